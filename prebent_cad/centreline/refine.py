"""Sub-voxel centre line: section centroids normal to the axis, end faces, arc-length resampling.

All coordinates are millimetres in the frame of the mesh (LPS for surfaces from CT).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

__all__ = ["SectionError", "Sections", "SectionCutter", "refine_axis", "resample_curve"]


class SectionError(ValueError):
    """The surface is open where the centre line needs it (a hole), or has no rod shape."""


@dataclass(frozen=True)
class Sections:
    """Planar sections of the surface at M stations."""

    centroid: np.ndarray  #: (M, 3) mm, area centroid of each section
    area_mm2: np.ndarray  #: (M,) section area (0 where the section is not closed)
    closed: np.ndarray  #: (M,) bool, the section is one or more closed loops


class SectionCutter:
    """Cuts a triangle surface with many planes at once.

    A plane through station c with unit normal n meets the triangles near c (face
    centroids within ``reach_mm``) in segments. Oriented along n × (outward face normal),
    the segments run counter-clockwise around the solid's section seen from +n, so the
    area and area centroid follow from Green's theorem without assembling loops:
    A = ½ Σ (p × q)·n and C = Σ (p + q)(p × q)·n / (6 A). A section is closed when each
    cut edge is cut by exactly two of the selected faces; edges with one cut face are on
    a hole of the mesh (or at the edge of the reach).
    """

    def __init__(self, mesh: trimesh.Trimesh, reach_mm: float):
        self.triangles = np.asarray(mesh.triangles)  # (F, 3, 3)
        self.face_normals = np.asarray(mesh.face_normals)  # (F, 3), outward
        self.face_edges = np.asarray(mesh.faces_unique_edges)  # (F, 3): edges (0,1), (1,2), (2,0)
        self.n_edges = len(mesh.edges_unique)
        self.vertices = np.asarray(mesh.vertices)
        self.reach_mm = float(reach_mm)
        self._face_tree = cKDTree(np.asarray(mesh.triangles_center))
        self._vertex_tree = cKDTree(self.vertices)

    def cut(self, centres: np.ndarray, normals: np.ndarray) -> Sections:
        """Sections through (M, 3) mm ``centres`` with (M, 3) unit ``normals``."""
        m = len(centres)
        lists = self._face_tree.query_ball_point(centres, self.reach_mm, workers=-1)
        counts = np.array([len(x) for x in lists])
        station = np.repeat(np.arange(m), counts)
        face = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists]) if counts.sum() else np.zeros(0, np.int64)
        tri = self.triangles[face] - centres[station][:, None, :]  # (P, 3, 3), relative to the station
        n = normals[station]
        d = np.einsum("pkj,pj->pk", tri, n)
        above = d > 0.0
        cuts = above != np.roll(above, -1, axis=1)  # edge k joins vertex k and k+1
        crossing = cuts.any(axis=1)
        tri, d, cuts, n, station, face = tri[crossing], d[crossing], cuts[crossing], n[crossing], station[crossing], face[crossing]
        # The two cut edges follow the uncut one.
        k0 = np.argmin(cuts, axis=1)
        ka, kb = (k0 + 1) % 3, (k0 + 2) % 3
        rows = np.arange(len(tri))

        def edge_point(k: np.ndarray) -> np.ndarray:
            a, b = tri[rows, k], tri[rows, (k + 1) % 3]
            da, db = d[rows, k], d[rows, (k + 1) % 3]
            t = da / (da - db)
            return a + t[:, None] * (b - a)

        p, q = edge_point(ka), edge_point(kb)
        forward = np.einsum("pj,pj->p", q - p, np.cross(n, self.face_normals[face])) >= 0.0
        p, q = np.where(forward[:, None], p, q), np.where(forward[:, None], q, p)
        twice_area = np.einsum("pj,pj->p", np.cross(p, q), n)
        area = 0.5 * np.bincount(station, weights=twice_area, minlength=m)
        moment = np.stack([np.bincount(station, weights=(p[:, j] + q[:, j]) * twice_area, minlength=m)
                           for j in range(3)], axis=1)
        # Closed: every cut edge is cut twice (once per adjacent face).
        keys = np.concatenate([station * self.n_edges + self.face_edges[face, ka],
                               station * self.n_edges + self.face_edges[face, kb]])
        uniq, times = np.unique(keys, return_counts=True)
        open_station = np.zeros(m, dtype=bool)
        open_station[(uniq[times != 2] // self.n_edges).astype(int)] = True
        closed = (~open_station) & (area > 0.0)
        safe = np.where(closed, area, 1.0)
        centroid = centres + np.where(closed[:, None], moment / (6.0 * safe[:, None]), 0.0)
        return Sections(centroid, np.where(closed, area, 0.0), closed)

    def radii(self, centres: np.ndarray, normals: np.ndarray, *, slab_mm: float = 0.5) -> np.ndarray:
        """(M,) mean distance from the axis of the surface vertices within ±``slab_mm`` of each plane.

        Vertices of a marching-cubes surface lie on the isosurface, so this avoids the
        inward bias of the section polygon's chords.
        """
        out = np.full(len(centres), np.nan)
        lists = self._vertex_tree.query_ball_point(centres, self.reach_mm, workers=-1)
        for i, idx in enumerate(lists):
            rel = self.vertices[idx] - centres[i]
            axial = rel @ normals[i]
            radial = np.linalg.norm(rel - axial[:, None] * normals[i], axis=1)
            near = np.abs(axial) <= slab_mm
            if np.any(near):
                out[i] = radial[near].mean()
        return out

    def ray_hit(self, origin: np.ndarray, direction: np.ndarray, max_mm: float) -> float | None:
        """Distance along the unit ``direction`` from ``origin`` to the first surface hit, or None."""
        idx = self._face_tree.query_ball_point(origin, max_mm + self.reach_mm)
        if not idx:
            return None
        tri = self.triangles[idx]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        pvec = np.cross(direction, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = origin - tri[:, 0]
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ direction) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= max_mm)
        return float(t[hit].min()) if np.any(hit) else None


def _tangents(points: np.ndarray) -> np.ndarray:
    """(M, 3) unit tangents of an ordered polyline by differences over ±2 points."""
    m = len(points)
    lo = np.clip(np.arange(m) - 2, 0, m - 1)
    hi = np.clip(np.arange(m) + 2, 0, m - 1)
    t = points[hi] - points[lo]
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _end_direction(points: np.ndarray, fit_mm: float = 8.0) -> np.ndarray:
    """Outward unit tangent at ``points[-1]`` from a quadratic fit over the last ``fit_mm``."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[::-1], axis=0), axis=1))])
    use = s <= fit_mm
    if np.count_nonzero(use) < 4:
        use[: min(4, len(s))] = True
    coef = np.polyfit(s[use], points[::-1][use], deg=2 if np.count_nonzero(use) >= 5 else 1)
    slope = -coef[-2]  # d/ds at s = 0, reversed parameter points outward
    return slope / np.linalg.norm(slope)


