# posegraph-lesson: `make lab` opens the course, `make test` runs the whole suite.
# Both create .venv when it is missing and install what they need when that is missing or older than pyproject.toml:
# `make lab` the course and JupyterLab (the `lab` extra), `make test` and `make instructor` also the grader,
# nbgrader and the test and book tools. One stamp per set of extras, so either order works.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The extras of the instructor's and developer's targets: `make test EXTRAS=dev,book,peers` adds GTSAM and g2o.
# book: the static book's tools (`make book`, tests/test_book.py).
EXTRAS ?= dev,book
LAB_EXTRAS := lab
comma := ,
STAMP := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))
LAB_STAMP := $(VENV)/.installed-$(subst $(comma),-,$(LAB_EXTRAS))
# Real maps: read from the shared folder next to the checkout when it exists (no network in tests/CI).
SHARED_DATA := $(abspath ../shared/datasets)
ifneq ($(wildcard $(SHARED_DATA)/README.md),)
export POSEGRAPH_LESSON_DATA ?= $(SHARED_DATA)
endif
export JUPYTER_PLATFORM_DIRS := 1
export OMP_NUM_THREADS := 1
export OPENBLAS_NUM_THREADS := 1
export PYDEVD_DISABLE_FILE_VALIDATION := 1

NBVAL := --nbval-current-env --nbval-sanitize-with tests/nbval_sanitize.cfg --nbval-cell-timeout=600 -p no:cacheprovider

.PHONY: lab test check instructor pytest nbval nbval-other-cpu notebooks exercises bench lint clean venv book book-pdf screenshots

venv: $(STAMP)
instructor: $(STAMP)

# .venv/.installed-<extras, dash-separated>: the package with those extras, the fast solvers and the kernel.
$(VENV)/.installed-%: pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "posegraph-lesson needs Python 3.11 or newer"'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[$(subst -,$(comma),$*)]'
	$(BIN)/python -m pip install --quiet --only-binary=cvxopt,pymetis -e '.[fast]' \
	  || echo "note: no cvxopt/pymetis wheel fits this machine; the solvers use qdldl instead (slower on large maps)"
	$(BIN)/python -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (posegraph-lesson)" >/dev/null
	touch $@

# The grader's Dask path (the cluster extra), for `make test` and `make pytest` only (tests/test_cluster.py): this
# explicit rule (not the pattern above) adds it to the venv after $(STAMP); `make lab` never installs it.
CLUSTER_STAMP := $(VENV)/.installed-cluster
$(CLUSTER_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[cluster]'
	touch $(CLUSTER_STAMP)

# JupyterLab refuses to run as root (containers, CI machines) unless told to.
ROOT_FLAG := $(shell [ "$$(id -u 2>/dev/null)" = 0 ] && echo --allow-root)

# The student's JupyterLab. LAB_CONFIG comes before the venv's own configuration: where `make test` has installed
# nbgrader into the same .venv, its menus, sidebar and server extensions stay out of the student's lab.
LAB_CONFIG := $(CURDIR)/tools/lab_config
lab: $(LAB_STAMP)
	JUPYTER_CONFIG_PATH=$(LAB_CONFIG) $(BIN)/jupyter lab --notebook-dir=. --LabApp.default_url='/lab/tree/notebooks/00_setup_and_notation.ipynb' $(ROOT_FLAG)

test: $(STAMP) $(CLUSTER_STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadscope tests
	$(BIN)/python -m pytest -q -n 2 --dist loadscope --nbval $(NBVAL) notebooks solutions
	$(BIN)/python -m pytest -q -n 2 --dist loadscope --nbval-lax $(NBVAL) exercises
	$(MAKE) --no-print-directory nbval-other-cpu

pytest: $(STAMP) $(CLUSTER_STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadscope tests

# The inner loop: the package's unit tests, without notebooks, kernels, real maps or browsers (markers set in
# tests/conftest.py). `make test` still runs everything.
check: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not slow and not browser and not integration and not realmap" tests

nbval: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadscope --nbval $(NBVAL) notebooks solutions

# Strict nbval once more under another OpenBLAS kernel, as on a student's CPU: the committed outputs must not
# depend on the rounding of the machine that executed them. Prescott (SSE3) rounds unlike the AVX2/AVX-512
# kernels OpenBLAS picks on today's x86-64; `make nbval-other-cpu OTHER_CPU=Haswell` tries another one.
# The first command checks that the variable reaches the kernels nbval starts and changes the BLAS kernel.
OTHER_CPU ?= Prescott
nbval-other-cpu: $(STAMP)
	OPENBLAS_CORETYPE=$(OTHER_CPU) $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_blas_kernel.py
	OPENBLAS_CORETYPE=$(OTHER_CPU) $(BIN)/python -m pytest -q -n 2 --dist loadscope --nbval $(NBVAL) notebooks solutions

# Re-execute the committed notebooks top to bottom (they are stored with outputs for nbval).
notebooks: $(STAMP)
	$(BIN)/python tools/execute_notebooks.py notebooks/*.ipynb solutions/*.ipynb

# Regenerate the student exercises from the solutions (the single source).
exercises: $(STAMP)
	$(BIN)/python -m posegraph_lesson.grading.generator solutions exercises

# The course as a static HTML site: _build/book/html/index.html (BOOK_REPOSITORY_URL: see book/build.py).
book: $(STAMP)
	$(BIN)/python book/build.py --out _build/book

# The book on paper: every page printed by Chromium, in reading order, in one PDF (_build/book/course.pdf).
book-pdf: book
	$(BIN)/python book/pdf.py --site _build/book/html --out _build/book/course.pdf

# The README's picture of what a student sees first (docs/first_notebook.png), taken by the browser test's landing
# case: retake it when notebook 00, the lab's configuration or JupyterLab changes. The book's pictures
# (docs/book_*.png) are taken by its dark-mode test.
screenshots: $(STAMP)
	POSEGRAPH_LESSON_SCREENSHOT=$(CURDIR)/docs/first_notebook.png $(BIN)/python -m pytest -q -p no:cacheprovider \
	  -m browser tests/test_browser.py -k make-lab-landing
	POSEGRAPH_LESSON_BOOK_SCREENSHOTS=$(CURDIR)/docs $(BIN)/python -m pytest -q -p no:cacheprovider \
	  -m browser tests/test_book_reader.py -k dark

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py
	$(BIN)/python benchmarks/grade_bench.py

lint: $(STAMP)
	$(BIN)/ruff check posegraph_lesson tests benchmarks tools notebooks solutions book

clean:
	rm -rf $(VENV) .pytest_cache _build
