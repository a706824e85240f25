"""Compiled hot loop of the standard-curve fit (numba): foot points of points on a B-spline.

Behind :func:`prebent_cad.bspline.project_to_curve`. The B-spline is evaluated here, point by
point, with its first two derivatives, so that Newton's method on each point runs without a
Python-level loop: the basis functions of degrees p, p - 1 and p - 2 of the point's span by
the Cox-de Boor recursion (Piegl & Tiller, *The NURBS Book*, algorithm A2.2, whose triangle
holds all three), against the control points and those of the first two derivative curves
(their differences, equation 3.8 there). A test checks the evaluation against scipy's
``BSpline``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _derivative_points(knots, cp, degree):
    """Control points (n - 1, 3) and (n - 2, 3) of S' and S'' on the same knot vector:
    Q_i = p (P_(i+1) - P_i) / (u_(i+p+1) - u_(i+1)), R_i likewise from Q with p - 1."""
    n, p = cp.shape[0], degree
    q = np.zeros((max(n - 1, 1), 3))
    r = np.zeros((max(n - 2, 1), 3))
    for i in range(n - 1):
        q[i] = p * (cp[i + 1] - cp[i]) / (knots[i + p + 1] - knots[i + 1])
    if p >= 2:
        for i in range(n - 2):
            r[i] = (p - 1) * (q[i + 1] - q[i]) / (knots[i + p + 1] - knots[i + 2])
    return q, r


@numba.njit(cache=True)
def _basis_triangle(knots, degree, n_ctrl, t, ndu, left, right):
    """The Cox-de Boor triangle of t's span into ndu (p+1, p+1) (left and right (p+1,) are
    scratch); returns the span. Column m of its upper triangle, ndu[j, m] for j = 0..m, holds
    the degree-m basis functions N_(span-m+j, m)(t)."""
    p = degree
    span = _span(knots, p, n_ctrl, t)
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
    return span


@numba.njit(cache=True)
def _evaluate_at(knots, cp, q, r, degree, t, out, ndu, left, right):
    """S(t), S'(t), S''(t) into out (3, 3). ndu (p+1, p+1), left and right (p+1,) are scratch."""
    p = degree
    span = _basis_triangle(knots, p, cp.shape[0], t, ndu, left, right)
    for c in range(3):
        s0 = 0.0
        for j in range(p + 1):
            s0 += ndu[j, p] * cp[span - p + j, c]
        s1 = 0.0
        for j in range(p):
            s1 += ndu[j, p - 1] * q[span - p + j, c]
        s2 = 0.0
        if p >= 2:
            for j in range(p - 1):
                s2 += ndu[j, p - 2] * r[span - p + j, c]
        out[0, c] = s0
        out[1, c] = s1
        out[2, c] = s2


@numba.njit(cache=True)
def evaluate(knots, cp, degree, t):
    """S, S', S'' at parameters t (K,): (3, K, 3) mm, mm per unit, mm per unit squared."""
    q, r = _derivative_points(knots, cp, degree)
    out = np.empty((3, len(t), 3))
    work = np.empty((3, 3))
    ndu = np.empty((degree + 1, degree + 1))
    left = np.empty(degree + 1)
    right = np.empty(degree + 1)
    for i in range(len(t)):
        _evaluate_at(knots, cp, q, r, degree, t[i], work, ndu, left, right)
        out[:, i, :] = work
    return out


@numba.njit(cache=True)
def foot_points(knots, cp, degree, points, t, t_lo, t_hi, max_steps, tolerance):
    """Newton's method on f(t) = (S(t) - q) . S'(t) for every point q (K, 3) mm, from t (K,),
    clipped to [t_lo, t_hi]; each point stops once its step is below ``tolerance`` or after
    ``max_steps``. Returns the parameters (K,) and the distances |S(t) - q| (K,) mm."""
    q, r = _derivative_points(knots, cp, degree)
    out_t = np.empty(len(t))
    dist = np.empty(len(t))
    work = np.empty((3, 3))
    ndu = np.empty((degree + 1, degree + 1))
    left = np.empty(degree + 1)
    right = np.empty(degree + 1)
    for i in range(len(t)):
        ti = min(max(t[i], t_lo), t_hi)
        for _ in range(max_steps):
            _evaluate_at(knots, cp, q, r, degree, ti, work, ndu, left, right)
            f = 0.0
            fp = 0.0
            for c in range(3):
                e = work[0, c] - points[i, c]
                f += e * work[1, c]
                fp += work[1, c] * work[1, c] + e * work[2, c]
            step = f / fp if fp > 1e-12 else 0.0
            t_new = min(max(ti - step, t_lo), t_hi)
            moved = abs(t_new - ti)
            ti = t_new
            if moved < tolerance:
                break
        _evaluate_at(knots, cp, q, r, degree, ti, work, ndu, left, right)
        d2 = 0.0
        for c in range(3):
            d2 += (work[0, c] - points[i, c]) ** 2
        out_t[i] = ti
        dist[i] = np.sqrt(d2)
    return out_t, dist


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
        span = _basis_triangle(knots, p, n_ctrl, t[k], ndu, left, right)
        for c in range(3):
            for d in range(3):
                m[c, d] = (1.0 if c == d else 0.0) - tangents[k, c] * tangents[k, d]
        for c in range(3):
            mq[c] = m[c, 0] * points[k, 0] + m[c, 1] * points[k, 1] + m[c, 2] * points[k, 2]
        for a in range(p + 1):
            i = span - p + a
            ba = ndu[a, p]
            for c in range(3):
                rhs[3 * i + c] += ba * mq[c]
            for b in range(p + 1):
                j = span - p + b
                bab = ba * ndu[b, p]
                for c in range(3):
                    for d in range(3):
                        normal[3 * i + c, 3 * j + d] += bab * m[c, d]
    return normal, rhs
