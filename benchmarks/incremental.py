"""Benchmark: incremental smoothing of city10000 in file order, against batch re-solves and GTSAM's ISAM2.

Poses arrive one at a time in row order with the edges whose later end they are (the loop closures arrive
with the pose that closes them). Three ways to keep an estimate of the whole trajectory after every arrival:

* ``posegraph_lesson.analysis.incremental.IncrementalSmoother`` (iSAM-style: block updates of the square-root factor,
  relinearization past a threshold, periodic reordering): the wall time of every step is recorded;
* a batch re-solve: Gauss-Newton on the graph that has arrived, started from the previous estimate (the new
  pose chained onto it). Running it after all 10000 arrivals would take an hour, so it is timed at every
  ``--batch-every``-th arrival and the total over the stream is the trapezoid sum of those samples;
* GTSAM's ``ISAM2`` (defaults, ``relinearizeThreshold=0.1``) fed the same stream, when GTSAM is installed.

It prints a Markdown summary, writes the per-step times to ``--out`` (``.npz``) and, with ``--plot``, a PNG of
the time per step. Nothing here asserts on time; the final costs are the lesson's F of each estimate.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from posegraph_lesson import datasets, linearize, peers, se2, solvers  # noqa: E402
from posegraph_lesson.analysis.incremental import IncrementalSmoother, arrival_steps, prefix_graph  # noqa: E402


def run_incremental(graph, **options) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, int]:
    """Estimates after the last arrival and after finish(), per-step seconds, seconds of both, rebuilds."""
    s = IncrementalSmoother(graph, **options)
    t0 = time.perf_counter()
    x_run = s.run()
    t1 = time.perf_counter()
    x = s.finish()
    return x_run, x, s.step_times(), t1 - t0, time.perf_counter() - t1, s.rebuilds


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
            guess[t] = se2.compose(guess[t - 1], se2.relative_pose(graph.poses[t - 1], graph.poses[t]))
        t0 = time.perf_counter()
        res = solvers.gauss_newton(pg, poses=guess)
        seconds.append(time.perf_counter() - t0)
        x[:n], done = res.poses, int(n)
    return sizes, np.array(seconds)


def run_isam2(graph) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(final estimate, per-step seconds, total seconds) of GTSAM's ISAM2 on the same stream, or None."""
    if not peers.have_gtsam():
        return None
    gtsam = peers.gtsam_module()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    steps = arrival_steps(graph)
    order = np.argsort(steps, kind="stable")
    starts = np.searchsorted(steps[order], np.arange(graph.n_poses + 1))
    est = graph.poses.copy()
    times = []
    t_all = time.perf_counter()
    for t in range(graph.n_poses):
        t0 = time.perf_counter()
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if t == 0:
            prior = gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)
            factors.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*graph.poses[0]), prior))
        else:
            est[t] = se2.compose(est[t - 1], se2.relative_pose(graph.poses[t - 1], graph.poses[t]))
        values.insert(t, gtsam.Pose2(*est[t]))
        for m in order[starts[t] : starts[t + 1]]:
            noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
            factors.add(gtsam.BetweenFactorPose2(int(graph.i[m]), int(graph.j[m]), gtsam.Pose2(*graph.z[m]), noise))
        isam.update(factors, values)
        p = isam.calculateEstimatePose2(t)
        est[t] = (p.x(), p.y(), p.theta())
        times.append(time.perf_counter() - t0)
    total = time.perf_counter() - t_all
    values = isam.calculateEstimate()
    return peers.gtsam_poses(values, graph.n_poses), np.array(times), total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="city10000")
    ap.add_argument("--batch-every", type=int, default=1000)
    ap.add_argument("--out", default=str(HERE / "incremental_steps.npz"))
    ap.add_argument("--plot", default="")
    args = ap.parse_args(argv)

    graph = datasets.load(args.map)
    t0 = time.perf_counter()
    batch = solvers.gauss_newton(graph)
    one_batch = time.perf_counter() - t0
    x_run, x_inc, steps_inc, total_inc, finish_s, rebuilds = run_incremental(graph)
    F_run, F_inc = linearize.cost(graph, x_run), linearize.cost(graph, x_inc)
    sizes, batch_sec = batch_samples(graph, args.batch_every)
    grid = np.arange(1, graph.n_poses + 1)
    batch_total = float(np.trapezoid(np.interp(grid, sizes, batch_sec), grid))
    isam2 = run_isam2(graph)

    print(f"## Incremental smoothing of {args.map} ({graph.n_poses} poses, {graph.n_edges} edges, file order)\n")
    print(f"One batch Gauss-Newton solve from the file's guess: {one_batch:.3f} s, F = {batch.cost:.6f}\n")
    print("| method | total for the stream [s] | median step, last 1000 [ms] | final F | rel. to batch |")
    print("|---|---:|---:|---:|---:|")
    print(f"| posegraph_lesson incremental, after the last arrival ({rebuilds} rebuilds in all) | {total_inc:.1f} | "
          f"{1e3 * np.median(steps_inc[-1000:]):.2f} | {F_run:.6f} | {abs(F_run - batch.cost) / batch.cost:.1e} |")
    print(f"| ... then finish() (relinearize until delta < 1e-8) | +{finish_s:.1f} | | {F_inc:.6f} | "
          f"{abs(F_inc - batch.cost) / batch.cost:.1e} |")
    print(f"| batch re-solve per step (GN, warm start; sampled every {args.batch_every}) | {batch_total:.0f} (est.) | "
          f"{1e3 * batch_sec[-1]:.0f} (at {sizes[-1]} poses) | {batch.cost:.6f} | 0 |")
    if isam2 is not None:
        x_g, steps_g, total_g = isam2
        F_g = linearize.cost(graph, x_g)
        print(f"| GTSAM ISAM2 (defaults) | {total_g:.1f} | {1e3 * np.median(steps_g[-1000:]):.2f} | {F_g:.6f} | "
              f"{abs(F_g - batch.cost) / batch.cost:.1e} |")
    else:
        steps_g = np.zeros(0)
        print("| GTSAM ISAM2 | not installed (make venv EXTRAS=dev,peers) | | | |")
    np.savez(args.out, incremental=steps_inc, isam2=steps_g, batch_sizes=sizes, batch_seconds=batch_sec)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        ax.semilogy(grid, steps_inc, ".", ms=1, label="posegraph_lesson incremental")
        if steps_g.size:
            ax.semilogy(grid, steps_g, ".", ms=1, label="GTSAM ISAM2")
        ax.semilogy(sizes, batch_sec, "o-", label="batch re-solve (GN, warm start)")
        ax.set_xlabel("poses arrived")
        ax.set_ylabel("time per step [s]")
        ax.legend()
        fig.savefig(args.plot, dpi=120, facecolor="white")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
