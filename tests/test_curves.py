import numpy as np
import pytest

from prebent_cad.curves import (arc_length, cut_interval, order_points, planarity, point_at_arc_length,
                                project_to_polyline, resample, standard_frame)


def _arc(n=400, radius=150.0):
    t = np.linspace(0, 1.6, n)
    return np.stack([radius * (1 - np.cos(t)), np.zeros(n), radius * np.sin(t)], axis=1)


def test_order_points_recovers_unordered_unevenly_spaced_noisy_points():
    rng = np.random.default_rng(1)
    curve = _arc()
    s = np.sort(rng.uniform(0, arc_length(curve)[-1], 600) ** 1.3 / arc_length(curve)[-1] ** 0.3)
    pts = point_at_arc_length(curve, s) + rng.normal(0, 0.05, (600, 3))
    shuffled = pts[rng.permutation(600)]
    ordered = order_points(shuffled, start_hint=curve[0] + [1.0, 0, 0])
    s_ordered, _, _ = project_to_polyline(curve, ordered)
    # monotone up to the noise
    assert np.all(np.diff(s_ordered) > -0.5)
    assert np.linalg.norm(ordered[0] - curve[0]) < 2.0
    assert len(ordered) == 600


def test_order_points_starts_at_the_end_nearest_the_hint():
    curve = _arc()
    assert np.allclose(order_points(curve, curve[-1])[0], curve[-1])


def test_cut_interval_interpolates_foot_points_on_segments():
    curve = _arc(n=50)  # coarse: samples ~5 mm apart
    s = arc_length(curve)
    a, b = point_at_arc_length(curve, [33.3, 171.7])
    iv = cut_interval(curve, a + [0.0, 2.0, 0.0], b + [0.0, -1.0, 0.0])
    assert iv.start_s_mm == pytest.approx(33.3, abs=1e-6)
    assert iv.end_s_mm == pytest.approx(171.7, abs=1e-6)
    assert np.allclose(iv.points[0], a) and np.allclose(iv.points[-1], b)
    assert iv.sacral_distance_mm == pytest.approx(2.0) and iv.t10_distance_mm == pytest.approx(1.0)
    assert iv.samples_inside == int(np.sum((s > 33.3) & (s < 171.7)))


def test_resample_keeps_length_and_ends():
    curve = _arc()
    r = resample(curve, 1.0)
    assert np.allclose(r[0], curve[0]) and np.allclose(r[-1], curve[-1])
    assert np.allclose(np.diff(arc_length(r)), arc_length(curve)[-1] / (len(r) - 1))


def test_planarity_of_planar_and_spatial_curves():
    assert planarity(_arc()).max() < 1e-9
    helix = np.stack([np.cos(np.linspace(0, 6, 100)), np.sin(np.linspace(0, 6, 100)), np.linspace(0, 5, 100)], 1) * 20
    assert planarity(helix).max() > 5


def test_standard_frame():
    rng = np.random.default_rng(0)
    curve = _arc() @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + [5, 6, 7]
    r, t = standard_frame(curve[0], curve[-1], curve)
    moved = curve @ r.T + t
    assert np.allclose(moved[0], 0, atol=1e-9)
    assert np.allclose(moved[-1][:2], 0, atol=1e-9) and moved[-1][2] > 0
    far = moved[np.argmax(np.hypot(moved[:, 0], moved[:, 1]))]
    assert far[0] > 0 and abs(far[1]) < 1e-9
    assert np.linalg.det(r) == pytest.approx(1.0)
