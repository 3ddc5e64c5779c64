# Conda / Binder environment: the student's, what `make lab` installs (no test, grading or book tools). Kept equal
# to pyproject.toml's dependencies plus the lab and fast extras by tests/test_project.py.
name: posegraph-lesson
channels:
  - conda-forge
dependencies:
  - python>=3.11
  - numpy>=1.26
  - scipy>=1.11
  - sympy>=1.12
  - matplotlib>=3.8
  - pillow>=9.1
  - ipywidgets>=8.1
  - jupyterlab>=4.0
  - ipykernel>=6.29
  - qdldl-python>=0.1.9
  - numba>=0.59
  - cvxopt>=1.3.2
  - pymetis>=2023.1
  - pip
  - pip:
      - -e .
