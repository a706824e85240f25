"""Compiled hot loops of the start-anchored alignment (numba), behind plain functions of registration.py.

Everything here works on plain float64 arrays in mm, with every curve's start point at the
origin. Nothing here validates its input: :mod:`prebent_cad.registration` does that.

The kernels are serial (no numba threads): the dissimilarity matrix is parallelised over
blocks of targets by joblib processes, so each process runs one kernel at a time on one core.
``cache=True`` writes the compiled code beside this file (``__pycache__``, or NUMBA_CACHE_DIR);
the first call in a fresh environment compiles it (a long wait: benchmarks/bench_dissimilarity.py
measures it), later processes load it (about 2 s).
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

#: Newton stops when every component of the rotation step is below this (rad): D is
#: stationary at the minimum, so its remaining error is of the order of the step squared.
OMEGA_TOLERANCE = 1e-9
_COARSE_ITERATIONS = 4
_CHUNK = 32  # vertices per ball of the nearest-vertex search
_FINE_ITERATIONS = 30


@_jit
def arc_lengths(points):
    """Cumulative arc length (N,) mm of a polyline (N, 3), starting at 0."""
    n = points.shape[0]
    s = np.empty(n)
    s[0] = 0.0
    for i in range(1, n):
        dx = points[i, 0] - points[i - 1, 0]
        dy = points[i, 1] - points[i - 1, 1]
        dz = points[i, 2] - points[i - 1, 2]
        s[i] = s[i - 1] + np.sqrt(dx * dx + dy * dy + dz * dz)
    return s


@_jit
def _at_arc_lengths(polyline, s_vertex, s):
    """Points (K, 3) at arc lengths s (K,) along a polyline with vertex arc lengths s_vertex."""
    out = np.empty((s.shape[0], 3))
    for k in range(3):
        out[:, k] = np.interp(s, s_vertex, np.ascontiguousarray(polyline[:, k]))
    return out


@_jit
def resample(polyline, step_mm):
    """The polyline (N, 3) resampled at a fixed arc-length step, both end points kept exactly."""
    s_vertex = arc_lengths(polyline)
    total = s_vertex[-1]
    count = max(int(np.ceil(total / step_mm - 1e-9)), 1) + 1
    s = np.linspace(0.0, total, count)
    return _at_arc_lengths(polyline, s_vertex, s)


@_jit
def _line_arrays(v):
    """Per-vertex and per-segment arrays of a polyline of (nearly) equal steps.

    Returns tangents (M, 3) (unit; central differences, one-sided at the ends), segments
    (M-1, 3), their unit directions and squared lengths (M-1,), curvature vectors kappa n
    (M, 3) 1/mm (zero at the ends), the mean step mm, and what :func:`_nearest_vertex` needs:
    the longest segment mm, the radius mm within which the squared distance to the vertices
    is convex along the line (see there), and the centres (G, 3) and radii (G,) mm of balls
    around runs of _CHUNK vertices.
    """
    m = v.shape[0]
    seg = np.empty((m - 1, 3))
    seg_dir = np.empty((m - 1, 3))
    seg_len2 = np.empty(m - 1)
    total = 0.0
    step_max = 0.0
    for i in range(m - 1):
        d2 = 0.0
        for k in range(3):
            seg[i, k] = v[i + 1, k] - v[i, k]
            d2 += seg[i, k] * seg[i, k]
        norm = np.sqrt(d2)
        total += norm
        step_max = max(step_max, norm)
        for k in range(3):
            seg_dir[i, k] = seg[i, k] / max(norm, 1e-300)
        seg_len2[i] = max(d2, 1e-300)
    step = total / (m - 1)
    tangent = np.empty((m, 3))
    for i in range(m):
        for k in range(3):
            if i == 0:
                tangent[i, k] = seg[0, k]
            elif i == m - 1:
                tangent[i, k] = seg[m - 2, k]
            else:
                tangent[i, k] = v[i + 1, k] - v[i - 1, k]
        norm = max(np.sqrt(tangent[i, 0] ** 2 + tangent[i, 1] ** 2 + tangent[i, 2] ** 2), 1e-300)
        for k in range(3):
            tangent[i, k] /= norm
    curvature = np.zeros((m, 3))
    for i in range(1, m - 1):
        for k in range(3):
            curvature[i, k] = (tangent[i + 1, k] - tangent[i - 1, k]) / (2.0 * step)
    # Second differences v[k+1] - 2 v[k] + v[k-1]: the squared distance from x to the vertices
    # has second differences |s+|^2 + |s-|^2 - 2 (x - v[k]) . (v[k+1] - 2 v[k] + v[k-1]) (s+-:
    # the segments beside v[k]), positive wherever |x - v[k]| < min |s|^2 / max |second diff|.
    step_min = np.sqrt(seg_len2.min())
    bend_max = 1e-300
    for i in range(1, m - 1):
        d0 = v[i + 1, 0] - 2.0 * v[i, 0] + v[i - 1, 0]
        d1 = v[i + 1, 1] - 2.0 * v[i, 1] + v[i - 1, 1]
        d2 = v[i + 1, 2] - 2.0 * v[i, 2] + v[i - 1, 2]
        bend_max = max(bend_max, np.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
    convex_mm = 0.999 * step_min * step_min / bend_max
    chunks = (m + _CHUNK - 1) // _CHUNK
    centres = np.empty((chunks, 3))
    radii = np.empty(chunks)
    for g in range(chunks):
        first, end = g * _CHUNK, min((g + 1) * _CHUNK, m)
        mid = (first + end - 1) // 2
        centres[g] = v[mid]
        r2 = 0.0
        for k in range(first, end):
            r2 = max(r2, _dist2(v, k, v[mid, 0], v[mid, 1], v[mid, 2]))
        radii[g] = np.sqrt(r2) * (1.0 + 1e-9) + 1e-9
    search = (step_max * (1.0 + 1e-9) + 1e-12, convex_mm, centres, radii)
    return tangent, seg, seg_dir, seg_len2, curvature, step, search


@_jit
def _dist2(v, j, x0, x1, x2):
    d0 = x0 - v[j, 0]
    d1 = x1 - v[j, 1]
    d2 = x2 - v[j, 2]
    return d0 * d0 + d1 * d1 + d2 * d2


@_jit
def _foot(v, tangent, seg, seg_dir, seg_len2, step, lo, hi, x0, x1, x2, j, newton):
    """Closest point on the segments lo..hi-1 of a polyline to the point (x0, x1, x2) from the
    vertex guess j.

    ``newton`` first jumps along the tangent (offset / step, at most 6 times); then the walk
    goes to the nearest vertex, and the segments on either side of it are searched. Returns
    the vertex nearest the foot, the foot's segment k and its parameter u on it (the foot is
    v[k] + u seg[k]), and the squared distance.
    """
    j = min(max(j, lo), hi)
    if newton:
        for _ in range(6):
            offset = ((x0 - v[j, 0]) * tangent[j, 0] + (x1 - v[j, 1]) * tangent[j, 1]
                      + (x2 - v[j, 2]) * tangent[j, 2])
            j_new = min(max(j + int(np.rint(offset / step)), lo), hi)
            if j_new == j:
                break
            j = j_new
    # Newton can stop one step off (far points, curved rods): walk down to the nearest vertex.
    d2_here = _dist2(v, j, x0, x1, x2)
    for _ in range(64):
        moved = False
        k = max(j - 1, lo)
        d2 = _dist2(v, k, x0, x1, x2)
        if d2 < d2_here:
            j, d2_here, moved = k, d2, True
        k = min(j + 1, hi)
        d2 = _dist2(v, k, x0, x1, x2)
        if d2 < d2_here:
            j, d2_here, moved = k, d2, True
        if not moved:
            break
    best = np.inf
    best_k = lo
    best_u = 0.0
    for k in (min(max(j - 1, lo), hi - 1), min(max(j, lo), hi - 1), min(max(j + 1, lo), hi - 1)):
        a0 = x0 - v[k, 0]
        a1 = x1 - v[k, 1]
        a2 = x2 - v[k, 2]
        u = (a0 * seg[k, 0] + a1 * seg[k, 1] + a2 * seg[k, 2]) / seg_len2[k]
        u = min(max(u, 0.0), 1.0)
        f0 = v[k, 0] + u * seg[k, 0]
        f1 = v[k, 1] + u * seg[k, 1]
        f2 = v[k, 2] + u * seg[k, 2]
        d2 = (x0 - f0) ** 2 + (x1 - f1) ** 2 + (x2 - f2) ** 2
        if d2 < best:
            best, best_k, best_u = d2, k, u
    return (best_k if best_u < 0.5 else best_k + 1), best_k, best_u, best


@_jit
def _nearest_vertex(v, search, lo, hi, x0, x1, x2, seed):
    """The vertex lo..hi nearest the point (x0, x1, x2) (exact), from a seed vertex near it.

    A walk from the seed ends at a vertex j nearer than both its neighbours, at distance d.
    Along the vertices within convex_mm - d of v[j] (arc length) the squared distance is convex
    (see :func:`_line_arrays`), so none of them is nearer than v[j]. Of the rest, only the runs
    of vertices whose ball comes nearer than the best so far are searched.
    """
    step_max, convex_mm, centres, radii = search
    j = min(max(seed, lo), hi)
    d2_best = _dist2(v, j, x0, x1, x2)
    while True:
        moved = False
        if j > lo:
            d2 = _dist2(v, j - 1, x0, x1, x2)
            if d2 < d2_best:
                j, d2_best, moved = j - 1, d2, True
        if not moved and j < hi:
            d2 = _dist2(v, j + 1, x0, x1, x2)
            if d2 < d2_best:
                j, d2_best, moved = j + 1, d2, True
        if not moved:
            break
    reach = int((convex_mm - np.sqrt(d2_best)) / step_max)
    w_lo, w_hi = j - max(reach, 0), j + max(reach, 0)  # no vertex in w_lo..w_hi is nearer
    best = j
    d_best = np.sqrt(d2_best)
    for g in range(centres.shape[0]):
        first, end = max(g * _CHUNK, lo), min((g + 1) * _CHUNK - 1, hi)
        if first > end or (first >= w_lo and end <= w_hi):
            continue
        bound = d_best + radii[g]
        c0, c1, c2 = x0 - centres[g, 0], x1 - centres[g, 1], x2 - centres[g, 2]
        if c0 * c0 + c1 * c1 + c2 * c2 >= bound * bound:
            continue
        for k in range(first, end + 1):
            if w_lo <= k <= w_hi:
                continue
            d2 = _dist2(v, k, x0, x1, x2)
            if d2 < d2_best or (d2 == d2_best and k < best):
                best, d2_best = k, d2
                d_best = np.sqrt(d2)
    return best


@_jit
def _rotvec_matrix(w0, w1, w2, out):
    """Rotation matrix (3, 3) of the rotation vector (w0, w1, w2) rad (Rodrigues)."""
    theta2 = w0 * w0 + w1 * w1 + w2 * w2
    if theta2 < 1e-12:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        theta = np.sqrt(theta2)
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta2
    out[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    out[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    out[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    out[0, 1] = b * w0 * w1 - a * w2
    out[1, 0] = b * w0 * w1 + a * w2
    out[0, 2] = b * w0 * w2 + a * w1
    out[2, 0] = b * w0 * w2 - a * w1
    out[1, 2] = b * w1 * w2 - a * w0
    out[2, 1] = b * w1 * w2 + a * w0


@_jit
def _pass(points, rotation, guess, lines, newton, exact, omega):
    """One Newton step on the rotation of the source points (m, 3) about the origin.

    The target is the mirrored polyline of ``lines`` (see :func:`_line_arrays`); the guesses
    (m,) of the closest vertices are updated in place (``exact``: replaced first by the exact
    nearest vertices). For a small rotation omega, d x = omega cross x. The gradient of the
    squared distances is g = sum w (x cross e), e = x - foot (the foot may move: the
    distance's derivative does not see it). The Hessian of half a squared distance to a curve
    is I - t t^T / (1 - e . kappa n), so with c = x cross t and mu = 1 / (1 - e . kappa n),
    A = sum w (|x|^2 I - x x^T - mu c c^T), plus the second-order term of the rotation itself,
    sum w ((e x^T + x e^T) / 2 - (e . x) I). Points whose foot is an end of the line have
    t = 0: their distance is to a point. Writes the step into omega (3,) (not applied).
    """
    v, tangent, seg, seg_dir, seg_len2, curvature, step, search = lines
    m = points.shape[0]
    last = v.shape[0] - 1
    a00 = a11 = a22 = a01 = a02 = a12 = 0.0
    b0 = b1 = b2 = 0.0
    for i in range(m):
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        x0 = rotation[0, 0] * p0 + rotation[0, 1] * p1 + rotation[0, 2] * p2
        x1 = rotation[1, 0] * p0 + rotation[1, 1] * p1 + rotation[1, 2] * p2
        x2 = rotation[2, 0] * p0 + rotation[2, 1] * p1 + rotation[2, 2] * p2
        if exact:
            guess[i] = _nearest_vertex(v, search, 0, last, x0, x1, x2, guess[i])
        j, k, u, _ = _foot(v, tangent, seg, seg_dir, seg_len2, step, 0, last, x0, x1, x2, guess[i], newton)
        guess[i] = j
        e0 = x0 - (v[k, 0] + u * seg[k, 0])
        e1 = x1 - (v[k, 1] + u * seg[k, 1])
        e2 = x2 - (v[k, 2] + u * seg[k, 2])
        if (k == 0 and u <= 0.0) or (k == last - 1 and u >= 1.0):
            t0 = t1 = t2 = 0.0  # the foot is an end of the line
        else:
            t0, t1, t2 = seg_dir[k, 0], seg_dir[k, 1], seg_dir[k, 2]
        c0, c1, c2 = x1 * t2 - x2 * t1, x2 * t0 - x0 * t2, x0 * t1 - x1 * t0
        bend = e0 * curvature[j, 0] + e1 * curvature[j, 1] + e2 * curvature[j, 2]
        mu = 1.0 / max(1.0 - bend, 0.2)
        ex = e0 * x0 + e1 * x1 + e2 * x2
        xx = x0 * x0 + x1 * x1 + x2 * x2
        a00 += xx - ex + e0 * x0 - x0 * x0 - mu * c0 * c0
        a11 += xx - ex + e1 * x1 - x1 * x1 - mu * c1 * c1
        a22 += xx - ex + e2 * x2 - x2 * x2 - mu * c2 * c2
        a01 += 0.5 * (e0 * x1 + x0 * e1) - x0 * x1 - mu * c0 * c1
        a02 += 0.5 * (e0 * x2 + x0 * e2) - x0 * x2 - mu * c0 * c2
        a12 += 0.5 * (e1 * x2 + x1 * e2) - x1 * x2 - mu * c1 * c2
        b0 -= x1 * e2 - x2 * e1
        b1 -= x2 * e0 - x0 * e2
        b2 -= x0 * e1 - x1 * e0
    w = 1.0 / m
    a00, a11, a22 = a00 * w + 1e-12, a11 * w + 1e-12, a22 * w + 1e-12
    a01, a02, a12 = a01 * w, a02 * w, a12 * w
    b0, b1, b2 = b0 * w, b1 * w, b2 * w
    # the symmetric 3 x 3 system by its adjugate
    m00, m01, m02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    m11, m12, m22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * m01 + a02 * m02
    omega[0] = (m00 * b0 + m01 * b1 + m02 * b2) / det
    omega[1] = (m01 * b0 + m11 * b1 + m12 * b2) / det
    omega[2] = (m02 * b0 + m12 * b1 + m22 * b2) / det


@_jit
def _newton(points, rotation, guess, iterations, lines, newton, exact_first, scratch):
    """Newton steps on the rotation (3, 3, updated in place) until every component of the step
    is below OMEGA_TOLERANCE (D is stationary there: its error is ~|omega|^2) or ``iterations``
    steps are taken."""
    omega = np.empty(3)
    for iteration in range(iterations):
        _pass(points, rotation, guess, lines, newton, exact_first and iteration == 0, omega)
        _rotvec_matrix(omega[0], omega[1], omega[2], scratch)
        rotation[:, :] = scratch @ rotation
        if max(abs(omega[0]), abs(omega[1]), abs(omega[2])) < OMEGA_TOLERANCE:
            break


@_jit
def _target_distances(points, rotation, guess, lines, origin):
    """Mean and largest squared distance of the rotated points (m, 3) to the target alone (the
    mirrored line from vertex ``origin`` on), with exact closest points; ``guess`` (m,) are
    vertices of the mirrored line near the points, used as seeds."""
    v, tangent, seg, seg_dir, seg_len2, curvature, step, search = lines
    last = v.shape[0] - 1
    total = 0.0
    largest = 0.0
    for i in range(points.shape[0]):
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        x0 = rotation[0, 0] * p0 + rotation[0, 1] * p1 + rotation[0, 2] * p2
        x1 = rotation[1, 0] * p0 + rotation[1, 1] * p1 + rotation[1, 2] * p2
        x2 = rotation[2, 0] * p0 + rotation[2, 1] * p1 + rotation[2, 2] * p2
        j = _nearest_vertex(v, search, origin, last, x0, x1, x2, max(guess[i], origin))
        d2 = _foot(v, tangent, seg, seg_dir, seg_len2, step, origin, last, x0, x1, x2, j, False)[3]
        total += d2
        largest = max(largest, d2)
    return total / points.shape[0], largest


@_jit
def _kabsch(src, dst):
    """Rotation (3, 3) minimising sum |R src_i - dst_i|^2 (no centring: about the origin)."""
    h = src.T @ dst
    u, _, vt = np.linalg.svd(h)
    d = -1.0 if np.linalg.det(u) * np.linalg.det(vt) < 0 else 1.0
    fix = np.eye(3)
    fix[2, 2] = d
    return vt.T @ fix @ u.T


@_jit
def align_batch(mirrored, origin, coarse, coarse_start, fine, fine_start):
    """Align many sources onto one target about their common start point (the origin).

    Parameters
    ----------
    mirrored : (2L-1, 3) mm, the target line and its reflection through the start point,
        joined at vertex ``origin`` = L-1 (``mirrored[origin:]`` is the target line).
    coarse, fine : (sum C_j, 3), (sum F_j, 3) mm, every source's coarse and fine points
        stacked; source j's are ``coarse[coarse_start[j]:coarse_start[j + 1]]``.
    coarse_start, fine_start : (J + 1,) int64 offsets.

    For every source: three closed-form starts (Kabsch on same-arc-length and
    proportional-arc-length correspondences, and the identity), each refined by Newton steps
    on the coarse points against the mirrored target and scored there against the target
    alone; the best refined on the fine points until the step is below OMEGA_TOLERANCE.

    Returns
    -------
    rotations : (J, 3, 3); rms_mm, max_mm : (J,) of the fine points against the target line.
    """
    lines = (mirrored,) + _line_arrays(mirrored)
    line = mirrored[origin:]
    s_line = arc_lengths(line)
    step_line = s_line[-1] / (line.shape[0] - 1)  # the mean step, as the guesses use it
    total_t = step_line * (line.shape[0] - 1)
    n_sources = coarse_start.shape[0] - 1
    rotations = np.empty((n_sources, 3, 3))
    rms = np.empty(n_sources)
    largest = np.empty(n_sources)
    scratch = np.empty((3, 3))
    for j in range(n_sources):
        c_pts = coarse[coarse_start[j]:coarse_start[j + 1]]
        f_pts = fine[fine_start[j]:fine_start[j + 1]]
        s_fine = arc_lengths(f_pts)
        s_coarse = arc_lengths(c_pts)
        total_s = max(s_fine[-1], 1e-12)
        same = _at_arc_lengths(line, s_line, np.minimum(np.maximum(s_fine, 0.0), total_t))
        prop = _at_arc_lengths(line, s_line, np.minimum(np.maximum(s_fine * (total_t / total_s), 0.0), total_t))
        starts = (_kabsch(f_pts, same), _kabsch(f_pts, prop), np.eye(3))
        coarse_guess = np.empty(c_pts.shape[0], dtype=np.int64)
        for i in range(c_pts.shape[0]):
            coarse_guess[i] = origin + int(np.rint(s_coarse[i] / step_line))
        best_score = np.inf
        best_rotation = np.eye(3)
        best_guess = coarse_guess.copy()
        for r0 in starts:
            # Each start refined on the coarse points and scored against the target alone
            # (against the merged target, a source laid along the reflected copy would score
            # as well).
            rotation = r0.copy()
            guess = coarse_guess.copy()
            _newton(c_pts, rotation, guess, _COARSE_ITERATIONS, lines, True, False, scratch)
            score, _ = _target_distances(c_pts, rotation, guess, lines, origin)
            if score < best_score:
                best_score, best_rotation, best_guess = score, rotation, guess
        # Seeds of the fine points: the coarse point at the nearest arc length, plus the
        # arc-length offset. The fine stage starts from the exact nearest vertices: far from the
        # target (D of 10 mm and more) the distance along an S-shaped rod can have more than one
        # local minimum, and a walk from a guess may end in the wrong one.
        fine_guess = np.empty(f_pts.shape[0], dtype=np.int64)
        k = 0
        for i in range(f_pts.shape[0]):
            while k + 1 < s_coarse.shape[0] and abs(s_coarse[k + 1] - s_fine[i]) <= abs(s_coarse[k] - s_fine[i]):
                k += 1
            fine_guess[i] = best_guess[k] + int(np.rint((s_fine[i] - s_coarse[k]) / step_line))
        rotation = best_rotation.copy()
        _newton(f_pts, rotation, fine_guess, _FINE_ITERATIONS, lines, False, True, scratch)
        mean_d2, max_d2 = _target_distances(f_pts, rotation, fine_guess, lines, origin)
        rotations[j] = rotation
        rms[j] = np.sqrt(mean_d2)
        largest[j] = np.sqrt(max_d2)
    return rotations, rms, largest


@_jit
def prepare(curve, target_step_mm, source_step_mm, coarse_step_mm):
    """A curve (N, 3) mm made ready for :func:`align_batch`: moved to its start point, resampled
    as a target line, its mirrored line (the line and its reflection through the start point),
    and as fine and coarse source points. Returns (line, mirrored, fine, coarse)."""
    rel = curve - curve[0]
    line = resample(rel, target_step_mm)
    n = line.shape[0]
    mirrored = np.empty((2 * n - 1, 3))
    for i in range(n - 1):
        mirrored[i] = -line[n - 1 - i]
    mirrored[n - 1:] = line
    return line, mirrored, resample(rel, source_step_mm), resample(rel, coarse_step_mm)