def resample_curve(points: np.ndarray, step_mm: float) -> np.ndarray:
    """Resample an ordered polyline through a cubic spline at a fixed arc-length step.

    Parameters
    ----------
    points : (N, 3) mm, ordered, N ≥ 2.
    step_mm : spacing along the spline.

    Returns
    -------
    (K, 3) mm: the first point, then every ``step_mm`` of arc length, and the last point
    (so the final spacing is at most ``step_mm``).
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    spline = CubicSpline(u, points, axis=0) if len(points) >= 4 else None
    dense_u = np.linspace(0.0, u[-1], max(2, int(np.ceil(u[-1] / 0.02)) + 1))
    dense = spline(dense_u) if spline is not None else np.stack(
        [np.interp(dense_u, u, points[:, k]) for k in range(3)], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    q = np.arange(0.0, s[-1], step_mm)
    if s[-1] - q[-1] > 1e-6:
        q = np.append(q, s[-1])
    uq = np.interp(q, s, dense_u)
    out = spline(uq) if spline is not None else np.stack([np.interp(uq, u, points[:, k]) for k in range(3)], axis=1)
    out[0], out[-1] = points[0], points[-1]
    return out


def _open_runs(closed: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index pairs of runs of False in ``closed``."""
    runs, start = [], None
    for i, c in enumerate(closed):
        if not c and start is None:
            start = i
        if c and start is not None:
            runs.append((start, i - 1))
            start = None
    if start is not None:
        runs.append((start, len(closed) - 1))
    return runs


@dataclass(frozen=True)
class RefinedAxis:
    """Result of :func:`refine_axis`."""

    points: np.ndarray  #: (N, 3) mm, end face centre, section centroids, end face centre
    diameter_mm: float  #: mean section diameter
    open_stations: int  #: stations skipped because their section does not close


