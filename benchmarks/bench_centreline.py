"""Centre-line extraction against known axes: this package versus skeletor (mesh contraction).

Generates CT-like rod meshes (flat-ended tube voxelised at 0.68 × 0.68 × 1.0 mm with
partial volume, 0.4 mm Gaussian blur, 20 HU noise, marching cubes at 1500 HU; about 30k
faces each): six scans of one rod, and scans of a patient's two rods in one oblique grid
with metal specks (the rods' surfaces taken as the scan's two largest components, as
``prebent run`` does). Extracts the centre line with
``prebent_cad.centreline.centreline_from_mesh``, with its baseline ("checked": the same with
the re-meshing's surface-distance check, as before 2026-12-16) and, when installed, with skeletor (``pip
install skeletor``; the ``bench`` extra), and prints mean/max distance to the true axis, end
error (distance to the true end point), end offset (the end points' distance from the true
axis, across it), diameter error and time per rod.

Run: ``python benchmarks/bench_centreline.py [--rods N] [--pairs N] [--no-skeletor]``
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import time

import networkx as nx
import numpy as np
import SimpleITK as sitk
from scipy.spatial import cKDTree

from prebent_cad.testing import phantoms as ph
from prebent_cad.testing.phantoms import axis_errors, end_axis_distances
from prebent_cad.centreline import centreline_from_mesh
from prebent_cad.centreline.mesh import remesh_isotropic, split_components
from prebent_cad.testing.synthetic import make_cohort


def _oblique(degrees: float) -> np.ndarray:
    return np.reshape(sitk.VersorTransform((1.0, 0.3, 0.0), np.deg2rad(degrees)).GetMatrix(), (3, 3))


#: (name, centre polyline mm, diameter mm, grid direction)
CASES = [
    ("arc R150 L320 d6.35", ph.planar_arc(320.0, 150.0), 6.35, None),
    ("S-curve L330 d6.35", ph.s_curve(330.0), 6.35, None),
    ("arc R100 L300 d6.0 oblique", ph.planar_arc(300.0, 100.0), 6.0, _oblique(20.0)),
    ("S-curve L330 d6.35 oblique", ph.s_curve(330.0, amplitude_x_mm=15.0, amplitude_y_mm=-20.0), 6.35, _oblique(35.0)),
    ("arc R200 L330 d5.5", ph.planar_arc(330.0, 200.0), 5.5, None),
    ("S-curve L300 d5.5", ph.s_curve(300.0, amplitude_x_mm=10.0, amplitude_y_mm=25.0), 5.5, _oblique(10.0)),
]


#: (seed of the synthetic cohort, patient number, grid tilt from the rods' principal axes in
#: degrees): both rods of a patient in one scan with 2 specks, the slices across the rods
#: (tilt 0, as prebent_cad.testing.phantoms.write_scan_study) or tilted against them
PAIR_CASES = [(3, 0, 0.0), (3, 1, 35.0), (5, 2, 20.0)]


def pair_rods(seed: int, patient: int, tilt_deg: float) -> list[tuple[str, object, np.ndarray, float]]:
    """(name, mesh, true axis, diameter) of the two rods in one CT-like scan of a synthetic patient."""
    rods = make_cohort(seed=seed, lateral_mm=40.0)
    name = list(dict.fromkeys(r.patient for r in rods))[patient]
    curves = [r.true_curve for r in rods if r.patient == name]
    direction = ph._pair_frame(curves) @ _oblique(tilt_deg)
    image = ph.rod_volume(curves, diameter_mm=5.5, direction=direction, specks=2, seed=seed + patient)
    components = split_components(ph.volume_surface(image, 1500.0))[:2]  # the rods; specks are far smaller
    out = []
    for number, component in enumerate(components):
        surface = component.mesh.vertices[::50]
        truth = min(curves, key=lambda c: cKDTree(c).query(surface)[0].mean())  # the axis inside this surface
        out.append((f"pair {name}/{number + 1} c{seed} tilt {tilt_deg:g}", component.mesh, truth, 5.5))
    return out


def checked_remesh_centreline(mesh) -> tuple[np.ndarray, float]:
    """The baseline: this package's centre line as it was before 2026-12-16, its re-meshing
    with pymeshlab's surface-distance check at 0.5 mm (the rest is the same)."""
    return centreline_from_mesh(mesh, max_surface_distance_mm=0.5)


