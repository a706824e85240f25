"""The stamping-die pair of a die curve: a block minus the groove, split into upper and lower halves.

Frames and units: mm. The *press frame* has z along the press direction (upper half on +z), x
along the die curve's chord projected normal to z, y = z x x, and its origin at the block's low
corner (the datum: faces x = 0, y = 0, z = 0). The die halves are built and written in the press
frame; ``PressFrame`` maps rod-frame points into it.

The pair, step by step (geometry in numpy, kernel calls through ``cad.kernel``):

1. The **block**: the die curve's bounding box in the press frame plus ``block_margin_mm`` on
   every side, grown where the groove's straight extensions need it, so that each extension
   leaves the block through one face with at least the margin of wall around the exit
   (:func:`block_extent`; the plain bounding box lets an extension that rises along z leave
   through the block's edge, cutting a notch into the top face), and in y where two guide pins
   would not fit clear of the groove.
2. The **groove**: a circle of radius r + ``clearance_mm`` swept (corrected Frenet) along the
   spine line - die curve - line, the lines straight along the end tangents until past the
   block; at the sacral end (and at the other end where its extension would leave through the
   top or bottom face) the groove stops at a vertical **end stop** plane (:func:`end_stop_plane`).
3. The **parting surface**: a height field z = h(x, y) (:class:`HeightField`), a clamped bicubic
   B-spline. Within r + clearance + 2 mm of the groove's centre line in plan, h is the height
   of its nearest point: the surface holds the rulings along z x tangent through the curve, so
   it passes through the groove's silhouette seen along z and each half releases its part of
   the groove. Farther out, over 5 mm, it blends into the **land** (:func:`land_heights`): flat
   at the block's mid-height wherever the groove allows, with slopes of at most 30 deg (or the
   die curve's own tilt + 1 deg, if steeper) between the flat and the groove's band. A graph
   over x, y cannot fold; the land keeps each half at least the block margin less the groove's
   radius thick and the surface no steeper than the curve makes it.
4. **Guide pins** (:func:`guide_pins`): a dowel hole through the lower half and a bushing bore
   through the upper at up to four places near the block's corners, clear of the groove.
5. The **halves**: the block minus the groove and the pin holes split by the parting surface
   (BRepAlgoAPI_Splitter): two solids, the upper one above h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.interpolate import BSpline, RegularGridInterpolator
from scipy.sparse import linalg as splinalg
from scipy.spatial import cKDTree

from ..bspline import StandardCurve

DEFAULT_CLEARANCE_MM = 0.1
DEFAULT_BLOCK_MARGIN_MM = 15.0
EXACT_BAND_MM = 2.0  # the parting surface follows the curve's rulings up to r + clearance + this
BLEND_MM = 5.0  # width of the blend from the band into the land
LAND_SLOPE_DEG = 30.0  # the land's slope from the band down or up to its flat part (steeper where the curve is)
LAND_SMOOTHING_MM = 2.0  # Gaussian width that rounds the land's creases
LAND_SOURCE_STEP_MM = 2.0  # spacing of the die curve's points that raise the land's cones
GRID_STEP_MM = 1.0  # height samples of the parting surface
KNOT_STEP_MM = 5.0  # knot spacing of the parting surface's B-spline
NEAR_WEIGHT = 100.0  # least-squares weight of the height samples near the groove
SURFACE_OVERHANG_MM = 1.5 * KNOT_STEP_MM  # the parting surface reaches at most this far past the block in x and y
SAMPLE_STEP_MM = 0.5  # groove samples along the spine for the numeric checks
SAMPLE_ANGLES = 64  # groove samples around the circle (offset half a step off the parting line)
#: the groove sweep's surface: degree 5 with up to 200 spans along the spine instead of OCCT's
#: degree 9-11 on 30 (same 1e-4 mm tolerance): the split, the meshes and the volumes evaluate it
#: faster (about 0.2-0.3 s of a pair's 2.5 s)
PIN_DIAMETER_MM = 8.0  # dowel hole through the lower half (an 8 mm m6 dowel pressed in; ream H7)
BUSHING_DIAMETER_MM = 12.0  # bushing bore through the upper half (a 12 mm OD guide bushing, 8 mm bore)
COUNTERBORE_MM = 1.0  # the bushing bore reaches this far into the lower half, below the parting surface
PIN_INSET_MM = 12.0  # pin axes this far inside the block's side faces
PIN_GROOVE_WALL_MM = 5.0  # least wall between a bushing bore and the groove, in plan
PIN_MAX_WIDEN_MM = 30.0  # the block grows in y by up to this on each side to make room for two pins
DEFAULT_EDGE_BREAK_MM = 0.5  # chamfer where the groove meets the parting surface ([die] edge_break_mm)
EDGE_BREAK_LAND_MM = 0.1  # the chamfer stops this far above (below) the parting line: a flat the parting surface crosses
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


def _clamped_knots(lo: float, hi: float, step: float, degree: int) -> np.ndarray:
    """Clamped knots over [lo, hi] widened by 1.5 spans on each side, spans of at most ``step``,
    with lo and hi (the block's faces) in the middle of a span: a knot line next to a face's
    edge leaves a sliver of a span that the adaptive volume rule refines for seconds."""
    n = max(1, int(math.ceil((hi - lo) / step)))
    h = (hi - lo) / n
    breaks = lo + h * (np.arange(-1, n + 2) - 0.5)
    return np.concatenate([[breaks[0]] * degree, breaks, [breaks[-1]] * degree])


def _grid(a: float, b: float) -> np.ndarray:
    """Samples from a to b at most ``GRID_STEP_MM`` apart, both ends included."""
    return np.linspace(a, b, int(math.ceil((b - a) / GRID_STEP_MM)) + 1)


def parting_surface(centre_mm: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray, groove_radius_mm: float,
                    plan_bend_radius_mm: float, *, land_slope_deg: float | None = None) -> HeightField:
    """The parting height field over [lo, hi] (x, y) plus 1.5 knot spans (press frame, mm).

    centre_mm (k, 3): the die curve with its straight extensions, as a fine polyline, reaching
    past the surface's x, y range. ``plan_bend_radius_mm``: the plan view's (x, y) smallest
    radius of curvature. Heights on a ``GRID_STEP_MM`` grid (module docstring, step 3): the
    band's exact heights, blended into the flat land of :func:`land_heights` (slope at most
    ``land_slope_deg``, default :func:`land_slope_deg`), fitted by least squares with knots
    every ``KNOT_STEP_MM``.
    """
    near = groove_radius_mm + EXACT_BAND_MM
    far = max(near + 1.0, min(near + BLEND_MM, 0.5 * plan_bend_radius_mm))
    degree = 3
    tx = _clamped_knots(lo_mm[0], hi_mm[0], KNOT_STEP_MM, degree)
    ty = _clamped_knots(lo_mm[1], hi_mm[1], KNOT_STEP_MM, degree)
    xs, ys = _grid(tx[0], tx[-1]), _grid(ty[0], ty[-1])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    query = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # beyond `far` only the land counts (blend 0): the foot point is needed within it, so
    # the nearest vertex within far + the longest segment (the same heights as a full search)
    longest = float(np.linalg.norm(np.diff(centre_mm[:, :2], axis=0), axis=1).max())
    seg, frac, dist = _foot_points(centre_mm[:, :2], query, max_distance_mm=far + longest)
    near_h = centre_mm[seg, 2] * (1 - frac) + centre_mm[seg + 1, 2] * frac
    inside = ((centre_mm[:, :2] >= [xs[0], ys[0]]) & (centre_mm[:, :2] <= [xs[-1], ys[-1]])).all(axis=1)
    sources = centre_mm[inside]
    slope = land_slope_deg if land_slope_deg is not None else _land_slope_deg(sources)
    z0 = 0.5 * (float(lo_mm[2]) + float(hi_mm[2]))
    # the land on a grid twice as coarse (its cones vary slowly), interpolated linearly: the
    # slope bound holds for the interpolant too
    cx, cy = xs[::2] if len(xs) % 2 else np.append(xs[::2], xs[-1]), ys[::2] if len(ys) % 2 else np.append(ys[::2], ys[-1])
    coarse = land_heights(*np.meshgrid(cx, cy, indexing="ij"), sources, far, z0, math.tan(math.radians(slope)))
    land_h = RegularGridInterpolator((cx, cy), coarse)(query)
    u = np.clip((dist - near) / (far - near), 0.0, 1.0)
    blend = 1.0 - u * u * (3.0 - 2.0 * u)
    heights = (blend * near_h + (1.0 - blend) * land_h).reshape(gx.shape)
    bx = BSpline.design_matrix(xs, tx, degree)
    by = BSpline.design_matrix(ys, ty, degree)
    # weighted least squares: the band that must hold the groove's silhouette counts NEAR_WEIGHT
    # times more than the blend and the land (row i * len(ys) + j is grid point (i, j))
    design = sparse.kron(bx, by, format="csr")
    weight = np.where(dist <= near, NEAR_WEIGHT, 1.0)
    lhs = (design.T @ sparse.diags(weight) @ design).tocsc()
    coefficients = splinalg.spsolve(lhs, design.T @ (weight * heights.ravel())).reshape(bx.shape[1], by.shape[1])
    return HeightField(tx, ty, coefficients, degree)


def _land_slope_deg(centre_mm: np.ndarray) -> float:
    """The land's slope: ``LAND_SLOPE_DEG``, or the steepest tilt of the (extended) die curve
    from the horizontal plus 1 deg where that is steeper (the band along the groove has the
    curve's own slope, and the land must not be steeper than its own rule next to it)."""
    step = np.diff(centre_mm, axis=0)
    tilt = np.degrees(np.arctan2(np.abs(step[:, 2]), np.linalg.norm(step[:, :2], axis=1))).max() if len(step) else 0.0
    return max(LAND_SLOPE_DEG, float(tilt) + 1.0)


def land_heights(gx: np.ndarray, gy: np.ndarray, centre_mm: np.ndarray, band_mm: float, z0_mm: float,
                 slope: float) -> np.ndarray:
    """The parting surface away from the groove: the flat land z = ``z0_mm`` wherever the
    groove allows, and slopes of at most ``slope`` (rise over run) down or up to the groove's
    band elsewhere. Press frame, mm.

    gx, gy (n, m): the plan grid. centre_mm (k, 3): the (extended) die curve. With the ramp
    d(p, q) = max(|p - q|_xy - band_mm, 0) from each centre point q, the cones
    U(p) = min_q z_q + slope d(p, q) and L(p) = max_q z_q - slope d(p, q) are Lipschitz with
    constant ``slope``, equal the curve's height at the band's edge where the curve itself is
    less steep, and h = clip(z0, L, U) is the flattest height field between them (flat at z0
    where the cones allow). A Gaussian of ``LAND_SMOOTHING_MM`` rounds its creases; a
    convolution keeps the Lipschitz bound. Between the band's highest and lowest heights, or
    at z0: inside the block by at least its margin less the groove's radius.
    """
    from scipy.ndimage import gaussian_filter
    from scipy.spatial.distance import cdist

    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre_mm, axis=0), axis=1))])
    picks = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1], LAND_SOURCE_STEP_MM)))
    src = centre_mm[np.append(picks, len(centre_mm) - 1)]  # about every LAND_SOURCE_STEP_MM along the curve
    p = np.stack([gx.ravel(), gy.ravel()], axis=1)
    upper = np.full(len(p), np.inf)
    lower = np.full(len(p), -np.inf)
    for a in range(0, len(src), 64):  # (points x sources) in chunks of 64 sources
        q = src[a:a + 64]
        ramp = cdist(p, q[:, :2])
        ramp -= band_mm
        np.maximum(ramp, 0.0, out=ramp)
        ramp *= slope
        upper = np.minimum(upper, (q[None, :, 2] + ramp).min(axis=1))
        lower = np.maximum(lower, (q[None, :, 2] - ramp).max(axis=1))
    h = np.where(lower <= upper, np.clip(z0_mm, lower, upper), 0.5 * (lower + upper))
    step = float(gx[1, 0] - gx[0, 0]) if gx.shape[0] > 1 else 1.0  # the grid's step along x (and y)
    return gaussian_filter(h.reshape(gx.shape), LAND_SMOOTHING_MM / step, mode="nearest")


