# Conda / Binder environment. Kept equal to pyproject.toml's dependencies plus the lab, grader, fast and dev
# extras by tests/test_project.py.
name: posegraph-lesson
channels:
  - conda-forge
dependencies:
  - python>=3.11
  - numpy>=1.26
  - scipy>=1.11
  - sympy>=1.12
  - matplotlib>=3.8
  - ipywidgets>=8.1
  - jupyterlab>=4.0
  - ipykernel>=6.29
  - nbformat>=5.9
  - qdldl-python>=0.1.9
  - jupyter_client>=8.0
  - pytest>=8.0
  - nbval>=0.11
  - nbclient>=0.10
  - cvxopt>=1.3.2
  - pymetis>=2023.1
  - pytest-xdist>=3.5
  - hypothesis>=6.100
  - ruff>=0.6
  - nbstripout>=0.7
  - nbgrader>=0.9.6
  - threadpoolctl>=3.1
  - playwright>=1.45
  - pip
  - pip:
      - -e .
