"""Why GTSAM's LM ends 5 % above our F on the 100 000-pose world: its stopping rule, or its error?

Runs, on ``synthetic.manhattan_world(100000, seed=0)`` from the odometry guess (the benchmark's world100k):
GTSAM's LM with its default parameters, printing its per-iteration summary (cost, cost change, lambda), then our
LM under GTSAM's error (``error="logmap"``) and under the lesson's. Prints what the appendix on performance quotes.
Takes minutes (GTSAM's run alone several on a loaded 2-core machine); needs the ``peers`` extra.

Usage: ``python benchmarks/gtsam_world100k.py [--poses N]``
"""

from __future__ import annotations

import argparse
import os

from posegraph_lesson import linearize, peers, solvers, synthetic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100000)
    args = ap.parse_args()
    gtsam = peers.gtsam_module()
    graph, _ = synthetic.manhattan_world(args.poses, seed=0)
    dof = 3 * graph.n_edges - 3 * (graph.n_poses - 1)
    print(f"{graph.n_poses} poses, {graph.n_edges} edges, {dof} degrees of freedom; load average {os.getloadavg()}")
    fg, values = peers.gtsam_problem(graph)
    params = gtsam.LevenbergMarquardtParams()
    params.setVerbosityLM("SUMMARY")  # GTSAM prints one line per lambda trial (its cost is half of F)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    poses = peers.gtsam_poses(result, graph.n_poses)
    f_log = peers.gtsam_edge_cost(fg, result, graph.n_edges)
    print(f"GTSAM LM (defaults): {opt.iterations()} iterations, final lambda {opt.lambda_():.0e}, "
          f"log-map F {f_log:.9g}, lesson's F {linearize.cost(graph, poses):.9g}")
    ours_log = solvers.levenberg_marquardt(graph, error="logmap")
    dpos, dth = peers.pose_difference(poses, ours_log.poses)
    print(f"ours, LM error='logmap': log-map F {ours_log.cost:.9g} (stop: {ours_log.stop_reason}), lesson's F "
          f"{linearize.cost(graph, ours_log.poses):.9g}; poses up to {dpos:.2f} m, {dth:.2f} rad from GTSAM's")
    ours = solvers.levenberg_marquardt(graph)
    print(f"ours, LM error='lesson': F {ours.cost:.9g} (stop: {ours.stop_reason}); F / dof = {ours.cost / dof:.0f}")


if __name__ == "__main__":
    main()