def parting_slope_deg(surface: HeightField, lo_mm: np.ndarray, hi_mm: np.ndarray, step_mm: float = 1.0
                      ) -> tuple[float, np.ndarray]:
    """Steepest slope of the parting surface over the block's plan [lo, hi] (x, y), degrees from
    the horizontal, and where (x, y) mm: central differences of h (0.05 mm) on a ``step_mm`` grid."""
    xs = np.linspace(lo_mm[0], hi_mm[0], max(2, int(math.ceil((hi_mm[0] - lo_mm[0]) / step_mm)) + 1))
    ys = np.linspace(lo_mm[1], hi_mm[1], max(2, int(math.ceil((hi_mm[1] - lo_mm[1]) / step_mm)) + 1))
    gx, gy = (g.ravel() for g in np.meshgrid(xs, ys, indexing="ij"))
    e = 0.05
    dx = (surface(gx + e, gy) - surface(gx - e, gy)) / (2 * e)
    dy = (surface(gx, gy + e) - surface(gx, gy - e)) / (2 * e)
    slope = np.degrees(np.arctan(np.hypot(dx, dy)))
    k = int(np.argmax(slope))
    return float(slope[k]), np.array([gx[k], gy[k]])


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


def volume_reference_mm(lo_mm: np.ndarray, hi_mm: np.ndarray) -> np.ndarray:
    """The point (3,) mm the halves' volumes are integrated from (``kernel.volume_centres``): the
    block's centre raised by a quarter of its height. Not in the plane of a block face nor of
    the flat land (at mid-height): a face through the reference point contributes a cone of
    no volume, which the adaptive rule, working to a relative tolerance, refines for seconds."""
    return 0.5 * (lo_mm + hi_mm) + np.array([0.0, 0.0, 0.25 * (hi_mm[2] - lo_mm[2])])


