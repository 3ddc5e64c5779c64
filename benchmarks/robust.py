"""Benchmark: robust kernels against wrong loop closures, beside GTSAM's ``noiseModel.Robust``.

For each map (M3500, ring, a seeded manhattan world like Vertigo's cityRing, intel, city10000) and
each outlier setting (1, 10, 100, 1000 random wrong closures; 10 and 100 repeated ones in groups of
10; :func:`posegraph_lesson.core.synthetic.add_outliers`) and seed, every solver starts from the
**odometry** guess (which the outliers do not move) and reports:

* ``rms opt``: position RMS [m] against the same solver family's optimum of the outlier-free graph
  (ours: LM with the lesson's error; GTSAM: its LM with its log-map error), anchored at pose 0;
* ``rms truth``: position RMS against the ground truth (ring, M3500, the synthetic world), pose 0
  aligned; the outlier-free optimum's own value is in the reference line;
* ``precision`` / ``recall`` of the loop closures the kernel turned off (final weight < 0.1);
* iterations (linear solves) and wall time.

Kernels use their default scales (:data:`posegraph_lesson.optimize.robust.DEFAULT_SCALES`) on the loop closures
(odometry quadratic), GTSAM the same kernel with the same scale (its mEstimators share our
conventions; its weights are recomputed from its final poses with the log-map error). Least squares is
LM capped at ``--ls-iterations``. A second table compares the time of one iteration's work with each kernel
to least squares, side by side, medians of ``--repeats`` rounds taking turns (see :func:`per_iteration`).
The tables go to stdout and to a marked section of ``RESULTS.md``.

``--pipeline`` runs the other comparison instead (:mod:`robust_pipeline`): ``robust_solve``, GNC-TLS and
GNC-GM beside GTSAM's ``GncOptimizer`` and DCS, on random wrong closures and on consistent groups.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from posegraph_lesson import datasets, linearize, peers, robust, se2, synthetic  # noqa: E402
from posegraph_lesson.core.metrics import position_rms  # noqa: E402
from posegraph_lesson.optimize.initial import initial_guess  # noqa: E402
from posegraph_lesson.optimize.objective import Objective  # noqa: E402
from posegraph_lesson.optimize.problem import Problem  # noqa: E402
from posegraph_lesson.optimize.solvers import levenberg_marquardt  # noqa: E402

KERNELS = ["huber", "cauchy", "geman_mcclure", "dcs"]  # --kernels narrows it
GTSAM_KERNELS = {"huber": "Huber", "cauchy": "Cauchy", "geman_mcclure": "GemanMcClure", "dcs": "DCS"}
SETTINGS = [("random", 1), ("random", 10), ("random", 100), ("random", 1000), ("repeated", 10), ("repeated", 100)]
BEGIN, END = "<!-- robust benchmark: begin -->", "<!-- robust benchmark: end -->"
REJECTED = 0.1  # a weight below this counts as "turned off"


def load_map(name: str) -> tuple[object, np.ndarray | None]:
    """The graph and its ground truth (None when there is none)."""
    if name == "world":
        return synthetic.manhattan_world(2000, seed=0)
    graph = datasets.load(name)
    truth = datasets.ground_truth(name) if name in ("m3500", "ring") else None
    return graph, truth


def aligned_truth(truth: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The truth moved rigidly so that its pose 0 is ``poses[0]`` (the anchor)."""
    rel = se2.relative_pose(np.broadcast_to(truth[0], truth.shape), truth)
    return se2.compose(np.broadcast_to(poses[0], truth.shape), rel)


def precision_recall(weights: np.ndarray | None, outliers: np.ndarray) -> tuple[float, float]:
    if weights is None:
        return float("nan"), float("nan")
    return robust.rejection_scores(weights, outliers, REJECTED)


