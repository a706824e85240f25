"""Synthetic adult-spinal-deformity rod cohorts with known answers.

What is modelled
----------------
* A rod is a curve integrated from curvature along its arc length s (mm), in the patient
  frame: +z cranial, +y anterior, +x to the patient's left. It runs from a short caudal
  overhang below the sacral fixation point, through the evaluation interval I_e (sacrum to
  T10, 250-330 mm), to a proximal part beyond T10.
* Sagittal plane: lumbar lordosis (20-70 deg) with a share (default 70 %) of it over L4-S1,
  the lowest ~70 mm, the rest over L1-L4; thoracic kyphosis (0-45 deg) from T12 upwards.
  The rod starts tilted forwards by about the lordosis angle so the lumbar apex is upright.
* Coronal plane: up to two bends (lumbar and thoracic, up to about +-30 deg), as from
  deformity correction.
* Both rods of a patient share the patient's shape up to small side-to-side differences and
  lie about 45 mm apart; shape families have known membership; each patient's scan has a
  random pose (rotation and translation); landmarks carry noise (default 1 mm); centre points
  are unevenly spaced, noisy (default 0.05 mm) and optionally shuffled.

What is not modelled
--------------------
Vertebral geometry, screw heads, notches and local kinks from hand bending, springback,
torsion of the rod, rods crossing connectors, and CT artefacts (see ``phantoms`` for
CT-like volumes and meshes made from these curves).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class RodShape:
    """Shape parameters of one rod (degrees and millimetres)."""

    lordosis_deg: float = 50.0
    kyphosis_deg: float = 30.0
    coronal_lumbar_deg: float = 0.0
    coronal_thoracic_deg: float = 0.0
    interval_mm: float = 290.0  #: arc length sacral point -> T10 point
    lower_share: float = 0.7  #: share of the lordosis over L4-S1
    overhang_mm: float = 10.0  #: rod below the sacral fixation point
    proximal_mm: float = 60.0  #: rod beyond T10

    def perturbed(self, rng: np.random.Generator, angle_deg: float, length_mm: float) -> "RodShape":
        """A similar shape: angles and the interval length jittered (normal, given sigmas)."""
        j = lambda s: float(rng.normal(0.0, s))  # noqa: E731
        return replace(
            self,
            lordosis_deg=self.lordosis_deg + j(angle_deg),
            kyphosis_deg=max(0.0, self.kyphosis_deg + j(angle_deg)),
            coronal_lumbar_deg=self.coronal_lumbar_deg + j(angle_deg),
            coronal_thoracic_deg=self.coronal_thoracic_deg + j(angle_deg),
            interval_mm=self.interval_mm + j(length_mm),
        )


def _bump(s: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Hann window of unit integral, centred at ``centre`` with full width ``width`` (mm)."""
    u = (s - centre) / width
    w = np.where(np.abs(u) < 0.5, 1.0 + np.cos(2.0 * np.pi * u), 0.0)
    return w / width


def rod_curve(shape: RodShape, step_mm: float = 0.25) -> tuple[np.ndarray, float, float]:
    """Centre curve of a rod in the patient frame.

    Returns
    -------
    points : (N, 3) mm from the caudal end, evenly spaced by ``step_mm``.
    sacral_s_mm, t10_s_mm : arc lengths of the two fixation points.
    """
    total = shape.overhang_mm + shape.interval_mm + shape.proximal_mm
    s = np.arange(0.0, total + step_mm / 2, step_mm)
    s0 = shape.overhang_mm
    lumbar = 0.62 * shape.interval_mm  # S1 .. L1
    lord = np.radians(shape.lordosis_deg)
    kyph = np.radians(shape.kyphosis_deg)
    kappa_sag = (
        -lord * shape.lower_share * _bump(s, s0 + 35.0, 80.0)
        - lord * (1.0 - shape.lower_share) * _bump(s, s0 + 0.5 * (70.0 + lumbar), lumbar - 40.0)
        + kyph * _bump(s, s0 + lumbar + 0.5 * (total - s0 - lumbar), 1.6 * (total - s0 - lumbar))
    )
    kappa_cor = (
        np.radians(shape.coronal_lumbar_deg) * _bump(s, s0 + 0.45 * lumbar, 0.9 * lumbar)
        + np.radians(shape.coronal_thoracic_deg) * _bump(s, s0 + lumbar + 40.0, 140.0)
    )
    alpha = 0.55 * lord + cumulative_trapezoid(kappa_sag, s, initial=0.0)  # sagittal tilt
    beta = cumulative_trapezoid(kappa_cor, s, initial=0.0)  # coronal tilt
    tangent = np.stack([np.sin(beta), np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta)], axis=1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    points = cumulative_trapezoid(tangent, s, axis=0, initial=0.0)
    return points, s0, s0 + shape.interval_mm


