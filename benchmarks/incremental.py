"""Benchmark: incremental smoothing of M3500 and city10000 in file order, against batch re-solves and GTSAM's ISAM2.

Poses arrive one at a time in row order with the edges whose later end they are (the loop closures arrive
with the pose that closes them). Three ways to keep an estimate of the whole trajectory after every arrival, run
one after the other in one process so that their times share the machine's load:

* ``posegraph_lesson.incremental.IncrementalSmoother`` (iSAM2-style: partial re-elimination of the top of the
  elimination tree, constrained ordering, fluid relinearization per component), with its defaults and with a
  threshold checked at every arrival; then ``finish()``;
* GTSAM's ``ISAM2`` with its defaults (relinearizeThreshold 0.1, relinearizeSkip 10) and with the same
  threshold checked at every arrival (relinearizeSkip 1), factor construction in Python included;
* optionally (``--batch-every``) a batch re-solve: Gauss-Newton on the graph that has arrived, warm-started,
  timed every n-th arrival; the total over the stream is the trapezoid sum of those samples.

It prints Markdown tables (totals, median and 99th-percentile step, each as wall-clock and as the process's CPU
time, which a loaded machine inflates less) and, with ``--out``, saves the per-step wall times (``.npz``).
Nothing here asserts on time; the final costs are the lesson's F of each estimate: ours from ``estimate()`` (every
row back-substituted) at the end of the stream and after ``finish()``, ISAM2's from ``calculateEstimate()`` (its
partially back-substituted delta) and from ``calculateBestEstimate()`` (every clique back-substituted).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from posegraph_lesson import datasets, linearize, peers, solvers  # noqa: E402
from posegraph_lesson.analysis.arrivals import arrival_steps, chained_pose, prefix_graph  # noqa: E402
from posegraph_lesson.analysis.incremental import IncrementalSmoother  # noqa: E402
from posegraph_lesson.analysis.tree_rebuild import cholesky_method  # noqa: E402


def run_incremental(graph, **options) -> dict:
    """Our smoother over the stream: estimate after the last arrival and after finish(), step seconds, counts."""
    s = IncrementalSmoother(graph, **options)
    cpu = []
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(graph.n_poses):
        c = time.process_time()
        s.step()
        cpu.append(time.process_time() - c)
    x_run = s.estimate()
    t1, c1 = time.perf_counter(), time.process_time()
    x = s.finish()
    paths = sorted({h.rebuilt for h in s.history if h.rebuilt})
    return {"x_run": x_run, "x": x, "steps": s.step_times(), "total": t1 - t0, "finish": time.perf_counter() - t1,
            "cpu_steps": np.array(cpu), "cpu": c1 - c0, "cpu_finish": time.process_time() - c1,
            "rebuilds": sum(bool(h.rebuilt) for h in s.history), "paths": paths or ["none"],
            "touched": np.array([h.touched for h in s.history])}


def warm_up(graph) -> float:
    """Seconds to run the smoother once over a prefix of ``graph``: loads its compiled loops (Numba) before timing.

    Like importing GTSAM, this happens once per process; the totals below do not include it.
    """
    t0 = time.perf_counter()
    s = IncrementalSmoother(prefix_graph(graph, min(300, graph.n_poses)), rebuild_min=50)
    s.run()
    s.finish()
    return time.perf_counter() - t0


def batch_samples(graph, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Seconds of one warm-started Gauss-Newton re-solve after ``n`` arrivals, for n = every, 2 every, ..."""
    sizes = np.arange(every, graph.n_poses + 1, every)
    if sizes[-1] != graph.n_poses:
        sizes = np.r_[sizes, graph.n_poses]
    x = graph.poses.copy()
    seconds = []
    done = 1
    for n in sizes:
        pg = prefix_graph(graph, int(n))
        # the previous estimate for the poses that had arrived, the file's relative guess chained on for the rest
        guess = x[:n].copy()
        for t in range(done, n):
            guess[t] = chained_pose(guess[t - 1], graph.poses, t)
        t0 = time.perf_counter()
        res = solvers.gauss_newton(pg, poses=guess)
        seconds.append(time.perf_counter() - t0)
        x[:n], done = res.poses, int(n)
    return sizes, np.array(seconds)


