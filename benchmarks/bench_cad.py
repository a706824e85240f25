"""CAD layer benchmark: seconds per step for one standard rod (target: <= 1 s in total per rod).

Steps: kernel curve (B-spline + clamped copy), sweep, every check, and the three exports.
The rods are realistic S-shapes (lordosis into kyphosis, ~280 mm, 5 control points on the
method's uniform knots, 5.5 mm diameter). The first rod is built once before timing, so the
one-off import and OCCT initialisation are reported separately.

    python benchmarks/bench_cad.py [--rods N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import make_lsq_spline

from prebent_cad.bspline import StandardCurve, knot_vector

DIAMETER_MM = 5.5


def s_rod(name: str, length_mm: float, amplitude_mm: float) -> StandardCurve:
    knots = knot_vector(3, 5, "uniform")
    s = np.linspace(0.0, 1.0, 200)
    target = np.c_[amplitude_mm * np.sin(2 * np.pi * s), 0.3 * amplitude_mm * np.sin(np.pi * s), length_mm * s]
    spline = make_lsq_spline(s, target, knots, k=3)
    return StandardCurve(3, knots, spline.c - spline(0.0), (0.0, 1.0), name, {"rod_diameter_mm": DIAMETER_MM})


def one_rod(curve: StandardCurve, out_dir: Path) -> dict[str, float]:
    from prebent_cad.cad import kernel
    from prebent_cad.cad.checks import MESH_ANGULAR_DEFLECTION_RAD, MESH_LINEAR_DEFLECTION_MM, check_rod
    from prebent_cad.cad.export import _merged_mesh, write_glb, write_rod_step, write_stl
    from prebent_cad.cad.rod import RodGeometry, kernel_curves

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    raw, clamped = kernel_curves(curve)
    edge = kernel.edge_from_curve(clamped)
    wire = kernel.wire_from_edges([edge])
    t1 = time.perf_counter()
    t["curve"] = t1 - t0
    solid = kernel.sweep_circle(wire, curve(0.0), curve(0.0, 1), DIAMETER_MM / 2)
    rod = RodGeometry(curve.name, curve, DIAMETER_MM, 0.0, raw, clamped, wire, solid, kernel.length_mm(wire))
    t2 = time.perf_counter()
    t["sweep"] = t2 - t1
    tess = kernel.tessellate(solid, MESH_LINEAR_DEFLECTION_MM, MESH_ANGULAR_DEFLECTION_RAD)
    t3 = time.perf_counter()
    t["tessellate (shared by the mesh check and STL/GLB)"] = t3 - t2
    timings: dict[str, float] = {}
    report = check_rod(rod, tessellation=tess, timings=timings)
    assert report.passed, report.format_table()
    t.update(timings)
    t4 = time.perf_counter()
    write_rod_step(rod, out_dir / f"{curve.name}.step", epoch=0)
    t5 = time.perf_counter()
    t["export step"] = t5 - t4
    verts, tris = _merged_mesh(*tess)
    write_stl(verts, tris, out_dir / f"{curve.name}.stl", curve.name)
    t6 = time.perf_counter()
    t["export stl (incl. vertex merge)"] = t6 - t5
    write_glb(verts, tris, out_dir / f"{curve.name}.glb", curve.name)
    t["export glb"] = time.perf_counter() - t6
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rods", type=int, default=5)
    args = parser.parse_args()
    curves = [s_rod(f"S{k + 1}", 260.0 + 10 * k, 10.0 + 1.5 * k) for k in range(args.rods)]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        t0 = time.perf_counter()
        import build123d  # noqa: F401  (what a user of rod_solid pays once)
        from prebent_cad.cad import export_standard_rod

        t_import = time.perf_counter() - t0
        t0 = time.perf_counter()
        export_standard_rod(s_rod("warmup", 280.0, 12.0), out, diameter_mm=DIAMETER_MM, epoch=0)
        t_warm = time.perf_counter() - t0
        runs = [one_rod(c, out) for c in curves]
        t0 = time.perf_counter()
        for c in curves:
            export_standard_rod(c, out, diameter_mm=DIAMETER_MM, epoch=0)
        t_api = (time.perf_counter() - t0) / len(curves)
    print(f"CAD benchmark: {len(curves)} rods, {os.cpu_count()} CPU(s); seconds per rod (median, max)")
    print(f"  {'one-off: import build123d + prebent_cad.cad':<52} {t_import:8.3f}")
    print(f"  {'one-off: first rod (OCCT initialisation)':<52} {t_warm:8.3f}")
    keys = list(runs[0])
    for key in keys:
        vals = np.array([r[key] for r in runs])
        print(f"  {key:<52} {np.median(vals):8.3f} {vals.max():8.3f}")
    totals = np.array([sum(r.values()) for r in runs])
    print(f"  {'total of the steps':<52} {np.median(totals):8.3f} {totals.max():8.3f}")
    print(f"  {'export_standard_rod (public API, end to end)':<52} {t_api:8.3f}")
    print(f"  target <= 1 s per rod: {'met' if max(totals.max(), t_api) <= 1.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