def gtsam_robust_lm(graph, poses: np.ndarray, kernel: str | None, mask: np.ndarray, max_iterations: int):
    """GTSAM LM with ``noiseModel.Robust`` on the masked edges; (poses, iterations, seconds)."""
    gtsam = peers.gtsam_module()
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in enumerate(poses.tolist()):
        values.insert(k, gtsam.Pose2(*p))
    scale = robust.DEFAULT_SCALES.get(kernel or "", 0.0)
    for m in range(graph.n_edges):
        noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
        if kernel is not None and mask[m]:
            est = getattr(gtsam.noiseModel.mEstimator, GTSAM_KERNELS[kernel]).Create(scale)
            noise = gtsam.noiseModel.Robust.Create(est, noise)
        fg.add(gtsam.BetweenFactorPose2(int(graph.i[m]), int(graph.j[m]), gtsam.Pose2(*graph.z[m].tolist()), noise))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*poses[0].tolist()), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    dt = time.perf_counter() - t0
    return peers.gtsam_poses(result, graph.n_poses), int(opt.iterations()), dt


def run_ours(graph, kernel: str | None, max_iterations: int):
    t0 = time.perf_counter()
    r = levenberg_marquardt(graph, init="odometry", kernel=kernel, max_iterations=max_iterations)
    return r.poses, r.weights, r.iterations, time.perf_counter() - t0, r.stop_reason


def gtsam_weights(graph, poses: np.ndarray, kernel: str | None, mask: np.ndarray) -> np.ndarray | None:
    if kernel is None:
        return None
    s = linearize.edge_costs(graph, poses, error="logmap")
    w = np.ones(graph.n_edges)
    w[mask] = robust.make_kernel(kernel).weight(s[mask])
    return w


