"""Standard-curve fit: seconds per cluster and RMS, against the committed fit of the baseline.

Clusters: the demo-csv study's clusters (as the run forms them) and synthetic clusters of
10 and 40 rods of one family. For each, ``fit_standard_curve`` as it is now, and the
baseline: ``fit_standard_curve`` as committed at BASELINE_COMMIT (nine full fits, one per
candidate start parameter), loaded from git into a throwaway module. Both run in this one
process, in turn, on the same clusters; wall time and CPU time of the process are printed
(CPU time is the steadier figure on a shared machine).

Targets: <= 0.3 s for 10 rods, <= 1 s for 40 rods, RMS within 0.5 % of the baseline.

    python benchmarks/bench_fit.py [--repeat 3] [--no-baseline]
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from prebent_cad.testing import synthetic
from prebent_cad.curves import cut_interval, order_points
from prebent_cad.standard import fit_standard_curve

BASELINE_COMMIT = "269f2cc"  #: the nine-start fit, before issue 9
ROOT = Path(__file__).resolve().parents[1]


def baseline_fit():
    """``fit_standard_curve`` of BASELINE_COMMIT (its standard.py and bspline.py; the other
    modules they import are today's), or None without git."""
    files = {}
    for name in ("standard", "bspline"):
        try:
            text = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE_COMMIT}:prebent_cad/{name}.py"],
                                  check=True, capture_output=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError):
            return None
        for module in ("curves", "registration", "errors"):
            text = text.replace(f"from .{module} import", f"from prebent_cad.{module} import")
        files[name] = text
    folder = Path(tempfile.mkdtemp(prefix="bench-fit-"))
    package = folder / "baseline_fit"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name, text in files.items():
        (package / f"{name}.py").write_text(text)
    sys.path.insert(0, str(folder))
    return importlib.import_module("baseline_fit.standard").fit_standard_curve


def demo_clusters() -> dict[str, list[np.ndarray]]:
    from prebent_cad.clustering import cluster, dissimilarity_matrix
    from prebent_cad.pipeline import load_rods
    from prebent_cad.study import load_study

    study = load_study(ROOT / "fixtures" / "demo-csv" / "study.toml")
    rods = load_rods(study, jobs=1)
    matrix = dissimilarity_matrix([r.interval for r in rods], jobs=1)
    clusters = cluster(matrix, study.tolerance_mm, [r.entry.id for r in rods])
    out = {}
    for k in range(1, clusters.count + 1):
        members = clusters.members(k)
        if len(members) >= study.min_cluster_size:
            out[f"demo-csv S{k}"] = [rods[i].interval for i in members]
    return out


def synthetic_cluster(n_rods: int, family: int, seed: int) -> list[np.ndarray]:
    patients = [(f"P{i:03d}", family, family) for i in range(n_rods // 2)]
    rods = synthetic.make_cohort(patients, seed=seed)
    return [cut_interval(order_points(r.points, r.sacral_point), r.sacral_point, r.t10_point).points for r in rods]


def timed(fit, curves, repeat: int):
    walls, cpus = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        result = fit(curves)
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return result, min(walls), min(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs of the new fit per cluster (the best is shown)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the (slow) baseline")
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {load:.1f}")
    old = None if args.no_baseline else baseline_fit()
    if old is None and not args.no_baseline:
        print("baseline unavailable (needs git and the repository's history)")
    clusters = demo_clusters()
    clusters["synthetic 10 rods"] = synthetic_cluster(10, 0, seed=21)
    clusters["synthetic 40 rods"] = synthetic_cluster(40, 0, seed=51)
    clusters["synthetic 40 rods, family 3"] = synthetic_cluster(40, 2, seed=51)
    fit_standard_curve(clusters["synthetic 10 rods"][:2])  # imports, first calls
    head = f"{'cluster':<28} {'rods':>4} {'points':>6} | {'now: s wall':>11} {'s CPU':>6} {'RMS mm':>9}"
    if old is not None:
        head += f" | {'baseline: s wall':>16} {'s CPU':>6} {'RMS mm':>9} | {'RMS now/base':>12}"
    print(head)
    worst = 0.0
    for name, curves in clusters.items():
        points = sum(len(c) for c in curves)
        new, wall, cpu = timed(fit_standard_curve, curves, args.repeat)
        line = f"{name:<28} {len(curves):>4} {points:>6} | {wall:>11.3f} {cpu:>6.3f} {new.rms_mm:>9.6f}"
        if old is not None:
            base, bwall, bcpu = timed(old, curves, 1)
            ratio = new.rms_mm / base.rms_mm
            worst = max(worst, ratio)
            line += f" | {bwall:>16.3f} {bcpu:>6.3f} {base.rms_mm:>9.6f} | {ratio:>12.6f}"
        print(line, flush=True)
    print("targets: <= 0.3 s for 10 rods, <= 1 s for 40 rods (wall, best of the runs)"
          + (f"; RMS within 0.5 % of the baseline: worst ratio {worst:.6f} "
             f"({'met' if worst <= 1.005 else 'NOT met'})" if old is not None else ""))


if __name__ == "__main__":
    main()
