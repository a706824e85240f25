"""The CadQuery plugin; runs in the CadQuery environment (.ci/cadquery.sh), skips elsewhere."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

if os.environ.get("PREBENT_REQUIRE_CADQUERY"):  # set by .ci/cadquery.sh: never skip there
    import cadquery as cq
else:
    cq = pytest.importorskip("cadquery", reason="CadQuery is not installed here (it has its own environment: .ci/cadquery.sh)")

import prebent_cad.cad.cadquery  # noqa: E402,F401  (registers Workplane.prebentRod)
from prebent_cad.bspline import StandardCurve, knot_vector  # noqa: E402
from prebent_cad.cad import kernel  # noqa: E402

DIAMETER_MM = 5.5


def s_rod(name: str = "S1") -> StandardCurve:
    """An S-shaped rod, ~280 mm, 5 control points on the method's uniform unclamped knots (mm)."""
    cp = np.array([[0.0, 0.0, -75.0], [-3.0, 0.0, 23.0], [20.0, 0.0, 140.0], [-20.0, 0.0, 257.0], [3.0, 0.0, 355.0]])
    curve = StandardCurve(3, knot_vector(3, 5, "uniform"), cp, (0.0, 1.0), name, {"rod_diameter_mm": DIAMETER_MM})
    return curve.transformed(np.eye(3), -curve(0.0))


def test_runs_on_ocp_7_9():
    assert kernel.OCP_MAJOR == 7
    with pytest.raises(ImportError):
        import build123d  # noqa: F401  (the CadQuery environment must not have it)


def test_workplane_prebent_rod_builds_the_rod():
    curve = s_rod()
    wp = cq.Workplane("XY").prebentRod(curve, DIAMETER_MM)
    solid = wp.val()
    assert isinstance(solid, cq.Solid) and solid.isValid()
    length = curve.length_mm(20001)
    assert solid.Volume() == pytest.approx(math.pi * (DIAMETER_MM / 2) ** 2 * length, rel=1e-5)
    ts = np.linspace(0.0, 1.0, 1000)
    rod = __import__("prebent_cad.cad.rod", fromlist=["build_rod"]).build_rod(curve, DIAMETER_MM)
    assert np.abs(kernel.evaluate(rod.clamped_curve, ts) - curve(ts)).max() < 1e-9


def test_prebent_rod_at_points_and_cut_from_a_die_block(tmp_path):
    curve = s_rod()
    path = tmp_path / "S1.json"
    path.write_text(json.dumps(curve.to_json_dict()))
    two = cq.Workplane("XY").pushPoints([(0, 0), (40, 0)]).prebentRod(path, combine=False)
    assert len(two.vals()) == 2
    xs = sorted(round(s.Center().x) for s in two.vals())
    assert xs[1] - xs[0] == 40
    block = cq.Workplane("XY").box(60, 20, 100).translate((0, 0, 150))
    die = block.prebentRod(curve, DIAMETER_MM, combine="cut")
    assert die.val().Volume() < 60 * 20 * 100


def test_checks_and_step_on_ocp_7_9(tmp_path):
    from prebent_cad.cad.export import check_path, write_rod_step
    from prebent_cad.cad.checks import check_rod
    from prebent_cad.cad.rod import build_rod

    rod = build_rod(s_rod(), DIAMETER_MM, proximal_extension_mm=15.0)
    report = check_rod(rod)
    assert report.passed and all(c.passed is True for c in report.checks), report.format_table()
    write_rod_step(rod, tmp_path / "S1.step", epoch=0)
    first = (tmp_path / "S1.step").read_bytes()
    write_rod_step(rod, tmp_path / "S1.step", epoch=0)
    assert (tmp_path / "S1.step").read_bytes() == first
    again = check_path(tmp_path / "S1.step")
    assert again.passed and again.name == "S1" and all(c.passed is True for c in again.checks), again.format_table()


def test_check_solid_on_a_cadquery_solid():
    from prebent_cad.cad import check_solid

    curve = s_rod()
    solid = cq.Workplane("XY").prebentRod(curve, DIAMETER_MM).val()
    report = check_solid(solid, curve=curve, diameter_mm=DIAMETER_MM)
    assert report.passed and all(c.passed is True for c in report.checks), report.format_table()
