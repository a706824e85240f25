"""The standard curve of a cluster: align its members, fit one B-spline, put it in the rod frame (section 3.5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .bspline import CurveFit, KnotMode, StandardCurve, fit_bspline, project_to_curve
from .curves import chord_length, resample, standard_frame
from .registration import align_prepared, prepare_curve

#: Arc-length step mm at which members are resampled for the fit, so that every member
#: counts by its length, not by how densely it was sampled.
FIT_STEP_MM = 1.0


@dataclass(frozen=True)
class MemberFit:
    rms_mm: float  #: RMS distance of the member's centre points from the standard curve
    max_mm: float  #: largest distance


@dataclass(frozen=True)
class StandardFit:
    """A cluster's standard curve, in the standard rod frame (start at the origin, chord on +z)."""

    curve: StandardCurve
    reference: int  #: index of the member with the longest chord (alignment target)
    aligned: list[np.ndarray]  #: members' centre points, aligned, in the rod frame (mm)
    members: list[MemberFit]
    rms_mm: float  #: RMS over all fitted points
    iterations: int
    converged: bool


def fit_standard_curve(curves: Sequence[np.ndarray], degree: int = 3, control_points: int = 5,
                       knots: KnotMode = "uniform", *, max_iterations: int = 200,
                       rel_tolerance: float = 1e-6) -> StandardFit:
    """Standard curve of a cluster of rods.

    Parameters
    ----------
    curves : member centre points, each (N_i, 3) mm ordered from the start (sacral) point,
        I_e only, in any pose.

    Every member is aligned (start points coincident, best rotation about them) to the member
    with the longest chord; one B-spline is fitted to all their points resampled every 1 mm,
    every member's start point anchored at the domain start (they coincide). Anchoring the far
    end too would force one member's end onto the curve's last parameter, and the curve then
    curls into a tight hook over its last millimetres to reach it (seen: a bend radius of 8 mm);
    so the far end is free, and the domain is cut where the members' points end;
    the curve and the aligned members are then moved into the rod frame: S(t_start) at the
    origin, the chord to S(t_end) along +z, +x towards the curve point farthest from the chord.
    """
    if len(curves) < 1:
        raise ValueError("a cluster needs at least one curve")
    curves = [np.asarray(c, dtype=float) for c in curves]
    reference = max(range(len(curves)), key=lambda i: chord_length(curves[i]))
    target = prepare_curve(curves[reference])
    rotations, _, _ = align_prepared(target, [prepare_curve(c) for c in curves])
    # x -> R (x - p1) + p1_reference: start points coincident, rotated about them
    aligned = [(c - c[0]) @ r.T + target.start for c, r in zip(curves, rotations)]
    aligned[reference] = curves[reference]
    samples = [resample(c, FIT_STEP_MM) for c in aligned]
    starts = np.cumsum([0] + [len(s) for s in samples[:-1]])
    fit: CurveFit = fit_bspline(np.concatenate(samples), degree=degree, control_points=control_points,
                                knots=knots, start_points=starts,
                                rel_tolerance=rel_tolerance, max_iterations=max_iterations)
    # The rod ends where the members' points end: the domain is cut at the largest foot
    # parameter, so no part of the curve runs on past the data.
    t0, t1 = fit.curve.domain
    curve = StandardCurve(fit.curve.degree, fit.curve.knots, fit.curve.control_points,
                          (t0, min(t1, float(fit.parameters.max()))))
    dense = curve.sample(2001)
    rotation, translation = standard_frame(dense[0], dense[-1], dense)
    curve = curve.transformed(rotation, translation)
    aligned = [a @ rotation.T + translation for a in aligned]
    members = []
    for a in aligned:
        _, d = project_to_curve(curve, a)
        members.append(MemberFit(float(np.sqrt(np.mean(d**2))), float(d.max())))
    return StandardFit(curve, reference, aligned, members, fit.rms_mm, fit.iterations, fit.converged)
