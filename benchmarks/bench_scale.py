"""Scale benchmark: `prebent run` end to end, with leave-one-out, on 400 rods and on 400 identical rods.

Studies (CSV centre lines, the default settings: linkage exported, both selections, held-out
coverage of both methods (above 60 rods: 10 folds by patient), CAD, checks and report):

* ``generated``: ``--rods`` rods of the demo's 5 shape families (as benchmarks/bench_run.py's
  200-rod study: both rods of a patient from one family);
* ``identical``: ``--rods`` rods that all point at one CSV (the demo's P01-L): duplicate and
  near-duplicate rods are common in real cohorts (re-scans, both rods bent on one template). Issue
  23 measured 114 s for the standard curves of 400 such rods, and more than 300 s with
  leave-one-out (the tie-break MILP of the cover, a variable per pair of rods within the
  tolerance, all tied at D = 0).

Each run is a subprocess (bench_run.run: wall time, peak resident memory, the run's "timings:"
line), after one untimed demo run that fills numba's cache. ``--baseline PATH`` (a checkout
holding prebent_cad/, e.g. from ``git archive``) runs the same studies first, so that both figures
are printed side by side; a run that takes longer than ``--timeout`` s is stopped and reported so.

    python benchmarks/bench_scale.py [--rods 400] [--jobs 2] [--baseline PATH] [--timeout 900]
                                     [--only generated|identical]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_run import DEMO, ROOT, large_study, line, run  # noqa: E402


def identical_study(folder: Path, n_rods: int) -> Path:
    """A study of n_rods rods that all point at one CSV (the demo's P01-L, its landmarks)."""
    (folder / "rods").mkdir(parents=True, exist_ok=True)
    shutil.copy(DEMO / "rods" / "P01-L.csv", folder / "rods" / "same.csv")
    lines = ["[study]", 'name = "identical-rods"', 'units = "mm"', "rod_diameter_mm = 5.5", "tolerance_mm = 6.0",
             "min_cluster_size = 2", "source_date_epoch = 1767225600", ""]
    for i in range(n_rods):
        lines += ["[[rods]]", f'id = "R{i:03d}"', f'patient = "Q{i // 2:03d}"',
                  f'side = "{"left" if i % 2 == 0 else "right"}"', 'centreline = "rods/same.csv"',
                  "sacral_point = [115.519, -49.017, -103.908]", "t10_point = [313.500, 96.999, -5.932]", ""]
    (folder / "study.toml").write_text("\n".join(lines), encoding="utf-8")
    return folder / "study.toml"


def timed(name: str, study: Path, out: Path, jobs: str, root: Path, timeout_s: float) -> str:
    """One run's line, or a line saying it did not finish within timeout_s."""
    try:
        return line(name, *run(study, out, jobs, root, timeout_s=timeout_s), float("inf"))
    except subprocess.TimeoutExpired:
        return f"{name}: did not finish in {timeout_s:.0f} s (stopped)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=400)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--jobs", default="2")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds before a run is stopped")
    ap.add_argument("--baseline", type=Path, help="a checkout (folder holding prebent_cad/) measured first")
    ap.add_argument("--only", choices=("generated", "identical"), help="one of the two studies")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}, --jobs {args.jobs}", flush=True)
    roots = ([("baseline " + str(args.baseline), args.baseline.resolve())] if args.baseline else []) + [("this", ROOT)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        studies = []
        if args.only in (None, "generated"):
            studies.append((f"{args.rods}-rod generated CSV study, 5 families",
                            large_study(tmp / "generated", args.rods, args.seed)))
        if args.only in (None, "identical"):
            studies.append((f"{args.rods} identical rods (one CSV)", identical_study(tmp / "identical", args.rods)))
        for label, root in roots:
            run(DEMO, tmp / f"warm-{len(list(tmp.iterdir()))}", args.jobs, root)  # numba's cache, imports on disk
            for name, study in studies:
                out = tmp / f"out-{len(list(tmp.iterdir()))}"
                print(timed(f"{name} [{label}]", study, out, args.jobs, root, args.timeout), flush=True)
                print(f"    load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)


if __name__ == "__main__":
    main()