@dataclass(frozen=True)
class SyntheticRod:
    """One generated rod with its known answers, in scanner coordinates (mm)."""

    id: str
    patient: str
    side: str
    family: int  #: known shape family (0-based)
    points: np.ndarray  #: (N, 3) noisy centre points as a scanner would give them
    true_curve: np.ndarray  #: (M, 3) noise-free centre curve from the caudal end
    sacral_point: np.ndarray  #: (3,) noisy landmark
    t10_point: np.ndarray  #: (3,)
    shape: RodShape = field(default_factory=RodShape)


def _sample_unevenly(curve: np.ndarray, rng: np.random.Generator, spacing_mm: tuple[float, float],
                     noise_mm: float) -> np.ndarray:
    from ..curves import arc_length, point_at_arc_length

    total = arc_length(curve)[-1]
    gaps = rng.uniform(*spacing_mm, size=int(total / spacing_mm[0]) + 2)
    s = np.concatenate([[0.0], np.cumsum(gaps)])
    s = np.append(s[s < total], total)
    return point_at_arc_length(curve, s) + rng.normal(0.0, noise_mm, size=(len(s), 3))


def make_patient(patient: str, shapes: dict[str, tuple[int, RodShape]], rng: np.random.Generator, *,
                 landmark_noise_mm: float = 1.0, point_noise_mm: float = 0.05,
                 spacing_mm: tuple[float, float] = (0.4, 1.6), shuffle: bool = False,
                 random_pose: bool = True, lateral_mm: float = 22.5) -> list[SyntheticRod]:
    """Both rods of a patient, placed side by side and posed together as in one CT scan.

    ``shapes`` maps side ("left"/"right") to (family, shape); the rods start ``lateral_mm``
    to either side of the midline.
    """
    rotation = Rotation.random(random_state=rng).as_matrix() if random_pose else np.eye(3)
    offset = rng.uniform(-100.0, 100.0, size=3) if random_pose else np.zeros(3)
    rods = []
    for side, (family, shape) in shapes.items():
        curve, s0, s1 = rod_curve(shape)
        lateral = np.array([lateral_mm if side == "left" else -lateral_mm, 0.0, 0.0])
        true_curve = (curve + lateral) @ rotation.T + offset
        from ..curves import point_at_arc_length

        marks = point_at_arc_length(true_curve, np.array([s0, s1]))
        marks = marks + rng.normal(0.0, landmark_noise_mm / np.sqrt(3.0), size=(2, 3))
        pts = _sample_unevenly(true_curve, rng, spacing_mm, point_noise_mm)
        if shuffle:
            pts = pts[rng.permutation(len(pts))]
        rod_id = f"{patient}-{side[0].upper()}"
        rods.append(SyntheticRod(rod_id, patient, side, family, pts, true_curve, marks[0], marks[1], shape))
    return rods


#: Shape families of the demo cohort, shaped like the method's case study (degrees, mm).
DEMO_FAMILIES = (
    RodShape(lordosis_deg=37, kyphosis_deg=24, coronal_lumbar_deg=-18, coronal_thoracic_deg=30, interval_mm=275),
    RodShape(lordosis_deg=56, kyphosis_deg=12, coronal_lumbar_deg=-22, coronal_thoracic_deg=-27, interval_mm=270),
    RodShape(lordosis_deg=24, kyphosis_deg=42, coronal_lumbar_deg=7, coronal_thoracic_deg=-23, interval_mm=267),
    RodShape(lordosis_deg=42, kyphosis_deg=17, coronal_lumbar_deg=-1, coronal_thoracic_deg=-22, interval_mm=273),
    RodShape(lordosis_deg=60, kyphosis_deg=30, coronal_lumbar_deg=21, coronal_thoracic_deg=26, interval_mm=261),
)
"""Chosen from random shapes in the modelled ranges so that the families' D_rms are 7.5-14 mm apart."""

