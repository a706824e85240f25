"""Medial axis of a rod surface by Laplacian mesh contraction (Au et al. 2008), then the longest path.

Contraction follows Au, Tai, Chu, Cohen-Or and Lee, "Skeleton extraction by mesh
contraction", SIGGRAPH 2008: each iteration solves the sparse least-squares system

    [ W_L L ]        [    0    ]
    [  W_H  ] V'  =  [ W_H V^t ]

with the cotangent Laplacian L of the current mesh, a contraction weight W_L that grows
by s_L each iteration, and attraction weights W_H,i = W_H,0 sqrt(A_i^0 / A_i^t) from the
one-ring areas. Instead of the paper's connectivity surgery (edge collapses down to a 1-D
skeleton), the contracted vertices are ordered by the longest shortest path in the mesh
graph weighted by contracted edge lengths: a rod's skeleton has no branches, so its
longest path is the skeleton, and the sub-voxel refinement (``refine.py``) replaces the
contracted positions by section centroids anyway.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.linalg import splu

from ..curves import arc_length, longest_shortest_path
from .refine import SectionError

__all__ = ["contract", "longest_path", "initial_axis"]


def _cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray, *, cot_max: float = 1e3) -> sp.csr_matrix:
    """(V, V) sparse cotangent Laplacian, L_ij = (cot α_ij + cot β_ij)/2, rows summing to zero.

    Cotangents are clipped to [0, ``cot_max``]: contracted triangles degenerate.
    """
    n = len(vertices)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        a = vertices[i] - vertices[o]
        b = vertices[j] - vertices[o]
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        dot = np.einsum("ij,ij->i", a, b)
        cot = np.clip(dot / np.maximum(cross, 1e-12), 0.0, cot_max)
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    w = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return w - sp.diags(np.asarray(w.sum(axis=1)).ravel())


def _one_ring_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) sum of the areas of the faces around each vertex, mm²."""
    area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                         vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    return np.bincount(faces.ravel(), weights=np.repeat(area, 3), minlength=len(vertices))


def contract(mesh: trimesh.Trimesh, *, iterations: int = 8, contraction_scale: float = 2.0,
             area_ratio_stop: float = 5e-3, initial_weight: float | None = None) -> np.ndarray:
    """Contract a closed surface towards its medial axis (Au et al. 2008).

    Parameters
    ----------
    mesh : the re-meshed rod surface (about 1 mm edges), vertices (V, 3) mm.
    iterations : most contraction steps.
    contraction_scale : s_L, factor on W_L per step (2 in the paper).
    area_ratio_stop : stop when the surface area falls below this fraction of the original.
    initial_weight : W_L at step 0; default 1.6 sqrt(mean face area). The paper's
        1e-3 sqrt(A) needs many more steps; on 1 mm rod meshes this start contracts in
        about 6 steps, and further steps only collapse the rod along its length.

    Returns
    -------
    (V, 3) array, mm: contracted vertex positions, same order as ``mesh.vertices``.
    """
    v = np.asarray(mesh.vertices, dtype=float).copy()
    faces = np.asarray(mesh.faces)
    n = len(v)
    area0 = _one_ring_areas(v, faces)
    total0 = area0.sum()
    w_l = initial_weight if initial_weight is not None else 1.6 * np.sqrt(mesh.area / len(faces))
    w_h = np.ones(n)
    for _ in range(iterations):
        lap = _cotangent_laplacian(v, faces)
        wh2 = sp.diags(w_h ** 2)
        lhs = (w_l ** 2) * (lap.T @ lap) + wh2
        # lhs is symmetric positive definite: a symmetric fill-reducing order and diagonal
        # pivots halve the factorisation (66 -> 33 ms on a 7,400-vertex rod; the same
        # positions to 2e-12 mm)
        lu = splu(lhs.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        v = lu.solve(np.ascontiguousarray(wh2 @ v))
        area = _one_ring_areas(v, faces)
        if area.sum() < area_ratio_stop * total0:
            break
        w_l *= contraction_scale
        w_h = np.sqrt(area0 / np.maximum(area, 1e-12 * area0.mean()))
    return v


def longest_path(mesh: trimesh.Trimesh, positions: np.ndarray) -> np.ndarray:
    """Vertex indices of the longest shortest path over the mesh edges (double sweep).

    Edge weights are the edge lengths at ``positions`` ((V, 3) mm, e.g. contracted), plus a
    tiny share of the original length so that collapsed edges still order the path.

    Returns
    -------
    (M,) int array: vertex indices from one end of the rod to the other.
    """
    edges = np.asarray(mesh.edges_unique)
    length = np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
    length += 1e-3 * np.asarray(mesh.edges_unique_length)
    n = len(positions)
    graph = sp.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return longest_shortest_path(graph)


def initial_axis(mesh: trimesh.Trimesh, *, station_mm: float = 1.0, smooth_mm: float = 4.0) -> np.ndarray:
    """A first ordered centre polyline: contraction, longest path, smoothing, resampling.

    Returns
    -------
    (M, 3) array, mm: points about ``station_mm`` apart from one end of the contracted
    axis to the other (the ends are short of the rod's end faces by about a radius).

    Raises
    ------
    refine.SectionError when the contracted axis breaks off (a gap over 2 ``smooth_mm``):
    a torn surface does not contract to one axis.
    """
    contracted = contract(mesh)
    path = contracted[longest_path(mesh, contracted)]
    s = arc_length(path)
    # Moving average over ±smooth_mm of arc length, then uniform resampling.
    q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / station_mm)) + 1))
    lo = np.searchsorted(s, q - smooth_mm)
    hi = np.searchsorted(s, q + smooth_mm, side="right")
    if np.any(hi == lo):
        k = int(np.argmax(np.diff(s)))
        where = ", ".join(f"{v:.1f}" for v in path[k])
        raise SectionError(f"the surface does not enclose one rod: its contracted axis breaks off over "
                           f"{s[k + 1] - s[k]:.1f} mm near ({where}) mm (a torn surface, or missing end faces?)")
    csum = np.vstack([np.zeros(3), np.cumsum(path, axis=0)])
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None]
