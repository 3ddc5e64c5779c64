"""Benchmark: grade 20 copies of the solutions folder (one notebook per exercise) with the instructor's grader.

Target: under 2 minutes on a 2-core machine. Prints the wall time of the whole
run, the median time per submission and the ratio to the target; every copy must score full marks.
Then (when Dask is installed: the ``cluster`` extra) the same folder again through a LocalCluster of
``--jobs`` single-threaded workers, as ``grade --scheduler local:N`` runs it, and that run's overhead
against ``--jobs``: with the cluster's start-up (what a user waits for) and without it (the grading).

Usage: python benchmarks/grade_bench.py [--copies 20] [--jobs 2] [--no-fork] [--no-cluster]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from posegraph_lesson.exercises import catalogue
from posegraph_lesson.grading import grader

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 120.0


def _full(results: list) -> int:
    return sum(r.status == "ok" and r.total == catalogue.max_points(r.exercise) for r in results)


def _cluster_run(subs: Path, out: Path, jobs: int, options: grader.GradeOptions) -> tuple[float, float, list]:
    """(start-up s, grading s, results) of one run through a LocalCluster of ``jobs`` workers."""
    from posegraph_lesson.grading import cluster

    t0 = time.perf_counter()
    with cluster.connect(f"local:{jobs}") as client:
        client.wait_for_workers(jobs)
        t1 = time.perf_counter()
        results = cluster.grade_on_cluster(subs, out, client=client, options=options)
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1, results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--copies", type=int, default=20)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--no-fork", action="store_true", help="start every kernel as python -m ipykernel_launcher")
    p.add_argument("--no-cluster", action="store_true", help="skip the LocalCluster run")
    args = p.parse_args(argv)
    try:
        import distributed  # noqa: F401
    except ImportError:
        args.no_cluster = True
        print("(Dask is not installed: no LocalCluster run; pip install 'posegraph_lesson[cluster]')")
    with tempfile.TemporaryDirectory(prefix="pgl_bench_") as tmp:
        subs = Path(tmp) / "submissions"
        for k in range(args.copies):
            shutil.copytree(ROOT / "solutions", subs / f"student{k:02d}")
        n = len(grader.find_submissions(subs))
        t0 = time.perf_counter()
        results = grader.grade_folder(subs, Path(tmp) / "grades.csv", timeout=args.timeout, jobs=args.jobs,
                                       fork=not args.no_fork)
        wall = time.perf_counter() - t0
        if not args.no_cluster:
            options = grader.GradeOptions(timeout=args.timeout, fork=not args.no_fork)
            start, grading, on_cluster = _cluster_run(subs, Path(tmp) / "cluster" / "grades.csv", args.jobs, options)
    full, per = _full(results), statistics.median(r.seconds for r in results)
    print(f"graded {n} notebooks ({args.copies} copies of solutions/) with --jobs {args.jobs}"
          f"{' (no fork server)' if args.no_fork else ''}")
    print(f"wall time {wall:.1f} s; median per submission {per:.2f} s; {n / wall:.2f} notebooks/s")
    print(f"ratio to the 120 s target: {wall / TARGET_S:.2f}")
    print(f"full marks: {full} / {n}")
    if args.no_cluster:
        return 0 if full == n else 1
    full_c, per_c = _full(on_cluster), statistics.median(r.seconds for r in on_cluster)
    print(f"LocalCluster of {args.jobs} workers: start-up {start:.1f} s, grading {grading:.1f} s; median per "
          f"submission {per_c:.2f} s; full marks: {full_c} / {n}")
    print(f"overhead against --jobs {args.jobs}: {100 * (start + grading - wall) / wall:+.1f}% with the start-up, "
          f"{100 * (grading - wall) / wall:+.1f}% without")
    return 0 if full == n and full_c == n else 1


if __name__ == "__main__":
    sys.exit(main())