@dataclass(frozen=True)
class DiePair:
    """The die pair of one die curve. Shapes are raw kernel solids in the press frame.

    ``curve``: the die curve in the press frame. ``lo_mm``, ``hi_mm``: the block's corners.
    ``groove_radius_mm``: rod radius + clearance. ``exits``: the straight extensions.
    ``surface``: the parting height field. ``groove``: the swept groove tool. ``halves``: (upper, lower) solids of the split, or
    fewer/more if the split did not give two. ``volumes_mm3`` their volumes (adaptive rule,
    ``kernel.volume_centres``: a face shared by the halves integrated once).
    ``block_volume_mm3``; ``groove_volume_mm3``: pi R^2 times the spine's length inside the block.
    ``pins_mm`` (k, 2): the guide pins' plan positions; ``hole_volume_mm3``: the pin holes'
    volume (dowel holes, bushing bores, counterbores). ``end_stops``: per end (sacral, other),
    (the stop plane's normal (3,) pointing out, its distance past the die curve's end, mm), or
    None where the groove runs out of the block.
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
    pins_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    hole_volume_mm3: float = 0.0
    end_stops: tuple = (None, None)
    edge_break_mm: float = 0.0


def groove_section_axes(tangent: np.ndarray) -> np.ndarray:
    """(2, 3): the groove section's axes at a spine point of unit ``tangent`` (3,), press frame:
    u = (z x T) / |z x T|, horizontal, the line along which the parting surface cuts the section
    (it holds the rulings along z x T through the curve), and v = T x u, upward (v . z > 0)."""
    u = np.cross([0.0, 0.0, 1.0], tangent)
    u = u / np.linalg.norm(u)
    return np.stack([u, np.cross(tangent, u)])


SECTION_GUIDE_OFFSET_MM = 10.0  # the groove sweep's guide runs this far beside the spine, along z x T
SECTION_GUIDE_STEP_MM = 1.0  # its interpolation points along the spine


def section_guide(curve: StandardCurve, start_mm: np.ndarray, end_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The guide that keeps the groove's section turned with u = z x T (:func:`groove_section_axes`)
    along the spine start - die curve - end (press frame, mm; the spine's straight parts run
    along the end tangents from ``start_mm`` to the curve and from the curve to ``end_mm``): the
    spine's points moved ``SECTION_GUIDE_OFFSET_MM`` along u, every ``SECTION_GUIDE_STEP_MM``,
    interpolated by one cubic B-spline (scipy, chord-length parameters). Each point lies in the
    spine's normal plane there (u is normal to T), which is where the sweep looks for the
    guide. Returns (control points (n, 3), full knot vector (n + 4,), degree 3) for
    ``kernel.bspline_curve``."""
    from scipy.interpolate import make_interp_spline

    t = np.linspace(*curve.domain, max(int(curve.length_mm(2001) / SECTION_GUIDE_STEP_MM), 50) + 1)
    points, tangents = curve(t), curve(t, 1)
    tangents = tangents / np.linalg.norm(tangents, axis=1, keepdims=True)
    parts_p, parts_t = [], []
    for line_start, line_end, tangent in ((start_mm, points[0], tangents[0]), (points[-1], end_mm, tangents[-1])):
        n = max(int(np.linalg.norm(line_end - line_start) / SECTION_GUIDE_STEP_MM), 2)
        s = np.linspace(0.0, 1.0, n + 1)[:, None]
        parts_p.append(line_start + s * (line_end - line_start))
        parts_t.append(np.repeat(tangent[None], n + 1, axis=0))
    path = np.concatenate([parts_p[0][:-1], points, parts_p[1][1:]])
    path_t = np.concatenate([parts_t[0][:-1], tangents, parts_t[1][1:]])
    u = np.cross([0.0, 0.0, 1.0], path_t)
    guide = path + SECTION_GUIDE_OFFSET_MM * u / np.linalg.norm(u, axis=1, keepdims=True)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(guide, axis=0), axis=1))])
    spline = make_interp_spline(chord, guide, k=3)
    return spline.c, spline.t, 3


