"""Benchmark: posegraph_lesson's solvers vs the lesson's loop and GTSAM, on real maps and a 100k-pose world.

``make bench`` runs this (never ``make test``). It prints Markdown tables and writes them, with the
machine and the date, to ``benchmarks/latest_run.md`` (not tracked): ``benchmarks/RESULTS.md`` is the
record of measured runs with what they show, edited by hand from such output, so a run never overwrites it.
Every wall time is the median over ``--repeats`` runs (``time.perf_counter``); ratios to GTSAM come from
the same run of this script. Nothing here asserts on time.

What is timed
-------------
* posegraph_lesson GN and LM: the whole call (pattern of H, ordering, symbolic analysis, every
  iteration), from the file's initial guess (the synthetic world: its odometry chain), anchored pose 0,
  ``linear_solver="auto"``. LM is run twice: with the package defaults (``cost_tol=1e-12`` and the
  rate rule, ``rate_tol=1e-10``) and with GTSAM's stopping rule added (``cost_tol=1e-5``, GTSAM's
  relativeErrorTol).
* the lesson's listing (``lesson_loop.py``): per-edge loop, ``lil_matrix`` scatter, ``spsolve``. On the
  big maps it runs only ``--loop-iterations`` iterations; its total is then extrapolated as
  (median time per iteration) x (GN's iteration count), and marked so.
* GTSAM 4.x LM with its default parameters (``peers.py``): the optimizer's construction and
  ``optimize()`` only (building the factor graph in Python is not timed). Skipped when not installed.
* the convergence matrix (``convergence.py``): GN, LM and dogleg from the file's guess, orientation-first
  and chordal on every map (and seeded M3500 heading-noise variants), beside GTSAM's LM and Dogleg from
  the same poses; the default ``solve`` (init auto); and a table of LM candidates. Single runs.

The final cost of every solver is the lesson's F (``linearize.cost``) of the poses it returns.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import convergence  # noqa: E402
import lesson_loop  # noqa: E402
import peers  # noqa: E402
import profile_iteration  # noqa: E402
from profile_iteration import median_time  # noqa: E402

from posegraph_lesson import datasets, linalg, linearize, solvers, synthetic  # noqa: E402

#: The maps of the full-solve table with their best known optima (the one table: datasets.OPTIMA).
OPTIMA = {name: datasets.optimum(name) for name in ("m3500", "intel", "city10000")}
WORLD = 100_000
WORLD_POSES = [WORLD]  # --world-poses overrides (for a quick check of the script)
MEMORY_ITERATIONS = 3
LM5 = "posegraph_lesson LM, cost_tol=1e-5 (GTSAM's rule)"
GTSAM = "GTSAM LM (defaults)"


def machine() -> dict[str, str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or "unknown"
    versions = {"python": platform.python_version(), "numpy": np.__version__}
    import scipy

    versions["scipy"] = scipy.__version__
    for mod in ("cvxopt", "pymetis", "qdldl", "gtsam"):
        try:
            from importlib.metadata import version

            versions[mod] = version(mod)
        except Exception:  # noqa: BLE001 - not installed
            versions[mod] = "not installed"
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    try:
        uname = subprocess.run(["uname", "-a"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        uname = " ".join(platform.uname())
    return {
        "uname": uname,
        "cpu": f"{cpu} ({os.cpu_count()} logical CPUs)",
        "versions": ", ".join(f"{k} {v}" for k, v in versions.items()),
        "threads": f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}",
        "load": "load average at start: " + ", ".join(f"{x:.2f}" for x in load),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }




def load_problem(name: str):
    if name == "world100k":
        graph, _ = synthetic.manhattan_world(WORLD_POSES[0], seed=0)
        return graph
    return datasets.load(name)


def fmt_rel(F: float, ref: float | None) -> str:
    if ref is None or not np.isfinite(F):
        return "-"
    return f"{(F - ref) / ref:+.1e}"


def lesson_listing_row(graph, ours: dict, huge: bool, args, repeats: int) -> tuple:
    """The lesson's listing: a full run on small maps, a few iterations and extrapolation on big ones."""
    edges = lesson_loop.edges_of(graph)
    first = next(iter(ours))
    gn_its = ours[first][1].iterations
    if graph.n_edges > 2000:
        its = 1 if huge else args.loop_iterations
        t, run = median_time(lambda: lesson_loop.gauss_newton(graph.poses, edges, iters=its), repeats)
        per = t / run.iterations
        return (f"lesson listing (loop, lil, spsolve): {its} it. run, x {gn_its}", float("nan"), gn_its,
                per * gn_its, f"extrapolated: {per:.2f} s/iteration x {gn_its} ({first})")
    t, run = median_time(lambda: lesson_loop.gauss_newton(graph.poses, edges, iters=50, stop_cost_tol=1e-12), repeats)
    return ("lesson listing (loop, lil, spsolve)", linearize.cost(graph, run.poses), run.iterations, t,
            "converged" if run.converged else "not converged")


