"""Centre-line extraction against known axes: this package versus skeletor (mesh contraction).

Generates CT-like rod meshes (flat-ended tube voxelised at 0.68 × 0.68 × 1.0 mm with
partial volume, 0.4 mm Gaussian blur, 20 HU noise, marching cubes at 1500 HU; about 30k
faces each), extracts the centre line with ``prebent_cad.centreline.centreline_from_mesh``
and, when installed, with skeletor (``pip install skeletor``; the ``bench`` extra), and
prints mean/max distance to the true axis, end error, diameter error and time per rod.

Run: ``python benchmarks/bench_centreline.py [--rods N] [--no-skeletor]``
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

from prebent_cad import phantoms as ph
from prebent_cad.phantoms import axis_errors
from prebent_cad.centreline import centreline_from_mesh
from prebent_cad.centreline.mesh import remesh_isotropic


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
    parser.add_argument("--rods", type=int, default=len(CASES))
    parser.add_argument("--no-skeletor", action="store_true")
    args = parser.parse_args()
    methods = [("prebent-cad", centreline_from_mesh)]
    if not args.no_skeletor:
        if importlib.util.find_spec("skeletor") is None:
            print("skeletor is not installed (pip install skeletor): only this package is measured")
        else:
            methods.append(("skeletor", skeletor_centreline))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    rows = []
    for name, curve, diameter, direction in CASES[: args.rods]:
        mesh = ph.rod_mesh(curve, diameter_mm=diameter, direction=direction, seed=len(rows))
        for method, run in methods:
            start, cpu = time.perf_counter(), time.process_time()
            points, measured = run(mesh)
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
            mean, largest, end = axis_errors(points, curve)
            rows.append((method, name, len(mesh.faces), mean, largest, end, measured - diameter, seconds, cpu))
    header = (f"{'method':<12} {'rod':<28} {'faces':>6} {'mean mm':>8} {'max mm':>7} {'end mm':>7} "
              f"{'diam err':>8} {'wall s':>7} {'cpu s':>6}")
    print(header)
    print("-" * len(header))
    for method, name, faces, mean, largest, end, derr, seconds, cpu in rows:
        print(f"{method:<12} {name:<28} {faces:>6d} {mean:>8.4f} {largest:>7.4f} {end:>7.3f} {derr:>+8.3f} "
              f"{seconds:>7.2f} {cpu:>6.2f}")
    print()
    for method, _ in methods:
        sel = [r for r in rows if r[0] == method]
        print(f"{method:<12} worst: mean {max(r[3] for r in sel):.4f} mm, max {max(r[4] for r in sel):.4f} mm, "
              f"end {max(r[5] for r in sel):.3f} mm, |diam err| {max(abs(r[6]) for r in sel):.3f} mm, "
              f"wall {np.mean([r[7] for r in sel]):.2f} s/rod (max {max(r[7] for r in sel):.2f}), "
              f"cpu {np.mean([r[8] for r in sel]):.2f} s/rod")
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes slow the wall times)")


if __name__ == "__main__":
    main()
