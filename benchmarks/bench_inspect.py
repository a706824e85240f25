"""`prebent inspect` per scan beside the centre-line extraction it starts with.

Builds CT-like rod meshes (``prebent_cad.testing.phantoms.rod_mesh``: voxelised flat-ended rods,
partial volume, blur, noise, marching cubes at 1500 HU) of three produced rods, each a standard
curve with a bend error (0.1, 0.5 and 1.5 degrees at a third of its length) at a random pose, and
prints per scan:

- centre line: ``prebent_cad.inspect.read_scan`` (the centre line as `prebent run` takes it:
  components, re-meshing, contraction, sections, end faces);
- best fit: ``prebent_cad.inspect.best_fit`` of that centre line onto the nominal (six starts);
- inspect: the whole ``run_inspect`` of that one scan (read, fit, CSV, JSON, figure, atomic OUT);

and the largest deviation found, beside the one of the true produced axis fitted the same way
(the extraction's share of the figure). Timings are the best of ``--repeat`` runs.

Run: ``python benchmarks/bench_inspect.py [--repeat N]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from prebent_cad.bspline import StandardCurve
from prebent_cad.inspect import best_fit, nominal_centreline, read_scan, run_inspect
from prebent_cad.testing import phantoms as ph
from prebent_cad.testing import synthetic

DIAMETER_MM = 5.5


def standard_curve() -> StandardCurve:
    return synthetic.s_curve_standard()


def produced(nominal: np.ndarray, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """The nominal with an extra bend at a third of its length, at a random pose (mm)."""
    i = len(nominal) // 3
    tangent = nominal[i + 1] - nominal[i]
    axis = np.cross(tangent, rng.normal(size=3))
    turn = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    rod = nominal.copy()
    rod[i:] = (nominal[i:] - nominal[i]) @ turn.T + nominal[i]
    pose = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return rod @ pose.T + rng.uniform(-50, 50, 3)


def best_of(repeat: int, fn):
    times, value = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return min(times), value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(2026)
    curve = standard_curve()
    nominal = nominal_centreline(curve)
    print(f"# bench_inspect: {platform.python_version()}, {os.cpu_count()} cores, best of {args.repeat}")
    print(f"{'scan':<12}{'centre line s':>14}{'best fit s':>12}{'inspect s':>11}{'max dev mm':>12}{'true axis mm':>14}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = curve.to_json_dict()
        data.update(rod_diameter_mm=DIAMETER_MM, proximal_extension_mm=0.0)
        std = tmp / "S1.json"
        std.write_text(json.dumps(data), encoding="utf-8")
        for angle in (0.1, 0.5, 1.5):
            axis = produced(nominal, angle, rng)
            path = tmp / f"bend{angle:g}.stl"
            ph.rod_mesh(axis[::5], diameter_mm=DIAMETER_MM).export(path)
            t_line, scan = best_of(args.repeat, lambda: read_scan(path, DIAMETER_MM))
            t_fit, fit = best_of(args.repeat, lambda: best_fit(scan.points, nominal))
            t_all, _ = best_of(args.repeat, lambda: run_inspect([path], std, tmp / "out", force=True))
            truth = best_fit(axis[::5], nominal).max_deviation_mm
            print(f"{path.name:<12}{t_line:>14.2f}{t_fit:>12.3f}{t_all:>11.2f}{fit.max_deviation_mm:>12.3f}{truth:>14.3f}")


if __name__ == "__main__":
    main()
