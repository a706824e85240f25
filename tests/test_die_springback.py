"""Springback model: M(kappa) against integration over the section and the closed-form limits;
release and its inverse; the compensated die curve released back to the standard curve."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from prebent_cad.bspline import StandardCurve
from prebent_cad.testing import synthetic
from prebent_cad.die.curve import compensate, release, rmf_profile
from prebent_cad.die.springback import (
    PRESETS,
    Material,
    die_curvature,
    moment_nmm,
    moment_numerical_nmm,
    plastic_moment_nmm,
    released_curvature,
    yield_curvature_per_mm,
    yield_moment_nmm,
)

R = 2.75  # 5.5 mm rod


def section_moment_quad(kappa: float, m: Material, r: float) -> float:
    """Independent reference: scipy quad over y of sigma(kappa y) y b(y), b = 2 sqrt(r^2 - y^2)."""
    e, h, sy = m.e_mpa, m.h_mpa, m.yield_strength_mpa

    def sigma(eps: float) -> float:
        if abs(eps) <= sy / e:
            return e * eps
        return math.copysign(sy + h * (abs(eps) - sy / e), eps)

    c = min(sy / (e * kappa), r)
    pts = [c] if c < r else None
    val, _ = quad(lambda y: sigma(kappa * y) * y * 2 * math.sqrt(max(r * r - y * y, 0.0)), 0.0, r,
                  points=pts, epsabs=0, epsrel=1e-12, limit=200)
    return 2 * val


@pytest.mark.parametrize("material", [PRESETS["Ti-6Al-4V"], PRESETS["CoCr"], Material("hardening", 110.0, 880.0, 2.0)],
                         ids=lambda m: m.name)
def test_moment_matches_integration_over_section(material):
    ky = yield_curvature_per_mm(material, R)
    kappas = np.linspace(0.0, 20 * ky, 41)[1:]
    closed = moment_nmm(kappas, material, R)
    for k, m in zip(kappas, closed):
        ref = section_moment_quad(float(k), material, R)
        assert abs(m / ref - 1) < 1e-3
        assert abs(moment_numerical_nmm(float(k), material, R, points=400) / ref - 1) < 1e-6


def test_moment_limits():
    m = PRESETS["Ti-6Al-4V"]
    ky = yield_curvature_per_mm(m, R)
    assert moment_nmm(ky, m, R) == pytest.approx(m.yield_strength_mpa * math.pi * R**3 / 4, rel=1e-12)
    assert yield_moment_nmm(m, R) == pytest.approx(m.yield_strength_mpa * math.pi * R**3 / 4)
    assert moment_nmm(1e5 * ky, m, R) == pytest.approx(4 * m.yield_strength_mpa * R**3 / 3, rel=1e-6)
    assert plastic_moment_nmm(m, R) == pytest.approx(4 * m.yield_strength_mpa * R**3 / 3)
    # odd, increasing
    k = np.linspace(-5 * ky, 5 * ky, 101)
    mk = moment_nmm(k, m, R)
    assert np.allclose(mk, -mk[::-1]) and np.all(np.diff(mk) > 0)


def test_release_figures_of_the_issue():
    """Ti (E 110 GPa, yield 880 MPa), perfectly plastic: a 100 mm die gives about 190 mm, 200 mm about 1,170 mm."""
    ti = Material("Ti", 110.0, 880.0)
    assert 1 / released_curvature(1 / 100, ti, R) == pytest.approx(190, rel=0.01)
    assert 1 / released_curvature(1 / 200, ti, R) == pytest.approx(1170, rel=0.01)
    assert released_curvature(0.5 * yield_curvature_per_mm(ti, R), ti, R) == 0.0


def test_die_curvature_inverts_release():
    m = Material("hardening", 110.0, 795.0, 1.5)
    target = np.array([0.0, 1e-5, 1e-3, 1 / 190, 1 / 50, 1 / 20])
    kd = die_curvature(target, m, R)
    assert kd[0] == 0.0
    assert np.all(kd[1:] > yield_curvature_per_mm(m, R))
    assert np.allclose(released_curvature(kd, m, R), target, rtol=1e-9, atol=1e-15)


def s_curve(twist_mm: float = 3.0) -> StandardCurve:
    """A 3D S-shaped centre curve of about 310 mm (radius >= 100 mm, one inflection)."""
    return synthetic.s_curve_standard(twist_mm)


def test_die_curve_releases_to_the_standard_curve():
    curve = s_curve()
    material = PRESETS["Ti-6Al-4V"]
    die = compensate(curve, material, R)
    # the die bends tighter than the standard curve
    assert die.springback_figures()["min_die_radius_mm"] < 0.8 * die.springback_figures()["min_standard_radius_mm"]
    # the fitted die curve, released by the model on its own, gives back the standard curve
    std = rmf_profile(curve)
    rel = release(die.curve, material, R, std.frames[0])
    at_s = np.stack([np.interp(std.s, rel.s, rel.points[:, j]) for j in range(3)], axis=1)
    assert np.linalg.norm(at_s - std.points, axis=1).max() < 0.05
    assert die.release_max_mm < 0.05
    # the die curve without compensation (the standard curve itself) springs back far: the check can fail
    plain = release(curve, material, R, std.frames[0])
    at_s = np.stack([np.interp(std.s, plain.s, plain.points[:, j]) for j in range(3)], axis=1)
    assert np.linalg.norm(at_s - std.points, axis=1).max() > 5.0
    # same start point and tangent, same degree, about the same length
    assert np.allclose(die.curve(die.curve.domain[0]), curve(curve.domain[0]), atol=1e-3)
    assert die.curve.degree == curve.degree
    assert die.curve.length_mm() == pytest.approx(curve.length_mm(), abs=0.05)
    assert die.fit_max_mm <= 0.01


def test_integrated_frame_reproduces_the_curve():
    """Integrating the RMF curvatures of a curve gives the curve back (the integrator itself)."""
    from prebent_cad.die.curve import integrate_frame

    curve = s_curve(10.0)
    p = rmf_profile(curve)
    back = integrate_frame(p.s, p.k1, p.k2, p.points[0], p.frames[0])
    assert np.linalg.norm(back.points - p.points, axis=1).max() < 0.01
