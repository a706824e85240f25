"""The stamping-die pair of a die curve: a block minus the groove, split into upper and lower halves.

Frames and units: mm. The *press frame* has z along the press direction (upper half on +z), x
along the die curve's chord projected normal to z, y = z x x, and its origin at the die curve's
start point (rod frame). The die halves are built and written in the press frame; ``PressFrame``
maps rod-frame points into it.

The pair, step by step (geometry in numpy, kernel calls through ``cad.kernel``):

1. The **block**: the die curve's bounding box in the press frame plus ``block_margin_mm`` on
   every side, grown where the groove's straight extensions need it, so that each extension
   leaves the block through one face with at least the margin of wall around the exit
   (:func:`block_extent`; the plain bounding box lets an extension that rises along z leave
   through the block's edge, cutting a notch into the top face).
2. The **groove**: a circle of radius r + ``clearance_mm`` swept (corrected Frenet) along the
   spine line - die curve - line, the lines straight along the end tangents until past the block.
3. The **parting surface**: a height field z = h(x, y) (:class:`HeightField`), a clamped bicubic
   B-spline. Within r + clearance + 2 mm of the die curve's plan view, h is the height of the
   nearest point of the (extended) die curve: the surface holds the rulings along z x tangent
   through the curve, so it passes through the groove's silhouette seen along z and each half
   releases its part of the groove. Farther out it blends (smoothstep, over 15 mm, staying
   inside half the plan view's smallest bend radius, where the nearest point is unique) into
   the curve's height smoothed along x (Gaussian, 15 mm): a graph over x, y cannot fold, which
   the issue's ruled surface does wherever the block is wider than the plan view's bend radius.
4. The **halves**: the block minus the groove split by the parting surface (BRepAlgoAPI_Splitter):
   two solids, the upper one above h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.interpolate import BSpline
from scipy.sparse import linalg as splinalg
from scipy.spatial import cKDTree

from ..bspline import StandardCurve

DEFAULT_CLEARANCE_MM = 0.1
DEFAULT_BLOCK_MARGIN_MM = 15.0
EXACT_BAND_MM = 2.0  # the parting surface follows the curve's rulings up to r + clearance + this
BLEND_MM = 15.0  # width of the blend into the far field
FAR_SMOOTHING_MM = 15.0  # Gaussian width of the far field's smoothing along x
GRID_STEP_MM = 1.0  # height samples of the parting surface
KNOT_STEP_MM = 5.0  # knot spacing of the parting surface's B-spline
NEAR_WEIGHT = 100.0  # least-squares weight of the height samples near the groove
SURFACE_OVERHANG_MM = 5.0  # the parting surface reaches this far past the block in x and y
SAMPLE_STEP_MM = 0.5  # groove samples along the spine for the numeric checks
SAMPLE_ANGLES = 64  # groove samples around the circle (offset half a step off the parting line)
#: the groove sweep's surface: degree 5 with up to 200 spans along the spine instead of OCCT's
#: degree 9-11 on 30 (same 1e-4 mm tolerance): the split, the meshes and the volumes evaluate it
#: faster (about 0.2-0.3 s of a pair's 2.5 s)
GROOVE_SWEEP_MAX_DEGREE = 5
GROOVE_SWEEP_MAX_SEGMENTS = 200


@dataclass(frozen=True)
class PressFrame:
    """The press frame: ``rotation`` (3, 3) rows x, y, z (z = press direction) in rod-frame
    coordinates, ``origin_mm`` (3,) in the rod frame. press = (rod - origin) @ rotation.T"""

    rotation: np.ndarray
    origin_mm: np.ndarray

    def curve(self, curve: StandardCurve) -> StandardCurve:
        """The curve in the press frame (control points mapped; exact)."""
        return curve.transformed(self.rotation, -self.rotation @ self.origin_mm)


def press_frame(curve: StandardCurve, press_direction: np.ndarray) -> PressFrame:
    """Press frame of a die curve (rod frame, mm) for a unit ``press_direction`` (3,) in the rod frame."""
    z = np.asarray(press_direction, dtype=float)
    z = z / np.linalg.norm(z)
    start, end = curve(curve.domain[0]), curve(curve.domain[1])
    chord = end - start
    x = chord - z * (chord @ z)
    if np.linalg.norm(x) < 1e-9 * max(np.linalg.norm(chord), 1.0):  # chord along the press: any normal
        x = np.cross(z, np.eye(3)[int(np.argmin(np.abs(z)))])
    x = x / np.linalg.norm(x)
    return PressFrame(np.stack([x, np.cross(z, x), z]), np.asarray(start, dtype=float))


@dataclass(frozen=True)
class Exit:
    """Where a straight groove extension leaves the block: from the curve end ``start_mm`` (3,)
    along the unit ``direction`` (3,), after ``length_mm``, through the face normal to ``axis``
    (0, 1, 2) on the ``side`` -1 (low) or +1 (high). Press frame, mm."""

    start_mm: np.ndarray
    direction: np.ndarray
    length_mm: float
    axis: int
    side: int

    @property
    def point_mm(self) -> np.ndarray:
        return self.start_mm + self.length_mm * self.direction


def _ray_exit(start: np.ndarray, direction: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, int, int]:
    """(distance, axis, side) at which a ray from inside the box [lo, hi] leaves it."""
    best = (math.inf, 0, 1)
    for axis in range(3):
        t = direction[axis]
        if abs(t) < 1e-12:
            continue
        side = 1 if t > 0 else -1
        dist = ((hi if side > 0 else lo)[axis] - start[axis]) / t
        if dist < best[0]:
            best = (float(dist), axis, side)
    return best


def block_extent(points_mm: np.ndarray, start_tangent: np.ndarray, end_tangent: np.ndarray, margin_mm: float
                 ) -> tuple[np.ndarray, np.ndarray, tuple[Exit, Exit]]:
    """The block [lo, hi] (press frame, mm) and where the two groove extensions leave it.

    points_mm (k, 3): the die curve; start/end tangents (3,): unit tangents at its two ends in
    the curve's direction. The box is the points' bounding box plus ``margin_mm``; where an
    extension (from the start backwards, from the end forwards) would leave it less than the
    margin away from another face, that face moves out to the margin (repeated until stable:
    faces only move out, so the exits settle).
    """
    lo = points_mm.min(axis=0) - margin_mm
    hi = points_mm.max(axis=0) + margin_mm
    ends = ((points_mm[0], -np.asarray(start_tangent, float)), (points_mm[-1], np.asarray(end_tangent, float)))
    for _ in range(10):
        moved, exits = False, []
        for start, direction in ends:
            length, axis, side = _ray_exit(start, direction, lo, hi)
            exit_ = Exit(start, direction, length, axis, side)
            point = exit_.point_mm
            for a in range(3):
                if a != axis and point[a] - margin_mm < lo[a]:
                    lo[a], moved = point[a] - margin_mm, True
                if a != axis and point[a] + margin_mm > hi[a]:
                    hi[a], moved = point[a] + margin_mm, True
            exits.append(exit_)
        if not moved:
            break
    return lo, hi, (exits[0], exits[1])


def _foot_points(polyline: np.ndarray, query: np.ndarray, max_distance_mm: float = math.inf
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point on a 2D polyline (k, 2) of each query point (m, 2): (segment index (m,),
    fraction along it (m,), distance (m,) mm). Exact for the polyline (KD-tree seed, then the
    two segments at the nearest vertex). A query point whose nearest vertex is farther than
    ``max_distance_mm`` gets distance inf, segment 0, fraction 0 (the KD-tree search stops
    there: far from a dense polyline it is most of the search time)."""
    vertex_d, nearest = cKDTree(polyline).query(query, distance_upper_bound=max_distance_mm)
    best_d = np.full(len(query), np.inf)
    best_seg = np.zeros(len(query), dtype=int)
    best_f = np.zeros(len(query))
    found = np.isfinite(vertex_d)
    query, nearest = query[found], nearest[found]
    d_found, seg_found, f_found = best_d[found], best_seg[found], best_f[found]
    for seg in (nearest - 1, nearest):
        seg = np.clip(seg, 0, len(polyline) - 2)
        a, ab = polyline[seg], polyline[seg + 1] - polyline[seg]
        f = np.clip(np.einsum("ij,ij->i", query - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        d = np.linalg.norm(a + f[:, None] * ab - query, axis=1)
        better = d < d_found
        d_found[better], seg_found[better], f_found[better] = d[better], seg[better], f[better]
    best_d[found], best_seg[found], best_f[found] = d_found, seg_found, f_found
    return best_seg, best_f, best_d


@dataclass(frozen=True)
class HeightField:
    """The parting surface z = h(x, y) (press frame, mm): a clamped B-spline of ``degree`` with
    knot vectors ``knots_x``, ``knots_y`` and coefficients ``coefficients`` (nx, ny) mm."""

    knots_x: np.ndarray
    knots_y: np.ndarray
    coefficients: np.ndarray
    degree: int = 3

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """h at points (x, y) (m,) each, clipped to the surface's domain; mm."""
        k = self.degree
        bx = BSpline.design_matrix(np.clip(np.asarray(x, float), self.knots_x[k], self.knots_x[-k - 1]), self.knots_x, k)
        by = BSpline.design_matrix(np.clip(np.asarray(y, float), self.knots_y[k], self.knots_y[-k - 1]), self.knots_y, k)
        return np.asarray((bx @ self.coefficients) * by.toarray()).sum(axis=1)

    def poles_mm(self) -> np.ndarray:
        """(nx, ny, 3) poles of the same surface as a parametric B-spline: x, y at the Greville
        abscissae (so x(u) = u, y(v) = v), z the coefficients."""
        gx, gy = _greville(self.knots_x, self.degree), _greville(self.knots_y, self.degree)
        out = np.empty(self.coefficients.shape + (3,))
        out[..., 0] = gx[:, None]
        out[..., 1] = gy[None, :]
        out[..., 2] = self.coefficients
        return out


def _greville(knots: np.ndarray, degree: int) -> np.ndarray:
    n = len(knots) - degree - 1
    return np.array([knots[i + 1 : i + degree + 1].mean() for i in range(n)])


def _clamped_knots(a: float, b: float, step: float, degree: int) -> np.ndarray:
    n = max(1, int(math.ceil((b - a) / step)))
    return np.concatenate([[a] * degree, np.linspace(a, b, n + 1), [b] * degree])


def parting_surface(centre_mm: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray, groove_radius_mm: float,
                    plan_bend_radius_mm: float) -> HeightField:
    """The parting height field over [lo, hi] (x, y) plus ``SURFACE_OVERHANG_MM`` (press frame, mm).

    centre_mm (k, 3): the die curve with its straight extensions, as a fine polyline, reaching
    past the surface's x, y range. ``plan_bend_radius_mm``: the plan view's (x, y) smallest
    radius of curvature. Heights on a ``GRID_STEP_MM`` grid (module docstring, step 3), fitted
    by least squares with knots every ``KNOT_STEP_MM``.
    """
    near = groove_radius_mm + EXACT_BAND_MM
    far = max(near + 1.0, min(near + BLEND_MM, 0.5 * plan_bend_radius_mm))
    xs = np.arange(lo_mm[0] - SURFACE_OVERHANG_MM, hi_mm[0] + SURFACE_OVERHANG_MM + GRID_STEP_MM / 2, GRID_STEP_MM)
    ys = np.arange(lo_mm[1] - SURFACE_OVERHANG_MM, hi_mm[1] + SURFACE_OVERHANG_MM + GRID_STEP_MM / 2, GRID_STEP_MM)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    query = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # beyond `far` only the far field counts (blend 0): the foot point is needed within it, so
    # the nearest vertex within far + the longest segment (the same heights as a full search)
    longest = float(np.linalg.norm(np.diff(centre_mm[:, :2], axis=0), axis=1).max())
    seg, frac, dist = _foot_points(centre_mm[:, :2], query, max_distance_mm=far + longest)
    near_h = centre_mm[seg, 2] * (1 - frac) + centre_mm[seg + 1, 2] * frac
    coarse = centre_mm[:: max(1, len(centre_mm) // 400)]
    bins = np.arange(xs[0], xs[-1] + GRID_STEP_MM / 2, GRID_STEP_MM)
    weight = np.exp(-0.5 * ((bins[:, None] - coarse[None, :, 0]) / FAR_SMOOTHING_MM) ** 2)
    far_of_x = (weight @ coarse[:, 2]) / weight.sum(axis=1)
    far_h = np.interp(query[:, 0], bins, far_of_x)
    u = np.clip((dist - near) / (far - near), 0.0, 1.0)
    blend = 1.0 - u * u * (3.0 - 2.0 * u)
    heights = (blend * near_h + (1.0 - blend) * far_h).reshape(gx.shape)
    degree = 3
    tx = _clamped_knots(xs[0], xs[-1], KNOT_STEP_MM, degree)
    ty = _clamped_knots(ys[0], ys[-1], KNOT_STEP_MM, degree)
    bx = BSpline.design_matrix(xs, tx, degree)
    by = BSpline.design_matrix(ys, ty, degree)
    # weighted least squares: the band that must hold the groove's silhouette counts NEAR_WEIGHT
    # times more than the blend and the far field (row i * len(ys) + j is grid point (i, j))
    design = sparse.kron(bx, by, format="csr")
    weight = np.where(dist <= near, NEAR_WEIGHT, 1.0)
    lhs = (design.T @ sparse.diags(weight) @ design).tocsc()
    coefficients = splinalg.spsolve(lhs, design.T @ (weight * heights.ravel())).reshape(bx.shape[1], by.shape[1])
    return HeightField(tx, ty, coefficients, degree)


def plan_bend_radius_mm(curve: StandardCurve, count: int = 4001) -> float:
    """Smallest radius of curvature of the curve's plan view (x, y), mm (inf if straight)."""
    t = np.linspace(*curve.domain, count)
    d1, d2 = curve(t, 1), curve(t, 2)
    cross = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    kappa = cross / np.maximum(np.hypot(d1[:, 0], d1[:, 1]) ** 3, 1e-300)
    return math.inf if kappa.max() <= 0 else float(1.0 / kappa.max())


@dataclass(frozen=True)
class GrooveSamples:
    """Points on the groove surface inside the block and their unit normals pointing away from
    the centre line (press frame, mm). ``end``: 0 on the die curve, 1 / 2 on the start / end
    extension (for the wall check, which skips an extension's own exit face)."""

    points_mm: np.ndarray
    normals: np.ndarray
    end: np.ndarray


def groove_samples(curve: StandardCurve, exits: tuple[Exit, Exit], radius_mm: float) -> GrooveSamples:
    """Sample the groove surface (radius ``radius_mm``) along the die curve (press frame) and
    both straight extensions up to their exits: ``SAMPLE_ANGLES`` per circle, none on the parting line."""
    n = max(50, int(curve.length_mm(2001) / SAMPLE_STEP_MM))
    t = np.linspace(*curve.domain, n)
    centre = [curve(t)]
    tangent = [curve(t, 1)]
    tags = [np.zeros(n, dtype=int)]
    for k, ex in enumerate(exits, start=1):
        s = np.arange(SAMPLE_STEP_MM, ex.length_mm, SAMPLE_STEP_MM)
        centre.append(ex.start_mm + s[:, None] * ex.direction)
        tangent.append(np.repeat(ex.direction[None], len(s), axis=0))
        tags.append(np.full(len(s), k))
    c, tan, tag = np.concatenate(centre), np.concatenate(tangent), np.concatenate(tags)
    tan = tan / np.linalg.norm(tan, axis=1, keepdims=True)
    d = np.cross(np.array([0.0, 0.0, 1.0]), tan)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = np.cross(tan, d)  # b_z = |t_xy| > 0: sin(theta) > 0 is the groove's upper side
    theta = (np.arange(SAMPLE_ANGLES) + 0.5) * (2 * math.pi / SAMPLE_ANGLES)
    normals = np.cos(theta)[None, :, None] * d[:, None, :] + np.sin(theta)[None, :, None] * b[:, None, :]
    points = c[:, None, :] + radius_mm * normals
    return GrooveSamples(points.reshape(-1, 3), normals.reshape(-1, 3), np.repeat(tag, SAMPLE_ANGLES))


def undercut_mm(samples: GrooveSamples, surface: HeightField) -> float:
    """Largest depth (mm, along z) by which a groove point lies on the wrong side of the parting
    surface: a point whose outward normal has a +z component must be in the upper half
    (z >= h), one with a -z component in the lower half. 0 or less: the groove is released."""
    p, nz = samples.points_mm, samples.normals[:, 2]
    gap = p[:, 2] - surface(p[:, 0], p[:, 1])  # > 0: above the parting surface
    wrong = np.where(nz > 0, -gap, np.where(nz < 0, gap, -np.inf))
    return float(wrong.max())


def thinnest_wall_mm(samples: GrooveSamples, lo_mm: np.ndarray, hi_mm: np.ndarray, exits: tuple[Exit, Exit]) -> tuple[float, str]:
    """Smallest distance from the groove surface to a block face (mm), and which face; each
    extension's own exit face is skipped for that extension's samples (the groove opens there)."""
    p = samples.points_mm
    best, where = math.inf, ""
    for axis in range(3):
        for side, dist in ((-1, p[:, axis] - lo_mm[axis]), (1, hi_mm[axis] - p[:, axis])):
            mask = np.ones(len(p), dtype=bool)
            for k, ex in enumerate(exits, start=1):
                if ex.axis == axis and ex.side == side:
                    mask &= samples.end != k
            if mask.any() and dist[mask].min() < best:
                best = float(dist[mask].min())
                where = f"{'-+'[side > 0]}{'xyz'[axis]} face"
    return best, where


def seam_direction(curve: StandardCurve) -> np.ndarray:
    """Where to start the groove's profile circle (unit (3,) normal to the start tangent, press
    frame) so that the swept faces' seam stays far from the parting line at both ends of the die
    curve: the parting surface cuts the circles where the straight extensions join the curve at
    the groove's sides (+-(z x T)), and a seam vertex next to such a cut leaves an edge of a
    micrometre that BRepAlgoAPI_Check rejects. The sweep (corrected Frenet) carries the seam
    along the rotation-minimising frame; the start angle is picked on a grid of 72 so that the
    seam's angle from the horizontal is as large as possible at both ends.
    """
    from .curve import rmf_profile

    frames = rmf_profile(curve, 2001).frames[[0, -1]]  # rows T, U1, U2 at both ends
    phi = np.arange(72) * (2 * math.pi / 72)
    score = np.full(len(phi), np.inf)
    for f in frames:
        d = np.cross([0.0, 0.0, 1.0], f[0])
        d /= np.linalg.norm(d)
        b = np.cross(f[0], d)
        v = np.cos(phi)[:, None] * f[1] + np.sin(phi)[:, None] * f[2]
        angle = np.abs(np.arctan2(v @ b, v @ d))  # 0..pi from the +d side
        score = np.minimum(score, np.minimum(angle, math.pi - angle))
    k = int(np.argmax(score))
    return np.cos(phi[k]) * frames[0, 1] + np.sin(phi[k]) * frames[0, 2]


ROD_MESH_MAX_STEP_MM = 1.0  # largest ring spacing of the rod's check mesh along the die curve
ROD_MESH_SIDES = 64  # vertices per ring (chord deflection r (1 - cos(pi / 64)) = 0.0033 mm at r = 2.75)


def rod_mesh(curve: StandardCurve, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle mesh of the rod: radius ``radius_mm`` along ``curve`` (mm, any frame),
    flat end caps. (vertices (V, 3) mm, triangles (T, 3), outward). Rings of ``ROD_MESH_SIDES``
    vertices on the tube at equal steps of the curve's parameter (its arc length for a die
    curve), in the curve's rotation-minimising frame (no twist between rings); a cap is a fan
    around the end point. The step is at most ``ROD_MESH_MAX_STEP_MM`` and, at the curve's
    largest curvature kappa, short enough that the chord between two rings on the bend's outer
    side (radius 1 / kappa + r) sags by no more than a ring's chord (step^2 (1 + r kappa) kappa / 8
    <= r (1 - cos(pi / sides))). Every vertex lies on the tube; the facets lie inside it by at
    most about twice the ring's chord deflection.
    """
    from .curve import rmf_profile

    length = curve.length_mm(2001)
    coarse = rmf_profile(curve, 2001)
    kappa = float(np.hypot(coarse.k1, coarse.k2).max())
    sag = radius_mm * (1 - math.cos(math.pi / ROD_MESH_SIDES))
    step = ROD_MESH_MAX_STEP_MM if kappa <= 0 else min(ROD_MESH_MAX_STEP_MM, math.sqrt(8 * sag / (kappa * (1 + radius_mm * kappa))))
    n = max(50, int(math.ceil(length / step)) + 1)
    profile = rmf_profile(curve, n)
    centre, u, w = profile.points, profile.frames[:, 1], profile.frames[:, 2]
    theta = np.arange(ROD_MESH_SIDES) * (2 * math.pi / ROD_MESH_SIDES)
    rings = centre[:, None, :] + radius_mm * (np.cos(theta)[None, :, None] * u[:, None, :]
                                             + np.sin(theta)[None, :, None] * w[:, None, :])
    vertices = np.concatenate([rings.reshape(-1, 3), centre[[0, -1]]])
    m = ROD_MESH_SIDES
    i, j = np.meshgrid(np.arange(n - 1), np.arange(m), indexing="ij")
    a, b = i * m + j, i * m + (j + 1) % m  # (a, b) along theta, (a, a + m) along the curve
    side = np.concatenate([np.stack([a, b, a + m], -1).reshape(-1, 3), np.stack([b, b + m, a + m], -1).reshape(-1, 3)])
    k = np.arange(m)
    first, last = n * m, n * m + 1
    caps = np.concatenate([np.stack([np.full(m, first), (k + 1) % m, k], 1),  # normal -T
                           np.stack([np.full(m, last), (n - 1) * m + k, (n - 1) * m + (k + 1) % m], 1)])  # +T
    return vertices, np.concatenate([side, caps]).astype(np.int64)


@dataclass(frozen=True)
class DiePair:
    """The die pair of one die curve. Shapes are raw kernel solids in the press frame.

    ``curve``: the die curve in the press frame. ``lo_mm``, ``hi_mm``: the block's corners.
    ``groove_radius_mm``: rod radius + clearance. ``exits``: the straight extensions.
    ``surface``: the parting height field. ``groove``: the swept groove tool. ``halves``: (upper, lower) solids of the split, or
    fewer/more if the split did not give two. ``volumes_mm3`` their volumes (adaptive rule,
    ``kernel.volume_centres``: a face shared by the halves integrated once).
    ``block_volume_mm3``; ``groove_volume_mm3``: pi R^2 times the spine's length inside the block.
    """

    name: str
    frame: PressFrame
    curve: StandardCurve
    lo_mm: np.ndarray
    hi_mm: np.ndarray
    rod_radius_mm: float
    groove_radius_mm: float
    exits: tuple[Exit, Exit]
    surface: HeightField
    groove: object
    halves: tuple
    volumes_mm3: tuple[float, ...]
    block_volume_mm3: float
    groove_volume_mm3: float


def build_die_pair(die_curve: StandardCurve, press_direction: np.ndarray, rod_radius_mm: float, *,
                   clearance_mm: float = DEFAULT_CLEARANCE_MM, block_margin_mm: float = DEFAULT_BLOCK_MARGIN_MM,
                   name: str | None = None) -> DiePair:
    """Block, groove, parting surface and the two halves of a die curve (rod frame, mm).

    press_direction (3,): unit vector in the rod frame. The halves are ordered (upper, lower) by
    the height of their centre of mass above the parting surface.
    """
    from ..cad import kernel
    from ..cad.rod import kernel_curves

    frame = press_frame(die_curve, press_direction)
    curve = frame.curve(die_curve)
    radius = float(rod_radius_mm) + float(clearance_mm)
    t = np.linspace(*curve.domain, 4001)
    points = curve(t)
    t0, t1 = curve(curve.domain[0], 1), curve(curve.domain[1], 1)
    t0, t1 = t0 / np.linalg.norm(t0), t1 / np.linalg.norm(t1)
    lo, hi, exits = block_extent(points, t0, t1, float(block_margin_mm))
    # the spine runs past each exit until the groove's end cap is clear of the exit face
    overshoot = [radius / max(abs(ex.direction[ex.axis]), 0.2) + 1.0 for ex in exits]
    a = exits[0].start_mm + (exits[0].length_mm + overshoot[0]) * exits[0].direction
    b = exits[1].start_mm + (exits[1].length_mm + overshoot[1]) * exits[1].direction
    _, clamped = kernel_curves(curve)
    curve_edge = kernel.edge_from_curve(clamped)
    spine = kernel.wire_from_edges([kernel.line_edge(a, points[0]), curve_edge, kernel.line_edge(points[-1], b)])
    groove = kernel.sweep_circle(spine, a, t0, radius, seam_direction=seam_direction(curve),
                                 max_degree=GROOVE_SWEEP_MAX_DEGREE, max_segments=GROOVE_SWEEP_MAX_SEGMENTS)
    box = kernel.box_solid(lo, hi)
    block = kernel.cut(box, groove)
    reach = float(np.linalg.norm(hi - lo)) + 2 * SURFACE_OVERHANG_MM  # the polyline must pass the surface's edges
    ext = np.linspace(0.0, reach, int(reach / SAMPLE_STEP_MM) + 2)[1:]
    centre = np.concatenate([points[0] - ext[::-1, None] * t0, points, points[-1] + ext[:, None] * t1])
    surface = parting_surface(centre, lo, hi, radius, plan_bend_radius_mm(curve))
    face = kernel.height_field_face(surface.poles_mm(), surface.knots_x, surface.knots_y, surface.degree)
    solids = kernel.split_solids(block, face)
    # the halves share their parting faces: integrated once (kernel.volume_centres)
    props = kernel.volume_centres(solids, 0.5 * (lo + hi))
    above = [float(c[2] - surface(c[:1], c[1:2])[0]) for _, c in props]
    order = sorted(range(len(solids)), key=lambda i: -above[i])
    length_inside = curve.length_mm(20001) + exits[0].length_mm + exits[1].length_mm
    return DiePair(
        name=name or die_curve.name, frame=frame, curve=curve, lo_mm=lo, hi_mm=hi, rod_radius_mm=float(rod_radius_mm),
        groove_radius_mm=radius, exits=exits, surface=surface, groove=groove,
        halves=tuple(solids[i] for i in order), volumes_mm3=tuple(props[i][0] for i in order),
        block_volume_mm3=float(np.prod(hi - lo)), groove_volume_mm3=math.pi * radius * radius * length_inside,
    )


__all__ = ["DiePair", "Exit", "GrooveSamples", "HeightField", "PressFrame", "block_extent", "build_die_pair",
           "groove_samples", "parting_surface", "press_frame", "rod_mesh", "thinnest_wall_mm", "undercut_mm",
           "DEFAULT_BLOCK_MARGIN_MM", "DEFAULT_CLEARANCE_MM"]