def bench_map(name: str, args, rows: list[dict]) -> dict:
    graph, truth = load_map(name)
    ref = levenberg_marquardt(graph, init="odometry")
    refs = {"ours": ref.poses}
    x0 = initial_guess(graph, "odometry")  # what init="odometry" starts ours from
    use_gtsam = peers.have_gtsam() and not args.no_gtsam
    if use_gtsam:
        refs["gtsam"] = gtsam_robust_lm(graph, x0, None, np.zeros(graph.n_edges, bool), args.max_iterations)[0]
    line = {"map": name, "poses": graph.n_poses, "edges": graph.n_edges,
            "ref_truth": position_rms(ref.poses, aligned_truth(truth, ref.poses)) if truth is not None else None}
    print(f"## {name}: {graph.n_poses} poses, {graph.n_edges} edges; outlier-free LM optimum F = {ref.cost:.6g}"
          + (f", {line['ref_truth']:.4f} m RMS from the truth" if truth is not None else ""), flush=True)
    big = graph.n_poses >= 5000
    for kind, count in SETTINGS:
        if (kind == "repeated" and count > graph.n_poses // 4) or (big and count > args.big_max_outliers):
            continue
        # 1000 random closures fill the factor of H (each joins two far places): fewer seeds there.
        for seed in (args.big_seeds if big or count >= 1000 else args.seeds):
            go, out = synthetic.add_outliers(graph, count, kind=kind, seed=seed)
            mask = go.is_loop_closure
            for kernel in (None, *KERNELS):
                cap = args.ls_iterations if kernel is None else args.max_iterations
                poses, w, its, dt, stop = run_ours(go, kernel, cap)
                rows.append(row(name, kind, count, seed, "ours", kernel, poses, w, out, its, dt, refs["ours"], truth,
                                stop == "max_iterations"))
                if use_gtsam and (kernel is None or kernel in GTSAM_KERNELS):
                    gp, gits, gdt = gtsam_robust_lm(go, x0, kernel, mask, cap)
                    rows.append(row(name, kind, count, seed, "gtsam", kernel, gp, gtsam_weights(go, gp, kernel, mask),
                                    out, gits, gdt, refs["gtsam"], truth, gits >= cap))
                r = rows[-1 - (use_gtsam and (kernel is None or kernel in GTSAM_KERNELS))]
                print(f"  {kind} {count} seed {seed} {kernel or 'LS'}: rms {r['rms']:.4g} m, "
                      f"P/R {r['precision']:.2f}/{r['recall']:.2f}, {its} it, {dt:.2f} s", flush=True)
    return line


def row(name, kind, count, seed, who, kernel, poses, w, out, its, dt, ref, truth, capped) -> dict:
    p, r = precision_recall(w, out)
    return {
        "map": name, "kind": kind, "count": count, "seed": seed, "who": who, "kernel": kernel or "LS",
        "rms": position_rms(poses, ref),
        "rms_truth": position_rms(poses, aligned_truth(truth, poses)) if truth is not None else float("nan"),
        "precision": p, "recall": r, "iterations": its, "time": dt, "capped": capped,
        "min_inlier_w": float(w[~out].min()) if w is not None else float("nan"),
        "max_outlier_w": float(w[out].max()) if w is not None and out.any() else float("nan"),
    }


def per_iteration(name: str, args) -> list[str]:
    """Time of one iteration's work with each kernel vs plain least squares, on the map with 100 random outliers.

    One iteration = assemble H and g (weights included) + factor and solve + F at the new point, at the
    odometry guess, through the solvers' own :class:`~posegraph_lesson.optimize.objective.Objective`: the same work
    for every kernel (an LM run's time per solve would also count which steps it rejects).
    """
    graph, _ = load_map(name)
    go, _ = synthetic.add_outliers(graph, 100, kind="random", seed=0)
    problem = Problem.build(go, init="odometry")
    objs = {lab: Objective(problem, kernel=None if lab == "LS" else lab) for lab in ("LS", *KERNELS)}
    x = problem.initial_poses

    def one(obj):
        H, g, _ = obj.assemble(x)
        dx = obj.solve(H, g)
        return obj.cost(obj.retract(x, dx))

    times: dict[str, list[float]] = {lab: [] for lab in objs}
    for _ in range(args.repeats):
        for lab, obj in objs.items():
            t0 = time.perf_counter()
            for _ in range(args.timing_iterations):
                one(obj)
            times[lab].append((time.perf_counter() - t0) / args.timing_iterations)
    med = {lab: float(np.median(v)) for lab, v in times.items()}
    return [f"| {name} | {lab} | {1e3 * med[lab]:.1f} | {med[lab] / med['LS']:.2f} |" for lab in times]


def fmt(v: float, spec: str = ".3g") -> str:
    return "-" if not np.isfinite(v) else format(v, spec)


def table_row(sel: list[dict], count: int, kind: str, label: str) -> str:
    """One Markdown row: medians over the seeds, the worst seed's rms, P/R and weights."""
    rms = np.array([r["rms"] for r in sel])
    cap = " (cap)" if any(r["capped"] for r in sel) else ""
    pr = f"{fmt(min(r['precision'] for r in sel), '.2f')} / {fmt(min(r['recall'] for r in sel), '.2f')}"
    w = f"{fmt(min(r['min_inlier_w'] for r in sel), '.2g')} / {fmt(max(r['max_outlier_w'] for r in sel), '.2g')}"
    its = int(np.median([r["iterations"] for r in sel]))
    return (f"| {count} {kind} | {label} | {fmt(np.median(rms))} / {fmt(rms.max())} | "
            f"{fmt(np.median([r['rms_truth'] for r in sel]))} | {pr} | {w} | {its}{cap} | "
            f"{np.median([r['time'] for r in sel]):.2f} |")


def tables(rows: list[dict], lines: list[dict], timing: list[str], args) -> list[str]:
    out = [BEGIN, "", "## Robust kernels against wrong loop closures (`benchmarks/robust.py`)", "",
           f"- Date: {_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}; command: "
           f"`python benchmarks/robust.py {' '.join(sys.argv[1:])}`".rstrip(),
           "- Every run starts from the **odometry** guess (the files' own vertices; the synthetic world's chained "
           "odometry), which the outliers do not move; anchored pose 0 (GTSAM: a prior of sigma 1e-4).",
           f"- Default scales {robust.DEFAULT_SCALES} on the loop closures; odometry quadratic. LS = plain LM, "
           f"capped at {args.ls_iterations} solves; kernels capped at {args.max_iterations}.",
           "- Medians over seeds " + ", ".join(map(str, args.seeds)) + " (maps of 5000 poses or more, and 1000 "
           "outliers: seeds " + ", ".join(map(str, args.big_seeds)) + "; those maps stop at "
           f"{args.big_max_outliers} outliers); 'worst' = the worst seed. "
           "rms opt: position RMS [m] against the outlier-free optimum of the same software; "
           f"P/R: precision/recall of the closures with final weight < {REJECTED}; "
           "'w in' = smallest inlier weight, 'w out' = largest outlier weight (worst seed).", ""]
    for line in lines:
        name = line["map"]
        head = f"### {name}: {line['poses']} poses, {line['edges']} edges"
        if line["ref_truth"] is not None:
            head += f" (outlier-free optimum: {line['ref_truth']:.4f} m RMS from the ground truth)"
        out += [head, "", "| outliers | solver | rms opt (median / worst) | rms truth | P / R (worst) | w in / w out | "
                "iterations | time [s] |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for kind, count in SETTINGS:
            for who, kernel in [("ours", k) for k in ("LS", *KERNELS)] + [("gtsam", k) for k in ("LS", *GTSAM_KERNELS)]:
                sel = [r for r in rows if r["map"] == name and r["kind"] == kind and r["count"] == count
                       and r["who"] == who and r["kernel"] == kernel]
                if not sel:
                    continue
                out.append(table_row(sel, count, kind, ("GTSAM " if who == "gtsam" else "") + kernel))
        out.append("")
    if timing:
        out += ["### Time per iteration, kernels beside least squares (100 random outliers, odometry guess)", "",
                "One iteration's work (assemble + factor and solve + F at the new point) through the solvers' "
                f"Objective, {args.timing_iterations} in a row, median of {args.repeats} rounds taking turns.", "",
                "| map | solver | ms / iteration | / LS |", "|---|---|---:|---:|", *timing, ""]
    out.append(END)
    return out


def write_section(path: Path, section: list[str]) -> None:
    """Replace (or append) the marked robust section of RESULTS.md, leaving the rest as it is."""
    text = path.read_text() if path.exists() else ""
    block = "\n".join(section)
    if BEGIN in text and END in text:
        text = text[: text.index(BEGIN)] + block + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="m3500,ring,world,intel,city10000")
    ap.add_argument("--seeds", default="0,1,2", type=lambda s: [int(v) for v in s.split(",")])
    ap.add_argument("--big-seeds", default="0,1", type=lambda s: [int(v) for v in s.split(",")],
                    help="seeds on maps of 5000 poses or more")
    ap.add_argument("--big-max-outliers", type=int, default=100, help="largest outlier count on those maps")
    ap.add_argument("--ls-iterations", type=int, default=100)
    ap.add_argument("--max-iterations", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timing-iterations", type=int, default=5, help="iterations per timing round")
    ap.add_argument("--timing-maps", default="m3500,city10000")
    ap.add_argument("--no-gtsam", action="store_true")
    ap.add_argument("--kernels", default=",".join(KERNELS), help="kernels to run (LS always runs)")
    ap.add_argument("--scale", action="append", default=[], metavar="KERNEL=VALUE",
                    help="run a kernel at another scale than its default (repeatable)")
    ap.add_argument("--out", default=str(HERE / "RESULTS.md"), help="Markdown file whose robust section to write")
    ap.add_argument("--settings", default="", help="outlier settings KIND:COUNT,... (--pipeline: KIND:COUNT:GROUP)")
    ap.add_argument("--solvers", default="", help="--pipeline: the solvers to run (default all)")
    ap.add_argument("--pipeline", action="store_true",
                    help="robust_solve and GNC beside GTSAM's GncOptimizer (benchmarks/robust_pipeline.py)")
    args = ap.parse_args(argv)
    if args.pipeline:
        from robust_pipeline import run_pipeline

        return run_pipeline(args)
    KERNELS[:] = [k for k in args.kernels.split(",") if k]
    if args.settings:
        SETTINGS[:] = [(k, int(c)) for k, c in (item.split(":") for item in args.settings.split(","))]
    for item in args.scale:
        name, value = item.split("=")
        robust.DEFAULT_SCALES[name] = float(value)  # what make_kernel(name) and the GTSAM runs read
    rows: list[dict] = []
    lines = [bench_map(name, args, rows) for name in args.maps.split(",") if name]
    timing = [t for name in args.timing_maps.split(",") if name for t in per_iteration(name, args)]
    section = tables(rows, lines, timing, args)
    print("\n".join(section))
    if args.out:
        write_section(Path(args.out), section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
