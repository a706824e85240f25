"""The standard curve of a cluster: align its members, fit one B-spline, put it in the rod frame (section 3.5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .bspline import CurveFit, KnotMode, StandardCurve, fit_bspline, knot_vector, project_to_curve
from .curves import arc_length, chord_length, reach_fall, resample, standard_frame
from .registration import align_prepared, prepare_curve

#: Arc-length step mm at which members are resampled for the fit, so that every member
#: counts by its length, not by how densely it was sampled.
FIT_STEP_MM = 1.0
#: Arc-length step mm of the coarser copy of the members on which the start parameter is
#: chosen (:func:`_choose_start_parameter`); the fit itself uses FIT_STEP_MM.
SEARCH_STEP_MM = 4.0
#: A fitted curve whose distance from its start falls by more than this (mm) anywhere is refitted
#: with a bending term (:func:`_without_turning_back`), starting at BENDING_START (relative), for at
#: most BENDING_ROUNDS 2-fold steps (1e-5 to 0.16).
TURN_BACK_MM = 0.25
BENDING_START = 1e-5
BENDING_ROUNDS = 14
#: Default slack mm of a member's reach along its standard curve beyond its own length (the
#: study's default ``landmark_tolerance_mm``; the run passes the study's).
REACH_SLACK_MM = 5.0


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
                       rel_tolerance: float = 1e-6, weights: Sequence[float] | None = None,
                       slack_mm: float = REACH_SLACK_MM) -> StandardFit:
    """Standard curve of a cluster of rods.

    Parameters
    ----------
    curves : member centre points, each (N_i, 3) mm ordered from the start (sacral) point,
        I_e only, in any pose.

    Every member is aligned (start points coincident, best rotation about them) to the member
    with the longest chord; one B-spline is fitted to all their points resampled every 1 mm
    (section 3.5), and the curve and the aligned members are moved into the rod frame:
    S(t_start) at the origin, the chord to S(t_end) along +z, +x towards the curve point
    farthest from the chord.

    Where the curve starts and ends on its knot vector is chosen, not assumed. Distances
    alone leave it open, and forcing the members' ends onto the ends of the domain bends
    the curve into a tight hook there (seen on the demo: bend radii of 8 mm at the T10 end and
    29 mm at the sacral end, where the member rods bend at 80 mm and more). So every
    member's start point (they coincide) is anchored at a start parameter chosen by least
    squares on a grid (:func:`_start_parameters`), the far end is free, and the domain is cut
    where the members' points end. The knots stay the method's; only ``domain`` moves inside
    [t_n, t_(m-n)]. The grid is searched on the members resampled every 4 mm (a quarter of
    the points, the same choice on every test cluster); one fit on the 1 mm samples follows,
    started from the chosen search fit's curve.

    No curve longer than its members: each member's foot points stay within its own arc
    length plus ``slack_mm`` (the study's ``landmark_tolerance_mm``, the slack of the cut to
    length) and within the longest member's length, so that no member slides along the curve
    (:func:`prebent_cad.bspline.fit_bspline`'s ``reach_mm``); the curve ends where its members'
    points end, so at most at the longest member's length.

    ``weights`` (one positive number per member, default 1) weight the members in the fit:
    a member is resampled every 1 mm / weight (4 mm / weight in the search), so it counts by
    its length times its weight.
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
    options = dict(degree=degree, control_points=control_points, knots=knots,
                   rel_tolerance=rel_tolerance, max_iterations=max_iterations)
    weights = np.ones(len(curves)) if weights is None else np.asarray(weights, dtype=float)
    lengths = np.array([arc_length(c)[-1] for c in curves])
    reach = np.minimum(lengths + slack_mm, lengths.max())  # mm along the curve, per member
    start_parameter, search_fit = _choose_start_parameter(aligned, SEARCH_STEP_MM, weights, reach, **options)
    points, starts = _stacked_samples(aligned, FIT_STEP_MM, weights)
    fit = fit_bspline(points, start_points=starts, start_parameter=start_parameter,
                      initial=search_fit.curve, reach_mm=_per_point(reach, starts, len(points)), **options)
    fit = _without_turning_back(fit, aligned, weights, reach, start_parameter, options)
    start_t = float(fit.parameters[starts[0]])
    curve = _cut_domain(fit, start_t)
    dense = curve.sample(2001)
    rotation, translation = standard_frame(dense[0], dense[-1], dense)
    curve = curve.transformed(rotation, translation)
    aligned = [a @ rotation.T + translation for a in aligned]
    members = []
    for a in aligned:
        _, d = project_to_curve(curve, a)
        members.append(MemberFit(float(np.sqrt(np.mean(d**2))), float(d.max())))
    return StandardFit(curve, reference, aligned, members, fit.rms_mm, fit.iterations, fit.converged)


def _stacked_samples(aligned: Sequence[np.ndarray], step_mm: float,
                     weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Members resampled every ``step_mm / weight`` (weights default 1), stacked: points (K, 3) mm
    and each member's first index."""
    weights = np.ones(len(aligned)) if weights is None else weights
    samples = [resample(c, step_mm / w) for c, w in zip(aligned, weights)]
    return np.concatenate(samples), np.cumsum([0] + [len(s) for s in samples[:-1]])


def _cut_domain(fit: CurveFit, start_t: float) -> StandardCurve:
    """The fitted curve on [start_t, the last foot point]: it ends where its members' points end."""
    return StandardCurve(fit.curve.degree, fit.curve.knots, fit.curve.control_points,
                         (start_t, min(fit.curve.domain[1], float(fit.parameters.max()))))


def _without_turning_back(fit: CurveFit, aligned: Sequence[np.ndarray], weights: np.ndarray, reach_mm: np.ndarray,
                          start_parameter: float, options: dict) -> CurveFit:
    """The fit, or where its curve turns back towards its start by more than TURN_BACK_MM (a
    cusp where members of different lengths and shapes end: the curve stalls and folds), a
    refit with a bending term (:func:`prebent_cad.bspline.fit_bspline`'s ``bending``): the
    least, growing 2-fold from BENDING_START times the squared RMS over a bending energy,
    whose fit on the members resampled every SEARCH_STEP_MM does not turn back, then refitted
    on the fit's points (every FIT_STEP_MM; growing on if that one still turns back). If none
    does, the last refit: the CAD check ``reach`` then fails the rod. ``reach_mm`` (M,) per member."""
    def turns_back(f: CurveFit) -> bool:
        return float(reach_fall(_cut_domain(f, start_parameter).sample(2001)).max()) > TURN_BACK_MM

    if not turns_back(fit):
        return fit
    # the squared RMS over the bending energy of a curve of the longest reach that bends by a
    # radian over the parameter interval dt (|S''| ~ reach / dt^2 over dt)
    dt = fit.curve.domain[1] - start_parameter
    scale = fit.rms_mm**2 * dt**3 / float(np.max(reach_mm)) ** 2
    samples = {step: _stacked_samples(aligned, step, weights) for step in (SEARCH_STEP_MM, FIT_STEP_MM)}

    def refit(step: float, initial: CurveFit, bending: float) -> CurveFit:
        points, starts = samples[step]
        return fit_bspline(points, start_points=starts, start_parameter=start_parameter, initial=initial.curve,
                           reach_mm=_per_point(reach_mm, starts, len(points)), bending=bending, **options)

    coarse = fine = fit
    for k in range(BENDING_ROUNDS):
        bending = BENDING_START * 2.0**k * scale
        coarse = refit(SEARCH_STEP_MM, coarse, bending)
        if turns_back(coarse) and k < BENDING_ROUNDS - 1:
            continue
        fine = refit(FIT_STEP_MM, coarse, bending)
        if not turns_back(fine):
            break
    return fine


def _per_point(per_member: np.ndarray, starts: np.ndarray, count: int) -> np.ndarray:
    """(count,) the member values (M,) repeated over each member's stacked points."""
    return np.repeat(per_member, np.diff(np.append(starts, count)))


def _start_fits(aligned: Sequence[np.ndarray], step_mm: float, weights: np.ndarray | None = None,
                reach_mm: np.ndarray | None = None, **options) -> list[tuple[float, CurveFit]]:
    """(start parameter, fit) for every candidate of :func:`_start_parameters`, on the members
    (aligned, start points coincident) resampled every ``step_mm``; ``reach_mm`` (M,) per member."""
    points, starts = _stacked_samples(aligned, step_mm, weights)
    reach = None if reach_mm is None else _per_point(reach_mm, starts, len(points))
    return [(float(a), fit_bspline(points, start_points=starts, start_parameter=a, reach_mm=reach, **options))
            for a in _start_parameters(options["degree"], options["control_points"], options["knots"])]


def _choose_start_parameter(aligned: Sequence[np.ndarray], step_mm: float, weights: np.ndarray | None = None,
                            reach_mm: np.ndarray | None = None, **options) -> tuple[float, CurveFit]:
    """The candidate start parameter of the least RMS among the fits that converged (if none
    did, of the least RMS), and its fit: the fits on every candidate that fail to converge
    within ``max_iterations`` are those that crawl towards a tight bend, so they are left out."""
    fits = _start_fits(aligned, step_mm, weights, reach_mm, **options)
    return min(fits, key=lambda af: (not af[1].converged, af[1].rms_mm))


def _start_parameters(degree: int, control_points: int, knots: KnotMode) -> np.ndarray:
    """Candidate start parameters: the first span of the domain in tenths (past it a span
    would only be wasted; its last tenth is left out, where the fit slides without end)."""
    kv = knot_vector(degree, control_points, knots)
    first, second = float(kv[degree]), float(kv[degree + 1])
    return first + (second - first) * np.arange(9) / 10.0
