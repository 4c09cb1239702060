# The course kit. Every target sets up what is missing first: run `make lab` or `make test`
# on a fresh machine and nothing else is needed. `make help` lists the targets.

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

.PHONY: lab instructor test check-fast testdeps release export lectures grade report \
	gradescope student-kit setup sysdeps clean help site

# Each target's line that starts with `## ` is its help.
help: ## this list of targets
	@echo "make TARGET [VARIABLE=value ...]"; echo
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | \
	  sed -E 's/^([a-z-]+):.*## (.*)/\1\t\2/' | \
	  while IFS=$$'\t' read -r target text; do printf '  %-13s %s\n' "$$target" "$$text"; done

setup: $(STAMP) ## install the course into .venv (every target does it first)

# The venv is rebuilt when the pins, the package metadata or the install steps (this file)
# change; an unchanged pin makes pip a quick no-op.
$(STAMP): requirements.txt pyproject.toml Makefile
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
sysdeps: ## bubblewrap and EGL from Debian, where apt and root exist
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

# Students work in WORK (git-ignored): the released labs are copied there on the first run,
# a lab released later is added on the next one, and nothing already there is overwritten.
# The student's JupyterLab has nbgrader's instructor menus and server extensions turned off
# (jupyter/student/). Containers and CI often run as root; JupyterLab refuses that without
# --allow-root.
WORK ?= work
ROOT_FLAG = $(if $(filter 0,$(shell id -u)),--allow-root)
lab: $(STAMP) ## JupyterLab on your own copy of the labs (work/), headless; prints the URL [ARGS=...]
	@$(BIN)/python -m rlcourse.kit workspace $(RELEASE_DIR) $(WORK)
	JUPYTER_CONFIG_PATH=$(CURDIR)/jupyter/student $(BIN)/jupyter lab --no-browser \
	  --ServerApp.root_dir=$(WORK) $(ROOT_FLAG) $(ARGS)

# formgrader reads nbgrader_config.py from the folder the server starts in, and needs the
# course root (RLCOURSE_COURSE_ROOT, default: the checkout) inside the server's root.
instructor: $(STAMP) ## JupyterLab with nbgrader's formgrader on the course root [ARGS=...]
	cd autograder && ../$(BIN)/jupyter lab --no-browser \
	  --ServerApp.root_dir=$${RLCOURSE_COURSE_ROOT:-$(CURDIR)} $(ROOT_FLAG) $(ARGS)

# Tests look at the grader's HTML feedback and formgrader in a real headless browser, and
# grade into a real PostgreSQL gradebook (a throwaway server each test starts and stops).
testdeps: ## chromium and PostgreSQL for the browser and gradebook tests
	@if ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing chromium for the headless-browser tests (apt-get)"; \
	    (apt-get install -y -qq chromium >/dev/null 2>&1 || \
	     (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) || \
	     echo "warning: apt has no chromium package here (on Ubuntu it is a snap); the headless-browser tests will be skipped"); \
	  else \
	    echo "warning: chromium not found; the headless-browser tests will be skipped"; \
	  fi; \
	fi
	@if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing PostgreSQL for the gradebook tests (apt-get)"; \
	    (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null 2>&1 || \
	     (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null)); \
	  else \
	    echo "warning: PostgreSQL not found; the PostgreSQL gradebook tests will be skipped"; \
	  fi; \
	fi

test: $(STAMP) testdeps ## the whole suite, as CI runs it (over an hour on 2 cores) [PYTEST_ARGS=...]
	$(BIN)/python -m pytest $(PYTEST_ARGS)

check-fast: $(STAMP) ## the quick subset for contributors: lint and every test not marked slow
	$(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

release: $(STAMP) ## regenerate labs/ from solutions/ with nbgrader
	@db=$$(mktemp -d)/release.db; cd autograder && for lab in ../solutions/lab*/; do \
	  ../$(BIN)/nbgrader generate_assignment $$(basename $$lab) --force --log-level=WARN \
	    --CourseDirectory.db_url=sqlite:///$$db \
	    --CourseDirectory.release_directory=$(abspath $(RELEASE_DIR)) || exit 1; \
	done; echo "$(RELEASE_DIR)/ regenerated from solutions/"

export: $(STAMP) ## regenerate rlcourse.reference and the oracle data from the solutions
	$(BIN)/python -m rlcourse.export
	$(BIN)/python -m rlcourse.checks.oracles

site: $(STAMP) ## the reader's site in build/site/: executed lectures, student labs, benchmarks [FULL=1]
	$(BIN)/python -m rlcourse.site $(if $(FULL),--full)

OUT ?= grading
grade: $(STAMP) ## grade a class: LAB=lab01 SUBMISSIONS=dir [OUT=grading] [WORKERS=n] [COURSE=file] [GRADEBOOK=url]
	@test -n "$(LAB)" -a -n "$(SUBMISSIONS)" || { echo "usage: make grade LAB=lab01 SUBMISSIONS=dir [OUT=grading] [WORKERS=n] [COURSE=autograder/course.toml] [GRADEBOOK=sqlite:///path]"; exit 2; }
	$(BIN)/rlcourse-grade batch $(LAB) $(SUBMISSIONS) --out $(OUT) $(if $(WORKERS),--workers $(WORKERS)) \
	  $(if $(COURSE),--course $(COURSE)) $(if $(GRADEBOOK),--gradebook $(GRADEBOOK))

REPORT ?= report
report: $(STAMP) ## the class report: GRADED="grading/lab01 grading/lab02" [REPORT=report]
	@test -n "$(GRADED)" || { echo 'usage: make report GRADED="grading/lab01 grading/lab02 ..." [REPORT=report]'; exit 2; }
	$(BIN)/rlcourse-grade report $(REPORT) $(GRADED)

KIT ?= build/student-kit-$(UPTO)
student-kit: $(STAMP) ## what to hand a class up to a lab: UPTO=lab03 [KIT=build/student-kit-lab03]
	@test -n "$(UPTO)" || { echo "usage: make student-kit UPTO=lab03 [KIT=dir]"; exit 2; }
	$(BIN)/python -m rlcourse.kit student-kit $(UPTO) $(KIT)

# The bundle holds the package, the lab's source and release, the hidden checks and the pins;
# setup.sh builds the same venv on Gradescope, run_autograder grades one submission.
gradescope: $(STAMP) ## build/gradescope/<lab>.zip, an uploadable Gradescope autograder: LAB=lab01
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

lectures: $(STAMP) ## run every lecture in full mode into build/lectures/
	@mkdir -p build/lectures
	for nb in lectures/*.ipynb; do \
	  (cd lectures && ../$(BIN)/papermill --cwd . $$(basename $$nb) ../build/lectures/$$(basename $$nb) -p FAST False) || exit 1; \
	done

clean: ## remove build/, caches and the checkout's gradebook (never work/)
	rm -rf build .pytest_cache gradebook.db
