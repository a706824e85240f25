"""The die pair's numeric parts (prebent_cad.die.blocks), without the kernel: block extent,
parting height field, undercut and wall measures against known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prebent_cad.bspline import StandardCurve
from prebent_cad.die import blocks


def test_block_grows_so_a_rising_extension_leaves_through_one_face_with_a_full_margin():
    pts = np.stack([np.linspace(0, 100, 101), np.zeros(101), np.zeros(101)], axis=1)
    up = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    lo, hi, (start, end) = blocks.block_extent(pts, np.array([1.0, 0, 0]), up, 15.0)
    assert (start.axis, start.side, end.axis, end.side) == (0, -1, 0, 1)
    assert start.length_mm == pytest.approx(15.0) and end.length_mm == pytest.approx(15.0 / up[0])
    # the plain box would end at z = 15; the exit is at z = 15 tan 30 = 8.66, so the top moves to 23.66
    assert hi[2] == pytest.approx(15.0 * math.tan(math.radians(30)) + 15.0) and lo[2] == pytest.approx(-15.0)
    assert hi[0] == pytest.approx(115.0) and lo[0] == pytest.approx(-15.0)


def _planar_s_curve_rising() -> StandardCurve:
    """An S in plan view (x, y) that rises along x (z = 0.15 x + 4 sin): mm."""
    from scipy.interpolate import make_interp_spline

    x = np.linspace(0.0, 240.0, 121)
    pts = np.stack([x, 25.0 * np.sin(2 * math.pi * x / 240.0), 0.15 * x + 4.0 * np.sin(math.pi * x / 240.0)], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = make_interp_spline(s, pts, k=3)
    return StandardCurve(3, spline.t, spline.c, (0.0, float(s[-1])), "T")


@pytest.fixture(scope="module")
def design():
    curve = _planar_s_curve_rising()
    ts = np.linspace(*curve.domain, 2001)
    pts = curve(ts)
    t0, t1 = curve(curve.domain[0], 1), curve(curve.domain[1], 1)
    t0, t1 = t0 / np.linalg.norm(t0), t1 / np.linalg.norm(t1)
    lo, hi, exits = blocks.block_extent(pts, t0, t1, 15.0)
    reach = float(np.linalg.norm(hi - lo)) + 10.0
    ext = np.linspace(0.0, reach, 200)[1:]
    centre = np.concatenate([pts[0] - ext[::-1, None] * t0, pts, pts[-1] + ext[:, None] * t1])
    surface = blocks.parting_surface(centre, lo, hi, 2.85, blocks.plan_bend_radius_mm(curve))
    return curve, lo, hi, exits, surface


def test_parting_surface_holds_the_groove_silhouette(design):
    """At the groove's sides seen along z (centre +- R (z x T)), h equals the centre's height."""
    curve, _, _, _, surface = design
    ts = np.linspace(*curve.domain, 1001)
    c, tan = curve(ts), curve(ts, 1)
    side = np.cross([0.0, 0.0, 1.0], tan)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    for sign in (1, -1):
        p = c + sign * 2.85 * side
        assert np.abs(surface(p[:, 0], p[:, 1]) - c[:, 2]).max() < 0.02


def test_undercut_measure_is_zero_on_the_parting_surface_and_sees_a_shifted_one(design):
    curve, lo, hi, exits, surface = design
    samples = blocks.groove_samples(curve, exits, 2.85)
    assert blocks.undercut_mm(samples, surface) <= 0.02
    lifted = blocks.HeightField(surface.knots_x, surface.knots_y, surface.coefficients + 1.0, surface.degree)
    # lifted by 1 mm: the groove's upper side just above the old parting line is now below it,
    # by 1 mm less the height of the first sample above that line (R sin(pi / 64) |T_xy| <= 0.14 mm)
    assert 1.0 - 2.85 * math.sin(math.pi / 64) - 0.02 <= blocks.undercut_mm(samples, lifted) <= 1.0
    # the B-spline as parametric poles (what the kernel gets) is the same graph
    poles = surface.poles_mm()
    assert poles.shape == surface.coefficients.shape + (3,)


def test_thinnest_wall_is_the_margin_minus_the_groove_radius(design):
    curve, lo, hi, exits, _ = design
    wall, face = blocks.thinnest_wall_mm(blocks.groove_samples(curve, exits, 2.85), lo, hi, exits)
    assert wall == pytest.approx(15.0 - 2.85, abs=0.01)


# --------------------------------------------------------------------------------------------
# The whole pair on one short synthetic rod (kernel; a few seconds): the demo's slow test runs
# the same checks on every demo pair
# --------------------------------------------------------------------------------------------


def _short_curve() -> StandardCurve:
    """An 83 mm rod bending in plan view and rising along x (press frame z up): mm."""
    from scipy.interpolate import make_interp_spline

    x = np.linspace(0.0, 80.0, 41)
    pts = np.stack([x, 8.0 * np.sin(math.pi * x / 80.0), 0.05 * x + 3.0 * np.sin(math.pi * x / 80.0)], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = make_interp_spline(s, pts, k=3)
    return StandardCurve(3, spline.t, spline.c, (0.0, float(s[-1])), "T")


@pytest.fixture(scope="module")
def short_pair():
    from prebent_cad.die import checks

    pair = blocks.build_die_pair(_short_curve(), np.array([0.0, 0.0, 1.0]), 2.75, name="T")
    return pair, checks.die_meshes(*pair.halves, pair)[0]


def test_check_meshes_are_watertight_and_fine_only_on_the_groove(short_pair):
    """The graded meshes close (manifold3d takes them), the halves' shared parting faces carry the
    same triangles (no common volume), and the groove's facets reach at most half the clearance
    into the groove (the mesh at the files' deflection alone: twice that, the whole clearance)."""
    from scipy.spatial import cKDTree

    from prebent_cad.cad import kernel
    from prebent_cad.die import checks

    pair, meshes = short_pair
    solids = [checks._manifold(*m) for m in meshes]
    assert all(s is not None for s in solids)
    assert abs((solids[0] ^ solids[1]).volume()) < 1e-6
    coarse = [kernel.tessellate(h, *checks.DIE_FILE_MESH_DEFLECTION) for h in pair.halves]
    assert all(len(m[1]) > len(c[1]) for m, c in zip(meshes, coarse))
    tree = cKDTree(pair.curve(np.linspace(*pair.curve.domain, 40001)))

    def groove_depth_mm(mesh):
        """Deepest facet point (centroids, edge midpoints) inside the groove along the die curve."""
        vertices, triangles = mesh
        on_groove = (np.abs(tree.query(vertices)[0][triangles] - pair.groove_radius_mm) < 1e-3).all(axis=1)
        tri = vertices[triangles[on_groove]]
        points = np.concatenate([tri.mean(axis=1), (0.5 * (tri + np.roll(tri, 1, axis=1))).reshape(-1, 3)])
        return pair.groove_radius_mm - tree.query(points)[0].min()

    clearance = pair.groove_radius_mm - pair.rod_radius_mm
    assert checks.die_mesh_deflection_mm(pair) == pytest.approx(0.5 * clearance)
    for mesh, file_mesh in zip(meshes, coarse):
        assert groove_depth_mm(mesh) <= 0.5 * clearance + 1e-3 < 0.9 * clearance < groove_depth_mm(file_mesh)


def test_graded_meshes_on_threads_are_the_serial_ones(short_pair):
    """die_meshes lets BRepMesh use OCCT's threads: the same triangles as one face at a time."""
    from prebent_cad.cad import kernel
    from prebent_cad.die import checks

    pair, meshes = short_pair
    faces = [kernel.subshapes(h, "face") for h in pair.halves]
    groove = [f for k in (0, 1) for f in faces[k] if not kernel.is_planar(f) and not any(f.IsSame(g) for g in faces[1 - k])]
    fine = (checks.die_mesh_deflection_mm(pair), checks.MESH_ANGULAR_DEFLECTION_RAD)
    serial = kernel.tessellate_graded(pair.halves, groove, fine, checks.DIE_FILE_MESH_DEFLECTION, parallel=False)
    for (v, t), (vs, ts) in zip(meshes, serial):
        assert np.array_equal(v, vs) and np.array_equal(t, ts)


def test_rod_mesh_is_a_closed_tube_on_the_rod():
    from prebent_cad.die.checks import _manifold

    curve = _short_curve()
    vertices, triangles = blocks.rod_mesh(curve, 2.75)
    solid = _manifold(vertices, triangles)
    assert solid is not None  # closed, oriented, no open edge
    # an inscribed 64-gon tube: volume pi r^2 L times sin(2 pi / 64) / (2 pi / 64)
    inscribed = math.sin(2 * math.pi / 64) / (2 * math.pi / 64)
    assert solid.volume() == pytest.approx(math.pi * 2.75 ** 2 * curve.length_mm() * inscribed, rel=1e-4)
    # every ring vertex lies on the tube: distance r from the curve
    ts = np.linspace(*curve.domain, 20001)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(curve(ts)).query(vertices[:-2])
    assert np.abs(dist - 2.75).max() < 2e-3


def test_rod_mesh_facets_stay_near_the_tube_on_a_tight_bend():
    """On a 12 mm bend the rings come closer than the 1 mm step: the facets (centroids, edge
    midpoints) lie inside the tube by at most twice a ring's chord deflection."""
    from scipy.spatial import cKDTree

    s = np.linspace(0.0, 0.75 * math.pi * 12.0, 200)
    pts = np.stack([12.0 * np.sin(s / 12.0), 12.0 * (1 - np.cos(s / 12.0)), 0.1 * s], axis=1)
    from scipy.interpolate import make_interp_spline

    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = make_interp_spline(arc, pts, k=3)
    curve = StandardCurve(3, spline.t, spline.c, (0.0, float(arc[-1])), "B")
    vertices, triangles = blocks.rod_mesh(curve, 2.75)
    assert len(vertices) > 64 * curve.length_mm() / blocks.ROD_MESH_MAX_STEP_MM * 1.5  # rings closer than 1 mm
    tri = vertices[triangles[:-128]]  # the tube, without the caps' fans
    points = np.concatenate([tri.mean(axis=1), (0.5 * (tri + np.roll(tri, 1, axis=1))).reshape(-1, 3)])
    dist, _ = cKDTree(curve(np.linspace(*curve.domain, 40001))).query(points)
    sag = 2.75 * (1 - math.cos(math.pi / blocks.ROD_MESH_SIDES))
    assert 2.75 - dist.max() < 1e-3 and 2.75 - dist.min() <= 2 * sag + 2e-4


def test_short_pair_passes_every_check_with_the_self_intersection_test(short_pair):
    from prebent_cad.die.checks import check_die_pair

    pair, meshes = short_pair
    assert len(pair.halves) == 2
    report = check_die_pair("T", *pair.halves, pair, meshes=meshes)  # self_intersection=True: prebent check's form
    assert report.passed, [c for c in report.checks if not c.passed]
    assert [c.name for c in report.checks] == ["upper_solid", "lower_solid", "groove_volume", "halves_overlap",
                                               "rod_clear", "undercut", "wall_thickness"]
    assert "with self-intersection test: 0 fault(s)" in report.checks[0].detail
    # the run's form leaves the self-intersection test out and says so in the detail
    run = check_die_pair("T", *pair.halves, pair, meshes=meshes, self_intersection=False)
    assert run.passed and "WITHOUT its self-intersection test" in run.checks[0].detail
    assert abs(run.checks[2].value / pair.groove_volume_mm3 - 1) < 1e-4


def test_short_pair_checks_fail_on_a_thicker_rod_and_a_half_without_groove(short_pair):
    """A rod 0.05 mm thicker than the groove fails rod_clear (and nothing else); the plain box as
    the upper half fails groove_volume, halves_overlap and rod_clear."""
    import dataclasses

    from prebent_cad.cad import kernel
    from prebent_cad.die.checks import DIE_FILE_MESH_DEFLECTION, check_die_pair

    pair, meshes = short_pair
    thick = dataclasses.replace(pair, rod_radius_mm=pair.groove_radius_mm + 0.05)
    report = check_die_pair("T", *pair.halves, thick, meshes=meshes, self_intersection=False)
    assert [c.name for c in report.failures] == ["rod_clear"]
    box = kernel.box_solid(pair.lo_mm, pair.hi_mm)
    box_mesh = kernel.tessellate(box, *DIE_FILE_MESH_DEFLECTION)
    report = check_die_pair("T", box, pair.halves[1], pair, meshes=(box_mesh, meshes[1]), self_intersection=False)
    assert [c.name for c in report.failures] == ["groove_volume", "halves_overlap", "rod_clear"]


def test_halves_volumes_integrate_the_shared_parting_faces_once(short_pair):
    """kernel.volume_centres integrates the parting faces the halves share once (negated for the
    half that holds them reversed): the same volumes and centres as each half on its own."""
    from prebent_cad.cad import kernel

    pair, _ = short_pair
    alone = [kernel.volume_centre(h) for h in pair.halves]
    for v, (v_alone, _) in zip(pair.volumes_mm3, alone):
        assert v == pytest.approx(v_alone, rel=1e-9)
    together = kernel.volume_centres(pair.halves, 0.5 * (pair.lo_mm + pair.hi_mm))
    for (v, c), (v_alone, c_alone) in zip(together, alone):
        assert v == pytest.approx(v_alone, rel=1e-9) and np.abs(c - c_alone).max() < 1e-6
    # one shape twice: its faces are met again with the same orientation
    (v1, _), (v2, _) = kernel.volume_centres([pair.halves[0]] * 2, (0.0, 0.0, 0.0))
    assert v1 == v2 == pytest.approx(alone[0][0], rel=1e-9)
