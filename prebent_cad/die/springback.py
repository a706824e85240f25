"""Springback of a round rod: moment-curvature of an elastic-plastic section and elastic release.

Model (pure bending of a straight prismatic rod, plane sections stay plane):

* round solid section of radius ``r`` (mm), second moment I = pi r^4 / 4;
* uniaxial stress-strain law, the same in tension and compression: sigma = E eps up to the yield
  strain eps_y = sigma_y / E, then sigma = sigma_y + H (eps - eps_y) (linear hardening with the
  hardening modulus H; H = 0 is elastic-perfectly plastic);
* bending to curvature kappa gives the strain eps(y) = kappa y at distance y from the neutral axis
  and the moment M(kappa) = integral of sigma(kappa y) y dA over the section;
* release (the die opens) is elastic unloading: kappa_released = kappa - M(kappa) / (E I).
  No Bauschinger effect (unloading never re-yields), no friction, no axial force, no
  cross-section ovalisation.

Units: curvature 1/mm, moduli and stresses in MPa (N/mm^2), moments in N mm.

Closed form. Writing sigma(eps) = H eps + (E - H) clip(eps, -eps_y, eps_y) splits M into
H I kappa plus (1 - H / E) times the elastic-perfectly-plastic moment, which for a circle with
elastic core half-depth c = eps_y / kappa < r is

    M_epp = 4 sigma_y / c * J(c) + 4 sigma_y / 3 * (r^2 - c^2)^(3/2),
    J(c)  = integral_0^c y^2 sqrt(r^2 - y^2) dy
          = c (2 c^2 - r^2) sqrt(r^2 - c^2) / 8 + r^4 / 8 * asin(c / r),

with the limits M_y = sigma_y pi r^3 / 4 at c = r and M_p = 4 sigma_y r^3 / 3 as c -> 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import elementwise


@dataclass(frozen=True)
class Material:
    """Elastic-plastic rod material. ``youngs_modulus_gpa`` E, ``yield_strength_mpa`` sigma_y,
    ``hardening_modulus_gpa`` H (slope of stress over strain beyond yield; 0: perfectly plastic).
    ``elongation``: the minimum elongation at break as a fraction (0.10 for 10 %), the limit of
    forming strain checks; None when not known (a custom material without it).
    ``source``: where the figures come from (shown in the README and the die JSON)."""

    name: str
    youngs_modulus_gpa: float
    yield_strength_mpa: float
    hardening_modulus_gpa: float = 0.0
    source: str = ""
    elongation: float | None = None

    def __post_init__(self) -> None:
        if not (self.youngs_modulus_gpa > 0 and self.yield_strength_mpa > 0):
            raise ValueError("youngs_modulus_gpa and yield_strength_mpa must be positive")
        if not (0 <= self.hardening_modulus_gpa < self.youngs_modulus_gpa):
            raise ValueError("hardening_modulus_gpa must be zero or positive and below youngs_modulus_gpa")
        if self.elongation is not None and not (0 < self.elongation < 1):
            raise ValueError("elongation must be a fraction between 0 and 1 (0.10 for 10 %)")

    @property
    def e_mpa(self) -> float:
        return 1e3 * self.youngs_modulus_gpa

    @property
    def h_mpa(self) -> float:
        return 1e3 * self.hardening_modulus_gpa

    @property
    def yield_strain(self) -> float:
        return self.yield_strength_mpa / self.e_mpa

    @staticmethod
    def from_dict(data: dict) -> "Material":
        """The material of :meth:`to_dict` (a die JSON's ``material``); KeyError, TypeError or
        ValueError for a missing or bad figure."""
        elongation = data.get("elongation")
        return Material(str(data["name"]), float(data["youngs_modulus_gpa"]), float(data["yield_strength_mpa"]),
                        float(data["hardening_modulus_gpa"]), str(data.get("source", "")),
                        None if elongation is None else float(elongation))

    def to_dict(self) -> dict:
        return {"name": self.name, "youngs_modulus_gpa": self.youngs_modulus_gpa,
                "yield_strength_mpa": self.yield_strength_mpa, "hardening_modulus_gpa": self.hardening_modulus_gpa,
                "elongation": self.elongation, "source": self.source}


#: Material presets. Yield strengths and elongations are the standards' specified minima for bar
#: (0.2 % offset yield; elongation at break in 4D gauge length); the standards do not specify a
#: modulus, so E is a typical published figure. Presets are elastic-perfectly plastic (H = 0):
#: give ``hardening_modulus_gpa`` in [die] or [bend] for hardening.
PRESETS: dict[str, Material] = {
    "Ti-6Al-4V": Material(
        "Ti-6Al-4V", 110.0, 795.0, 0.0,
        "yield: ASTM F136 (Ti-6Al-4V ELI, annealed bar 4.75-44.45 mm) minimum 795 MPa; "
        "elongation: ASTM F136 minimum 10 %; "
        "E: typical 105-114 GPa in mill data sheets, 110 GPa taken (not specified by F136)",
        0.10,
    ),
    "CoCr": Material(
        "CoCr", 230.0, 827.0, 0.0,
        "yield: ASTM F1537 (CoCr-Mo, warm-worked bar) minimum 827 MPa; "
        "elongation: ASTM F1537 warm-worked minimum 12 %; "
        "E: typical 210-240 GPa, 230 GPa taken (not specified by F1537)",
        0.12,
    ),
    "316L": Material(
        "316L", 193.0, 690.0, 0.0,
        "yield: ASTM F138 (316LVM, cold-worked bar) minimum 690 MPa; "
        "elongation: ASTM F138 cold-worked minimum 12 %; "
        "E: typical 193 GPa (not specified by F138)",
        0.12,
    ),
}


def second_moment_mm4(radius_mm: float) -> float:
    """I = pi r^4 / 4 of a solid round section, mm^4."""
    return math.pi * radius_mm**4 / 4.0


def yield_curvature_per_mm(material: Material, radius_mm: float) -> float:
    """kappa_y = eps_y / r: the curvature at which the outer fibre yields, 1/mm."""
    return material.yield_strain / radius_mm


def yield_moment_nmm(material: Material, radius_mm: float) -> float:
    """M_y = sigma_y pi r^3 / 4, N mm."""
    return material.yield_strength_mpa * math.pi * radius_mm**3 / 4.0


def plastic_moment_nmm(material: Material, radius_mm: float) -> float:
    """M_p = 4 sigma_y r^3 / 3 (fully plastic, perfectly plastic material), N mm."""
    return 4.0 * material.yield_strength_mpa * radius_mm**3 / 3.0


def _moment_epp(kappa: np.ndarray, e_mpa: float, sigma_y: float, r: float) -> np.ndarray:
    """Elastic-perfectly-plastic moment of a circle of radius r at curvatures |kappa| (closed form)."""
    k = np.abs(kappa)
    elastic = e_mpa * math.pi * r**4 / 4.0 * k
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.minimum(sigma_y / (e_mpa * k), r)
        root = np.sqrt(np.maximum(r * r - c * c, 0.0))
        j = c * (2 * c * c - r * r) * root / 8.0 + r**4 / 8.0 * np.arcsin(c / r)
        plastic = 4.0 * sigma_y / c * j + 4.0 * sigma_y / 3.0 * root**3
    return np.where(e_mpa * k * r <= sigma_y, elastic, plastic)


def moment_nmm(kappa_per_mm: np.ndarray | float, material: Material, radius_mm: float) -> np.ndarray:
    """Bending moment M(kappa) of the round section, N mm (odd in kappa).

    kappa_per_mm : (k,) curvatures, 1/mm. Closed form (module docstring), elastic-plastic with
    linear hardening.
    """
    kappa = np.asarray(kappa_per_mm, dtype=float)
    e, h = material.e_mpa, material.h_mpa
    epp = _moment_epp(kappa, e, material.yield_strength_mpa, radius_mm)
    m = h * second_moment_mm4(radius_mm) * np.abs(kappa) + (1.0 - h / e) * epp
    return np.sign(kappa) * m


def moment_numerical_nmm(kappa_per_mm: float, material: Material, radius_mm: float, *, points: int = 4000) -> float:
    """M(kappa) by direct integration of the stress over the section (reference for the tests).

    The section is cut into ``points`` strips of equal angle (y = r sin(phi), width 2 r cos(phi));
    each strip's stress comes from the stress-strain law at eps = kappa y. Gauss-Legendre in phi
    per strip, with the strip edges at the elastic-plastic boundary when it lies in the section.
    """
    r = radius_mm
    e, h, sy = material.e_mpa, material.h_mpa, material.yield_strength_mpa
    eps_y = sy / e

    def stress(eps: np.ndarray) -> np.ndarray:
        return np.where(np.abs(eps) <= eps_y, e * eps, np.sign(eps) * (sy + h * (np.abs(eps) - eps_y)))

    # integrand in phi over [-pi/2, pi/2]: sigma(kappa r sin phi) * r sin phi * 2 r cos phi * r cos phi
    breaks = [-math.pi / 2, math.pi / 2]
    if abs(kappa_per_mm) * r > eps_y:
        b = math.asin(eps_y / (abs(kappa_per_mm) * r))
        breaks = [-math.pi / 2, -b, b, math.pi / 2]
    x, w = np.polynomial.legendre.leggauss(8)
    total = 0.0
    per = max(1, points // (len(breaks) - 1))
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        edges = np.linspace(lo, hi, per + 1)
        mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
        phi = (mid[:, None] + half[:, None] * x[None, :]).ravel()
        wt = (half[:, None] * w[None, :]).ravel()
        y = r * np.sin(phi)
        total += float(np.sum(wt * stress(kappa_per_mm * y) * y * 2.0 * r * np.cos(phi) ** 2 * r))
    return total


def released_curvature(kappa_per_mm: np.ndarray | float, material: Material, radius_mm: float) -> np.ndarray:
    """kappa_released = kappa - M(kappa) / (E I): the curvature after the die opens, 1/mm.

    Zero for |kappa| <= kappa_y (an elastic bend springs back straight); odd and increasing in
    kappa beyond. kappa_per_mm : (k,) die curvatures, 1/mm.
    """
    kappa = np.asarray(kappa_per_mm, dtype=float)
    rel = kappa - moment_nmm(kappa, material, radius_mm) / (material.e_mpa * second_moment_mm4(radius_mm))
    return np.where(np.abs(kappa) <= yield_curvature_per_mm(material, radius_mm), 0.0, rel)


def die_curvature(kappa_target_per_mm: np.ndarray | float, material: Material, radius_mm: float) -> np.ndarray:
    """The die curvature magnitude that releases to ``kappa_target_per_mm`` (>= 0), 1/mm.

    Solves the monotone relation released_curvature(kappa_die) = kappa_target per point
    (``scipy.optimize.elementwise.find_root`` on a bracket from kappa_y to a curvature that
    releases past the target). A zero target gives 0 (no bend; any die curvature up to kappa_y
    releases to 0 as well). kappa_target_per_mm : (k,) >= 0.
    """
    target = np.asarray(kappa_target_per_mm, dtype=float)
    if np.any(target < 0) or not np.all(np.isfinite(target)):
        raise ValueError("target curvatures must be finite and >= 0")
    ky = yield_curvature_per_mm(material, radius_mm)
    ei = material.e_mpa * second_moment_mm4(radius_mm)
    # kappa_released >= (1 - H/E) kappa - M_p/(EI) - kappa_y, so this upper end releases past the target
    hi = (target + plastic_moment_nmm(material, radius_mm) / ei + ky) / (1.0 - material.h_mpa / material.e_mpa) + ky
    lo = np.full_like(target, ky)
    res = elementwise.find_root(lambda k, t: released_curvature(k, material, radius_mm) - t, (lo, hi),
                                args=(target,), tolerances={"xatol": 1e-15, "xrtol": 4 * np.finfo(float).eps})
    out = np.where(target > 0, res.x, 0.0)
    return out if out.ndim else float(out)
