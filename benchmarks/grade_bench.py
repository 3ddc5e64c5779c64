"""Benchmark: grade 20 copies of the solutions folder (one notebook per exercise) with the instructor's grader.

Target: under 2 minutes on a 2-core machine. Prints the wall time of the whole
run, the median time per submission and the ratio to the target; every copy must score full marks.
Then (when Dask is installed: the ``cluster`` extra) the same folder again through a LocalCluster of
``--jobs`` single-threaded workers, as ``grade --scheduler local:N`` runs it, and that path's overhead
against ``--jobs`` (the grading; the cluster's start-up is reported apart). ``--rounds R`` alternates
R runs of each path and reports medians, for a machine whose load drifts.

Usage: python benchmarks/grade_bench.py [--copies 20] [--jobs 2] [--rounds 1] [--no-fork] [--no-cluster]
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


def _jobs_run(subs: Path, out: Path, args: argparse.Namespace) -> tuple[float, list]:
    t0 = time.perf_counter()
    results = grader.grade_folder(subs, out, timeout=args.timeout, jobs=args.jobs, fork=not args.no_fork)
    return time.perf_counter() - t0, results


def _cluster_run(subs: Path, out: Path, client, args: argparse.Namespace) -> tuple[float, list]:
    from posegraph_lesson.grading import cluster

    options = grader.GradeOptions(timeout=args.timeout, fork=not args.no_fork)
    t0 = time.perf_counter()
    results = cluster.grade_on_cluster(subs, out, client=client, options=options)
    return time.perf_counter() - t0, results


def _report(name: str, walls: list[float], results: list, n: int) -> None:
    per = statistics.median(r.seconds for r in results)
    print(f"{name}: wall time {statistics.median(walls):.1f} s (median of {', '.join(f'{w:.1f}' for w in walls)}); "
          f"median per submission {per:.2f} s; {n / statistics.median(walls):.2f} notebooks/s; "
          f"full marks: {_full(results)} / {n}")


def _rounds(subs: Path, tmp: Path, args: argparse.Namespace) -> tuple[list[float], list, list[float], list, float]:
    """Alternate --jobs and LocalCluster runs (the cluster started once); walls, last results, start-up."""
    jobs_w: list[float] = []
    clus_w: list[float] = []
    jobs_r: list = []
    clus_r: list = []
    if args.no_cluster:
        for r in range(args.rounds):
            w, jobs_r = _jobs_run(subs, tmp / f"jobs{r}.csv", args)
            jobs_w.append(w)
        return jobs_w, jobs_r, clus_w, clus_r, 0.0
    from posegraph_lesson.grading import cluster

    t0 = time.perf_counter()
    with cluster.connect(f"local:{args.jobs}") as client:
        client.wait_for_workers(args.jobs)
        start = time.perf_counter() - t0
        for r in range(args.rounds):  # alternate which goes first: a drifting load favours neither
            for which in ("jobs", "cluster") if r % 2 == 0 else ("cluster", "jobs"):
                if which == "jobs":
                    w, jobs_r = _jobs_run(subs, tmp / f"jobs{r}.csv", args)
                    jobs_w.append(w)
                else:
                    w, clus_r = _cluster_run(subs, tmp / f"cluster{r}.csv", client, args)
                    clus_w.append(w)
    return jobs_w, jobs_r, clus_w, clus_r, start


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--copies", type=int, default=20)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--rounds", type=int, default=1, help="alternated runs of each path (medians are reported)")
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--no-fork", action="store_true", help="start every kernel as python -m ipykernel_launcher")
    p.add_argument("--no-cluster", action="store_true", help="skip the LocalCluster runs")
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
        jobs_w, jobs_r, clus_w, clus_r, start = _rounds(subs, Path(tmp), args)
    wall = statistics.median(jobs_w)
    print(f"graded {n} notebooks ({args.copies} copies of solutions/) with --jobs {args.jobs}"
          f"{' (no fork server)' if args.no_fork else ''}")
    _report(f"--jobs {args.jobs}", jobs_w, jobs_r, n)
    print(f"ratio to the 120 s target: {wall / TARGET_S:.2f}")
    ok = _full(jobs_r) == n
    if not args.no_cluster:
        _report(f"LocalCluster of {args.jobs} workers", clus_w, clus_r, n)
        ratios = [c / j for c, j in zip(clus_w, jobs_w, strict=True)]
        over = statistics.median(ratios) - 1.0
        print(f"overhead against --jobs {args.jobs}: {100 * over:+.1f}% (median of the rounds' ratios "
              f"{', '.join(f'{x:.2f}' for x in ratios)}); starting the cluster: {start:.1f} s more, once per run")
        ok = ok and _full(clus_r) == n
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
