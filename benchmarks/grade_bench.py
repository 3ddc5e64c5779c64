"""Benchmark: grade 20 copies of the solutions folder (120 notebooks) with the instructor's grader.

Target: under 2 minutes on a 2-core machine. Prints the wall time of the whole
run, the median time per submission and the ratio to the target; every copy must score full marks.

Usage: python benchmarks/grade_bench.py [--copies 20] [--jobs 2] [--no-fork]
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--copies", type=int, default=20)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--no-fork", action="store_true", help="start every kernel as python -m ipykernel_launcher")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="pgl_bench_") as tmp:
        subs = Path(tmp) / "submissions"
        for k in range(args.copies):
            shutil.copytree(ROOT / "solutions", subs / f"student{k:02d}")
        n = len(grader.find_submissions(subs))
        t0 = time.perf_counter()
        results = grader.grade_folder(subs, Path(tmp) / "grades.csv", timeout=args.timeout, jobs=args.jobs,
                                       fork=not args.no_fork)
        wall = time.perf_counter() - t0
    full = sum(r.status == "ok" and r.total == catalogue.max_points(r.exercise) for r in results)
    per = statistics.median(r.seconds for r in results)
    print(f"graded {n} notebooks ({args.copies} copies of solutions/) with --jobs {args.jobs}"
          f"{' (no fork server)' if args.no_fork else ''}")
    print(f"wall time {wall:.1f} s; median per submission {per:.2f} s; {n / wall:.2f} notebooks/s")
    print(f"ratio to the 120 s target: {wall / TARGET_S:.2f}")
    print(f"full marks: {full} / {n}")
    return 0 if full == n else 1


if __name__ == "__main__":
    sys.exit(main())