def groove_profile(groove_radius_mm: float, break_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The groove's section with the edge break, in the section's (u, v) mm
    (:func:`groove_section_axes`; the parting line is v = 0): (vertices (10, 2), arc midpoints
    (10, 2), NaN for a line), for ``kernel.sweep_profile``.

    The circle of radius R = ``groove_radius_mm`` with, on each side and in each half, a chamfer
    of c = ``break_mm``: a line from the wall at height c (u = sqrt(R^2 - c^2)) towards the
    parting line at u = R + c, stopped ``EDGE_BREAK_LAND_MM`` above it, and a short flat
    (the *land*, normal to the parting line) from there to the mirrored chamfer of the other
    half. The parting surface crosses the groove's section only through these two flats, at
    right angles and ``EDGE_BREAK_LAND_MM`` from their ends, not along the chamfer's tip or
    tangent to the circle: a Boolean that splits an edge lying in a face is slow and fragile.
    Each half's groove edge is then the chamfer and a ``EDGE_BREAK_LAND_MM`` step down to the
    parting face, c + R - sqrt(R^2 - c^2) wide."""
    r, c, land = float(groove_radius_mm), float(break_mm), EDGE_BREAK_LAND_MM
    wall = np.array([math.sqrt(r * r - c * c), c])
    tip = wall + (1.0 - land / c) * (np.array([r + c, 0.0]) - wall)  # on the chamfer line, at v = land
    nan = np.full(2, np.nan)
    # counter-clockwise from the right wall point of the upper half
    vertices = [wall, wall * [-1, 1], tip * [-1, 1], tip * [-1, -1], wall * [-1, -1], wall * [1, -1], tip * [1, -1], tip]
    mids = [np.array([0.0, r]), nan, nan, nan, np.array([0.0, -r]), nan, nan, nan]
    return np.array(vertices), np.array(mids)


EDGE_BREAK_PROBE_STEP_MM = 2.0  # stations of the edge-break check along the die curve
EDGE_BREAK_PROBE_END_MM = 5.0  # the check leaves out this much of the die curve at each end (end stops, exits)


def edge_break_probes(curve: StandardCurve, groove_radius_mm: float, break_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Points that tell a groove edge with the break of ``break_mm`` from a sharp one, for each
    half (press frame, mm): (``clear`` (2, n, 3), ``solid`` (2, n, 3)), half 0 the upper.

    At stations every ``EDGE_BREAK_PROBE_STEP_MM`` along the die curve (``EDGE_BREAK_PROBE_END_MM``
    left out at each end), on both sides of the groove, in the groove's section
    (:func:`groove_section_axes`; the parting line v = 0): a *clear* point at the incentre of the
    corner the break removes (the triangle of the sharp corner (R, 0), the chamfer's foot
    (R + c, 0) and its top on the wall (sqrt(R^2 - c^2), c); 0.14 mm from its sides for
    c = 0.5 mm: more than the meshes' deflection there), and a *solid* point at u = R + c + 0.5 mm, v = 0.5 mm, past the break, in the
    half's material either way (R the groove radius, c = ``break_mm``; v negated for the lower
    half). Stations where the die curve runs within 1 mm of vertical are left out."""
    r, c = float(groove_radius_mm), float(break_mm)
    corner, foot, wall = np.array([r, 0.0]), np.array([r + c, 0.0]), np.array([math.sqrt(r * r - c * c), c])
    sides = np.array([np.linalg.norm(foot - wall), np.linalg.norm(corner - wall), np.linalg.norm(foot - corner)])
    u_clear, v_clear = (sides @ np.stack([corner, foot, wall])) / sides.sum()  # the corner triangle's incentre
    length = curve.length_mm(2001)
    count = max(int((length - 2 * EDGE_BREAK_PROBE_END_MM) / EDGE_BREAK_PROBE_STEP_MM), 1) + 1
    s = np.linspace(EDGE_BREAK_PROBE_END_MM, length - EDGE_BREAK_PROBE_END_MM, count)
    t = curve.domain[0] + (curve.domain[1] - curve.domain[0]) * s / length  # near enough arc length for stations
    points, tangents = curve(t), curve(t, 1)
    tangents = tangents / np.linalg.norm(tangents, axis=1, keepdims=True)
    keep = np.abs(tangents[:, 2]) < math.cos(math.radians(1.0))
    points, tangents = points[keep], tangents[keep]
    axes = np.stack([groove_section_axes(tt) for tt in tangents])  # (m, 2, 3)
    clear, solid = [], []
    for half in (1.0, -1.0):
        cl, so = [], []
        for side in (1.0, -1.0):
            cl.append(points + side * u_clear * axes[:, 0] + half * v_clear * axes[:, 1])
            so.append(points + side * (r + c + 0.5) * axes[:, 0] + half * 0.5 * axes[:, 1])
        clear.append(np.concatenate(cl))
        solid.append(np.concatenate(so))
    return np.array(clear), np.array(solid)


def groove_section_area_mm2(groove_radius_mm: float, break_mm: float) -> float:
    """Area (mm^2) of :func:`groove_profile`'s section (pi R^2 for ``break_mm`` 0): the polygon of
    its vertices plus the circle's segments over its two arcs."""
    r = float(groove_radius_mm)
    if break_mm <= 0:
        return math.pi * r * r
    vertices, _ = groove_profile(r, break_mm)
    u, v = vertices[:, 0], vertices[:, 1]
    polygon = 0.5 * float(np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v))
    theta = math.pi - 2 * math.asin(vertices[0, 1] / r)  # the angle each arc spans
    return polygon + 2 * 0.5 * r * r * (theta - math.sin(theta))


