"""The two selections (linkage, cover): which rods get which standard rod, and how sure we are.

Everything here works on the dissimilarity matrix (n, n) of D_rms mm and on fitted standard
curves, with rods named by their index 0..n-1 in the study. A rod is *within* a standard
curve when its start-anchored D_rms to it (the rod's I_e re-aligned onto the curve, as in
``dissimilarity.csv``) is at most the tolerance, and, when ``max_deviation_mm`` is given,
its largest point distance after that alignment is at most ``max_deviation_mm``.

* ``linkage``: the method's complete linkage cut at the tolerance (every pair of a cluster
  within it); one standard curve per cluster of at least ``min_group_size`` rods.
* ``cover``: the fewest standard curves that hold every rod within the tolerance of its own
  curve: an exact minimum set cover with the rods as candidate centres (:func:`set_cover`,
  ``scipy.optimize.milp``), one curve fitted per group, members beyond it pulled in by a
  weighted refit (:meth:`CurveFitter.fit`, Lawson-like), moved to another curve, or kept apart
  from their centre when the cover is solved again; then curves are dropped where the others
  can take their members (:func:`select_cover`).

Fitting is the slow part (seconds per group), so fits go through a :class:`CurveFitter` that
caches them by (members, weights): a leave-one-out rerun refits only the groups that change.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_array

from .clustering import cluster
from .registration import PreparedCurve, align_cut_to_length, prepare_curve
from .standard import StandardFit, fit_standard_curve

Method = Literal["linkage", "cover"]
METHODS: tuple[str, ...] = ("linkage", "cover")

#: Points sampled on a standard curve to make it a target polyline (resampled every 0.5 mm).
CURVE_SAMPLES = 2001
#: Rounds of the weighted refit of one group; weights are capped at ``_MAX_WEIGHT``.
LAWSON_ROUNDS = 3
_MAX_WEIGHT = 8.0
#: Rounds of "solve the cover, fit, repair" before the members still beyond are left uncovered.
_COVER_ROUNDS = 10
#: Slack mm of the cut to length by default: a rod of I_e length L meets a standard curve's
#: first L + CUT_SLACK_MM (the study's default ``landmark_tolerance_mm``).
CUT_SLACK_MM = 5.0


# ---------------------------------------------------------------------------------------
# D to a standard curve


def distances_to_curve(curve_points: np.ndarray, rods: Sequence[PreparedCurve], *,
                       slack_mm: float | None = CUT_SLACK_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start-anchored D of rods to one standard curve cut to each rod's length.

    Parameters
    ----------
    curve_points : (M, 3) mm, the standard curve sampled from its start point (any frame).
    rods : prepared I_e of the rods (:func:`prebent_cad.registration.prepare_curve`), the
        sources: each is moved so its start point lies on the curve's and rotated about it.
    slack_mm : a rod whose I_e is L mm long meets the curve's first L + slack_mm of arc length
        (the surgeon's cut; the study's ``landmark_tolerance_mm``), or the whole curve when it
        is shorter (:func:`prebent_cad.registration.align_cut_to_length`). None: the whole
        curve for every rod.

    Returns
    -------
    rms_mm : (J,) D_rms of each rod.
    max_mm : (J,) the largest point distance after the alignment.
    rotations : (J, 3, 3); x -> R (x - rod start) + curve start places the rod on the curve.
    """
    if not len(rods):
        return np.zeros(0), np.zeros(0), np.zeros((0, 3, 3))
    rotations, rms, largest = align_cut_to_length(curve_points, list(rods), slack_mm)
    return rms, largest, rotations


# ---------------------------------------------------------------------------------------
# Fitting with a cache


@dataclass(frozen=True)
class FittedGroup:
    """A group's standard curve and every rod's D to it."""

    members: tuple[int, ...]
    weights: tuple[float, ...]  #: fit weight of each member (1 = counted by its length)
    fit: StandardFit
    d_rms_mm: np.ndarray  #: (n,) D_rms of every rod of the study to this curve
    d_max_mm: np.ndarray  #: (n,) largest point distance of every rod after that alignment


