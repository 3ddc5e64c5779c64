"""Convergence matrix for the benchmark: every solver from every initial guess on every map.

For each map (the shared files and the seeded M3500 heading-noise variants of ``variants.py``) and
each initial guess (the file's poses, ``orientation_first``, ``chordal``): posegraph_lesson's
Gauss-Newton, Levenberg-Marquardt and Powell's dogleg with their defaults, and GTSAM's LM and
Dogleg with theirs, started from the same poses. Every final F is the lesson's F of the returned
poses. Then ``solve(init="auto")`` (what ``python -m posegraph_lesson solve FILE`` runs) and a table
of LM candidates (the damping schedule, the Gauss-Newton trial, the lookahead) on the same starts.
Times are single runs (the matrix has hundreds of cells): noisy, for orientation only.
"""

from __future__ import annotations

import time

import numpy as np
import peers
from variants import VARIANTS, load_variant

from posegraph_lesson import auto, datasets, linearize
from posegraph_lesson.optimize.problem import Problem
from posegraph_lesson.optimize.solvers import gauss_newton, levenberg_marquardt
from posegraph_lesson.optimize.trust_region import dogleg

MAPS = ["intel", "ring", "ring_groundtruth", "csail", "fr079", "m3500", "m3500a", "city10000", *VARIANTS]
INITS = ["file", "orientation_first", "chordal"]
OURS = {"GN": gauss_newton, "LM": levenberg_marquardt, "dogleg": dogleg}
#: LM candidates: label -> (solver, keywords). What each changes is said in the RESULTS text.
CANDIDATES = {
    "classic LM (Nielsen, lambda0 1e-5)": (levenberg_marquardt, {"try_gauss_newton": False}),
    "classic LM, lambda0 1e-2": (levenberg_marquardt, {"try_gauss_newton": False, "lambda_init": 1e-2}),
    "classic LM, D = I": (levenberg_marquardt, {"try_gauss_newton": False, "damping": "identity"}),
    "GN trial first, no lookahead": (levenberg_marquardt, {"lookahead": 0}),
    "GN trial + lookahead 1": (levenberg_marquardt, {"lookahead": 1}),
    "GN trial + lookahead 2 (default)": (levenberg_marquardt, {}),
    "dogleg, no lookahead": (dogleg, {"lookahead": 0}),
    "dogleg (default)": (dogleg, {}),
}
CANDIDATE_MAPS = ["ring", "intel", "m3500", "m3500a", "city10000", "m3500_h020"]
CANDIDATE_NOTES = """
What the candidates show:

- **Why LM needed many more solves than GN from a good guess** (ring, orientation_first): the first damped
  step, at lambda = 1e-5 with D = diag(H), is several times shorter than GN's although lambda is tiny. H has
  soft directions (a long loop bending as a whole) whose curvature is below 1e-5 diag(H), and the damping cuts
  exactly those. From that point GN's step raises F, the GN trials fail and back off, and Nielsen's rule lowers
  lambda by at most 3x per accepted step, so it takes a dozen steps to free the soft directions. Starting with
  the GN step (the column "GN trial first") removes this: GN's first step from a good guess is good.
- **Why LM crawled on intel from the file**: GN's first step raises F about 30x and its next two bring F far
  below the start (linearized, a rotation of a whole sub-trajectory overshoots its positions; the next step
  puts them back). A descent method rejects that first step, and its damped steps creep along the curved valley
  for hundreds of solves. No damping schedule changes that: a larger or smaller lambda0, D = I, a faster
  decrease of lambda (at most 10x per step instead of 3x) or lambda shrunk after every accepted GN step (the
  last two measured with a prototype) all stay in the hundreds.
- **The fix, the lookahead** (a watchdog, as in Chamberlain, Powell, Lemarechal and Pedersen, 1982; Ceres'
  non-monotonic steps are the same idea): after a GN trial that raises F, up to `lookahead` further GN steps are
  taken from there and the first point below the current F is kept. The kept points still decrease, so where GN
  diverges (the M3500 variants from the odometry guess) the excursion fails, the trials back off (1, 2, 4, ...
  accepted steps), and LM spends about what classic LM spends. Two steps suffice on every map here.
- **Dogleg** takes the same GN step inside its radius and the same lookahead; a rejected step only shrinks the
  radius and reuses the factorization, so on hard starts it needs fewer solves than it makes trials.
- Not measured: Moré's scaling (D = the running maximum of diag(H)) and geodesic acceleration; accepting a GN
  step by its actual decrease is what the lookahead does, with the decrease measured where the excursion ends.
"""


def load(name: str):
    return load_variant(name) if name in VARIANTS else datasets.load(name)


def _cell(F: float, solves: int | str, seconds: float, best: float) -> str:
    if not np.isfinite(F):
        return f"failed: {solves}"
    text = f"{F:.9g} ({solves}, {seconds:.2f} s)"
    return f"**{text}**" if F <= best * (1 + 1e-9) else text


