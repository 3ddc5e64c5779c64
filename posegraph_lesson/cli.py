"""Command line: ``python -m posegraph_lesson solve FILE ...`` (and ``grade`` for instructors).

``solve FILE`` with no options runs Levenberg-Marquardt from the ``auto`` initial guesses
(:mod:`posegraph_lesson.optimize.auto`: the chordal and orientation-first guesses, and the file's poses
when they start lower) and keeps the lowest optimum; ``--init file`` is the lesson's own start.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

#: The names of posegraph_lesson.optimize.initial.INITS and "auto" (spelled out: importing the package is slow
#: for --help).
INIT_CHOICES = ("auto", "file", "odometry", "spanning_tree", "orientation_first", "chordal")
#: --method choices (posegraph_lesson.optimize.result.METHODS, spelled out for the same reason) and how the first
#: line names them.
METHOD_NAMES = {"gauss_newton": "Gauss-Newton", "levenberg_marquardt": "Levenberg-Marquardt",
                "dogleg": "Powell's dogleg"}


def _solve(args: argparse.Namespace) -> int:
    from .core import io
    from .optimize import auto
    from .optimize import result as results

    try:
        graph = io.read_graph(args.file, skip_unknown=args.skip_unknown)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.file}: {graph.n_poses} poses, {graph.n_edges} edges; {METHOD_NAMES[args.method]}, "
          f"initial guess: {args.init}")
    t0 = time.perf_counter()
    try:
        cap = {} if args.max_iterations is None else {"max_iterations": args.max_iterations}  # else the solver's
        runs = auto.solve_from_each(graph, init=args.init, method=args.method, error=args.error,
                                    linear_solver=args.linear_solver, **cap)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - t0
    for r in runs:
        print(f"initial guess {r.init_name}: F = {r.initial_cost:.6f}" + (
            f" -> {r.cost:.6f} in {r.iterations} iterations ({r.stop_reason})" if len(runs) > 1 else ""))
    result = results.best_run(runs)
    if len(runs) > 1:
        print(f"kept: the run from {result.init_name} (lowest final F); its iterations:")
    print("\n".join(results.history_lines(result)))
    print(
        f"summary: poses {graph.n_poses}, edges {graph.n_edges}, init {result.init_name}, "
        f"initial F {result.initial_cost:.6f}, final F {result.cost:.6f}, iterations {result.iterations}, "
        f"linear solves {result.solves}, "
        f"time {elapsed:.3f} s, stop reason {result.stop_reason}"
    )
    try:  # an unwritable output path is the user's input too: one line, status 2
        if args.out:
            io.write_g2o(graph, args.out, poses=result.poses)
            print(f"wrote {args.out}")
        if args.plot:
            import matplotlib

            matplotlib.use("Agg")
            from .teach import plotting

            fig = plotting.plot_before_after(graph, result.problem.initial_poses, result)
            fig.savefig(args.plot, dpi=120)
            print(f"wrote {args.plot}")
    except (OSError, ValueError) as exc:
        print(f"error: cannot write the output: {exc}", file=sys.stderr)
        return 2
    return 0


def _grade(args: argparse.Namespace) -> int:
    from .grading.cli import main_grade

    return main_grade(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m posegraph_lesson", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="optimize a g2o/TORO pose graph file")
    s.add_argument("file")
    s.add_argument("--method", choices=tuple(METHOD_NAMES), default="levenberg_marquardt")
    s.add_argument("--init", choices=INIT_CHOICES, default="auto",
                   help="initial guess (default auto: the best of the chordal and orientation-first guesses, "
                        "and the file's poses when they start lower; 'file': the poses as read)")
    s.add_argument("--error", choices=("lesson", "logmap"), default="lesson")
    s.add_argument("--linear-solver", default="auto")
    s.add_argument("--max-iterations", type=int, default=None,
                   help="cap on the iterations (default: the solver's, 50 for Gauss-Newton, 1000 otherwise)")
    s.add_argument("--skip-unknown", action="store_true", help="skip unknown line tags with a warning")
    s.add_argument("--out", help="write the optimized graph as g2o")
    s.add_argument("--plot", help="save a PNG of the initial and optimized trajectories")
    s.set_defaults(func=_solve)
    g = sub.add_parser("grade", help="grade a folder of exercise submissions into a CSV",
                       description="Grade every *.ipynb under SUBMISSIONS (recursively) in confined kernels; "
                                   "write one CSV row per notebook and one feedback file per notebook in "
                                   "<out stem>_feedback/<submission>.txt beside the CSV.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g.add_argument("submissions", help="folder of submitted notebooks (never written to)")
    g.add_argument("--out", default="grades.csv", help="the CSV to write (outside SUBMISSIONS)")
    g.add_argument("--timeout", type=float, default=300.0, help="wall-clock seconds per submission")
    g.add_argument("--memory", type=float, default=2048.0, help="memory limit per kernel, MiB (0: none)")
    g.add_argument("--jobs", type=int, default=1, help="submissions graded at the same time")
    g.add_argument("--require-sandbox", action="store_true",
                   help="refuse to grade where the kernels cannot be confined (Landlock, Linux 5.13+)")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="grade on a Dask cluster: its scheduler's address (tcp://host:8786), or local:N to start "
                        "N worker processes here; the workers' threads replace --jobs (needs the cluster extra)")
    g.set_defaults(func=_grade)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
