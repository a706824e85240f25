"""CAD layer benchmark: seconds per step for one standard rod (target: <= 1 s in total per rod).

Steps: kernel curve (B-spline + clamped copy), sweep, every check, and the three exports.
The rods are realistic S-shapes (lordosis into kyphosis, ~280 mm, 5 control points on the
method's uniform knots, 5.5 mm diameter). The first rod is built once before timing, so the
one-off import and OCCT initialisation are reported separately.

Then the CAD stage as ``prebent run`` does it, on the standard rods of the demo-csv study
(fitted as the run fits them): ``export_standard_rod`` per rod (build, tessellation, every
check, STEP + STL + GLB, the GLB being the report's review mesh) and ``export_assembly``
(every rod rebuilt and written into standard_rods.step), with the study's options. Wall
and CPU time of the process are printed (CPU is the steadier figure on a shared machine).

    python benchmarks/bench_cad.py [--rods N] [--no-demo]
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
    parser.add_argument("--no-demo", action="store_true", help="skip the CAD stage on the demo's standard rods")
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
    if not args.no_demo:
        run_stage()


def demo_standard_rods():
    """The demo-csv study's standard curves as ``prebent run`` fits and names them, and the study."""
    from bench_fit import ROOT, demo_clusters

    from prebent_cad.standard import fit_standard_curve
    from prebent_cad.study import load_study

    study = load_study(ROOT / "fixtures" / "demo-csv" / "study.toml")
    curves = []
    for label, members in demo_clusters().items():
        c = fit_standard_curve(members, study.fit.degree, study.fit.control_points, study.fit.knots,
                               max_iterations=study.fit.max_iterations).curve
        curves.append(StandardCurve(c.degree, c.knots, c.control_points, c.domain, label.split()[-1]))
    return curves, study


def run_stage() -> None:
    """The run's CAD stage on the demo's standard rods (after the one-offs above)."""
    from prebent_cad.cad import export_assembly, export_standard_rod

    curves, study = demo_standard_rods()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for c in curves:
            w, p = time.perf_counter(), time.process_time()
            report = export_standard_rod(c, out / "standard_rods", diameter_mm=study.rod_diameter_mm,
                                         step_schema=study.step_schema, epoch=0,
                                         proximal_extension_mm=study.proximal_extension_mm,
                                         min_bend_radius_mm=study.min_bend_radius_mm)
            rows.append((f"export_standard_rod {c.name} ({'passed' if report.passed else 'FAILED'})",
                         time.perf_counter() - w, time.process_time() - p))
        w, p = time.perf_counter(), time.process_time()
        export_assembly(curves, out / "standard_rods.step", diameter_mm=study.rod_diameter_mm,
                        step_schema=study.step_schema, epoch=0)
        rows.append((f"export_assembly ({len(curves)} rods)", time.perf_counter() - w, time.process_time() - p))
    print(f"CAD stage as the run does it: demo-csv, {len(curves)} standard rods; seconds (wall, CPU)")
    for label, wall, cpu in rows:
        print(f"  {label:<52} {wall:8.3f} {cpu:8.3f}")
    wall = sum(r[1] for r in rows) / len(curves)
    cpu = sum(r[2] for r in rows) / len(curves)
    print(f"  {'per standard rod (assembly included)':<52} {wall:8.3f} {cpu:8.3f}")
    print(f"  target <= 1 s per rod: {'met' if wall <= 1.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