def _gtsam(graph, x0, method: str) -> tuple[float, str, float]:
    run = peers.optimize(graph, peers.build(graph, x0), method)
    if run.poses is None:
        return float("nan"), run.error or "error", run.seconds
    return linearize.cost(graph, run.poses), f"{run.iterations} it.", run.seconds


def matrix_for_map(name: str, have_gtsam: bool) -> tuple[list[str], dict]:
    """The Markdown table of one map and its summary numbers."""
    graph = load(name)
    cells: dict[tuple[str, str], tuple[float, int | str, float]] = {}
    start_F = {}
    for init in INITS:
        problem = Problem.build(graph, init=init)
        start_F[init] = linearize.cost(graph, problem.initial_poses)
        for label, fn in OURS.items():
            t0 = time.perf_counter()
            r = fn(problem=problem, max_iterations=200 if label == "GN" else 1000)
            cells[init, label] = (r.cost, r.solves, time.perf_counter() - t0)
        if have_gtsam:
            for label, method in (("GTSAM LM", "lm"), ("GTSAM Dogleg", "dogleg")):
                cells[init, label] = _gtsam(graph, problem.initial_poses, method)
    t0 = time.perf_counter()
    best_run = auto.solve(graph)
    auto_cell = (best_run.cost, best_run.solves, time.perf_counter() - t0)
    finite = [c[0] for c in cells.values() if np.isfinite(c[0])] + [auto_cell[0]]
    best = min(finite)
    labels = list(OURS) + (["GTSAM LM", "GTSAM Dogleg"] if have_gtsam else [])
    out = [f"\n### {name}: {graph.n_poses} poses, {graph.n_edges} edges", "",
           "| start | initial F | " + " | ".join(labels) + " |", "|---|---:|" + "---:|" * len(labels)]
    for init in INITS:
        row = [_cell(*cells[init, lab], best) for lab in labels]
        out.append(f"| {init} | {start_F[init]:.6g} | " + " | ".join(row) + " |")
    out.append("")
    out.append(f"`solve` (init auto, LM; from {best_run.init_name}): {_cell(*auto_cell, best)}")
    gn_file, lm_file, dl_file = (cells["file", k] for k in ("GN", "LM", "dogleg"))
    summary = {"name": name, "best": best, "auto": auto_cell[0], "auto_solves": auto_cell[1],
               "auto_init": best_run.init_name, "gn": gn_file, "lm": lm_file, "dogleg": dl_file}
    return out, summary


def candidates_table(out: list[str]) -> None:
    out.append("\n### LM candidates: linear solves (final F relative to the best F of the row's map and start)\n")
    out.append("| map, start | " + " | ".join(CANDIDATES) + " |")
    out.append("|---|" + "---:|" * len(CANDIDATES))
    for name in CANDIDATE_MAPS:
        graph = load(name)
        for init in ("file", "orientation_first"):
            problem = Problem.build(graph, init=init)
            runs = {label: fn(problem=problem, **kw) for label, (fn, kw) in CANDIDATES.items()}
            best = min(r.cost for r in runs.values())
            row = [f"{r.solves} ({(r.cost - best) / best:+.0e})" if r.cost > best * (1 + 1e-9) else f"{r.solves}"
                   for r in runs.values()]
            out.append(f"| {name}, {init} | " + " | ".join(row) + " |")
            print(out[-1], flush=True)
    out.append(CANDIDATE_NOTES)


def convergence(args, out: list[str]) -> list[dict]:
    """All of the above, appended to ``out`` as Markdown; returns the per-map summaries."""
    have_gtsam = peers.import_gtsam() is not None and not args.no_gtsam
    out.append("\n## Convergence: every solver from every initial guess\n")
    out.append("Cell: final F (the lesson's) (linear solves for ours, GTSAM's iteration count for GTSAM; wall time of "
               "one run). Bold: within 1e-9 of the best F on that map. GN capped at 200 iterations, LM and dogleg at "
               "1000 iterations; GTSAM with its default parameters (100 iterations).")
    summaries = []
    for name in (args.matrix_maps.split(",") if args.matrix_maps else MAPS):
        lines, s = matrix_for_map(name, have_gtsam)
        out += lines
        summaries.append(s)
        print("\n".join(lines), flush=True)
    out.append("\n### Summary: from the file's guess, and the default `solve`\n")
    out.append("| map | best F | `solve` F | `solve` solves (all starts) | GN solves | LM solves | dogleg solves "
               "| LM F = GN F |")
    out.append("|---|---:|---:|---:|---:|---:|---:|---|")
    for s in summaries:
        same = "yes" if abs(s["lm"][0] - s["gn"][0]) <= 1e-9 * s["gn"][0] else "no"
        out.append(f"| {s['name']} | {s['best']:.9g} | {s['auto']:.9g} | {s['auto_solves']} | {s['gn'][1]} | "
                   f"{s['lm'][1]} | {s['dogleg'][1]} | {same} |")
    if not args.no_candidates:
        candidates_table(out)
    return summaries