def run_isam2(graph, threshold: float = 0.1, skip: int = 10) -> dict | None:
    """GTSAM's ISAM2 on the same stream (Gauss-Newton, Cholesky; ``threshold`` and ``skip`` its relinearization)."""
    if not peers.have_gtsam():
        return None
    gtsam = peers.gtsam_module()
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(threshold)
    params.relinearizeSkip = skip
    isam = gtsam.ISAM2(params)
    steps = arrival_steps(graph)
    order = np.argsort(steps, kind="stable")
    starts = np.searchsorted(steps[order], np.arange(graph.n_poses + 1))
    est = graph.poses.copy()
    times, cpu = [], []
    t_all, c_all = time.perf_counter(), time.process_time()
    for t in range(graph.n_poses):
        t0, c0 = time.perf_counter(), time.process_time()
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if t == 0:
            prior = gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)
            factors.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*graph.poses[0]), prior))
        else:
            est[t] = chained_pose(est[t - 1], graph.poses, t)
        values.insert(t, gtsam.Pose2(*est[t]))
        for m in order[starts[t] : starts[t + 1]]:
            noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
            factors.add(gtsam.BetweenFactorPose2(int(graph.i[m]), int(graph.j[m]), gtsam.Pose2(*graph.z[m]), noise))
        isam.update(factors, values)
        p = isam.calculateEstimatePose2(t)
        est[t] = (p.x(), p.y(), p.theta())
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    total, cpu_total = time.perf_counter() - t_all, time.process_time() - c_all
    # calculateEstimate() adds ISAM2's kept delta (partial back-substitution, below its wildfire threshold stale);
    # calculateBestEstimate() back-substitutes every clique, like our estimate(): both are reported (not timed).
    return {"x": peers.gtsam_poses(isam.calculateEstimate(), graph.n_poses),
            "x_best": peers.gtsam_poses(isam.calculateBestEstimate(), graph.n_poses), "steps": np.array(times),
            "total": total, "cpu_steps": np.array(cpu), "cpu": cpu_total}


def _ms(steps: np.ndarray, q: float) -> str:
    return f"{1e3 * np.percentile(steps, q):.2f}"


def _times(r: dict) -> str:
    """Total wall / CPU seconds, median wall / CPU step and p99 wall / CPU step (ms): the table's time columns."""
    return (f"{r['total']:.1f} / {r['cpu']:.1f} | {_ms(r['steps'], 50)} / {_ms(r['cpu_steps'], 50)} | "
            f"{_ms(r['steps'], 99)} / {_ms(r['cpu_steps'], 99)}")


def _configurations(name: str, args) -> tuple[list, list]:
    """Our and ISAM2's relinearization settings on this map: the defaults, and the matched threshold if asked."""
    thr = args.matched_threshold
    ours = [("defaults: threshold 0.1 m / 0.1 rad, check every 10", {})]
    theirs = [("defaults: relinearizeThreshold 0.1, relinearizeSkip 10", (0.1, 10))]
    if args.matched_maps is None or name.split(" ")[0] in args.matched_maps:
        ours.append((f"threshold {thr} m / {thr} rad, check every arrival",
                     {"relinearize_threshold": thr, "relinearize_skip": 1}))
        theirs.append((f"relinearizeThreshold {thr}, relinearizeSkip 1", (thr, 1)))
    return ours, theirs


