"""Compiled hot loops of the standard-curve fit (numba): foot points of points on a B-spline,
and the normal equations of the control-point step.

Behind :func:`prebent_cad.bspline.project_to_curve` and the fit's Gauss-Newton step. A curve
is turned once per call into its polynomial pieces in the power basis, one per knot span
(:func:`span_polynomials`), so that S, S' and S'' at a parameter cost a few multiply-adds
(Horner's rule, :func:`_piece`), and Newton's method on each point runs without a
Python-level loop. The basis functions come from the Cox-de Boor triangle (Piegl & Tiller,
*The NURBS Book*, algorithm A2.2). A test checks the evaluation against scipy's ``BSpline``.
"""

from __future__ import annotations

import numba
import numpy as np

#: Functions only other kernels call: no wrappers for calls from Python (they shorten the cold
#: compile); calling one from Python raises TypeError.
_inner = numba.njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)


@_inner
def _span(knots, degree, n_ctrl, t):
    """Index i in [degree, n_ctrl - 1] with knots[i] <= t < knots[i + 1] (the last span for
    t at or past its end, the first for t before it: the polynomial pieces extrapolate)."""
    lo, hi = degree, n_ctrl - 1
    if t >= knots[hi]:
        return hi
    if t <= knots[lo]:
        return lo
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if knots[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo


@_inner
def _basis_at_span(knots, degree, span, t, ndu, left, right):
    """The Cox-de Boor triangle of the polynomial piece of span ``span`` at t into ndu (p+1, p+1)
    (left and right (p+1,) are scratch). Column m of its upper triangle, ndu[j, m] for
    j = 0..m, holds the degree-m basis functions N_(span-m+j, m)(t)."""
    p = degree
    ndu[0, 0] = 1.0
    for j in range(1, p + 1):
        left[j] = t - knots[span + 1 - j]
        right[j] = knots[span + j] - t
        saved = 0.0
        for k in range(j):
            ndu[j, k] = right[k + 1] + left[j - k]
            temp = ndu[k, j - 1] / ndu[j, k]
            ndu[k, j] = saved + right[k + 1] * temp
            saved = left[j - k] * temp
        ndu[j, j] = saved


@numba.njit(cache=True)
def span_polynomials(knots, cp, degree):
    """The curve's polynomial piece on every span of its domain knots[p]..knots[n], in the
    power basis: coefficients (n - p, p + 1, 3) with S(t) = sum_k c[s, k] (t - knots[p + s])^k
    on span s (mm per unit^k). Each piece interpolates p + 1 equally spaced points of its span,
    evaluated by the Cox-de Boor triangle, in Newton's divided-difference form, expanded to
    powers; exact up to rounding. Zero-width spans get zeros (no parameter falls in them)."""
    p, n = degree, cp.shape[0]
    coef = np.zeros((n - p, p + 1, 3))
    ndu = np.empty((p + 1, p + 1))
    left = np.empty(p + 1)
    right = np.empty(p + 1)
    x = np.empty(p + 1)
    d = np.empty((p + 1, 3))
    for s in range(n - p):
        a, b = knots[p + s], knots[p + s + 1]
        if not b > a:
            continue
        for j in range(p + 1):
            x[j] = (b - a) * j / max(p, 1)
            _basis_at_span(knots, p, p + s, a + x[j], ndu, left, right)
            for c in range(3):
                v = 0.0
                for i in range(p + 1):
                    v += ndu[i, p] * cp[s + i, c]
                d[j, c] = v
        for level in range(1, p + 1):  # divided differences, in place
            for j in range(p, level - 1, -1):
                for c in range(3):
                    d[j, c] = (d[j, c] - d[j - 1, c]) / (x[j] - x[j - level])
        for c in range(3):  # Newton form to powers: P = d_p, then P = P (u - x_j) + d_j
            poly = np.zeros(p + 1)
            poly[0] = d[p, c]
            for j in range(p - 1, -1, -1):
                for k in range(p, 0, -1):
                    poly[k] = poly[k - 1] - x[j] * poly[k]
                poly[0] = d[j, c] - x[j] * poly[0]
            for k in range(p + 1):  # a loop: the slice assignment coef[s, :, c] = poly would compile
                coef[s, k, c] = poly[k]  # numba's shape-mismatch message (2 s of string code, cold)
    return coef


@_inner
def _piece(coef, s, u):
    """S, S' and S'' (nine floats: x, y, z of each) of span s's piece (:func:`span_polynomials`)
    at u = t - the span's first knot, by Horner's rule for a polynomial and its derivatives."""
    e0 = e1 = e2 = 0.0
    d0 = d1 = d2 = 0.0
    h0 = h1 = h2 = 0.0
    for k in range(coef.shape[1] - 1, -1, -1):
        h0 = h0 * u + 2.0 * d0
        h1 = h1 * u + 2.0 * d1
        h2 = h2 * u + 2.0 * d2
        d0 = d0 * u + e0
        d1 = d1 * u + e1
        d2 = d2 * u + e2
        e0 = e0 * u + coef[s, k, 0]
        e1 = e1 * u + coef[s, k, 1]
        e2 = e2 * u + coef[s, k, 2]
    return e0, e1, e2, d0, d1, d2, h0, h1, h2


def evaluate(knots, cp, degree, t):
    """S, S', S'' at parameters t (K,): (3, K, 3) mm, mm per unit, mm per unit squared (the
    pieces extrapolate outside the domain, as scipy's ``BSpline(extrapolate=True)``).

    Not compiled: numpy applies :func:`_piece`'s Horner steps to all K parameters at once,
    on the pieces of :func:`span_polynomials` (the same operations in the same order, so the
    same values to the bit), and a cold numba cache has one kernel fewer to compile; the
    spans are :func:`_span`'s (the last knot at or before t, clipped to [degree, n - 1])."""
    coef = span_polynomials(knots, cp, degree)
    span = np.clip(np.searchsorted(knots, t, side="right") - 1, degree, cp.shape[0] - 1)
    pieces = coef[span - degree]  # (K, p + 1, 3)
    u = (t - knots[span])[:, None]
    e = np.zeros((len(t), 3))
    d = np.zeros((len(t), 3))
    h = np.zeros((len(t), 3))
    for k in range(coef.shape[1] - 1, -1, -1):
        h = h * u + 2.0 * d
        d = d * u + e
        e = e * u + pieces[:, k]
    return np.stack([e, d, h])


@numba.njit(cache=True)
def foot_points(knots, cp, degree, points, t, fixed, t_lo, t_hi, max_steps, tolerance):
    """Newton's method on f(t) = (S(t) - q) . S'(t) for every point q (K, 3) mm, from t (K,),
    clipped to [t_lo, t_hi]; each point stops once its step is below ``tolerance`` or after
    ``max_steps``; points where ``fixed`` (K,) bool is set keep their t (anchored). Returns the parameters (K,), the distances |S(t) - q| (K,) mm and the unit
    tangents S'/|S'| (K, 3) there.

    S, S' and S'' come from the span's power-basis piece (:func:`span_polynomials`) by Horner's
    rule: a few multiply-adds per coordinate and derivative."""
    p = degree
    n = cp.shape[0]
    coef = span_polynomials(knots, cp, degree)
    out_t = np.empty(len(t))
    dist = np.empty(len(t))
    tangent = np.empty((len(t), 3))
    for i in range(len(t)):
        q0, q1, q2 = points[i, 0], points[i, 1], points[i, 2]
        ti = t[i] if fixed[i] else min(max(t[i], t_lo), t_hi)
        last = 0 if fixed[i] else max_steps  # the pass that only evaluates S at the final t
        for step_count in range(max_steps + 1):
            span = _span(knots, p, n, ti)
            e0, e1, e2, d0, d1, d2, h0, h1, h2 = _piece(coef, span - p, ti - knots[span])
            e0 -= q0
            e1 -= q1
            e2 -= q2
            if step_count == last:
                break
            f = e0 * d0 + e1 * d1 + e2 * d2
            fp = d0 * d0 + d1 * d1 + d2 * d2 + e0 * h0 + e1 * h1 + e2 * h2
            step = f / fp if fp > 1e-12 else 0.0
            t_new = min(max(ti - step, t_lo), t_hi)
            moved = abs(t_new - ti)
            ti = t_new
            if moved < tolerance:
                last = step_count + 1
        out_t[i] = ti
        dist[i] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        speed = max(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-300)
        tangent[i, 0] = d0 / speed
        tangent[i, 1] = d1 / speed
        tangent[i, 2] = d2 / speed
    return out_t, dist, tangent


@numba.njit(cache=True)
def normal_equations(knots, degree, n_ctrl, t, tangents, points):
    """Normal equations of the tangent-distance least squares over the control points.

    Each point q_k (K, 3) mm at parameter t_k (K,) contributes its residual S(t_k) - q_k
    projected normal to the unit tangent t_k (``tangents`` (K, 3); a zero row counts the whole
    residual): with b_k the k-th row of the design matrix and m_k = I - t t^T, the system
    (b_k kron I3)^T m_k (b_k kron I3) x = (b_k kron I3)^T m_k q_k over x = cp.ravel()
    (row-major, index 3 i + c). Only the p + 1 basis functions of t_k's span are nonzero, so
    the cost is (p + 1)^2 9 per point. Returns A^T A (3n, 3n) and A^T q (3n,).
    """
    p = degree
    normal = np.zeros((3 * n_ctrl, 3 * n_ctrl))
    rhs = np.zeros(3 * n_ctrl)
    ndu = np.empty((p + 1, p + 1))
    left = np.empty(p + 1)
    right = np.empty(p + 1)
    m = np.empty((3, 3))
    mq = np.empty(3)
    for k in range(t.shape[0]):
        span = _span(knots, p, n_ctrl, t[k])
        _basis_at_span(knots, p, span, t[k], ndu, left, right)
        for c in range(3):
            for d in range(3):
                m[c, d] = (1.0 if c == d else 0.0) - tangents[k, c] * tangents[k, d]
        for c in range(3):
            mq[c] = m[c, 0] * points[k, 0] + m[c, 1] * points[k, 1] + m[c, 2] * points[k, 2]
        # the (a, b) blocks with a <= b and their (c, d) entries with c <= d; mirrored below
        for a in range(p + 1):
            i = span - p + a
            ba = ndu[a, p]
            for c in range(3):
                rhs[3 * i + c] += ba * mq[c]
            for b in range(a, p + 1):
                j = span - p + b
                bab = ba * ndu[b, p]
                for c in range(3):
                    for d in range(c, 3):
                        normal[3 * i + c, 3 * j + d] += bab * m[c, d]
    for i in range(n_ctrl):  # fill the lower triangle of every diagonal block, then the blocks below
        for c in range(3):
            for d in range(c):
                normal[3 * i + c, 3 * i + d] = normal[3 * i + d, 3 * i + c]
        for j in range(i + 1, n_ctrl):
            for c in range(3):
                for d in range(c):
                    normal[3 * i + c, 3 * j + d] = normal[3 * i + d, 3 * j + c]
    for r in range(3 * n_ctrl):
        for col in range(r):
            normal[r, col] = normal[col, r]
    return normal, rhs