def end_stop_plane(end_mm: np.ndarray, outward: np.ndarray, rod_radius_mm: float, clearance_mm: float
                   ) -> tuple[np.ndarray, float]:
    """An end stop: the vertical plane past a die curve's end that the rod's end face comes up
    to. ``outward`` (3,): the unit direction leaving the curve at that end (minus the start
    tangent at the sacral end, the end tangent at the other). Returns (n (3,): the plane's
    horizontal unit normal pointing out, away from the curve; d mm: its distance past
    ``end_mm`` along n). The rod's flat end face, normal to the tangent (tilted by beta from the
    horizontal), reaches out by r sin(beta) at its rim: d = r sin(beta) + clearance keeps the
    clearance there. Press frame, mm. The plane is vertical, so both halves release from it
    along the press direction."""
    out = np.asarray(outward, dtype=float)
    horizontal = np.array([out[0], out[1], 0.0])
    n = horizontal / np.linalg.norm(horizontal)  # the die_draft check keeps the tangent off vertical
    return n, float(rod_radius_mm) * abs(float(out[2])) + float(clearance_mm)


def guide_pins(groove_path_mm: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray, groove_radius_mm: float) -> np.ndarray:
    """Plan positions (k, 2) mm of the guide pins: one near each corner of the block, on the
    line ``PIN_INSET_MM`` inside its faces, the nearest point to the corner whose bushing bore
    keeps ``PIN_GROOVE_WALL_MM`` from the groove (groove_path_mm (m, 3): the groove's centre
    line, the die curve with its straight extensions). A corner with no such point gets no pin.
    Press frame."""
    inset = PIN_INSET_MM
    x0, y0, x1, y1 = lo_mm[0] + inset, lo_mm[1] + inset, hi_mm[0] - inset, hi_mm[1] - inset
    n = max(2, int(math.ceil(2 * ((x1 - x0) + (y1 - y0)))))  # about every 0.5 mm round the inset rectangle
    u = np.linspace(0.0, 1.0, n, endpoint=False)
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    edges = np.roll(corners, -1, axis=0) - corners
    lengths = np.linalg.norm(edges, axis=1)
    arc = u * lengths.sum()
    k = np.minimum(np.searchsorted(np.cumsum(lengths), arc, side="right"), 3)
    start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    candidates = corners[k] + ((arc - start[k]) / np.maximum(lengths[k], 1e-12))[:, None] * edges[k]
    clear = cKDTree(groove_path_mm[:, :2]).query(candidates)[0] >= groove_radius_mm + 0.5 * BUSHING_DIAMETER_MM + PIN_GROOVE_WALL_MM
    pins = []
    for corner in corners:
        if clear.any():
            d = np.where(clear, np.linalg.norm(candidates - corner, axis=1), np.inf)
            best = int(np.argmin(d))
            if d[best] <= 0.5 * min(x1 - x0, y1 - y0) and not any(np.linalg.norm(candidates[best] - q) < 2 * BUSHING_DIAMETER_MM for q in pins):
                pins.append(candidates[best])
    return np.array(pins).reshape(-1, 2)


