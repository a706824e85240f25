"""Coverage benchmark: `prebent run --method cover` with leave-one-out against the linkage run
without it, on the 26-rod centre-line demo, in one run; optionally the counts on a large cohort.

Both runs go through the CLI in subprocesses (the same code path a user takes), CAD and report
included, into temporary folders. Printed: wall time of each run, the stage timings, and the
selection counts (linkage vs cover standard rods, uncovered, lower bound, leave-one-out).

    python benchmarks/bench_coverage.py [--cohort-rods 200 --seed 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "fixtures" / "demo-csv"


def run(study: Path, out: Path, *args: str) -> tuple[float, dict]:
    cmd = [sys.executable, "-m", "prebent_cad.cli", "run", str(study), "-o", str(out), "--quiet", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    elapsed = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    return elapsed, json.loads((out / "summary.json").read_text())


def counts(summary: dict) -> str:
    sel = summary["selection"]
    text = (f"linkage {sel['linkage_standard_rods']} standard rods "
            f"({len(sel['methods']['linkage']['uncovered'])} uncovered), "
            f"cover {sel['cover_standard_rods']} ({len(sel['methods']['cover']['uncovered'])} uncovered), "
            f"lower bound {sel['lower_bound']}")
    for method, loo in summary.get("leave_one_out", {}).items():
        text += (f"; leave-one-out {method} {loo['covered']}/{loo['rods_left_out']} "
                 f"[{loo['wilson_95'][0]:.2f}, {loo['wilson_95'][1]:.2f}]")
    return text


def large_cohort(folder: Path, n_rods: int, seed: int) -> Path:
    """A cohort of n_rods rods from random families in the modelled ranges (as tests/test_selection.py)."""
    import numpy as np

    from prebent_cad.testing import synthetic

    rng = np.random.default_rng(seed)
    families = tuple(synthetic.RodShape(lordosis_deg=rng.uniform(20, 70), kyphosis_deg=rng.uniform(0, 45),
                                        coronal_lumbar_deg=rng.uniform(-25, 25),
                                        coronal_thoracic_deg=rng.uniform(-25, 25), interval_mm=rng.uniform(255, 300))
                     for _ in range(12))
    patients = []
    for p in range(n_rods // 2):
        a, b = int(rng.integers(12)), int(rng.integers(12))
        patients.append((f"P{p:03d}", a, a if rng.random() < 0.7 else b))
    rods = synthetic.make_cohort(patients, families, seed=seed, patient_sigma_deg=2.5)
    return synthetic.write_study(folder, rods, name=f"cohort-{n_rods}-seed{seed}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cohort-rods", type=int, default=0, help="also count on a generated cohort of this size")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", default="2")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base_s, base = run(DEMO, tmp / "linkage", "--method", "linkage", "--no-leave-one-out", "--jobs", args.jobs)
        cover_s, cover = run(DEMO, tmp / "cover", "--method", "cover", "--jobs", args.jobs)
        print(f"26-rod CSV demo, {os.cpu_count()} cores, --jobs {args.jobs}")
        print("| run | wall time | counts |\n|---|---|---|")
        print(f"| baseline: `prebent run --method linkage`, no leave-one-out | {base_s:.1f} s | {counts(base)} |")
        print(f"| `prebent run --method cover`, leave-one-out on | {cover_s:.1f} s | {counts(cover)} |")
        print(f"ratio: {cover_s / base_s:.1f}x")
        if args.cohort_rods:
            study = large_cohort(tmp / "cohort", args.cohort_rods, args.seed)
            sec, s = run(study, tmp / "cohort-out", "--method", "cover", "--no-leave-one-out", "--jobs", args.jobs)
            print(f"{args.cohort_rods}-rod generated cohort (seed {args.seed}), cover, no leave-one-out: "
                  f"{sec:.1f} s; {counts(s)}")


if __name__ == "__main__":
    main()