def bench_map(name: str, args, out: list[str]) -> dict:
    graph = load_problem(name)
    ref = OPTIMA.get(name)
    rows = []
    huge = name == "world100k"  # one run per solver (each takes minutes), LM with GTSAM's rule only
    repeats = args.big_repeats if huge else args.repeats

    # The solvers take turns (GTSAM, GN, LM, LM with GTSAM's rule, then again): a change of the
    # machine's load during the run hits all of them alike, so the ratios stay fair.
    solvers_to_run = []
    have_gtsam = peers.import_gtsam() is not None and not args.no_gtsam
    if have_gtsam:
        built = peers.build(graph)
        solvers_to_run.append((GTSAM, lambda: peers.levenberg_marquardt(graph, built)))
    runs = [
        ("posegraph_lesson GN", solvers.gauss_newton, {}),
        ("posegraph_lesson LM", solvers.levenberg_marquardt, {}),
        (LM5, solvers.levenberg_marquardt, {"cost_tol": 1e-5}),
    ]
    for label, fn, kw in runs[2:] if huge else runs:
        solvers_to_run.append((label, lambda fn=fn, kw=kw: fn(graph, **kw)))
    times: dict[str, list[float]] = {label: [] for label, _ in solvers_to_run}
    last: dict[str, object] = {}
    for _ in range(repeats):
        for label, fn in solvers_to_run:
            t0 = time.perf_counter()
            last[label] = fn()
            times[label].append(time.perf_counter() - t0)
    med = {label: float(np.median(v)) for label, v in times.items()}

    gt = None
    if have_gtsam:
        run = last[GTSAM]
        F = linearize.cost(graph, run.poses) if run.poses is not None else float("nan")
        moved = run.poses is not None and F < linearize.cost(graph) * (1 - 1e-9)
        note = run.error or ("" if moved else "no decrease: stopped at the initial guess")
        gt = med[GTSAM] if moved else None
        rows.append((GTSAM, F, run.iterations, med[GTSAM], note))
    ours = {}
    for label, _ in solvers_to_run:
        if label == GTSAM:
            continue
        res = last[label]
        ours[label] = (med[label], res)
        rows.append((label, res.cost, res.iterations, med[label], f"stop: {res.stop_reason}; {res.solves} solves"))
    if ref is None:  # synthetic world: the best cost found stands in for the optimum
        ref = min(r[1] for r in rows if np.isfinite(r[1]))

    if not args.no_loop and not (huge and args.no_big_loop):
        rows.append(lesson_listing_row(graph, ours, huge, args, repeats))

    out.append(f"\n### {name}: {graph.n_poses} poses, {graph.n_edges} edges" + (
        f" (optimum F = {OPTIMA[name]})" if name in OPTIMA else " (seeded manhattan_world; best F found as reference)"))
    out.append("")
    out.append("| solver | final F | rel. to optimum | iterations | median wall [s] | / GTSAM | note |")
    out.append("|---|---:|---:|---:|---:|---:|---|")
    for label, F, its, t, note in rows:
        ratio = f"{t / gt:.2f}" if gt else "-"
        Fs = f"{F:.6f}" if np.isfinite(F) else "-"
        out.append(f"| {label} | {Fs} | {fmt_rel(F, ref)} | {its} | {t:.3f} | {ratio} | {note} |")
    print("\n".join(out[-(len(rows) + 4):]), flush=True)
    lm5 = ours[LM5]
    lm = ours.get("posegraph_lesson LM", lm5)
    loop_t = next((r[3] for r in rows if r[0].startswith("lesson listing")), None)
    return {
        "name": name, "gtsam": gt, "lm": lm[0], "lm5": lm5[0],
        "lm_ok": abs(lm[1].cost - ref) <= 1e-6 * ref, "lm5_ok": abs(lm5[1].cost - ref) <= 1e-6 * ref,
        "loop": loop_t,
    }


