"""``benchmarks/robust.py --pipeline``: one robust call, GNC and GTSAM's GncOptimizer on the same outlier sets.

For each map and each outlier setting (random wrong closures; consistent groups,
:func:`posegraph_lesson.core.synthetic.add_outliers` with ``kind="consistent"``) and seed, side by side in one
process, every solver starts from the odometry and reports the position RMS [m] against one reference, the
outlier-free optimum of our LM (GTSAM's own LM on the outlier-free graph is reported beside it per map: on
intel it does not reach that optimum from the odometry), the precision / recall of the closures it rejected,
and its wall time:

* ``robust_solve``: the package's pipeline with its defaults (no scale given);
* ``gnc_tls``, ``gnc_gm``: :func:`posegraph_lesson.optimize.gnc.gnc` at the default ``cbar^2 = chi2_3(0.99)``;
* ``GTSAM GNC-TLS``, ``GTSAM GNC-GM``: ``GncLMOptimizer`` with the odometry (and the anchor prior) as known
  inliers and ``setInlierCostThresholdsAtProbability(0.99)`` (the same threshold: GTSAM's factor error is
  half our chi2, and its threshold half the quantile);
* ``dcs``: LM with DCS at the default ``Phi = 1`` (the kernel the issue of scale starts from).

Rejected = ``result.rejected`` (ours), a final GNC weight below 0.5 (GTSAM), a DCS weight below 0.1.
"""

from __future__ import annotations

import datetime as _dt
import os
import sys
import time
from pathlib import Path

import numpy as np

from posegraph_lesson import datasets, peers, robust, synthetic
from posegraph_lesson.analysis.rejection import robust_solve
from posegraph_lesson.core.metrics import position_rms
from posegraph_lesson.optimize.gnc import gnc
from posegraph_lesson.optimize.initial import initial_guess
from posegraph_lesson.optimize.solvers import levenberg_marquardt

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- robust pipeline benchmark: begin -->", "<!-- robust pipeline benchmark: end -->"
SETTINGS = (("random", 30, 10), ("random", 100, 10), ("consistent", 10, 10), ("consistent", 30, 30),
            ("consistent", 40, 20))


def _scores(rejected: np.ndarray, out: np.ndarray) -> tuple[float, float]:
    return robust.rejection_scores(np.where(rejected, 0.0, 1.0), out, 0.5)


def gtsam_graph(graph, x0: np.ndarray):
    gtsam = peers.gtsam_module()
    fg, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, p in enumerate(x0.tolist()):
        values.insert(k, gtsam.Pose2(*p))
    for m in range(graph.n_edges):
        noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
        fg.add(gtsam.BetweenFactorPose2(int(graph.i[m]), int(graph.j[m]), gtsam.Pose2(*graph.z[m].tolist()), noise))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*x0[0].tolist()), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    return fg, values


def gtsam_gnc(graph, x0: np.ndarray, loss: str):
    """GTSAM's GncLMOptimizer; (poses, rejected mask (M,), seconds)."""
    gtsam = peers.gtsam_module()
    fg, values = gtsam_graph(graph, x0)
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS if loss == "tls" else gtsam.GncLossType.GM)
    known = np.flatnonzero(~graph.is_loop_closure).tolist() + [graph.n_edges]
    params.setKnownInliers(known)
    params.setMaxIterations(100)  # mu steps (GTSAM's default), each an LM solve capped like ours
    params.baseOptimizerParams.setMaxIterations(10)
    t0 = time.perf_counter()
    opt = gtsam.GncLMOptimizer(fg, values, params)
    opt.setInlierCostThresholdsAtProbability(0.99)
    result = opt.optimize()
    dt = time.perf_counter() - t0
    w = np.asarray(opt.getWeights())[: graph.n_edges]
    return peers.gtsam_poses(result, graph.n_poses), graph.is_loop_closure & (w < 0.5), dt


def gtsam_ls(graph, x0: np.ndarray) -> np.ndarray:
    gtsam = peers.gtsam_module()
    fg, values = gtsam_graph(graph, x0)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
    return peers.gtsam_poses(gtsam.LevenbergMarquardtOptimizer(fg, values, params).optimize(), graph.n_poses)


def ours(graph, label: str):
    t0 = time.perf_counter()
    if label == "robust_solve":
        r = robust_solve(graph)
        rej = r.rejected
    elif label == "dcs":
        r = levenberg_marquardt(graph, init="odometry", kernel="dcs", max_iterations=100)
        rej = graph.is_loop_closure & (r.weights < 0.1)
    else:
        r = gnc(graph, loss=label.split("_")[1])
        rej = r.rejected
    return r.poses, rej, time.perf_counter() - t0


