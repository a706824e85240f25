"""Die stage benchmark: seconds per standard rod (target: <= 2 s per rod).

Steps per rod: the compensated die curve (RMF profile, die curvature per point, frame
integration, B-spline fit, release back), the die checks, and the die JSON + die-curve STEP.
The rods are the S-shapes of bench_cad.py (lordosis into kyphosis, ~280 mm, 5.5 mm) in
Ti-6Al-4V (ASTM F136 preset). The first rod runs once before timing (imports, OCCT start-up).

    python benchmarks/bench_die.py [--rods N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_cad import s_rod

TARGET_S = 2.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rods", type=int, default=4)
    args = parser.parse_args()

    from prebent_cad.die.springback import PRESETS
    from prebent_cad.die.stage import run_die_stage
    from prebent_cad.study import DieConfig

    config = DieConfig(PRESETS["Ti-6Al-4V"])
    rods = [s_rod(f"S{k + 1}", 260.0 + 10 * k, 30.0 + 5 * k) for k in range(args.rods)]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_die_stage(rods[:1], config, diameter_mm=5.5, out_dir=Path(tmp) / "warm", epoch=0)
        warm = time.perf_counter() - t0
        times = []
        for rod in rods:
            t = time.perf_counter()
            report = run_die_stage([rod], config, diameter_mm=5.5, out_dir=Path(tmp), epoch=0)[rod.name]
            times.append(time.perf_counter() - t)
            assert report["passed"], report
    print(f"first rod incl. imports and OCCT start-up: {warm:.2f} s")
    print(f"die stage per standard rod: median {np.median(times):.2f} s, max {max(times):.2f} s "
          f"over {len(times)} rods (target <= {TARGET_S:g} s)")


if __name__ == "__main__":
    main()
