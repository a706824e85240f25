"""Whole-run benchmark: `prebent run` end to end through the CLI, as a user runs it.

Studies: the 26-rod CSV demo (fixtures/demo-csv) and a generated CSV study of 200 rods of the
demo's 5 shape families (100 patients, both rods of a patient from one family, 40 rods per
family). Each run is a subprocess with the default settings (linkage selection, leave-one-out
for both methods, CAD, checks and report), ``--jobs 2``, into a temporary folder. Printed: wall
time, the run's stage timings (its "timings:" line), the counts, and the peak memory: the
largest resident set of any one process of the run (the run itself or a worker it waited for;
getrusage of a wrapper's children), not the sum over processes.

Cold against warm: the demo run once with an empty numba cache (NUMBA_CACHE_DIR a new temporary
folder: what a fresh install pays, every kernel compiled) and once more with that cache filled;
both wall times and their difference are printed. The run checks that NUMBA_CACHE_DIR took all
of numba's cache files (none written beside the package's sources, where an installed wheel
would write them into site-packages). ``--baseline PATH`` measures another checkout (e.g. the
commit before a change, from ``git archive``) the same way in the same run, before this one.

Before the other timed runs, one untimed run of the demo warms numba's default cache (the
targets are for a warm cache).

Targets (issue 9): demo <= 15 s, 200 rods <= 60 s, on 2 cores; a cold demo run within 10 s of a
warm one.

``--mesh-demo`` adds the bundled demo (26 rods from 13 CT-like meshes, so centre-line extraction
is in it), after the baseline's run of it when there is a baseline.

    python benchmarks/bench_run.py [--rods 200] [--skip-large] [--skip-cold] [--cold-only] [--baseline PATH]
                                   [--mesh-demo]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "fixtures" / "demo-csv"
MESH_DEMO = ROOT / "fixtures" / "demo"  # the bundled demo: 26 rods in 13 CT-like meshes


def run(study: Path, out: Path, jobs: str, root: Path = ROOT,
        env: dict[str, str] | None = None, timeout_s: float | None = None) -> tuple[float, float, dict, str]:
    """(wall s, peak resident MB of the run's processes, summary.json, the run's timings line)
    of one `prebent run` of the package in ``root``, with these extra environment variables
    (``subprocess.TimeoutExpired`` after ``timeout_s``)."""
    code = ("import resource, subprocess, sys; p = subprocess.run(sys.argv[1:]); "
            "s = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
            "c = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss; "
            "print(s, c, file=sys.stderr); sys.exit(p.returncode)")
    cmd = [sys.executable, "-c", code, sys.executable, "-m", "prebent_cad.cli", "run", str(study), "-o", str(out),
           "--jobs", jobs]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=root,  # -m puts the working folder first
                            env={**os.environ, "PYTHONPATH": str(root), "COLUMNS": "500", **(env or {})},
                            start_new_session=True)  # its own process group: stopped whole on a timeout
    try:
        _, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        raise SystemExit(f"prebent run {study} failed ({proc.returncode}):\n{stderr}")
    # the wrapper's children are the run and its workers: the largest resident set of any of them
    peak_kb = int(stderr.strip().splitlines()[-1].split()[1])
    timings = next((t for t in stderr.splitlines() if t.startswith("timings:")), "timings: -")
    return wall, peak_kb / 1024.0, json.loads((out / "summary.json").read_text()), timings


def large_study(folder: Path, n_rods: int, seed: int) -> Path:
    """A CSV study of n_rods rods of the demo's 5 families, both rods of a patient alike."""
    from prebent_cad.testing import synthetic

    families = len(synthetic.DEMO_FAMILIES)
    patients = [(f"P{p:03d}", p % families, p % families) for p in range(n_rods // 2)]
    rods = synthetic.make_cohort(patients, synthetic.DEMO_FAMILIES, seed=seed, patient_sigma_deg=1.5)
    return synthetic.write_study(folder, rods, name=f"generated-{n_rods}-rods")


def line(name: str, wall: float, peak_mb: float, summary: dict, timings: str, target_s: float) -> str:
    sel = summary["selection"]
    loo = summary.get("leave_one_out", {}).get(sel["method"], {})
    target = "no target"
    if target_s < float("inf"):
        target = f"target {target_s:.0f} s: {'met' if wall <= target_s else 'NOT met'}"
    return (f"{name}: {wall:.1f} s wall ({target}), "
            f"peak resident {peak_mb:.0f} MB; {sel['standard_rods']} standard rods ({sel['method']}), "
            f"{loo.get('scheme', 'held out')} {loo.get('covered', '-')}/{loo.get('rods_left_out', '-')} covered"
            f"\n    {timings}")


def numba_files(root: Path) -> set[Path]:
    """numba's cache files (index and data) under a folder."""
    return {p for pattern in ("*.nbi", "*.nbc") for p in root.rglob(pattern)}


def cold_and_warm(root: Path, jobs: str, tmp: Path) -> tuple[float, float, str, str]:
    """Wall s of a demo run with an empty numba cache, then of one with that cache filled, and
    their timings lines. Fails if a numba cache file appeared beside the package's sources."""
    package = root / "prebent_cad"
    before = numba_files(package)
    cache = tmp / f"numba-cache-{len(list(tmp.iterdir()))}"
    cache.mkdir()
    env = {"NUMBA_CACHE_DIR": str(cache), "PYTHONDONTWRITEBYTECODE": "1"}
    cold, _, cold_summary, cold_timings = run(DEMO, tmp / f"{cache.name}-cold", jobs, root, env)
    filled = len(numba_files(cache))
    warm, _, warm_summary, warm_timings = run(DEMO, tmp / f"{cache.name}-warm", jobs, root, env)
    stray = numba_files(package) - before
    if stray or not filled:
        raise SystemExit(f"NUMBA_CACHE_DIR did not take numba's cache: {filled} files in it, "
                         f"{len(stray)} new beside the sources (e.g. {sorted(stray)[:1]})")
    if cold_summary["file_sha256"] != warm_summary["file_sha256"]:
        raise SystemExit("the cold and the warm run wrote different files")
    return cold, warm, cold_timings, warm_timings


def cold_line(name: str, cold: float, warm: float, cold_timings: str, warm_timings: str) -> str:
    difference = cold - warm
    return (f"{name}: cold (empty numba cache) {cold:.1f} s, warm (that cache filled) {warm:.1f} s: "
            f"difference {difference:.1f} s (target <= 10 s: {'met' if difference <= 10.0 else 'NOT met'})"
            f"\n    cold {cold_timings}\n    warm {warm_timings}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=200, help="size of the generated study")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--jobs", default="2")
    ap.add_argument("--skip-large", action="store_true", help="only the demo")
    ap.add_argument("--skip-cold", action="store_true", help="no cold-against-warm runs")
    ap.add_argument("--cold-only", action="store_true", help="only the cold-against-warm runs")
    ap.add_argument("--baseline", type=Path, help="a checkout (folder holding prebent_cad/) measured cold "
                                                  "against warm too, first (and on the mesh demo)")
    ap.add_argument("--mesh-demo", action="store_true", help="also the bundled demo (centre lines from 13 "
                                                             "CT-like meshes; no target), after the baseline's")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}, --jobs {args.jobs}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.skip_cold:
            if args.baseline:
                print(cold_line(f"26-rod CSV demo, baseline {args.baseline}",
                                *cold_and_warm(args.baseline.resolve(), args.jobs, tmp)), flush=True)
                print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
            print(cold_line("26-rod CSV demo", *cold_and_warm(ROOT, args.jobs, tmp)), flush=True)
            print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
            if args.cold_only:
                return
        run(DEMO, tmp / "warm", args.jobs)  # numba's cache, imports on disk
        print(line("26-rod CSV demo", *run(DEMO, tmp / "demo", args.jobs), 15.0), flush=True)
        if args.mesh_demo:
            if args.baseline:
                run(DEMO, tmp / "warm-baseline", args.jobs, args.baseline.resolve())
                print(line(f"bundled mesh demo, baseline {args.baseline}",
                           *run(MESH_DEMO, tmp / "mesh-baseline", args.jobs, args.baseline.resolve()), float("inf")))
            print(line("bundled mesh demo (26 rods, 13 CT-like meshes)", *run(MESH_DEMO, tmp / "mesh", args.jobs),
                       float("inf")), flush=True)
        if not args.skip_large:
            study = large_study(tmp / "large", args.rods, args.seed)
            print(line(f"{args.rods}-rod generated CSV study, 5 families", *run(study, tmp / "large-out", args.jobs),
                       60.0))
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
