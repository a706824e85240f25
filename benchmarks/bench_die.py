"""Die stage benchmark: seconds per standard rod (target: <= 2 s per rod).

Steps per rod: the compensated die curve (RMF profile, die curvature per point, frame
integration, B-spline fit, release back), the die curve checks, the die pair (block, groove
sweep, end stop and cut with the guide pin holes, parting surface with its land, split, the
halves' volumes with their shared parting faces integrated once), one mesh per half (groove at
half the clearance), the die pair checks as `prebent run` does them (BRepCheck,
BRepAlgoAPI_Check without its self-intersection test, groove volume, manifold3d Booleans of the
meshes: halves overlap, rod against each half; undercut, thickness over the plan, parting
slope) and the files (die JSON, die-curve STEP, two half STEPs, STL and GLB from the check
meshes, the pair's assembly STEP). Before/after: run it at the commit before the die-blocks
work (8a94eb0) and at this one. Baseline in the same run: the die curve stage alone (``die_pair=False``, what the
stage did before the pair).
The rods are the S-shapes of bench_cad.py (lordosis into kyphosis, ~280 mm, 5.5 mm) in
Ti-6Al-4V (ASTM F136 preset). The first rod runs once before timing (imports, OCCT start-up).
One rod per call, in this process. Besides the wall time the run prints the process's CPU time
per rod (``time.process_time``: all its threads; BRepMesh and BRepAlgoAPI_Check run on OCCT's threads):
under load from other processes the wall time grows more than the CPU time. Then, with
``--jobs N`` (default 2; 1 skips it), all rods in one call shared by N joblib worker processes
(``run_die_stage(jobs=N)``, as ``prebent run -j N`` does): wall time per rod, the workers'
start-up (imports, OCCT) included.

    python benchmarks/bench_die.py [--rods N] [--jobs N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_cad import s_rod

TARGET_S = 2.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rods", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2, help="worker processes for the parallel run (1: skip it)")
    args = parser.parse_args()

    from prebent_cad.die.springback import PRESETS
    from prebent_cad.die.stage import run_die_stage
    from prebent_cad.study import DieConfig

    config = DieConfig(PRESETS["Ti-6Al-4V"])
    rods = [s_rod(f"S{k + 1}", 260.0 + 10 * k, 30.0 + 5 * k) for k in range(args.rods)]
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_die_stage(rods[:1], config, diameter_mm=5.5, out_dir=Path(tmp) / "warm", epoch=0)
        warm = time.perf_counter() - t0
        curve_only, times, cpu_times = [], [], []
        for rod in rods:
            t = time.perf_counter()
            report = run_die_stage([rod], config, diameter_mm=5.5, out_dir=Path(tmp) / "curve", epoch=0, die_pair=False)[rod.name]
            curve_only.append(time.perf_counter() - t)
            assert report["passed"], report
            t, cpu = time.perf_counter(), time.process_time()
            report = run_die_stage([rod], config, diameter_mm=5.5, out_dir=Path(tmp), epoch=0)[rod.name]
            times.append(time.perf_counter() - t)
            cpu_times.append(time.process_time() - cpu)
            assert report["passed"], [c for c in report["checks"] if not c["passed"]]
        parallel = None
        if args.jobs > 1:
            t = time.perf_counter()
            reports = run_die_stage(rods, config, diameter_mm=5.5, out_dir=Path(tmp) / "parallel", epoch=0, jobs=args.jobs)
            parallel = (time.perf_counter() - t) / len(rods)
            assert all(r["passed"] for r in reports.values())
    print(f"first rod incl. imports and OCCT start-up: {warm:.2f} s")
    print(f"baseline, die curve only: median {np.median(curve_only):.2f} s per rod")
    print(f"die stage incl. the die pair per standard rod: median {np.median(times):.2f} s, max {max(times):.2f} s "
          f"over {len(times)} rods (target <= {TARGET_S:g} s); CPU time median {np.median(cpu_times):.2f} s per rod")
    if parallel is not None:
        print(f"parallel: {len(rods)} rods in one call over {args.jobs} worker processes (start-up included): "
              f"{parallel:.2f} s wall per rod (target <= {TARGET_S:g} s)")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
