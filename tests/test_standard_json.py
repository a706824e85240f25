"""The standard rod JSON: the clamped curve of the STEP file in scipy's convention, and the method's form."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_lsq_spline

from prebent_cad.bspline import StandardCurve, clamped, curve_json_fields, knot_vector
from prebent_cad.errors import StudyError

DIAMETER_MM = 5.5


def cut_rod(name: str = "S1", length_mm: float = 300.0) -> StandardCurve:
    """A rod cut inside its knot domain, as the method's fits give: uniform unclamped knots on
    [0, 1], the rod on (0.3, 0.7) only, so the poles outside govern nothing and lie far away."""
    knots = knot_vector(3, 5, "uniform")
    s = np.linspace(0.3, 0.7, 200)
    u = (s - 0.3) / 0.4
    target = np.c_[15.0 * np.sin(2 * np.pi * u), 4.0 * u**2, length_mm * u]
    spline = make_lsq_spline(s, target, knots, k=3)
    cp = spline.c - spline(0.3)
    return StandardCurve(3, knots, cp, (0.3, 0.7), name, {"rod_diameter_mm": DIAMETER_MM})


def _distance_to_curve_mm(points: np.ndarray, curve_points: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(points[:, None, :] - curve_points[None, :, :], axis=2), axis=1)


def test_json_top_level_is_the_clamped_curve_in_scipys_convention():
    curve = cut_rod()
    data = json.loads(json.dumps(curve.to_json_dict()))
    p, knots, cp = data["degree"], np.array(data["knots"]), np.array(data["control_points"])
    assert np.all(knots[: p + 1] == data["domain"][0]) and np.all(knots[-p - 1:] == data["domain"][1])
    t = np.linspace(*data["domain"], 1001)
    assert np.max(np.linalg.norm(BSpline(knots, cp, p)(t) - curve(t), axis=1)) < 1e-8
    # the clamped poles are near the rod; the method's poles of this cut rod are not
    length = curve.length_mm()
    samples = curve.sample(4001)
    assert _distance_to_curve_mm(cp, samples).max() < length
    method = np.array(data["method_form"]["control_points"])
    assert _distance_to_curve_mm(method, samples).max() > length
    assert data["method_form"]["knots"] == [float(k) for k in curve.knots]


def test_json_round_trip_returns_the_method_form(tmp_path):
    curve = cut_rod()
    path = tmp_path / "S1.json"
    path.write_text(json.dumps(curve.to_json_dict()))
    loaded = StandardCurve.load(path)
    assert np.array_equal(loaded.knots, curve.knots) and loaded.domain == curve.domain
    assert np.allclose(loaded.control_points, curve.control_points, atol=1e-9, rtol=0)
    assert loaded.meta["rod_diameter_mm"] == DIAMETER_MM and "method_form" not in loaded.meta
    # a file with only the top-level curve (a user's clamped curve, or the old format) loads as given
    data = json.loads(path.read_text())
    del data["method_form"]
    top = StandardCurve.from_json_dict(data, path)
    t = np.linspace(*curve.domain, 301)
    assert np.max(np.linalg.norm(top(t) - curve(t), axis=1)) < 1e-8


def test_json_with_two_different_curves_is_refused(tmp_path):
    data = cut_rod().to_json_dict()
    data["control_points"][2][0] += 1.0  # an edited top-level curve, a stale method_form
    with pytest.raises(StudyError, match=r"S1.json: method_form: not the curve of knots/control_points"):
        StandardCurve.from_json_dict(data, tmp_path / "S1.json")
    data = cut_rod().to_json_dict()
    data["method_form"]["degree"] = 0
    with pytest.raises(StudyError, match=r"method_form.degree"):
        StandardCurve.from_json_dict(data, "S1.json")
    data["method_form"] = [1, 2]
    with pytest.raises(StudyError, match=r"method_form: must be a JSON object"):
        StandardCurve.from_json_dict(data, "S1.json")


def test_clamped_at_a_domain_end_whose_mean_rounds_up():
    """The mean of three equal end knots exceeds the end in floating point for some domains
    (a pipeline run hit it): the Greville abscissae must stay inside the domain."""
    t1 = 0.33465
    assert np.mean([t1, t1, t1]) > t1
    curve = StandardCurve(3, knot_vector(3, 5, "uniform"), np.arange(15.0).reshape(5, 3) ** 1.5, (0.0, t1))
    c = clamped(curve)
    t = np.linspace(0.0, t1, 101)
    assert np.max(np.linalg.norm(c(t) - curve(t), axis=1)) < 1e-9


def test_clamped_keeps_a_clamped_curve():
    knots = np.r_[[0.0] * 4, 0.5, [1.0] * 4]
    cp = np.array([[0, 0, 0], [1, 2, 30], [3, 1, 60], [2, -1, 90], [0, 0, 120.0]])
    curve = StandardCurve(3, knots, cp, (0.0, 1.0))
    again = clamped(curve)
    assert np.array_equal(again.knots, knots) and np.allclose(again.control_points, cp, atol=1e-9)
    assert curve_json_fields(curve, knot_mode="clamped")["method_form"]["knot_mode"] == "clamped"


def _gmsh_bspline_curves(path) -> list[tuple[tuple[float, float], object]]:
    """(parameter range, evaluator) of every B-spline curve gmsh's OpenCASCADE reads in a STEP file."""
    import gmsh

    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.occ.importShapes(str(path), highestDimOnly=False)  # the solid and the centre wire
        gmsh.model.occ.synchronize()
        found = []
        for _, tag in gmsh.model.getEntities(1):
            if gmsh.model.getType(1, tag) != "BSpline":
                continue
            low, high = gmsh.model.getParametrizationBounds(1, tag)
            t = np.linspace(low[0], high[0], 1001)
            found.append(((low[0], high[0]), t, np.reshape(gmsh.model.getValue(1, tag, t), (-1, 3))))
        return found
    finally:
        gmsh.finalize()


def test_json_curve_and_step_curve_agree(tmp_path):
    pytest.importorskip("build123d")
    pytest.importorskip("gmsh")
    from prebent_cad.cad import export_standard_rod

    curve = cut_rod()
    export_standard_rod(curve, tmp_path, diameter_mm=DIAMETER_MM, epoch=0)
    data = json.loads(json.dumps(curve.to_json_dict()))
    from_json = BSpline(np.array(data["knots"]), np.array(data["control_points"]), data["degree"])
    found = _gmsh_bspline_curves(tmp_path / "S1.step")
    # the centre curve: the B-spline edge on the rod's parameter range that starts at the origin
    centre = [(t, pts) for (bounds, t, pts) in found
              if np.allclose(bounds, data["domain"], atol=1e-9) and np.linalg.norm(pts[0]) < 1e-6]
    assert len(centre) == 1, [b for b, _, _ in found]
    t, step_points = centre[0]
    assert np.max(np.linalg.norm(from_json(t) - step_points, axis=1)) < 1e-6