def scaling(args, out: list[str]) -> float:
    sizes = [int(s) for s in args.sizes.split(",")]
    out.append("\n### Time per iteration vs size (synthetic manhattan_world, seed 0, at the odometry guess)")
    out.append("")
    out.append("Median of 5 iterations with the symbolic factorization reused (the first factorization, with the")
    out.append("ordering, is reported apart). An iteration = linearize (e, A, B) + assemble H, g + refactor + solve")
    out.append("+ F at the new point.")
    out.append("")
    out.append("| poses | edges | n = 3(N-1) | nnz(H) | ordering | nnz(L) | linearize [ms] "
               "| assemble (incl. lin.) [ms] | factor [ms] | solve [ms] | cost [ms] | iteration [ms] "
               "| first factor [ms] |")
    out.append("|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for n in sizes:
        graph, _ = synthetic.manhattan_world(n, seed=0)
        p = profile_iteration.profile(graph, repeats=5)
        rows.append((graph.n_edges, p))
        out.append(
            f"| {n} | {graph.n_edges} | {p['n']} | {p['nnz_H']} | {p['ordering']} | {p['nnz_L']} | "
            f"{1e3 * p['linearize']:.1f} | "
            f"{1e3 * p['assemble']:.1f} | {1e3 * p['factor']:.1f} | {1e3 * p['solve']:.1f} | {1e3 * p['cost']:.1f} | "
            f"{1e3 * p['iteration']:.1f} | {1e3 * p['first_factor']:.1f} |"
        )
        print(out[-1], flush=True)
    m = np.log([r[0] for r in rows])
    slope = float(np.polyfit(m, np.log([r[1]["iteration"] for r in rows]), 1)[0])
    lin = float(np.polyfit(m, np.log([r[1]["assemble"] + r[1]["cost"] for r in rows]), 1)[0])
    fac = float(np.polyfit(m, np.log([r[1]["factor"] + r[1]["solve"] for r in rows]), 1)[0])
    fill = float(np.polyfit(m, np.log([r[1]["nnz_L"] for r in rows]), 1)[0])
    out.append("")
    out.append(f"Log-log slope of the time per iteration vs edges ({sizes[0]}..{sizes[-1]} poses): **{slope:.2f}** "
               f"(assemble + cost alone: {lin:.2f}; factor + solve alone: {fac:.2f}; nnz(L): {fill:.2f}).")
    print(out[-1], flush=True)
    return slope


def memory(args, out: list[str]) -> float:
    """Peak memory of one LM solve of the 100k world, in a fresh process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--memory-child", str(WORLD)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    info = json.loads(res.stdout.strip().splitlines()[-1])
    out.append("")
    out.append(f"Peak memory of LM on the {WORLD}-pose world ({info['iterations']} iterations: setup, ordering, "
               f"factorizations; later iterations reuse the same buffers) in a fresh process: max RSS "
               f"**{info['maxrss_mb']:.0f} MB** (VmHWM; tracemalloc peak of Python/NumPy allocations "
               f"{info['traced_mb']:.0f} MB; the factorization's C buffers count in RSS only); "
               f"{info['seconds']:.1f} s.")
    print(out[-1], flush=True)
    return info["maxrss_mb"]


def memory_child(n: int) -> None:
    import tracemalloc

    graph, _ = synthetic.manhattan_world(n, seed=0)
    tracemalloc.start()
    t0 = time.perf_counter()
    res = solvers.levenberg_marquardt(graph, max_iterations=MEMORY_ITERATIONS)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    print(json.dumps({"maxrss_mb": peak_rss_mb(), "traced_mb": peak / 2**20, "cost": res.cost,
                      "iterations": res.iterations, "seconds": seconds}))


def peak_rss_mb() -> float:
    """This process's peak resident memory in MB.

    Linux: ``VmHWM`` of /proc/self/status, the high-water mark of this program's own memory. Not
    ``ru_maxrss``: Linux carries that over from the parent through fork and exec, so a child started
    by a big parent would report the parent's peak.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes (bytes on macOS)
    return maxrss / (1024**2 if sys.platform == "darwin" else 1024)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="m3500,intel,city10000,world100k")
    ap.add_argument("--repeats", type=int, default=3, help="runs per solver; the median is reported (>= 3)")
    ap.add_argument("--big-repeats", type=int, default=1, help="runs per solver on the 100k world")
    ap.add_argument("--loop-iterations", type=int, default=2, help="iterations of the lesson's loop on big maps")
    ap.add_argument("--sizes", default="1000,2000,5000,10000,20000,50000,100000")
    ap.add_argument("--no-gtsam", action="store_true")
    ap.add_argument("--no-loop", action="store_true")
    ap.add_argument("--no-big-loop", action="store_true", help="skip the lesson's listing on the 100k world (~10 min)")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-matrix", action="store_true", help="skip the convergence matrix")
    ap.add_argument("--matrix-maps", default="", help="maps of the convergence matrix (default: all)")
    ap.add_argument("--no-candidates", action="store_true", help="skip the LM candidates table")
    ap.add_argument("--out", default=str(HERE / "latest_run.md"), help="Markdown file to write ('' for none)")
    ap.add_argument("--world-poses", type=int, default=WORLD, help="size of the 'world100k' problem")
    ap.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_child:
        memory_child(args.memory_child)
        return 0

    WORLD_POSES[0] = args.world_poses
    info = machine()
    out = ["# posegraph_lesson benchmark", ""]
    out += [f"- Machine (`uname -a`): `{info['uname']}`", f"- CPU: {info['cpu']}; {info['threads']}; {info['load']}",
            f"- Versions: {info['versions']}; linear solver 'auto' = {linalg.resolve_name('auto')}",
            f"- Date: {info['date']}; command: `python benchmarks/run.py {' '.join(argv or sys.argv[1:])}`".rstrip()]
    print("\n".join(out), flush=True)
    if peers.import_gtsam() is None and not args.no_gtsam:
        print("GTSAM not importable: its rows are skipped (pip install 'posegraph_lesson[peers]').", flush=True)
        out.append("- GTSAM not installed: no GTSAM rows, no ratios.")
    out.append("\n## Full solves from the file's initial guess\n")
    out.append(f"Median wall time over {args.repeats} runs, the solvers taking turns. '/ GTSAM' = this row's time / "
               "GTSAM LM's time in this run.")
    results = [bench_map(name, args, out) for name in args.maps.split(",") if name]

    if not args.no_matrix:
        convergence.convergence(args, out)
    slope = scaling(args, out) if not args.no_scaling else None
    mem = memory(args, out) if not args.no_memory else None

    out.append("\n## Targets, as measured in this run\n")
    done_at = len(out) - 1
    for r in results:
        if r["name"] in ("m3500", "city10000") and r["gtsam"]:
            within = {True: "within", False: "NOT within"}
            out.append(f"- {r['name']}: LM / GTSAM LM = {r['lm'] / r['gtsam']:.2f} (package defaults, final F "
                       f"{within[r['lm_ok']]} 1e-6), {r['lm5'] / r['gtsam']:.2f} (GTSAM's stopping rule, F "
                       f"{within[r['lm5_ok']]} 1e-6); target <= 0.5.")
        if r["name"] == "city10000" and r["loop"]:
            out.append(f"- city10000: lesson listing / LM = {r['loop'] / r['lm']:.0f}x (target >= 50x).")
        if r["name"] == "intel":
            out.append(f"- intel: LM final F {'within' if r['lm_ok'] else 'NOT within'} 1e-6 of the optimum"
                       + ("; GTSAM does not decrease F." if not r["gtsam"] else "."))
    if slope is not None:
        out.append(f"- time per iteration vs edges: log-log slope {slope:.2f} (target <= 1.2).")
    if mem is not None:
        out.append(f"- peak memory at {WORLD} poses: {mem:.0f} MB (target < 2048 MB).")
    print("\n".join(out[done_at:]), flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(out) + "\n")
        print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
