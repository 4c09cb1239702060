# The course kit. Every target sets up what is missing first: run `make lab` or `make test`
# on a fresh machine and nothing else is needed.
#
#   make lab [ARGS=...]   JupyterLab on labs/, headless; prints the URL
#   make test [PYTEST_ARGS=...]  the whole test suite
#   make release          regenerate labs/ from solutions/ with nbgrader
#   make export           regenerate src/rlcourse/reference/ from the solution notebooks
#   make lectures         run every lecture notebook in full mode into build/lectures/
#   make grade LAB=lab01 SUBMISSIONS=dir [OUT=grading] [WORKERS=n]  grade a whole class
#   make gradescope LAB=lab01   build/gradescope/<lab>.zip, an uploadable Gradescope autograder

SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.rlcourse-installed
RELEASE_DIR ?= labs
export PATH := $(CURDIR)/$(BIN):$(PATH)
export MUJOCO_GL ?= egl
# Slow pip and the CPU torch wheel: never let pip fetch a CUDA build.
PIP := $(BIN)/python -m pip --disable-pip-version-check

.PHONY: lab test testdeps release export lectures grade gradescope setup sysdeps clean help

help:
	@sed -n '1,12p' Makefile | sed 's/^# \{0,1\}//'

setup: $(STAMP)

# The venv is rebuilt when the pins or the package metadata change.
$(STAMP): requirements.txt pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if v == (3, 11) else \
	  f"Python 3.11 is required, but $(PYTHON) is {v[0]}.{v[1]}: run make PYTHON=python3.11 ...")'
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade "pip>=24" "setuptools>=68" wheel
	$(PIP) install --quiet -r requirements.txt
	$(PIP) install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)
	@echo "rlcourse is installed in $(VENV)"

# Headless MuJoCo rendering needs EGL (Mesa); the grader's sandbox needs bubblewrap. Both are
# installed from Debian where apt and root exist; elsewhere, say what is missing and go on
# (only videos need EGL; without bubblewrap the grader falls back to rlimits and says so).
sysdeps:
	@if ! command -v bwrap >/dev/null; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing bubblewrap for the grader's sandbox (apt-get)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq bubblewrap >/dev/null; \
	  else \
	    echo "warning: bubblewrap not found; the grader will run kernels without a sandbox"; \
	  fi; \
	fi
	@if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing EGL for headless MuJoCo rendering (apt-get)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 >/dev/null; \
	  else \
	    echo "warning: libEGL.so.1 not found; MuJoCo videos need it (Debian: apt-get install libegl1 libegl-mesa0)"; \
	  fi; \
	fi

# Containers and CI often run as root; JupyterLab refuses that without --allow-root.
lab: $(STAMP)
	$(BIN)/jupyter lab --no-browser --ServerApp.root_dir=labs \
	  $(if $(filter 0,$(shell id -u)),--allow-root) $(ARGS)

# Tests look at the grader's HTML feedback in a real headless browser.
testdeps:
	@if ! command -v chromium >/dev/null; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing chromium for the headless-browser tests (apt-get)"; \
	    (apt-get install -y -qq chromium >/dev/null 2>&1 || \
	     (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null)); \
	  else \
	    echo "warning: chromium not found; the headless-browser tests will be skipped"; \
	  fi; \
	fi

test: $(STAMP) testdeps
	$(BIN)/python -m pytest $(PYTEST_ARGS)

release: $(STAMP)
	@db=$$(mktemp -d)/release.db; cd autograder && for lab in ../solutions/lab*/; do \
	  ../$(BIN)/nbgrader generate_assignment $$(basename $$lab) --force --log-level=WARN \
	    --CourseDirectory.db_url=sqlite:///$$db \
	    --CourseDirectory.release_directory=$(abspath $(RELEASE_DIR)) || exit 1; \
	done; echo "$(RELEASE_DIR)/ regenerated from solutions/"

export: $(STAMP)
	$(BIN)/python -m rlcourse.export
	$(BIN)/python -m rlcourse.checks.oracles

OUT ?= grading
grade: $(STAMP)
	@test -n "$(LAB)" -a -n "$(SUBMISSIONS)" || { echo "usage: make grade LAB=lab01 SUBMISSIONS=dir [OUT=grading] [WORKERS=n]"; exit 2; }
	$(BIN)/rlcourse-grade batch $(LAB) $(SUBMISSIONS) --out $(OUT) $(if $(WORKERS),--workers $(WORKERS))

# The bundle holds the package, the lab's source and release, the hidden checks and the pins;
# setup.sh builds the same venv on Gradescope, run_autograder grades one submission.
gradescope: $(STAMP)
	@test -n "$(LAB)" || { echo "usage: make gradescope LAB=lab01"; exit 2; }
	@lab=$$($(BIN)/python -c "from rlcourse.grading.engine import find_lab; print(find_lab('$(LAB)'))") && \
	stage=build/gradescope/$$lab && rm -rf $$stage && mkdir -p $$stage/source/solutions $$stage/source/labs && \
	cp autograder/gradescope/setup.sh autograder/gradescope/run_autograder $$stage/ && \
	cp -r src autograder requirements.txt pyproject.toml README.md $$stage/source/ && \
	cp -r solutions/$$lab $$stage/source/solutions/ && cp -r labs/$$lab $$stage/source/labs/ && \
	echo $$lab > $$stage/source/LAB && \
	find $$stage \( -name __pycache__ -o -name "*.egg-info" \) -prune -exec rm -rf {} + && \
	rm -f build/gradescope/$$lab.zip && (cd $$stage && $(CURDIR)/$(BIN)/python -m zipfile -c ../$$lab.zip setup.sh run_autograder source) && \
	echo "build/gradescope/$$lab.zip: upload it as the autograder of $$lab on Gradescope"

lectures: $(STAMP)
	@mkdir -p build/lectures
	for nb in lectures/*.ipynb; do \
	  (cd lectures && ../$(BIN)/papermill --cwd . $$(basename $$nb) ../build/lectures/$$(basename $$nb) -p FAST False) || exit 1; \
	done

clean:
	rm -rf build .pytest_cache gradebook.db