def refine_axis(mesh: trimesh.Trimesh, initial: np.ndarray, *, station_mm: float = 1.0,
                end_clearance_mm: float = 1.5, max_iterations: int = 12, tolerance_mm: float = 1e-4,
                max_open_gap_mm: float = 6.0) -> RefinedAxis:
    """Move stations onto section centroids and extend the axis to the end-face centres.

    Parameters
    ----------
    mesh : the rod surface to cut (the fine, original surface), mm, outward oriented.
    initial : (M, 3) mm, an ordered first axis (e.g. from contraction) inside the rod.
    station_mm : station spacing along the axis (≤ 2 mm).
    end_clearance_mm : stations stay this far from the end faces, whose centres are found
        by casting the end tangent onto the surface.
    max_iterations, tolerance_mm : centroid iteration stops when no station moves more.
    max_open_gap_mm : longest stretch of open sections (holes) bridged by interpolation.

    Returns
    -------
    RefinedAxis with points ordered like ``initial``.

    Raises
    ------
    SectionError when sections fail to close over more than ``max_open_gap_mm``, or an
    end face cannot be found.
    """
    pts = np.asarray(initial, dtype=float)
    radius_guess = float(np.median(cKDTree(pts).query(mesh.vertices)[0]))
    cutter = SectionCutter(mesh, reach_mm=2.5 * radius_guess + 3.0)
    stations = resample_curve(pts, station_mm) if len(pts) >= 2 else pts
    closed = np.ones(len(stations), dtype=bool)
    ends: list[np.ndarray] = []
    for extension_pass in range(3):
        for _ in range(max_iterations):
            normals = _tangents(stations)
            sec = cutter.cut(stations, normals)
            closed = sec.closed
            if not np.any(closed):
                raise SectionError("no section of the surface closes: not a closed rod surface")
            shift = np.linalg.norm(sec.centroid - stations, axis=1)
            stations = np.where(closed[:, None], sec.centroid, stations)
            if shift[closed].max() < tolerance_mm:
                break
        # End faces: cast the end tangent of the closed stations onto the surface.
        good = stations[closed]
        ends = []
        changed = False
        new_stations = stations
        for side in (0, 1):
            chain = good if side == 1 else good[::-1]
            direction = _end_direction(chain)
            origin = chain[-1]
            t = cutter.ray_hit(origin, direction, max_mm=4.0 * radius_guess + 10.0)
            if t is None:
                raise SectionError(f"the end face near ({origin[0]:.1f}, {origin[1]:.1f}, {origin[2]:.1f}) mm "
                                   "is open: no surface found beyond the last section")
            end = origin + t * direction
            ends.append(end)
            if t > end_clearance_mm + station_mm:
                add = origin + np.outer(np.arange(station_mm, t - end_clearance_mm, station_mm), direction)
                new_stations = np.vstack([new_stations, add]) if side == 1 else np.vstack([add[::-1], new_stations])
                changed = True
        if not changed:
            break
        stations = new_stations
        closed = np.ones(len(stations), dtype=bool)
    # Drop stations too close to an end face (their planes may cut the cap), and open ones.
    dist_start = np.linalg.norm(stations - ends[0], axis=1)
    dist_end = np.linalg.norm(stations - ends[1], axis=1)
    usable = closed & (dist_start >= 0.5 * end_clearance_mm) & (dist_end >= 0.5 * end_clearance_mm)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(stations, axis=0), axis=1))])
    for first, last in _open_runs(closed):
        lo, hi = s[max(first - 1, 0)], s[min(last + 1, len(s) - 1)]
        if hi - lo > max_open_gap_mm or first == 0 or last == len(closed) - 1:
            p = stations[(first + last) // 2]
            raise SectionError(f"the surface has a hole: sections do not close over {hi - lo:.1f} mm of the rod "
                               f"near ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm")
    stations = stations[usable]
    normals = _tangents(stations)
    sec = cutter.cut(stations, normals)
    radii = cutter.radii(stations, normals)
    diameter = 2.0 * float(np.nanmean(radii[sec.closed])) if np.any(sec.closed) else float("nan")
    points = np.vstack([ends[0], stations, ends[1]])
    return RefinedAxis(points, diameter, int(np.count_nonzero(~closed)))