@dataclass
class CurveFitter:
    """Fits standard curves of groups of a study's rods and measures D to them, with a cache.

    ``intervals`` are the rods' I_e (N_i, 3) mm; ``fit_options`` go to ``fit_function``
    (default :func:`prebent_cad.standard.fit_standard_curve`, called as
    ``fit_function(curves, weights=..., **fit_options)``; any function returning an object
    whose ``curve.sample(count)`` gives (count, 3) mm points from the start will do).
    ``fits`` counts the fits actually run.
    """

    intervals: Sequence[np.ndarray]
    tolerance_mm: float
    max_deviation_mm: float | None = None
    fit_options: dict = field(default_factory=dict)
    fit_function: Callable[..., StandardFit] = fit_standard_curve
    slack_mm: float | None = CUT_SLACK_MM  #: D to a curve cut to each rod's length (:func:`distances_to_curve`)
    fits: int = 0
    _prepared: list[PreparedCurve] = field(default_factory=list, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._prepared = [prepare_curve(c) for c in self.intervals]

    @property
    def prepared(self) -> list[PreparedCurve]:
        return self._prepared

    def within(self, group: FittedGroup, rods: Sequence[int]) -> np.ndarray:
        """(len(rods),) bool: each rod within the tolerance (and max deviation) of the group's curve."""
        rods = np.asarray(rods, dtype=int)
        ok = group.d_rms_mm[rods] <= self.tolerance_mm
        if self.max_deviation_mm is not None:
            ok &= group.d_max_mm[rods] <= self.max_deviation_mm
        return ok

    def fit_once(self, members: Sequence[int], weights: Sequence[float] | None = None) -> FittedGroup:
        """One least-squares fit of the members (weights default to 1), cached."""
        members = tuple(int(i) for i in members)
        weights = tuple(1.0 for _ in members) if weights is None else tuple(float(w) for w in weights)
        key = (members, weights)
        if key not in self._cache:
            fit = self.fit_function([self.intervals[i] for i in members], weights=weights, **self.fit_options)
            rms, largest, _ = distances_to_curve(fit.curve.sample(CURVE_SAMPLES), self._prepared,
                                                 slack_mm=self.slack_mm)
            self._cache[key] = FittedGroup(members, weights, fit, rms, largest)
            self.fits += 1
        return self._cache[key]

    def copy(self) -> "CurveFitter":
        """A copy with its own cache (the fits in it are shared: they are not changed)."""
        import copy

        other = copy.copy(self)
        other._cache = dict(self._cache)
        return other

    def cached_keys(self) -> list:
        return list(self._cache)

    def fits_since(self, known: set) -> dict:
        """The cache entries whose keys are not in ``known`` (fits made since)."""
        return {k: v for k, v in self._cache.items() if k not in known}

    def add_fits(self, fits: dict) -> None:
        """Cache entries made elsewhere (another process's copy of this fitter), counted as fits."""
        for key, group in fits.items():
            if key not in self._cache:
                self._cache[key] = group
                self.fits += 1

    def fit(self, members: Sequence[int], *, weighted: bool = True) -> FittedGroup:
        """The group's curve; members beyond the tolerance pulled in by a weighted refit.

        As in Lawson's iteration towards a minimax fit, the weight of each member beyond the
        tolerance is multiplied by 2 D / tolerance (capped at 8) and the curve refitted, for
        at most ``LAWSON_ROUNDS`` rounds; the fit with the fewest members beyond (then the
        smallest worst D) is kept. ``weighted=False``: the plain fit only (linkage).
        """
        members = tuple(sorted(int(i) for i in members))
        best = group = self.fit_once(members)
        if not weighted:
            return group
        weights = np.ones(len(members))
        for _ in range(LAWSON_ROUNDS):
            beyond = ~self.within(group, members)
            if not beyond.any():
                break
            d = group.d_rms_mm[list(members)]
            weights[beyond] *= np.maximum(2.0 * d[beyond] / self.tolerance_mm, 1.5)
            weights = np.minimum(weights, _MAX_WEIGHT)
            group = self.fit_once(members, np.round(weights, 3))
            if _badness(self, group) < _badness(self, best):
                best = group
        return best


def _badness(fitter: CurveFitter, group: FittedGroup) -> tuple[int, float]:
    m = list(group.members)
    return int(np.sum(~fitter.within(group, m))), float(np.max(group.d_rms_mm[m]))


# ---------------------------------------------------------------------------------------
# Set cover and lower bound


@dataclass(frozen=True)
class Cover:
    """An exact minimum set cover with rods as centres."""

    centres: tuple[int, ...]  #: chosen centre rods, ascending
    assignment: dict[int, int]  #: rod -> its centre (centres map to themselves)
    unassigned: tuple[int, ...]  #: rods in no group of at least ``min_group_size`` within the tolerance
    total_d_mm: float  #: sum of the members' D to their centres (the tie-break)


def set_cover(matrix: np.ndarray, tolerance_mm: float, *, min_group_size: int = 1,
              rods: Sequence[int] | None = None, forbidden: set[tuple[int, int]] | frozenset = frozenset(),
              tie_break: bool = True) -> Cover:
    """Exact minimum set cover of rods by rods, on the dissimilarity matrix.

    Parameters
    ----------
    matrix : (n, n) D_rms mm, symmetric.
    tolerance_mm : a rod may belong to a centre's group when their D is at most this.
    min_group_size : a group (its centre included) holds at least this many rods; rods that
        can be in no such group stay unassigned and cost nothing.
    rods : the rods to cover (default all); the others are ignored.
    forbidden : (rod, centre) pairs that may not be assigned.
    tie_break : among the covers with the fewest centres, take the one with the smallest sum
        of the members' D to their centres (each rod then belongs to its nearest chosen centre
        unless a group's minimum size needs it elsewhere).

    Solved with ``scipy.optimize.milp`` (HiGHS) in two stages: first the most rods covered,
    then the fewest centres (one objective, weighted lexicographically), then the smallest
    sum of D at that optimum. The plain covering problem is tried first (:func:`_plain_cover`):
    it has one variable per rod instead of one per pair within the tolerance (tens of
    thousands on a few hundred rods), and when its cover can be assigned into groups of the
    minimum size it is also optimal here; with the tie-break, it is taken when its sum of D
    meets a lower bound (:func:`_least_total`), as for identical rods.
    """
    rods = list(range(len(matrix))) if rods is None else sorted(int(i) for i in rods)
    r = len(rods)
    if r == 0:
        return Cover((), {}, (), 0.0)
    # Any minimum size above the rods is the same problem (no group); HiGHS refuses the
    # coefficient of a huge one ("Model error" at study.min_cluster_size = 2**63 - 1).
    min_group_size = min(min_group_size, r + 1)
    sub = np.asarray(matrix, dtype=float)[np.ix_(rods, rods)]
    if not forbidden:
        plain = _plain_cover(sub, tolerance_mm, min_group_size)
        if plain is not None and (not tie_break or _least_total(sub, tolerance_mm, min_group_size, plain)):
            centres, assignment, unassigned, total = plain
            return Cover(tuple(rods[b] for b in centres), {rods[a]: rods[b] for a, b in assignment.items()},
                         tuple(rods[a] for a in unassigned), total)
    pairs = [(a, b) for a in range(r) for b in range(r)
             if a != b and sub[a, b] <= tolerance_mm and (rods[a], rods[b]) not in forbidden]
    # variables: x_b (centre) r, u_a (unassigned) r, y_ab (a in b's group) len(pairs)
    nv = 2 * r + len(pairs)
    rows, cols, vals, lo, hi = [], [], [], [], []

    def constraint(entries: list[tuple[int, float]], low: float, high: float) -> None:
        k = len(lo)
        for col, val in entries:
            rows.append(k), cols.append(col), vals.append(val)
        lo.append(low), hi.append(high)

    member_of: dict[int, list[tuple[int, float]]] = {a: [(a, 1.0), (r + a, 1.0)] for a in range(r)}
    group_of: dict[int, list[tuple[int, float]]] = {b: [(b, -(min_group_size - 1.0))] for b in range(r)}
    for p, (a, b) in enumerate(pairs):
        member_of[a].append((2 * r + p, 1.0))
        group_of[b].append((2 * r + p, 1.0))
        constraint([(2 * r + p, 1.0), (b, -1.0)], -np.inf, 0.0)  # y_ab <= x_b
    for a in range(r):
        constraint(member_of[a], 1.0, 1.0)  # a is a centre, a member, or unassigned
        if min_group_size > 1:
            constraint(group_of[a], 0.0, np.inf)  # sum_a y_ab >= (m - 1) x_b
    a_matrix = coo_array((vals, (rows, cols)), shape=(len(lo), nv)).tocsr()
    base = LinearConstraint(a_matrix, lo, hi)
    primary = np.zeros(nv)
    primary[:r] = 1.0
    primary[r:2 * r] = r + 1.0
    integrality = np.ones(nv)
    bounds = Bounds(np.zeros(nv), np.ones(nv))
    res = milp(primary, constraints=[base], integrality=integrality, bounds=bounds)
    if not res.success:
        raise RuntimeError(f"set cover: {res.message}")
    x = res.x
    if tie_break and pairs:
        best = float(np.rint(primary @ x))
        secondary = np.zeros(nv)
        secondary[2 * r:] = [sub[a, b] for a, b in pairs]
        res2 = milp(secondary, constraints=[base, LinearConstraint(primary[None, :], -np.inf, best + 0.5)],
                    integrality=integrality, bounds=bounds)
        if res2.success:
            x = res2.x
    on = x > 0.5
    centres = tuple(rods[b] for b in range(r) if on[b])
    assignment = {rods[b]: rods[b] for b in range(r) if on[b]}
    total = 0.0
    for p, (a, b) in enumerate(pairs):
        if on[2 * r + p]:
            assignment[rods[a]] = rods[b]
            total += sub[a, b]
    unassigned = tuple(rods[a] for a in range(r) if on[r + a])
    return Cover(centres, assignment, unassigned, float(total))


def _least_total(sub: np.ndarray, tolerance_mm: float, min_group_size: int, plain) -> bool:
    """Whether a cover of :func:`_plain_cover` has the least sum of D of all covers with as many
    centres: each of the n - k members (n rods covered, k centres) is at least its nearest
    possible centre's D from its own, so the n - k smallest of those bound the sum from below.
    Identical rods (D = 0: re-scans, rods bent on one template) meet the bound at once, where
    the tie-break's MILP, with a variable per pair within the tolerance, all of them tied,
    took minutes on a few hundred rods."""
    centres, assignment, _, total = plain
    within = sub <= tolerance_mm
    np.fill_diagonal(within, False)
    heads = (within.sum(axis=0) + 1) >= min_group_size
    nearest = np.where(within & heads[None, :], sub, np.inf).min(axis=1)
    members = len(assignment) - len(centres)
    bound = float(np.sort(nearest[sorted(assignment)])[:members].sum()) if members else 0.0
    return total <= bound + 1e-9


def _plain_cover(sub: np.ndarray, tolerance_mm: float, min_group_size: int):
    """The set cover of :func:`set_cover` without its assignment variables, or None.

    Rod a may join centre b when D(a, b) <= tolerance; a centre whose ball holds fewer than
    ``min_group_size`` rods can never head a group, and rods in no other ball stay
    unassigned. The fewest centres covering all the other rods (``milp``, one variable per
    rod) are a lower bound for :func:`set_cover`, which must cover those rods too. Each rod
    then joins its nearest chosen centre; if every group reaches the minimum size this is a
    cover of set_cover's problem with that many centres, hence optimal there: returned as
    (centres, assignment, unassigned, total D), indices into ``sub``. Else None.
    """
    r = len(sub)
    within = sub <= tolerance_mm
    np.fill_diagonal(within, True)
    heads = within.sum(axis=0) >= min_group_size  # within[a, b]: a in b's ball
    coverable = within[:, heads].any(axis=1)
    cols = np.flatnonzero(heads)
    if len(cols) == 0:
        return (), {}, tuple(range(r)), 0.0
    rows = np.flatnonzero(coverable)
    a_matrix = coo_array(within[np.ix_(rows, cols)].astype(float)).tocsr()
    res = milp(np.ones(len(cols)), constraints=[LinearConstraint(a_matrix, 1.0, np.inf)],
               integrality=np.ones(len(cols)), bounds=Bounds(0, 1))
    if not res.success:
        return None
    centres = [int(cols[k]) for k in range(len(cols)) if res.x[k] > 0.5]
    assignment = {b: b for b in centres}
    total = 0.0
    for a in rows:
        if a in assignment:
            continue
        options = [b for b in centres if within[a, b]]
        b = min(options, key=lambda c: (sub[a, c], c))
        assignment[int(a)] = b
        total += float(sub[a, b])
    sizes = {b: 0 for b in centres}
    for b in assignment.values():
        sizes[b] += 1
    if min(sizes.values()) < min_group_size:
        return None
    return tuple(centres), assignment, tuple(int(a) for a in np.flatnonzero(~coverable)), total


def lower_bound(matrix: np.ndarray, tolerance_mm: float, rods: Sequence[int] | None = None) -> int:
    """The most rods that are pairwise more than 2 x tolerance apart (exact, ``milp``).

    If D were a metric, no standard curve could be within the tolerance of two such rods
    (triangle inequality), so covering them needs at least this many standard curves. D is
    start-anchored ICP and is only nearly a metric, so this is a bound in practice, not a proof.
    """
    rods = list(range(len(matrix))) if rods is None else sorted(int(i) for i in rods)
    if len(rods) == 0:
        return 0
    sub = np.asarray(matrix, dtype=float)[np.ix_(rods, rods)]
    # Copies of a rod (equal rows: identical rods) are within 2 x tolerance of each other and
    # of the same rods: at most one of them counts, any one. One of each keeps the problem small
    # (with 400 identical rods it had 79,800 tied constraints, slow to branch on).
    _, first = np.unique(sub, axis=0, return_index=True)
    first = np.sort(first)
    sub = sub[np.ix_(first, first)]
    r = len(sub)
    a_idx, b_idx = np.nonzero(np.triu(sub <= 2.0 * tolerance_mm, k=1))
    constraints = []
    if len(a_idx):
        k = np.arange(len(a_idx))
        a_matrix = coo_array((np.ones(2 * len(k)), (np.concatenate([k, k]), np.concatenate([a_idx, b_idx]))),
                             shape=(len(k), r)).tocsr()
        constraints.append(LinearConstraint(a_matrix, -np.inf, 1.0))
    res = milp(-np.ones(r), constraints=constraints, integrality=np.ones(r), bounds=Bounds(0, 1))
    if not res.success:
        raise RuntimeError(f"lower bound: {res.message}")
    return int(np.rint(-res.fun))


def cover_vs_tolerance(matrix: np.ndarray, tolerances_mm: Sequence[float], min_group_size: int = 1
                       ) -> list[tuple[float, int, int]]:
    """(tolerance_mm, cover count with rods as centres, lower bound) per tolerance.

    The count uses the member rods as centres, so it is an upper bound on what fitted curves
    need (they sit nearer their members than any member does); the lower bound is over the
    rods the cover assigns.
    """
    out = []
    for tol in tolerances_mm:
        c = set_cover(matrix, float(tol), min_group_size=min_group_size, tie_break=False)
        covered = sorted(c.assignment)
        out.append((float(tol), len(c.centres), lower_bound(matrix, float(tol), covered)))
    return out


# ---------------------------------------------------------------------------------------
# The selections


@dataclass(frozen=True)
class Selection:
    """Which rods get which standard curve."""

    method: str
    groups: tuple[FittedGroup, ...]  #: the standard curves, by descending size, ties by first member
    outliers: tuple[int, ...]  #: rods in groups below the minimum size: no standard curve of their own
    rods: tuple[int, ...]  #: the rods selected on (all of the study, or all but one)

    def nearest(self, rod: int) -> tuple[int | None, float]:
        """Index of the standard curve nearest to a rod by D_rms, and that D (None, inf if none)."""
        if not self.groups:
            return None, float("inf")
        d = [g.d_rms_mm[rod] for g in self.groups]
        k = int(np.argmin(d))
        return k, float(d[k])

    def uncovered(self, tolerance_mm: float) -> tuple[int, ...]:
        """Rods of the selection with no standard curve within the tolerance (by D_rms)."""
        return tuple(i for i in self.rods if self.nearest(i)[1] > tolerance_mm)


def _ordered(groups: Sequence[FittedGroup], ids: Sequence[str]) -> tuple[FittedGroup, ...]:
    return tuple(sorted(groups, key=lambda g: (-len(g.members), min(ids[i] for i in g.members))))


def select_linkage(matrix: np.ndarray, fitter: CurveFitter, ids: Sequence[str], *, min_group_size: int = 2,
                   rods: Sequence[int] | None = None) -> Selection:
    """Complete linkage on the rods given (default all), one plain fit per cluster of at least
    ``min_group_size`` rods; smaller clusters are outliers."""
    rods = list(range(len(matrix))) if rods is None else sorted(int(i) for i in rods)
    sub = np.asarray(matrix)[np.ix_(rods, rods)]
    if len(rods) >= 2:
        c = cluster(sub, fitter.tolerance_mm, [ids[i] for i in rods])
        clusters = [[rods[i] for i in c.members(k)] for k in range(1, c.count + 1)]
    else:  # linkage needs two rods (a leave-one-out of a two-rod study)
        clusters = [rods] if rods else []
    groups, outliers = [], []
    for members in clusters:
        if len(members) >= min_group_size:
            groups.append(fitter.fit(members, weighted=False))
        else:
            outliers.extend(members)
    return Selection("linkage", _ordered(groups, ids), tuple(sorted(outliers)), tuple(rods))


def select_cover(matrix: np.ndarray, fitter: CurveFitter, ids: Sequence[str], *, min_group_size: int = 2,
                 rods: Sequence[int] | None = None, progress: Callable[[], None] | None = None) -> Selection:
    """The fewest standard curves holding every rod within the tolerance of its own curve.

    1. :func:`set_cover` with the rods as centres; rods that fit in no group of
       ``min_group_size`` are outliers.
    2. One curve fitted per group (:meth:`CurveFitter.fit`: members beyond the tolerance are
       pulled in by a weighted refit). A member still beyond is moved to another curve within
       the tolerance (both groups refitted, kept only if all their members stay within); one
       that cannot move is kept apart: in the next cover it may only be a centre itself (and
       when it was one already, it may hold no other rod), and the cover is solved again.
    3. Each curve in turn (smallest group first) is dropped if the other curves take all its
       members within the tolerance after refitting.

    Members that no round placed within the tolerance are taken out of their group (which is
    refitted without them) and become outliers; :meth:`Selection.uncovered` then says whether
    another curve happens to be within the tolerance of them.
    """
    rods = list(range(len(matrix))) if rods is None else sorted(int(i) for i in rods)
    forbidden: set[tuple[int, int]] = set()
    groups: list[FittedGroup] = []
    outliers: tuple[int, ...] = ()
    for _ in range(_COVER_ROUNDS):
        cover = set_cover(matrix, fitter.tolerance_mm, min_group_size=min_group_size, rods=rods,
                          forbidden=forbidden)
        outliers = cover.unassigned
        groups = [fitter.fit([i for i, c in cover.assignment.items() if c == centre]) for centre in cover.centres]
        groups, stuck = _repair(groups, fitter, min_group_size)
        if progress:
            progress()
        if not stuck:
            break
        for i in stuck:
            forbidden |= {(i, c) for c in rods if c != i}
            if cover.assignment[i] == i:
                forbidden |= {(c, i) for c in rods if c != i}
    groups, dropped = _strip(groups, fitter, min_group_size)
    groups = _drop_curves(groups, fitter, min_group_size)
    return Selection("cover", _ordered(groups, ids), tuple(sorted(set(outliers) | set(dropped))), tuple(rods))


def _strip(groups: list[FittedGroup], fitter: CurveFitter, min_group_size: int
           ) -> tuple[list[FittedGroup], list[int]]:
    """Take members beyond their curve out of their group and refit it, until none is beyond;
    the rods taken out (a group left below the minimum size is taken out whole)."""
    out, dropped = [], []
    for g in groups:
        while True:
            beyond = _beyond(fitter, g)
            if not beyond:
                out.append(g)
                break
            rest = [i for i in g.members if i not in beyond]
            dropped += beyond
            if len(rest) < max(min_group_size, 1):
                dropped += rest
                break
            g = fitter.fit(rest)
    return out, dropped


def _beyond(fitter: CurveFitter, group: FittedGroup) -> list[int]:
    m = list(group.members)
    return [i for i, ok in zip(m, fitter.within(group, m)) if not ok]


def _regroup(groups: list[FittedGroup], fitter: CurveFitter, changes: dict[int, list[int]],
             min_group_size: int) -> list[FittedGroup] | None:
    """Groups with new member lists (index -> members; empty: dropped), refitted; None unless
    every member of every changed group is within the tolerance."""
    out = []
    for k, g in enumerate(groups):
        if k not in changes:
            out.append(g)
            continue
        members = changes[k]
        if not members:
            continue
        if len(members) < min_group_size:
            return None
        new = fitter.fit(members)
        if _beyond(fitter, new):
            return None
        out.append(new)
    return out


def _repair(groups: list[FittedGroup], fitter: CurveFitter, min_group_size: int
            ) -> tuple[list[FittedGroup], list[int]]:
    """Move members beyond their curve to another curve within the tolerance; the rods that
    could not be moved."""
    stuck = []
    for k in range(len(groups)):
        for rod in _beyond(fitter, groups[k]):
            if rod not in groups[k].members:
                continue
            d = [(g.d_rms_mm[rod], j) for j, g in enumerate(groups) if j != k and fitter.within(g, [rod])[0]]
            moved = None
            for _, j in sorted(d):
                moved = _regroup(groups, fitter, {k: [i for i in groups[k].members if i != rod],
                                                  j: sorted(groups[j].members + (rod,))}, min_group_size)
                if moved is not None:
                    break
            if moved is None:
                stuck.append(rod)
            else:
                groups = moved
    stuck = [rod for rod in stuck if any(rod in g.members and rod in _beyond(fitter, g) for g in groups)]
    return groups, stuck


def _drop_curves(groups: list[FittedGroup], fitter: CurveFitter, min_group_size: int) -> list[FittedGroup]:
    """Try to do with fewer: drop a curve, its members to the nearest other curve within the
    tolerance, refit; keep the change only if every member is still within it."""
    k = 0
    order = sorted(range(len(groups)), key=lambda j: (len(groups[j].members), groups[j].members))
    groups = [groups[j] for j in order]
    while k < len(groups) and len(groups) > 1:
        if _beyond(fitter, groups[k]):
            k += 1
            continue
        changes: dict[int, list[int]] = {k: []}
        for rod in groups[k].members:
            near = [(g.d_rms_mm[rod], j) for j, g in enumerate(groups) if j != k and fitter.within(g, [rod])[0]]
            if not near:
                changes = {}
                break
            j = min(near)[1]
            changes.setdefault(j, list(groups[j].members)).append(rod)
        new = _regroup(groups, fitter, {j: sorted(m) for j, m in changes.items()}, min_group_size) if changes else None
        if new is None:
            k += 1
        else:
            groups = new  # the dropped group's place is taken by the next one
    return groups


def select(method: str, matrix: np.ndarray, fitter: CurveFitter, ids: Sequence[str], *,
           min_group_size: int = 2, rods: Sequence[int] | None = None) -> Selection:
    """``select_linkage`` or ``select_cover`` by name."""
    if method == "linkage":
        return select_linkage(matrix, fitter, ids, min_group_size=min_group_size, rods=rods)
    if method == "cover":
        return select_cover(matrix, fitter, ids, min_group_size=min_group_size, rods=rods)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


# ---------------------------------------------------------------------------------------
# Leave-one-out


#: Up to this many rods each rod is held out on its own (leave-one-out: one selection per rod);
#: above, the rods are held out in CROSS_VALIDATION_FOLDS folds (one selection per fold).
LEAVE_ONE_OUT_MAX_RODS = 60
CROSS_VALIDATION_FOLDS = 10


def holdout_folds(ids: Sequence[str], patients: Sequence[str] | None = None,
                  max_rods: int = LEAVE_ONE_OUT_MAX_RODS, folds: int = CROSS_VALIDATION_FOLDS) -> list[list[int]]:
    """The groups of rods held out together: every rod alone for up to ``max_rods`` rods (in
    index order), else ``folds`` folds that keep each patient's rods together (a new patient
    brings both rods; both of a patient tend to be bent alike, so holding out one would let the
    other vouch for it). Patients, sorted by name, are dealt to the folds in turn."""
    n = len(ids)
    if n <= max_rods:
        return [[i] for i in range(n)]
    patients = list(ids) if patients is None else list(patients)
    names = sorted(set(patients))
    fold_of = {name: k % folds for k, name in enumerate(names)}
    out = [[i for i in range(n) if fold_of[patients[i]] == k] for k in range(min(folds, len(names)))]
    return [f for f in out if f]


@dataclass(frozen=True)
class LeaveOneOut:
    """For each rod: select and fit on the rods not held out with it, D from the rod to the
    nearest standard curve (each rod alone: leave-one-out; else patient-grouped folds)."""

    method: str
    d_rms_mm: np.ndarray  #: (n,) D to the nearest standard curve of the selection without the rod
    standard_rod: tuple[int | None, ...]  #: index (in that selection's order) of that curve
    covered: np.ndarray  #: (n,) bool, D <= tolerance
    folds: int = 0  #: how many selections held rods out (n for leave-one-out)

    @property
    def scheme(self) -> str:
        n = len(self.covered)
        return "leave-one-out" if self.folds == n else f"{self.folds}-fold by patient"

    @property
    def fraction_covered(self) -> float:
        return float(np.mean(self.covered)) if len(self.covered) else 0.0

    def wilson_interval(self, confidence: float = 0.95) -> tuple[float, float]:
        """The Wilson score interval of the fraction covered (``scipy.stats.binomtest``)."""
        from scipy.stats import binomtest  # imported here: 0.3 s that every start would pay

        ci = binomtest(int(np.sum(self.covered)), len(self.covered)).proportion_ci(confidence, method="wilson")
        return float(ci.low), float(ci.high)


def leave_one_out(method: str, matrix: np.ndarray, fitter: CurveFitter, ids: Sequence[str], *,
                  min_group_size: int = 2, progress: Callable[[int], None] | None = None,
                  jobs: int | None = None, folds: Sequence[Sequence[int]] | None = None) -> LeaveOneOut:
    """Leave-one-out coverage of a selection method (or coverage over held-out folds).

    For every rod i the selection runs on the other n - 1 rods (the dissimilarity matrix
    without row and column i; fits of unchanged groups come from the fitter's cache, which is
    exact: the same members and weights give the same curve), and D from rod i to each
    resulting standard curve is measured; i is covered when the nearest is within the tolerance.
    ``folds`` (default: each rod alone; see :func:`holdout_folds`) hold several rods out of
    one selection together, each measured against it.

    ``jobs`` (joblib processes, None or 1: this process; -1: all cores) share the folds out in
    contiguous runs; each process starts from a copy of the fitter's cache, and the results
    do not depend on the number of processes.
    """
    n = len(matrix)
    folds = [[i] for i in range(n)] if folds is None else [list(f) for f in folds]
    d = np.full(n, np.inf)
    chosen: list[int | None] = [None] * n
    for run, results, fits in _left_out_runs(method, matrix, fitter, ids, min_group_size, folds, jobs):
        fitter.add_fits(fits)
        for fold, fold_results in zip(run, results):
            for i, (k, d_i) in zip(fold, fold_results):
                chosen[i], d[i] = k, d_i
        if progress:
            progress(sum(len(f) for f in run))
    return LeaveOneOut(method, d, tuple(chosen), d <= fitter.tolerance_mm, len(folds))


def _left_out_runs(method, matrix, fitter, ids, min_group_size, folds, jobs):
    """(folds, per fold [(nearest curve, D) per rod], the fits made) for runs of folds, in
    order, run by ``jobs`` processes."""
    workers = 1 if not jobs or jobs == 1 or len(folds) < 4 else min(jobs if jobs > 0 else (os.cpu_count() or 1),
                                                                   len(folds))
    if workers == 1:
        for fold in folds:
            yield ([fold], *_left_out(method, matrix, fitter, ids, min_group_size, [fold]))
        return
    from joblib import Parallel, delayed

    runs = [[folds[k] for k in r] for r in np.array_split(np.arange(len(folds)), 2 * workers) if len(r)]
    snapshot = fitter.copy()  # what the processes get: the caller's cache grows meanwhile
    parallel = Parallel(n_jobs=workers, return_as="generator")
    for run, (results, fits) in zip(runs, parallel(delayed(_left_out)(method, matrix, snapshot, ids, min_group_size, r)
                                                  for r in runs)):
        yield run, results, fits


def _left_out(method, matrix, fitter, ids, min_group_size, folds):
    """For each fold: the selection on the other rods, and for each rod of the fold its nearest
    curve and D; and the fits this made (the cache entries that were not there before)."""
    n = len(matrix)
    known = set(fitter.cached_keys())
    out = []
    for fold in folds:
        held = set(fold)
        others = [j for j in range(n) if j not in held]
        sel = select(method, matrix, fitter, ids, min_group_size=min_group_size, rods=others)
        out.append([sel.nearest(i) for i in fold])
    return out, fitter.fits_since(known)


# ---------------------------------------------------------------------------------------
# The stage as the pipeline runs it


def with_select(study, method: str | None = None, leave_one_out: bool | None = None):
    """The study with its [select] method and leave-one-out overridden (``--method``)."""
    from dataclasses import replace

    from .errors import StudyError

    if method is not None and method not in METHODS:
        raise StudyError(study.path, "--method", f"must be 'linkage' or 'cover', got {method!r}")
    settings = study.select
    if method is not None:
        settings = replace(settings, method=method)
    if leave_one_out is not None:
        settings = replace(settings, leave_one_out=bool(leave_one_out))
    return replace(study, select=settings)


def tolerance_grid(tolerance_mm: float) -> np.ndarray:
    """Tolerances at which the cover count and lower bound are given: 0.5 mm steps to 2 x tolerance."""
    return np.arange(1, int(np.floor(4.0 * tolerance_mm)) + 1) * 0.5


@dataclass
class SelectionRun:
    """Both selections of a study, the exported one, and their leave-one-out coverage."""

    study: object
    matrix: np.ndarray
    ids: list[str]
    fitter: CurveFitter
    selections: dict[str, Selection]
    loo: dict[str, LeaveOneOut] = field(default_factory=dict)

    @property
    def method(self) -> str:
        return self.study.select.method

    @property
    def exported(self) -> Selection:
        return self.selections[self.method]

    @property
    def clusters(self):
        """The exported grouping as a Clustering: groups 1..k, then each other rod on its own
        (linkage: its clusters as the dendrogram cuts them)."""
        from .clustering import Clustering

        c = cluster(self.matrix, self.study.tolerance_mm, self.ids)
        if self.method == "linkage":
            return c
        labels = np.zeros(len(self.ids), dtype=int)
        for k, g in enumerate(self.exported.groups, start=1):
            labels[list(g.members)] = k
        rest = sorted((i for i in range(len(self.ids)) if labels[i] == 0), key=lambda i: self.ids[i])
        for k, i in enumerate(rest, start=len(self.exported.groups) + 1):
            labels[i] = k
        return Clustering(labels, c.linkage, c.tolerance_mm)

    @property
    def fits(self) -> dict[int, tuple[str, StandardFit]]:
        return {k: (f"S{k}", g.fit) for k, g in enumerate(self.exported.groups, start=1)}

    @property
    def d_rms_mm(self) -> dict[str, dict[str, float]]:
        """Per exported standard rod, each member's D_rms to it."""
        return {f"S{k}": {self.ids[i]: float(g.d_rms_mm[i]) for i in g.members}
                for k, g in enumerate(self.exported.groups, start=1)}

    @property
    def d_max_mm(self) -> dict[str, dict[str, float]]:
        """Per exported standard rod, each member's largest point distance after that alignment."""
        return {f"S{k}": {self.ids[i]: float(g.d_max_mm[i]) for i in g.members}
                for k, g in enumerate(self.exported.groups, start=1)}

    def leave_one_out(self, progress=None, jobs: int | None = None) -> None:
        """Leave-one-out (above LEAVE_ONE_OUT_MAX_RODS rods: patient-grouped folds) for both
        methods (progress: the pipeline's Progress; jobs: processes)."""
        n = len(self.ids)
        patients = {r.id: r.patient for r in getattr(self.study, "rods", ())}
        folds = holdout_folds(self.ids, [patients.get(i, i) for i in self.ids])
        if progress:
            progress.start("leave-one-out" if len(folds) == n else "held-out folds", len(METHODS) * n)
        for method in METHODS:
            self.loo[method] = leave_one_out(method, self.matrix, self.fitter, self.ids,
                                             min_group_size=self.study.min_cluster_size,
                                             progress=progress.advance if progress else None, jobs=jobs,
                                             folds=folds)
        if progress:
            progress.end()

    def summary(self) -> dict:
        """summary.json's ``selection``, ``cover_vs_tolerance`` and ``leave_one_out``."""
        tol = self.study.tolerance_mm
        r = lambda v: float(f"{v:.6f}")  # noqa: E731
        ex = self.exported
        covered = [i for i in ex.rods if i not in ex.uncovered(tol)]
        out = {
            "selection": {
                "method": self.method,
                "tolerance_mm": r(tol),
                "max_deviation_mm": self.fitter.max_deviation_mm,
                "standard_rods": len(ex.groups),
                "lower_bound": lower_bound(self.matrix, tol, covered),
                "lower_bound_note": "rods pairwise more than 2 x tolerance apart, among the rods covered; "
                                    "D is nearly, not exactly, a metric",
                "linkage_standard_rods": len(self.selections["linkage"].groups),
                "cover_standard_rods": len(self.selections["cover"].groups),
                "outliers": [self.ids[i] for i in ex.outliers],
                "uncovered": [self.ids[i] for i in ex.uncovered(tol)],
                "methods": {
                    m: {"standard_rods": len(s.groups), "outliers": [self.ids[i] for i in s.outliers],
                        "uncovered": [self.ids[i] for i in s.uncovered(tol)],
                        "groups": [[self.ids[i] for i in g.members] for g in s.groups],
                        "weights": [[r(w) for w in g.weights] for g in s.groups],
                        "members_d_rms_mm": {self.ids[i]: r(g.d_rms_mm[i]) for g in s.groups for i in g.members}}
                    for m, s in self.selections.items()
                },
            },
            "cover_vs_tolerance": [
                {"tolerance_mm": r(t), "cover_standard_rods": c, "lower_bound": lb}
                for t, c, lb in cover_vs_tolerance(self.matrix, tolerance_grid(tol), self.study.min_cluster_size)
            ],
        }
        if self.loo:
            out["leave_one_out"] = {}
            for m, loo in self.loo.items():
                low, high = loo.wilson_interval()
                out["leave_one_out"][m] = {
                    "scheme": loo.scheme,
                    "folds": loo.folds,
                    "fraction_covered": r(loo.fraction_covered),
                    "covered": int(np.sum(loo.covered)),
                    "rods_left_out": len(self.ids),
                    "wilson_95": [r(low), r(high)],
                    "rods": {self.ids[i]: {"covered": bool(loo.covered[i]),
                                           "d_rms_mm": r(loo.d_rms_mm[i]) if np.isfinite(loo.d_rms_mm[i]) else None,
                                           "standard_rod": None if loo.standard_rod[i] is None
                                           else f"S{loo.standard_rod[i] + 1}"}
                             for i in range(len(self.ids))},
                }
        return out


def run_selection(study, matrix: np.ndarray, intervals: Sequence[np.ndarray], ids: Sequence[str],
                  progress=None) -> SelectionRun:
    """Both selections of a study (the pipeline's stage): fits shared through one cache."""
    fitter = CurveFitter(intervals, study.tolerance_mm, study.select.max_deviation_mm,
                         {"degree": study.fit.degree, "control_points": study.fit.control_points,
                          "knots": study.fit.knots, "max_iterations": study.fit.max_iterations,
                          "slack_mm": study.landmark_tolerance_mm},
                         slack_mm=study.landmark_tolerance_mm)
    ids = list(ids)
    if progress:
        progress.start("selections", len(METHODS))  # linkage, cover: the bar counts them
    selections = {}
    for method in METHODS:
        selections[method] = select(method, matrix, fitter, ids, min_group_size=study.min_cluster_size)
        if progress:
            progress.advance(1)
    if progress:
        progress.end()
    return SelectionRun(study, np.asarray(matrix), ids, fitter, selections)
