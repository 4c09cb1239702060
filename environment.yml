# The conda route: `conda env create -f environment.yml && conda activate rlcourse`.
# Versions are pinned in requirements.txt alone; this file only names Python and pip.
# tests/test_environment.py fails if the two routes drift apart.
name: rlcourse
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r requirements.txt
      - -e .
