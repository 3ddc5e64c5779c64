"""Project-level checks: the environment files agree, CI runs the README's command, the public API exists."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import posegraph_lesson

ROOT = Path(__file__).resolve().parents[1]
REQUIREMENT = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)\s*>=\s*(?P<bound>[0-9][0-9A-Za-z.]*)$")


#: conda-forge names that differ from the PyPI names.
CONDA_TO_PYPI = {"qdldl-python": "qdldl"}


def normalize(name: str) -> str:
    """PEP 503 name normalization; conda-forge names mapped to their PyPI names."""
    n = re.sub(r"[-_.]+", "-", name).lower()
    return CONDA_TO_PYPI.get(n, n)


def parse_requirements(lines: list[str]) -> dict[str, str]:
    """``{name: lower bound}`` of ``name>=X`` lines (a platform marker after ``;`` is allowed); pins etc. fail."""
    out = {}
    for line in lines:
        m = REQUIREMENT.match(line.split(";", 1)[0].strip())
        assert m, f"not a lower-bounded requirement: {line!r}"
        name = normalize(m["name"])
        assert name not in out, f"{name} listed twice"
        out[name] = m["bound"]
    return out


def environment_yml() -> tuple[dict[str, str], list[str], list[str]]:
    """A minimal reader for environment.yml: (conda dependencies, pip entries, channels).

    Only the shapes this file uses: top-level keys, ``- item`` lists, one nested ``- pip:`` list.
    """
    conda: list[str] = []
    pip: list[str] = []
    channels: list[str] = []
    section = None
    in_pip = False
    for raw in (ROOT / "environment.yml").read_text().splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        if not line.startswith((" ", "-")):
            section = line.split(":", 1)[0].strip()
            in_pip = False
            continue
        item = line.strip()
        assert item.startswith("- "), f"unexpected environment.yml line: {raw!r}"
        item = item[2:].strip()
        indent = len(line) - len(line.lstrip())
        if section == "channels":
            channels.append(item)
        elif section == "dependencies":
            if item == "pip:":
                in_pip, pip_indent = True, indent
            elif in_pip and indent > pip_indent:
                pip.append(item)
            else:
                in_pip = False
                conda.append(item)
    return conda, pip, channels  # type: ignore[return-value]


@pytest.fixture(scope="module")
def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


SELF_EXTRAS = re.compile(r"^posegraph_lesson\[(?P<extras>[a-z,]+)\]$")


def extra_requirements(extras: dict[str, list[str]], name: str) -> list[str]:
    """The requirements of one extra, with ``posegraph_lesson[a,b]`` expanded into extras a and b."""
    out: list[str] = []
    for line in extras[name]:
        m = SELF_EXTRAS.match(line)
        for req in (r for e in m["extras"].split(",") for r in extra_requirements(extras, e)) if m else [line]:
            if req not in out:
                out.append(req)
    return out


def test_environment_yml_equals_pyproject(pyproject):
    conda, pip, channels = environment_yml()
    project = pyproject["project"]
    extras = project["optional-dependencies"]
    # The student's environment (Binder, conda): what `make lab` installs.
    wanted = parse_requirements(project["dependencies"] + extras["fast"] + extra_requirements(extras, "lab"))
    # python and pip are the conda environment's own; python's bound is pyproject's requires-python.
    rest = [c for c in conda if normalize(c.split(">")[0].split("=")[0]) not in ("python", "pip")]
    assert parse_requirements(rest) == wanted
    pythons = [c for c in conda if c.replace(" ", "").startswith("python")]
    assert pythons == [f"python{project['requires-python']}"]
    assert "pip" in conda
    assert pip == ["-e ."]
    assert channels == ["conda-forge"]


TOOLS = ("pytest", "nbval", "nbclient", "jupyter-client", "nbgrader", "jupyterlab")


def test_pyproject_dependencies_are_lower_bounded(pyproject):
    deps = parse_requirements(pyproject["project"]["dependencies"])
    for needed in ("numpy", "scipy", "sympy", "matplotlib", "ipywidgets"):
        assert needed in deps, needed
    assert not set(TOOLS) & set(deps), "test, grading and lab tools belong in the extras"
    extras = pyproject["project"]["optional-dependencies"]
    dev = parse_requirements(extra_requirements(extras, "dev"))
    assert {"hypothesis", *TOOLS} <= set(dev)
    assert {"jupyter-client", "nbformat"} <= set(parse_requirements(extras["grader"]))
    assert pyproject["project"]["requires-python"] == ">=3.11"


def test_dask_is_in_the_cluster_extra_only(pyproject):
    """The grader's Dask path is the instructor's: never in what students (or `make lab`) install."""
    project = pyproject["project"]
    extras = project["optional-dependencies"]
    dask = {"dask", "distributed"}
    assert dask <= set(parse_requirements(extra_requirements(extras, "cluster")))
    for name in ("lab", "grader", "dev"):
        assert not dask & set(parse_requirements(extra_requirements(extras, name))), name
    assert not dask & set(parse_requirements(project["dependencies"]))


def _runtime_closure(name: str, seen: set[str]) -> None:
    """Add ``name`` and everything its installed metadata requires without an extra (markers evaluated)."""
    from importlib import metadata

    from packaging.requirements import Requirement

    key = normalize(name)
    if key in seen:
        return
    seen.add(key)
    try:
        requires = metadata.requires(name) or []
    except metadata.PackageNotFoundError:
        return
    for line in requires:
        req = Requirement(line)
        if req.marker is None or req.marker.evaluate({"extra": ""}):
            _runtime_closure(req.name, seen)


def test_plain_install_pulls_no_test_or_grading_tools():
    """What ``pip install .`` resolves (this install's own metadata, followed through the installed packages)."""
    pytest.importorskip("packaging")
    seen: set[str] = set()
    _runtime_closure("posegraph_lesson", seen)
    assert {"numpy", "scipy", "matplotlib", "ipywidgets"} <= seen
    assert not seen & {"pytest", "nbval", "nbclient", "jupyter-client", "nbgrader", "dask", "distributed"}, sorted(seen)


def test_ci_runs_make_test():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [line.strip() for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert any(c == "make test" or c.startswith("make test ") for c in commands), commands
    assert (ROOT / ".ci" / "run").stat().st_mode & 0o111, ".ci/run must be executable"


def test_makefile_has_the_readme_targets():
    makefile = (ROOT / "Makefile").read_text()
    for target in ("lab", "test"):
        assert re.search(rf"^{target}:", makefile, re.MULTILINE), target


def test_readme_opens_with_the_two_commands():
    head = "\n".join((ROOT / "README.md").read_text().splitlines()[:15])
    assert re.search(r"^make lab\b", head, re.MULTILINE)
    assert re.search(r"^make test\b", head, re.MULTILINE)


@pytest.mark.parametrize(
    "name", ["read_graph", "write_g2o", "cost", "gauss_newton", "levenberg_marquardt", "PoseGraph", "SolverResult"]
)
def test_public_api_at_top_level(name):
    obj = getattr(posegraph_lesson, name)
    assert callable(obj)
    assert name in posegraph_lesson.__all__


def test_public_api_is_the_submodules_objects():
    from posegraph_lesson import graph, io, linearize, solvers

    assert posegraph_lesson.read_graph is io.read_graph
    assert posegraph_lesson.write_g2o is io.write_g2o
    assert posegraph_lesson.cost is linearize.cost
    assert posegraph_lesson.gauss_newton is solvers.gauss_newton
    assert posegraph_lesson.levenberg_marquardt is solvers.levenberg_marquardt
    assert posegraph_lesson.PoseGraph is graph.PoseGraph
    assert posegraph_lesson.SolverResult is solvers.SolverResult


def test_result_has_the_documented_fields():
    graph, _ = posegraph_lesson.synthetic.lesson_arc(n=8)
    result = posegraph_lesson.gauss_newton(graph)
    for field in ("poses", "cost", "iterations", "stop_reason", "history"):
        assert hasattr(result, field), field
    assert result.poses.shape == (8, 3)


# --------------------------------------------------------------------------------------------------
# The product speaks of the course alone, and stays readable
# --------------------------------------------------------------------------------------------------

#: What the product must not say: tracker and team talk a reader of the repository has never seen.
TRACKER_WORDS = re.compile(
    r"\bissues? #?[0-9]|\bdone[ _-]?when\b|\bconftest\b|\btracker\b|\bengineers?\b|\bthe lead\b|\bthis session\b"
    r"|\bnb[ab]\b|\b(?:arch|conv|grader|lead|robust|manifold|book) ?->",  # the team's notes: "conv -> arch: ..."
    re.IGNORECASE,
)
#: Where the product lives (the notebooks' and exercises' cell sources, the code, the tests).
PRODUCT = ("posegraph_lesson", "notebooks", "solutions", "exercises", "tests", "benchmarks")


def product_lines() -> list[tuple[str, int, str]]:
    """(file, line, text) of every line of the product's text files (notebook cells line by line)."""
    out = []
    for top in PRODUCT:
        for path in sorted((ROOT / top).rglob("*")):
            if not path.is_file() or ".ipynb_checkpoints" in path.parts or path.suffix not in (".py", ".ipynb", ".md"):
                continue
            rel = str(path.relative_to(ROOT))
            if path.suffix == ".ipynb":
                cells = json.loads(path.read_text())["cells"]
                for k, cell in enumerate(cells):
                    for n, text in enumerate("".join(cell["source"]).splitlines(), 1):
                        out.append((f"{rel} cell {k}", n, text))
            else:
                out.extend((rel, n, text) for n, text in enumerate(path.read_text().splitlines(), 1))
    return out


def test_no_tracker_words_in_the_product():
    """No work-item numbers, acceptance-criteria headings, conftest names or team talk in the product."""
    this = str(Path(__file__).relative_to(ROOT))
    hits = [
        f"{where}:{n}: {text.strip()[:100]}"
        for where, n, text in product_lines()
        if where != this
        and TRACKER_WORDS.search(text)
        and not re.match(r"\s*from conftest import ", text)  # pytest's own plumbing, not prose
    ]
    assert not hits, "tracker words in the product:\n" + "\n".join(hits)


def test_the_tracker_word_check_can_fail():
    # Spelled in pieces so that this file itself does not read as tracker text to plain searches.
    for text in ("see iss" + "ue 2", "Done" + " when: it works", "tests/conftest" + ".OPTIMA", "the lead engineer said",
                 "conv -> arch: ok", "nbb: re-run"):
        assert TRACKER_WORDS.search(text), text
    for text in ("an issue with the gauge", "what is done, when the step is small", "a Jupyter session",
                 "a robust kernel", "the grader's report", "the manifold update x -> x Exp(dx)"):
        assert not TRACKER_WORDS.search(text), text


def body_lengths(source: str) -> list[tuple[str, int, int]]:
    """(name, line, body lines) of every function in ``source``, the docstring left out."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and isinstance(
                body[0].value.value, str
            ):
                body = body[1:]
            if body:
                out.append((node.name, node.lineno, node.end_lineno - body[0].lineno + 1))
    return out


MAX_MODULE_LINES = 450
MAX_BODY_LINES = 60


def test_modules_and_functions_stay_short():
    """No module of the package over 450 lines, no function body over 60 (docstring aside)."""
    long = []
    for path in sorted((ROOT / "posegraph_lesson").rglob("*.py")):
        source = path.read_text()
        rel = path.relative_to(ROOT)
        if len(source.splitlines()) > MAX_MODULE_LINES:
            long.append(f"{rel}: {len(source.splitlines())} lines")
        long += [f"{rel}:{line} {name}: body of {n} lines"
                 for name, line, n in body_lengths(source) if n > MAX_BODY_LINES]
    assert not long, "over the size limits:\n" + "\n".join(long)


def test_body_length_leaves_out_the_docstring():
    source = 'def f():\n    """Doc\n\n    more doc.\n    """\n    a = 1\n    return a\n\n\ndef g():\n    return 2\n'
    assert body_lengths(source) == [("f", 1, 2), ("g", 10, 1)]


def package_imports() -> dict[str, set[str]]:
    """Each package module and the package modules it imports anywhere (top level or in a function)."""
    files = (ROOT / "posegraph_lesson").rglob("*.py")
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p for p in files}
    edges: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
                found |= {t for t in [target] + [f"{target}.{a.name}" for a in node.names] if t in modules}
            elif isinstance(node, ast.ImportFrom | ast.Import):
                names = [node.module] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                found |= {n for n in names if n in modules}
        edges[name] = found - {name, "posegraph_lesson"}
    return edges


def test_no_import_cycle_in_the_package():
    """Counting imports inside functions too: a lazy import that hides a cycle is still a cycle."""
    edges = package_imports()
    assert "posegraph_lesson.core.se2" in edges["posegraph_lesson.core.io"]  # the scan sees imports
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(path[path.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [module])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


#: The sub-packages in layer order, and which sub-packages each may import (besides itself).
LAYERS = {
    "core": set(),
    "optimize": {"core"},
    "analysis": {"core", "optimize"},
    "teach": {"core", "optimize", "analysis"},
    "exercises": {"core", "optimize", "analysis", "teach"},
    "grading": {"core", "optimize", "analysis", "teach", "exercises"},
}
#: Imports against the layering that are still to be moved (each is a module-to-module edge); none at present.
LAYERING_EXCEPTIONS: set[tuple[str, str]] = set()


def layering_violations(edges: dict[str, set[str]]) -> set[tuple[str, str]]:
    """(importer, imported) pairs of package modules that break :data:`LAYERS` (the top-level modules aside)."""
    def layer(module: str) -> str | None:
        parts = module.split(".")
        return parts[1] if len(parts) > 2 else None  # posegraph_lesson.<layer>.<module>; None: top level

    bad = set()
    for importer, imported in edges.items():
        for target in imported:
            src, dst = layer(importer), layer(target)
            if src is None or dst is None or dst == src or target == f"posegraph_lesson.{dst}":
                continue  # the top level (cli, __init__) may import anything; a sub-package's __init__ holds no code
            if dst not in LAYERS[src]:
                bad.add((importer, target))
    return bad


def test_the_package_keeps_its_layers():
    """core imports only core; optimize builds on core; analysis on both; teach on those; exercises on all but
    grading; grading on everything; only the command line imports grading."""
    edges = package_imports()
    assert set(LAYERS) == {p.name for p in (ROOT / "posegraph_lesson").iterdir() if (p / "__init__.py").exists()}
    bad = layering_violations(edges)
    assert bad <= LAYERING_EXCEPTIONS, "imports against the layering:\n" + "\n".join(
        f"{a} -> {b}" for a, b in sorted(bad - LAYERING_EXCEPTIONS))
    assert LAYERING_EXCEPTIONS <= bad, f"no longer needed, drop from LAYERING_EXCEPTIONS: {LAYERING_EXCEPTIONS - bad}"
    users_of_grading = {a for a, targets in edges.items() for b in targets
                        if b.startswith("posegraph_lesson.grading") and not a.startswith("posegraph_lesson.grading")}
    assert users_of_grading <= {"posegraph_lesson.cli"}, users_of_grading


def test_the_layering_check_can_fail():
    edges = {"posegraph_lesson.core.se2": {"posegraph_lesson.optimize.solvers"},
             "posegraph_lesson.exercises.ex01": {"posegraph_lesson.grading.grader", "posegraph_lesson.core.se2"},
             "posegraph_lesson.teach.plotting": {"posegraph_lesson.analysis.covariance", "posegraph_lesson.core"},
             "posegraph_lesson.cli": {"posegraph_lesson.grading.cli"}}
    assert layering_violations(edges) == {("posegraph_lesson.core.se2", "posegraph_lesson.optimize.solvers"),
                                          ("posegraph_lesson.exercises.ex01", "posegraph_lesson.grading.grader")}


def test_importing_the_package_loads_no_heavy_module():
    """``import posegraph_lesson`` is instant: SymPy, Matplotlib and the grader load when a module needs them."""
    code = ("import sys, posegraph_lesson as p\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('sympy', 'matplotlib', 'ipywidgets')\n"
            "               or m.startswith('posegraph_lesson.'))\n"
            "assert not heavy, heavy\n"
            "from posegraph_lesson import se2, solvers, plotting, symbolic, gauss_newton, solve\n"
            "assert se2 is sys.modules['posegraph_lesson.core.se2'] and solve is p.optimize.auto.solve\n"
            "assert callable(solve) and gauss_newton is solvers.gauss_newton and plotting.plt and symbolic.sp\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
