# The software every rule runs: this project's locked Python environment. `make setup` builds the
# same thing in .venv, which is how the workflow normally runs; this file serves `--use-conda`.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r ../../requirements.lock
      - -e ../..