SOLVERS = ("robust_solve", "gnc_tls", "gnc_gm", "dcs", "GTSAM GNC-TLS", "GTSAM GNC-GM")


def bench(name: str, seeds: list[int], use_gtsam: bool, rows: list[dict], solvers=SOLVERS, settings=SETTINGS) -> None:
    graph = datasets.load(name)
    ref = levenberg_marquardt(graph, init="odometry").poses
    x0 = initial_guess(graph, "odometry")
    if use_gtsam:
        rows.append({"map": name, "setting": "none", "solver": "GTSAM LM (outlier-free)", "seed": -1,
                     "rms": position_rms(gtsam_ls(graph, x0), ref), "p": float("nan"), "r": float("nan"),
                     "t": float("nan")})
    for kind, count, size in settings:
        for seed in seeds:
            bad, out = synthetic.add_outliers(graph, count, kind=kind, seed=seed, group_size=size)
            runs = [(lab, *ours(bad, lab), ref) for lab in solvers if not lab.startswith("GTSAM")]
            if use_gtsam:
                runs += [(lab, *gtsam_gnc(bad, x0, lab[-3:].strip("-").lower()), ref) for lab in solvers
                         if lab.startswith("GTSAM")]
            for lab, poses, rej, dt, r0 in runs:
                p, r = _scores(rej, out)
                rows.append({"map": name, "setting": f"{count} {kind}" + (f" (groups of {size})" if kind != "random"
                             else ""), "solver": lab, "seed": seed, "rms": position_rms(poses, r0), "p": p, "r": r,
                             "t": dt})
                print(f"{name} {kind} {count}/{size} seed {seed} {lab}: rms {rows[-1]['rms']:.4g} P/R {p:.2f}/{r:.2f}"
                      f" {dt:.1f} s", flush=True)


def table(rows: list[dict], argv: list[str]) -> list[str]:
    load = os.getloadavg()[0]
    out = [BEGIN, "", "## One robust call, GNC and GTSAM's GncOptimizer (`benchmarks/robust.py --pipeline`)", "",
           f"- Date: {_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}; command: "
           f"`python benchmarks/robust.py {' '.join(argv)}`; load average at the end {load:.1f} (2 shared cores: "
           "times are for comparison within a row group only).",
           "- From the odometry; rms opt = position RMS [m] against our outlier-free LM optimum, for every solver "
           "(the 'GTSAM LM (outlier-free)' row: where GTSAM's own LM ends on the outlier-free graph); "
           "P / R = precision / recall of the rejected closures (worst seed); medians over the seeds.", "",
           "| map | outliers | solver | rms opt (median / worst) | P / R (worst) | time [s] |",
           "|---|---|---|---:|---:|---:|"]
    keys = list(dict.fromkeys((r["map"], r["setting"], r["solver"]) for r in rows))
    for m, s, lab in keys:
        sel = [r for r in rows if (r["map"], r["setting"], r["solver"]) == (m, s, lab)]
        rms = np.array([r["rms"] for r in sel])
        pr = "-" if s == "none" else f"{min(r['p'] for r in sel):.2f} / {min(r['r'] for r in sel):.2f}"
        t = "-" if s == "none" else f"{np.median([r['t'] for r in sel]):.1f}"
        out.append(f"| {m} | {s} | {lab} | {np.median(rms):.3g} / {rms.max():.3g} | {pr} | {t} |")
    return out + ["", END]


def run_pipeline(args) -> int:
    use_gtsam = peers.have_gtsam() and not args.no_gtsam
    rows: list[dict] = []
    solvers = tuple(args.solvers.split(",")) if args.solvers else SOLVERS
    settings = SETTINGS
    if args.settings:
        settings = tuple((k, int(c), int(g)) for k, c, g in (item.split(":") for item in args.settings.split(",")))
    for name in [m for m in args.maps.split(",") if m]:
        bench(name, args.seeds, use_gtsam, rows, solvers, settings)
    section = table(rows, sys.argv[1:])
    print("\n".join(section))
    if args.out:
        path = Path(args.out)
        text = path.read_text() if path.exists() else ""
        block = "\n".join(section)
        if BEGIN in text and END in text:
            text = text[: text.index(BEGIN)] + block + text[text.index(END) + len(END):]
        else:
            text = text.rstrip("\n") + "\n\n" + block + "\n"
        path.write_text(text)
    return 0