def build_die_pair(die_curve: StandardCurve, press_direction: np.ndarray, rod_radius_mm: float, *,
                   clearance_mm: float = DEFAULT_CLEARANCE_MM, block_margin_mm: float = DEFAULT_BLOCK_MARGIN_MM,
                   name: str | None = None, end_stop: bool = True, pins: bool = True,
                   edge_break_mm: float = DEFAULT_EDGE_BREAK_MM) -> DiePair:
    """Block, groove, parting surface and the two halves of a die curve (rod frame, mm).

    press_direction (3,): unit vector in the rod frame. The halves are ordered (upper, lower) by
    the height of their centre of mass above the parting surface. ``end_stop``: the groove ends
    at the sacral end stop (:func:`end_stop_plane`) instead of running out of the block there,
    and at a stop at the other end too where its straight extension would leave the block
    through its top or bottom face.
    ``pins``: guide pin holes (:func:`guide_pins`): a dowel hole of ``PIN_DIAMETER_MM`` through
    the lower half, a bushing bore of ``BUSHING_DIAMETER_MM`` through the upper (and
    ``COUNTERBORE_MM`` into the lower, so that the bore's bottom is not on the parting surface);
    a block with no room for two of them clear of the groove grows in y (5 mm steps on each side,
    up to ``PIN_MAX_WIDEN_MM``).
    ``edge_break_mm``: the chamfer where the groove meets the parting surface
    (:func:`groove_profile`; 0: a sharp edge).
    """
    from ..cad import kernel
    from ..cad.rod import kernel_curves

    frame = press_frame(die_curve, press_direction)
    radius = float(rod_radius_mm) + float(clearance_mm)
    t = np.linspace(*die_curve.domain, 4001)
    widen = 0.0
    for datum in (False, True):  # the block in the frame at the curve's start, then at its corner
        curve = frame.curve(die_curve)
        points = curve(t)
        t0, t1 = curve(curve.domain[0], 1), curve(curve.domain[1], 1)
        t0, t1 = t0 / np.linalg.norm(t0), t1 / np.linalg.norm(t1)
        lo, hi, exits = block_extent(points, t0, t1, float(block_margin_mm))
        # end stops: at the sacral end; at the other end too where its extension would leave
        # through the top or the bottom face (cutting a half through)
        ends = ((points[0], -t0), (points[-1], t1))
        stopped = [end_stop, end_stop and exits[1].axis == 2]
        stops = [end_stop_plane(e, d, rod_radius_mm, clearance_mm) if on else None for on, (e, d) in zip(stopped, ends)]
        # a stopped end's groove runs to where the stop plane crosses its axis (the oblique cut
        # through an axis point removes as much of the tube as it leaves)
        exits = tuple(ex if stop is None else Exit(ex.start_mm, ex.direction, stop[1] / float(d @ stop[0]), ex.axis, ex.side)
                      for ex, stop, (_, d) in zip(exits, stops, ends))
        path = np.concatenate([points, *(e + np.linspace(0.0, ex.length_mm + 2 * radius, 200)[:, None] * d
                                         for ex, (e, d) in zip(exits, ends))])
        while pins and not datum and widen < PIN_MAX_WIDEN_MM and len(guide_pins(path, lo - [0, widen, 0], hi + [0, widen, 0], radius + edge_break_mm)) < 2:
            widen += 5.0  # a block too narrow for two guide pins clear of the groove grows in y
        lo, hi = lo - [0.0, widen, 0.0], hi + [0.0, widen, 0.0]
        if not datum:  # the datum: the press frame's origin at the block's low corner (block_extent moves with it)
            frame = PressFrame(frame.rotation, frame.origin_mm + frame.rotation.T @ lo)
    # the parting surface follows the groove's centre line: past an open end its straight
    # extension to beyond the surface's edges, past a stopped end only its short tail
    reach = float(np.linalg.norm(hi - lo)) + 2 * SURFACE_OVERHANG_MM
    lengths = [reach if stop is None else ex.length_mm + 2 * radius + 1.0 for ex, stop in zip(exits, stops)]
    ext = [np.linspace(0.0, n, int(n / SAMPLE_STEP_MM) + 2)[1:] for n in lengths]
    centre = np.concatenate([points[0] - ext[0][::-1, None] * t0, points, points[-1] + ext[1][:, None] * t1])
    surface = parting_surface(centre, lo, hi, radius, plan_bend_radius_mm(curve))
    # the spine runs past each open exit until the groove's end cap is clear of the exit face;
    # at a stopped end, to just past the stop plane (the tube's cap wholly past it)
    spine_ends = []
    for ex, stop, (e, d) in zip(exits, stops, ends):
        if stop is None:
            spine_ends.append(e + (ex.length_mm + radius / max(abs(ex.direction[ex.axis]), 0.2) + 1.0) * d)
        else:
            cos_beta = float(d @ stop[0])
            spine_ends.append(e + (stop[1] + 0.5 + radius * math.sqrt(max(1.0 - cos_beta ** 2, 0.0))) / cos_beta * d)
    a, b = spine_ends
    _, clamped = kernel_curves(curve)
    curve_edge = kernel.edge_from_curve(clamped)
    spine = kernel.wire_from_edges([kernel.line_edge(a, points[0]), curve_edge, kernel.line_edge(points[-1], b)])
    if edge_break_mm > 0:  # the section with the edge break, its flats kept across the parting line (z x T)
        guide = kernel.wire_from_edges([kernel.edge_from_curve(kernel.bspline_curve(*section_guide(curve, a, b)))])
        groove = kernel.sweep_profile(spine, a, groove_section_axes(t0), *groove_profile(radius, edge_break_mm), guide,
                                      max_degree=GROOVE_SWEEP_MAX_DEGREE, max_segments=GROOVE_SWEEP_MAX_SEGMENTS)
    else:
        groove = kernel.sweep_circle(spine, a, t0, radius, seam_direction=seam_direction(curve),
                                     max_degree=GROOVE_SWEEP_MAX_DEGREE, max_segments=GROOVE_SWEEP_MAX_SEGMENTS)
    tails = []  # the tube's tail past a stop plane cut off: a box round the tail
    for stop, (e, _), tip in zip(stops, ends, spine_ends):
        if stop is not None:
            inward = -stop[0]
            rows = np.stack([inward, np.cross([0.0, 0.0, 1.0], inward), [0.0, 0.0, 1.0]])
            size = float(np.linalg.norm(tip - e)) + radius + 1.0
            reach_y = radius + edge_break_mm + 1.0
            tails.append(kernel.box_in_frame(rows, e + stop[1] * stop[0], (-size, -reach_y, -size), (0.0, reach_y, size)))
    groove = kernel.cut_all(groove, tails) if tails else groove
    pin_xy = guide_pins(path, lo, hi, radius + edge_break_mm) if pins else np.zeros((0, 2))
    tools, hole_volume = [groove], 0.0
    for xy in pin_xy:
        ring = xy + 0.5 * BUSHING_DIAMETER_MM * np.stack([np.cos(np.linspace(0, 2 * np.pi, 73)), np.sin(np.linspace(0, 2 * np.pi, 73))], 1)
        bottom = float(min(surface(ring[:, 0], ring[:, 1]).min(), surface(xy[:1], xy[1:])[0])) - COUNTERBORE_MM
        tools.append(kernel.cylinder_solid(xy, 0.5 * PIN_DIAMETER_MM, lo[2] - 1.0, hi[2] + 1.0))
        tools.append(kernel.cylinder_solid(xy, 0.5 * BUSHING_DIAMETER_MM, bottom, hi[2] + 1.0))
        hole_volume += math.pi / 4 * (PIN_DIAMETER_MM ** 2 * (bottom - lo[2]) + BUSHING_DIAMETER_MM ** 2 * (hi[2] - bottom))
    box = kernel.box_solid(lo, hi)
    block = kernel.cut_all(box, tools)
    face = kernel.height_field_face(surface.poles_mm(), surface.knots_x, surface.knots_y, surface.degree)
    solids = kernel.split_solids(block, face)
    # the halves share their parting faces: integrated once (kernel.volume_centres)
    props = kernel.volume_centres(solids, volume_reference_mm(lo, hi))
    above = [float(c[2] - surface(c[:1], c[1:2])[0]) for _, c in props]
    order = sorted(range(len(solids)), key=lambda i: -above[i])
    length_inside = curve.length_mm(20001) + exits[0].length_mm + exits[1].length_mm
    return DiePair(
        name=name or die_curve.name, frame=frame, curve=curve, lo_mm=lo, hi_mm=hi, rod_radius_mm=float(rod_radius_mm),
        groove_radius_mm=radius, exits=exits, surface=surface, groove=groove,
        halves=tuple(solids[i] for i in order), volumes_mm3=tuple(props[i][0] for i in order),
        block_volume_mm3=float(np.prod(hi - lo)),
        groove_volume_mm3=groove_section_area_mm2(radius, edge_break_mm) * length_inside,
        edge_break_mm=float(edge_break_mm),
        pins_mm=pin_xy, hole_volume_mm3=float(hole_volume),
        end_stops=tuple(None if stop is None else (tuple(float(v) for v in stop[0]), float(stop[1])) for stop in stops),
    )


__all__ = ["DiePair", "Exit", "GrooveSamples", "HeightField", "PressFrame", "block_extent", "build_die_pair",
           "end_stop_plane", "groove_samples", "guide_pins", "parting_surface", "parting_slope_deg", "press_frame", "rod_mesh", "undercut_mm",
           "DEFAULT_BLOCK_MARGIN_MM", "DEFAULT_CLEARANCE_MM"]
