"""Selection: exact set cover against brute force, the lower bound, cover vs linkage, leave-one-out."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest

from prebent_cad import selection
from prebent_cad.testing import synthetic
from prebent_cad.clustering import dissimilarity_matrix
from prebent_cad.curves import arc_length, chord_length, cut_interval, order_points, point_at_arc_length
from prebent_cad.registration import align_prepared, prepare_curve


# ---------------------------------------------------------------------------------------
# A fast real fit for the selection logic: the weighted mean of the members aligned onto the
# longest one, point by point at equal arc-length fractions. (The B-spline fit takes seconds
# per group; the selection only needs some curve fitted to the members and D to it.)


@dataclass(frozen=True)
class _Polyline:
    points: np.ndarray

    def sample(self, count: int) -> np.ndarray:
        s = arc_length(self.points)
        return point_at_arc_length(self.points, np.linspace(0.0, s[-1], count))


@dataclass(frozen=True)
class _MeanFit:
    curve: _Polyline


def mean_fit(curves, weights=None, samples: int = 300):
    curves = [np.asarray(c, float) for c in curves]
    weights = np.ones(len(curves)) if weights is None else np.asarray(weights, float)
    ref = max(range(len(curves)), key=lambda i: chord_length(curves[i]))
    target = prepare_curve(curves[ref])
    rotations, _, _ = align_prepared(target, [prepare_curve(c) for c in curves])
    stacked = []
    for c, r in zip(curves, rotations):
        a = (c - c[0]) @ r.T
        stacked.append(point_at_arc_length(a, np.linspace(0.0, arc_length(a)[-1], samples)))
    return _MeanFit(_Polyline(np.einsum("j,jmk->mk", weights / weights.sum(), np.array(stacked))))


def _intervals(rods):
    out = []
    for r in rods:
        ordered = order_points(r.points, r.sacral_point)
        out.append(cut_interval(ordered, r.sacral_point, r.t10_point).points)
    return out


def _cohort(n_rods: int, seed: int, families: int = 6, sigma_deg: float = 2.5):
    """A cohort of n_rods rods drawn from random families in the modelled ranges."""
    rng = np.random.default_rng(seed)
    fams = tuple(synthetic.RodShape(lordosis_deg=rng.uniform(20, 70), kyphosis_deg=rng.uniform(0, 45),
                                    coronal_lumbar_deg=rng.uniform(-25, 25), coronal_thoracic_deg=rng.uniform(-25, 25),
                                    interval_mm=rng.uniform(255, 300)) for _ in range(families))
    patients = [(f"P{p:03d}", int(rng.integers(families)), int(rng.integers(families))) for p in range(n_rods // 2)]
    patients = [(p, a, a if rng.random() < 0.7 else b) for p, a, b in patients]
    rods = synthetic.make_cohort(patients, fams, seed=seed, patient_sigma_deg=sigma_deg)
    intervals = _intervals(rods)
    return [r.id for r in rods], intervals, dissimilarity_matrix(intervals)


@pytest.fixture(scope="module")
def small():
    """12 rods of 3 families (the tests' small study) with its dissimilarity matrix."""
    patients = (("P01", 0, 0), ("P02", 0, 0), ("P03", 1, 1), ("P04", 1, 1), ("P05", 2, 2), ("P06", 2, 4))
    rods = synthetic.make_cohort(patients, seed=3)
    intervals = _intervals(rods)
    return [r.id for r in rods], intervals, dissimilarity_matrix(intervals)


# ---------------------------------------------------------------------------------------
# Set cover and lower bound against brute force


def brute_force_cover(matrix, tolerance_mm, min_group_size=1):
    """(unassigned, centres, sum of D) of the best of every subset of centres and assignment."""
    n = len(matrix)
    best = None
    for k in range(n + 1):
        if best is not None and best[0] == 0 and best[1] < k:
            break
        for centres in itertools.combinations(range(n), k):
            choices = [[a] if a in centres else [None] + [b for b in centres if matrix[a, b] <= tolerance_mm]
                       for a in range(n)]
            if min_group_size <= 1:  # nearest centre: the best assignment
                choices = [[min(c[1:], key=lambda b: matrix[a, b])] if len(c) > 1 else c
                           for a, c in enumerate(choices)]
            for assign in itertools.product(*choices):
                if any(assign.count(b) < min_group_size for b in centres):
                    continue
                score = (sum(x is None for x in assign), k,
                         sum(matrix[a, x] for a, x in enumerate(assign) if x is not None))
                if best is None or score[:2] < best[:2] or (score[:2] == best[:2] and score[2] < best[2] - 1e-9):
                    best = score
    return best


def _metric_matrix(rng, n):
    pts = rng.uniform(0, 20, size=(n, 2))
    return np.linalg.norm(pts[:, None] - pts[None], axis=-1)


@pytest.mark.parametrize("seed", range(6))
def test_set_cover_equals_brute_force_min_size_1(seed):
    rng = np.random.default_rng(seed)
    m = _metric_matrix(rng, 12)
    c = selection.set_cover(m, 5.0, min_group_size=1)
    un, k, total = brute_force_cover(m, 5.0, 1)
    assert (len(c.unassigned), len(c.centres)) == (un, k) == (0, k)
    assert c.total_d_mm == pytest.approx(total, abs=1e-9)
    for rod, centre in c.assignment.items():  # each rod on its nearest chosen centre
        assert m[rod, centre] == pytest.approx(min(m[rod, list(c.centres)]))


@pytest.mark.parametrize("seed", range(4))
def test_set_cover_equals_brute_force_min_size_2(seed):
    rng = np.random.default_rng(100 + seed)
    m = _metric_matrix(rng, 8)
    c = selection.set_cover(m, 5.0, min_group_size=2)
    un, k, total = brute_force_cover(m, 5.0, 2)
    assert (len(c.unassigned), len(c.centres)) == (un, k)
    assert c.total_d_mm == pytest.approx(total, abs=1e-9)
    sizes = [sum(1 for v in c.assignment.values() if v == b) for b in c.centres]
    assert min(sizes, default=2) >= 2


@pytest.mark.parametrize("seed", range(8))
def test_set_cover_without_tie_break_equals_brute_force(seed):
    """The plain-cover shortcut (tie_break=False) gives the exact counts, or falls back."""
    rng = np.random.default_rng(200 + seed)
    m = _metric_matrix(rng, 8)
    for tol, size in ((4.0, 2), (6.0, 2), (6.0, 3), (9.0, 3)):
        c = selection.set_cover(m, tol, min_group_size=size, tie_break=False)
        un, k, _ = brute_force_cover(m, tol, size)
        assert (len(c.unassigned), len(c.centres)) == (un, k), (tol, size)
        assert all(m[a, b] <= tol for a, b in c.assignment.items())
        assert min((list(c.assignment.values()).count(b) for b in c.centres), default=size) >= size


@pytest.mark.parametrize("seed", range(6))
def test_set_cover_with_duplicate_rods_equals_brute_force(seed):
    """Rods that are copies of others (D = 0 between them), at sizes of 1 and 2."""
    rng = np.random.default_rng(50 + seed)
    pts = rng.uniform(0, 20, size=(5, 2))
    pts = pts[rng.integers(0, 5, size=8)] + (rng.uniform(0, 1, size=(8, 2)) < 0.3) * rng.normal(size=(8, 2))
    m = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    for size in (1, 2):
        c = selection.set_cover(m, 6.0, min_group_size=size)
        unassigned, k, total = brute_force_cover(m, 6.0, size)
        assert (len(c.unassigned), len(c.centres)) == (unassigned, k)
        assert c.total_d_mm == pytest.approx(total, abs=1e-9)


def test_set_cover_of_identical_rods_is_quick():
    """300 copies of one rod: one centre, every rod assigned. The tie-break's MILP (a variable
    per pair, all tied at D = 0) took 162 s on 200 such rods; the plain cover meets its bound."""
    import time

    t0 = time.perf_counter()
    c = selection.set_cover(np.zeros((300, 300)), 6.0, min_group_size=2)
    assert len(c.centres) == 1 and len(c.assignment) == 300 and c.total_d_mm == 0.0
    assert time.perf_counter() - t0 < 20.0


@pytest.mark.parametrize("tie_break", [True, False])
def test_set_cover_with_a_minimum_size_above_the_rods_assigns_none(tie_break):
    """study.min_cluster_size = 9223372036854775807 failed the selection stage ("HiGHS Status 2:
    Model error": a constraint coefficient of 9e18); any size above the rods is no group at all."""
    m = _metric_matrix(np.random.default_rng(7), 8)
    for size in (9, 2**63 - 1):
        c = selection.set_cover(m, 50.0, min_group_size=size, tie_break=tie_break)
        assert (c.centres, c.assignment, len(c.unassigned)) == ((), {}, 8)


def test_set_cover_equals_brute_force_on_rods(small):
    ids, _, m = small
    for tol in (2.0, 6.0, 9.0):
        c = selection.set_cover(m, tol, min_group_size=2)
        un, k, total = brute_force_cover(m, tol, 1) if tol > 8 else (None, None, None)
        if un is not None:
            assert len(c.centres) >= k  # min size 2 never needs fewer centres
        c1 = selection.set_cover(m, tol, min_group_size=1)
        assert (len(c1.unassigned), len(c1.centres)) == brute_force_cover(m, tol, 1)[:2]


def test_forbidden_pairs_are_respected(small):
    _, _, m = small
    c = selection.set_cover(m, 6.0, min_group_size=1)
    rod, centre = next((r, c_) for r, c_ in c.assignment.items() if r != c_)
    again = selection.set_cover(m, 6.0, min_group_size=1, forbidden={(rod, centre)})
    assert again.assignment.get(rod) != centre


def test_lower_bound_equals_brute_force_and_bounds_the_cover():
    for seed in range(5):
        m = _metric_matrix(np.random.default_rng(seed), 11)
        for tol in (1.5, 3.0, 5.0):
            best = max(len(s) for k in range(12) for s in itertools.combinations(range(11), k)
                       if all(m[a, b] > 2 * tol for a, b in itertools.combinations(s, 2)))
            lb = selection.lower_bound(m, tol)
            assert lb == best
            assert lb <= len(selection.set_cover(m, tol).centres)  # a metric: a true bound


def test_lower_bound_with_copies_of_rods_equals_brute_force():
    """Copies of a rod (equal rows) among the rods, subsets of the rods given."""
    for seed in range(5):
        rng = np.random.default_rng(70 + seed)
        pts = rng.uniform(0, 20, size=(6, 2))[rng.integers(0, 6, size=11)]
        m = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        rods = sorted(rng.choice(11, size=9, replace=False))
        for tol in (1.5, 3.0, 5.0):
            best = max(len(s) for k in range(10) for s in itertools.combinations(rods, k)
                       if all(m[a, b] > 2 * tol for a, b in itertools.combinations(s, 2)))
            assert selection.lower_bound(m, tol, rods) == best
    import time

    t0 = time.perf_counter()
    assert selection.lower_bound(np.zeros((400, 400)), 6.0) == 1  # 400 identical rods
    assert time.perf_counter() - t0 < 3.0  # 12.8 s before copies were merged (loaded machine)


def test_cover_vs_tolerance_is_monotone(small):
    _, _, m = small
    rows = selection.cover_vs_tolerance(m, [1.0, 3.0, 6.0, 12.0], 2)
    counts = [c for _, c, _ in rows]
    assert counts == sorted(counts, reverse=True)
    assert all(lb <= c for _, c, lb in rows)


# ---------------------------------------------------------------------------------------
# cover against linkage, with fitted curves


def _check_cover_against_linkage(ids, intervals, m, tol):
    fitter = selection.CurveFitter(intervals, tol, fit_function=mean_fit)
    link = selection.select_linkage(m, fitter, ids, min_group_size=2)
    cov = selection.select_cover(m, fitter, ids, min_group_size=2)
    assert len(cov.groups) <= len(link.groups) + len(link.uncovered(tol))
    for g in cov.groups:
        assert np.all(g.d_rms_mm[list(g.members)] <= tol), g.members
    members = sorted(i for g in cov.groups for i in g.members)
    assert len(members) == len(set(members))  # every rod in at most one group
    assert set(members) | set(cov.outliers) == set(range(len(ids)))
    return link, cov


@pytest.mark.parametrize("n_rods, seed, tol", [(26, 1, 6.0), (26, 2, 4.0)])
def test_cover_never_needs_more_than_linkage_plus_uncovered(n_rods, seed, tol):
    ids, intervals, m = _cohort(n_rods, seed)
    _check_cover_against_linkage(ids, intervals, m, tol)


@pytest.mark.slow
@pytest.mark.parametrize("n_rods, seed, tol", [(40, 3, 6.0), (60, 4, 6.0), (60, 5, 5.0)])
def test_cover_never_needs_more_than_linkage_plus_uncovered_larger(n_rods, seed, tol):
    ids, intervals, m = _cohort(n_rods, seed)
    _check_cover_against_linkage(ids, intervals, m, tol)


def test_weighted_refit_pulls_a_far_member_in(small):
    ids, intervals, m = small
    group = [0, 1, 2, 3, 4]  # family 1 and one member of family 2 at an impossible tolerance
    tol = float(np.sort(m[4, :4])[0]) * 0.6
    fitter = selection.CurveFitter(intervals, tol, fit_function=mean_fit)
    plain = fitter.fit(group, weighted=False)
    weighted = fitter.fit(group)
    assert weighted.d_rms_mm[4] < plain.d_rms_mm[4]
    assert max(weighted.weights) > 1.0 and weighted.weights[4] == max(weighted.weights)


def test_outliers_cost_no_coverage(small):
    ids, intervals, m = small
    fitter = selection.CurveFitter(intervals, 6.0, fit_function=mean_fit)
    cov = selection.select_cover(m, fitter, ids, min_group_size=2)
    lone = [i for i in range(len(ids)) if np.sum(m[i] <= 6.0) < 2]
    assert lone and set(lone) <= set(cov.outliers)
    assert all(np.all(g.d_rms_mm[list(g.members)] <= 6.0) for g in cov.groups)


# ---------------------------------------------------------------------------------------
# Leave-one-out


@pytest.mark.parametrize("method", ["linkage", "cover"])
def test_leave_one_out_equals_real_reruns(small, method):
    ids, intervals, m = small
    fitter = selection.CurveFitter(intervals, 6.0, fit_function=mean_fit)
    loo = selection.leave_one_out(method, m, fitter, ids, min_group_size=2)
    assert 0.0 <= loo.wilson_interval()[0] <= loo.fraction_covered <= loo.wilson_interval()[1] <= 1.0
    for left_out in (2, len(ids) - 1):
        keep = [i for i in range(len(ids)) if i != left_out]
        sub_ids = [ids[i] for i in keep]
        sub_intervals = [intervals[i] for i in keep]
        sub_m = dissimilarity_matrix(sub_intervals)  # recomputed, not the full matrix reused
        fresh = selection.CurveFitter(sub_intervals, 6.0, fit_function=mean_fit)
        sel = selection.select(method, sub_m, fresh, sub_ids, min_group_size=2)
        curves = [g.fit.curve.sample(selection.CURVE_SAMPLES) for g in sel.groups]
        d = [selection.distances_to_curve(c, [prepare_curve(intervals[left_out])])[0][0] for c in curves]
        assert loo.d_rms_mm[left_out] == pytest.approx(min(d), abs=1e-6)
        assert loo.standard_rod[left_out] == int(np.argmin(d))
        assert loo.covered[left_out] == (min(d) <= 6.0)


def test_leave_one_out_does_not_depend_on_the_processes(small):
    ids, intervals, m = small
    runs = [selection.leave_one_out("cover", m, selection.CurveFitter(intervals, 6.0, fit_function=mean_fit), ids,
                                    min_group_size=2, jobs=jobs) for jobs in (1, 2)]
    assert np.array_equal(runs[0].d_rms_mm, runs[1].d_rms_mm)
    assert runs[0].standard_rod == runs[1].standard_rod


def test_holdout_folds_keep_patients_together():
    ids = [f"P{p:03d}-{side}" for p in range(40) for side in "LR"]
    patients = [i[:4] for i in ids]
    assert selection.holdout_folds(ids[:60], patients[:60]) == [[i] for i in range(60)]
    folds = selection.holdout_folds(ids, patients)
    assert len(folds) == selection.CROSS_VALIDATION_FOLDS
    assert sorted(i for f in folds for i in f) == list(range(80))
    for f in folds:
        assert {patients[i] for i in f} == {p for p in patients if patients.index(p) in f}
        assert len(f) == 8  # 4 patients of 2 rods each


def test_held_out_folds_equal_real_reruns(small):
    ids, intervals, m = small
    folds = [[0, 1], [2, 3, 4]] + [[i] for i in range(5, len(ids))]
    fitter = selection.CurveFitter(intervals, 6.0, fit_function=mean_fit)
    held = selection.leave_one_out("linkage", m, fitter, ids, min_group_size=2, folds=folds)
    assert held.folds == len(folds) and held.scheme == f"{len(folds)}-fold by patient"
    keep = list(range(2, len(ids)))
    sub_intervals = [intervals[i] for i in keep]
    fresh = selection.CurveFitter(sub_intervals, 6.0, fit_function=mean_fit)
    sel = selection.select("linkage", dissimilarity_matrix(sub_intervals), fresh, [ids[i] for i in keep],
                           min_group_size=2)
    curves = [g.fit.curve.sample(selection.CURVE_SAMPLES) for g in sel.groups]
    for left_out in (0, 1):
        d = [selection.distances_to_curve(c, [prepare_curve(intervals[left_out])])[0][0] for c in curves]
        assert held.d_rms_mm[left_out] == pytest.approx(min(d), abs=1e-6)


def test_wilson_interval():
    loo = selection.LeaveOneOut("cover", np.zeros(26), (0,) * 26, np.array([True] * 25 + [False]))
    low, high = loo.wilson_interval()
    assert loo.fraction_covered == pytest.approx(25 / 26)
    assert low == pytest.approx(0.8113, abs=1e-3) and high == pytest.approx(0.9932, abs=1e-3)


def test_distance_to_curve_is_the_dissimilarity(small):
    """D to a whole standard curve is the same start-anchored D as dissimilarity.csv; cut to
    length, it is that D against the curve's first L + slack."""
    from prebent_cad import dissimilarity
    from prebent_cad.curves import head

    _, intervals, _ = small
    a, b = sorted((intervals[0], intervals[5]), key=chord_length)  # b the target, as in D
    rms, largest, _ = selection.distances_to_curve(b, [prepare_curve(a)], slack_mm=2.0)
    cut = head(b, arc_length(a)[-1] + 2.0)
    assert chord_length(cut) > chord_length(a)  # the cut curve is still the target
    assert rms[0] == pytest.approx(dissimilarity(a, cut).rms_mm, abs=1e-6)
    assert largest[0] == pytest.approx(dissimilarity(a, cut).max_mm, abs=1e-6)
    rms, largest, rot = selection.distances_to_curve(b, [prepare_curve(a)], slack_mm=None)
    assert rms[0] == pytest.approx(dissimilarity(a, b).rms_mm, abs=1e-6)
    assert largest[0] == pytest.approx(dissimilarity(a, b).max_mm, abs=1e-6)
    moved = (a - a[0]) @ rot[0].T + b[0]
    assert np.linalg.norm(moved[0] - b[0]) < 1e-9