def skeletor_centreline(mesh) -> tuple[np.ndarray, float]:
    """skeletor: contraction (defaults), vertex clusters at 1 mm, longest path, knn radii."""
    import skeletor as sk

    remeshed = remesh_isotropic(mesh, target_edge_mm=1.0)
    contracted = sk.pre.contract(remeshed, epsilon=0.1, progress=False)
    skel = sk.skeletonize.by_vertex_clusters(contracted, sampling_dist=1.0, progress=False)
    graph = skel.get_graph().to_undirected()
    a = max(nx.single_source_dijkstra_path_length(graph, next(iter(graph.nodes))).items(), key=lambda kv: kv[1])[0]
    lengths, paths = nx.single_source_dijkstra(graph, a)
    b = max(lengths, key=lengths.get)
    order = paths[b]
    points = np.asarray(skel.vertices)[order]
    radius = sk.post.radii(skel, mesh=mesh, method="knn")
    diameter = 2.0 * float(np.mean(np.asarray(skel.radius)[order])) if radius is None else 2.0 * float(np.mean(np.asarray(radius)[order]))
    return points, diameter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rods", type=int, default=len(CASES), help="how many of the one-rod scans")
    parser.add_argument("--pairs", type=int, default=len(PAIR_CASES), help="how many of the two-rod scans")
    parser.add_argument("--no-skeletor", action="store_true")
    args = parser.parse_args()
    methods = [("prebent-cad", centreline_from_mesh), ("checked", checked_remesh_centreline)]
    if not args.no_skeletor:
        if importlib.util.find_spec("skeletor") is None:
            print("skeletor is not installed (pip install skeletor): only this package is measured")
        else:
            methods.append(("skeletor", skeletor_centreline))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    rods = [(name, ph.rod_mesh(curve, diameter_mm=diameter, direction=direction, seed=seed), curve, diameter)
            for seed, (name, curve, diameter, direction) in enumerate(CASES[: args.rods])]
    for cohort_seed, patient, tilt_deg in PAIR_CASES[: args.pairs]:
        rods += pair_rods(cohort_seed, patient, tilt_deg)
    header = (f"{'method':<12} {'rod':<28} {'faces':>6} {'mean mm':>8} {'max mm':>7} {'end mm':>7} "
              f"{'end off':>7} {'diam err':>8} {'wall s':>7} {'cpu s':>6}")
    print(header)
    print("-" * len(header), flush=True)
    rows = []
    for name, mesh, curve, diameter in rods:
        for method, run in methods:
            start, cpu = time.perf_counter(), time.process_time()
            points, measured = run(mesh)
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
            mean, largest, end = axis_errors(points, curve)
            offset = max(end_axis_distances(points, curve))
            rows.append((method, name, len(mesh.faces), mean, largest, end, offset, measured - diameter, seconds, cpu))
            print(f"{method:<12} {name:<28} {len(mesh.faces):>6d} {mean:>8.4f} {largest:>7.4f} {end:>7.3f} "
                  f"{offset:>7.3f} {measured - diameter:>+8.3f} {seconds:>7.2f} {cpu:>6.2f}", flush=True)
    print()
    for method, _ in methods:
        sel = [r for r in rows if r[0] == method]
        print(f"{method:<12} worst: mean {max(r[3] for r in sel):.4f} mm, max {max(r[4] for r in sel):.4f} mm, "
              f"end {max(r[5] for r in sel):.3f} mm, end offset from the axis {max(r[6] for r in sel):.3f} mm "
              f"(target <= 0.10), |diam err| {max(abs(r[7]) for r in sel):.3f} mm, "
              f"wall {np.mean([r[8] for r in sel]):.2f} s/rod (max {max(r[8] for r in sel):.2f}), "
              f"cpu {np.mean([r[9] for r in sel]):.2f} s/rod")
    print("checked: the same with the re-meshing's surface-distance check (as before 2026-12-16), the baseline")
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes slow the wall times)")


if __name__ == "__main__":
    main()