#: (patient, left family, right family): 26 rods of 13 patients, families of 8, 7, 6, 4, 1 rods.
#: P12 and P13 have rods of different families, as the method saw left and right rods of
#: different patients sharing a cluster.
DEMO_PATIENTS = (
    ("P01", 0, 0), ("P02", 0, 0), ("P03", 0, 0), ("P04", 0, 0),
    ("P05", 1, 1), ("P06", 1, 1), ("P07", 1, 1),
    ("P08", 2, 2), ("P09", 2, 2),
    ("P10", 3, 3), ("P11", 3, 3),
    ("P12", 1, 2), ("P13", 2, 4),
)


def make_cohort(patients=DEMO_PATIENTS, families=DEMO_FAMILIES, *, seed: int = 7,
                patient_sigma_deg: float = 1.0, side_sigma_deg: float = 0.4, length_sigma_mm: float = 4.0,
                **patient_kwargs) -> list[SyntheticRod]:
    """A cohort of rods: each patient's shape is its family's, jittered by ``patient_sigma_deg``;
    each rod jitters its patient's shape by ``side_sigma_deg``.

    ``patients`` is a sequence of (patient id, left family, right family).
    """
    rng = np.random.default_rng(seed)
    rods: list[SyntheticRod] = []
    for patient, left, right in patients:
        base = {fam: families[fam].perturbed(rng, patient_sigma_deg, length_sigma_mm) for fam in {left, right}}
        shapes = {
            "left": (left, base[left].perturbed(rng, side_sigma_deg, 1.0)),
            "right": (right, base[right].perturbed(rng, side_sigma_deg, 1.0)),
        }
        rods.extend(make_patient(patient, shapes, rng, **patient_kwargs))
    return rods


def s_curve_standard(twist_mm: float = 3.0, name: str = "S1"):
    """A standard curve of the tests and benchmarks: a 3D S-shaped centre curve of about 310 mm
    (bend radius >= 100 mm, one inflection; ``twist_mm`` its sideways bow), as a
    ``prebent_cad.bspline.StandardCurve`` (cubic, parameter z in [0, 300] mm, rod frame mm)."""
    from scipy.interpolate import make_interp_spline

    from ..bspline import StandardCurve

    z = np.linspace(0, 300, 40)
    x = 25 * np.sin(z / 300 * 2 * np.pi * 0.9) + 0.0005 * (z - 150) ** 2
    y = twist_mm * np.sin(z / 100)
    sp = make_interp_spline(z, np.c_[x, y, z], k=3)
    return StandardCurve(3, sp.t, sp.c, (0.0, 300.0), name)


def write_centreline_csv(path: Path, points: np.ndarray) -> None:
    """Centre points as CSV with header x,y,z (mm, 6 decimals)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["x", "y", "z"])
        w.writerows([[f"{v:.6f}" for v in p] for p in points])


def write_study(folder: Path, rods: list[SyntheticRod], *, name: str = "synthetic-cohort",
                tolerance_mm: float = 6.0, rod_diameter_mm: float = 5.5, extra: str = "") -> Path:
    """Write a study folder (study.toml + rods/<id>.csv) for a generated cohort."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fmt = lambda p: "[" + ", ".join(f"{v:.3f}" for v in p) + "]"  # noqa: E731
    lines = [
        "# Generated by prebent_cad.testing.synthetic: a synthetic cohort with known shape families.",
        "[study]",
        f'name = "{name}"',
        'units = "mm"',
        f"rod_diameter_mm = {rod_diameter_mm}",
        f"tolerance_mm = {tolerance_mm}",
        "min_cluster_size = 2",
        "source_date_epoch = 1767225600  # fixed STEP timestamp: 2026-01-01, for reproducible files",
        extra,
        "",
    ]
    for rod in rods:
        write_centreline_csv(folder / "rods" / f"{rod.id}.csv", rod.points)
        lines += [
            "[[rods]]",
            f'id = "{rod.id}"',
            f'patient = "{rod.patient}"',
            f'side = "{rod.side}"',
            f'centreline = "rods/{rod.id}.csv"',
            f"sacral_point = {fmt(rod.sacral_point)}",
            f"t10_point = {fmt(rod.t10_point)}",
            f"# family {rod.family + 1} (known answer)",
            "",
        ]
    path = folder / "study.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