def report(name: str, graph, batch_F: float, args) -> dict:
    """Run every method on ``graph`` one after the other and print the Markdown table; returns the step times."""
    rel = lambda F: f"{(F - batch_F) / batch_F:+.1e}"  # noqa: E731
    cost = lambda x: linearize.cost(graph, x)  # noqa: E731
    rows, saved, first = [], {}, {}
    ours, theirs = _configurations(name, args)
    for label, opts in ours:
        r = run_incremental(graph, **opts)
        first.setdefault("ours", r)
        saved[f"ours {label}"] = r["steps"]
        touched = f"{int(np.median(r['touched']))} / {int(np.percentile(r['touched'], 99))}"
        rows.append(f"| posegraph_lesson incremental ({label}; {r['rebuilds']} whole-factor rebuilds, "
                    f"path {'/'.join(r['paths'])}) | {_times(r)} | {touched} | {rel(cost(r['x_run']))} |")
        rows.append(f"| ... then finish() | +{r['finish']:.1f} / +{r['cpu_finish']:.1f} | | | | {rel(cost(r['x']))} |")
    for label, (t, k) in theirs:
        g = run_isam2(graph, t, k)
        if g is None:
            rows.append("| GTSAM ISAM2 | not installed (the peers extra) | | | | |")
            break
        first.setdefault("isam2", g)
        saved[f"isam2 {label}"] = g["steps"]
        rows.append(f"| GTSAM ISAM2 ({label}; calculateEstimate()) | {_times(g)} | | {rel(cost(g['x']))} |")
        rows.append("| ... its calculateBestEstimate() (every clique back-substituted) | | | | | "
                    f"{rel(cost(g['x_best']))} |")
    if args.batch_every:
        sizes, sec = batch_samples(graph, args.batch_every)
        grid = np.arange(1, graph.n_poses + 1)
        total = float(np.trapezoid(np.interp(grid, sizes, sec), grid))
        rows.append(f"| batch re-solve after every arrival (GN, warm start; sampled every {args.batch_every}, "
                    f"trapezoid sum) | {total:.0f} (est., wall) | {1e3 * sec[-1]:.0f} (at {sizes[-1]} poses) | | | 0 |")
    print(f"### {name}: {graph.n_poses} poses, {graph.n_edges} edges, file order (batch optimum F = {batch_F:.6f})\n")
    print("| method | total for the stream, wall / CPU [s] | median step, wall / CPU [ms] | "
          "99th percentile step, wall / CPU [ms] | block rows re-eliminated, median / p99 | final F rel. to batch |")
    print("|---|---:|---:|---:|---:|---:|")
    print("\n".join(rows) + "\n", flush=True)
    if "isam2" in first:
        a, b = first["ours"], first["isam2"]
        print(f"defaults, ours / ISAM2: total {a['total'] / b['total']:.2f}x wall, {a['cpu'] / b['cpu']:.2f}x CPU; "
              f"median step {np.median(a['steps']) / np.median(b['steps']):.2f}x wall, "
              f"{np.median(a['cpu_steps']) / np.median(b['cpu_steps']):.2f}x CPU\n", flush=True)
    return saved


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=["m3500", "city10000"])
    ap.add_argument("--prefix", type=int, nargs="+", default=[0],
                    help="poses of each map's stream to run (0: all); one number for all maps or one per map")
    ap.add_argument("--matched-threshold", type=float, default=0.05)
    ap.add_argument("--batch-every", type=int, default=0, help="sample the batch re-solve every n arrivals (0: skip)")
    ap.add_argument("--matched-maps", nargs="*", default=None,
                    help="maps on which to run the matched-threshold configurations as well (default: all)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    prefixes = args.prefix * len(args.maps) if len(args.prefix) == 1 else args.prefix
    print(f"load average at start: {os.getloadavg()[0]:.2f}, {os.getloadavg()[1]:.2f}, {os.getloadavg()[2]:.2f}; "
          f"rebuild Cholesky: {cholesky_method()}\n", flush=True)
    saved = {}
    for name, n in zip(args.maps, prefixes, strict=True):
        graph = datasets.load(name)
        if n and n < graph.n_poses:
            graph = prefix_graph(graph, n)
        batch = solvers.gauss_newton(graph)
        if not saved:
            print(f"the smoother's compiled loops loaded in {warm_up(graph):.1f} s (once per process, not in the "
                  "totals)\n", flush=True)
        for k, v in report(name + (f" (first {n} poses)" if n else ""), graph, batch.cost, args).items():
            saved[f"{name}: {k}"] = v
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.out:
        np.savez(args.out, **saved)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
