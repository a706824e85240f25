"""Bend program rows -> the formed rod (straights and circular arcs), and its deviation from the
standard curve.

Frame and units: the standard rod's frame, mm; angles in degrees in the rows. The conventions
are those of :data:`prebent_cad.bend.program.CONVENTIONS`.
"""

from __future__ import annotations

import math

import numpy as np

from ..bspline import StandardCurve
from ..curves import project_to_polyline, resample
from ..registration import align_direct

#: Arcs are drawn with a point at least every this many degrees.
ARC_STEP_DEG = 0.25
#: Both rods are resampled at this arc-length step mm before their distances are taken.
COMPARE_STEP_MM = 0.2


def _turn(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """v turned by ``angle`` rad right-handed about the unit ``axis`` (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1.0 - c)


def formed_rod(feed_mm: np.ndarray, rotation_deg: np.ndarray, released_angle_deg: np.ndarray,
               released_radius_mm: np.ndarray, *, start_mm: np.ndarray, start_tangent: np.ndarray,
               reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The released rod of a program, from its sacral end.

    Parameters
    ----------
    feed_mm, rotation_deg, released_angle_deg, released_radius_mm : (n + 1,) the program's
        columns (the last row the final straight).
    start_mm (3,) mm, start_tangent (3,), reference (3,) : the sacral end, the tangent there and
        the zero reference (the bend side at rotation 0), in the standard rod's frame.

    Returns
    -------
    points : (k, 3) mm, the centre line: straights as their end points, arcs sampled every
        ARC_STEP_DEG or finer.
    bends : (n, 3) mm, the middle of every bend's arc.

    Each row: the rod turns by rotation_deg right-handed about its tangent T (so the bend side,
    in the rod, turns by -rotation_deg), the straight feed_mm follows along T, then the arc of
    released_radius_mm over released_angle_deg bends T towards the bend side.
    """
    point = np.asarray(start_mm, dtype=float).copy()
    tangent = np.asarray(start_tangent, dtype=float) / np.linalg.norm(start_tangent)
    side = np.asarray(reference, dtype=float) - tangent * (tangent @ reference)
    side /= np.linalg.norm(side)
    points, middles = [point], []
    for feed, rotation, angle_deg, radius in zip(feed_mm, rotation_deg, released_angle_deg, released_radius_mm):
        side = _turn(side, tangent, -math.radians(rotation))
        point = point + feed * tangent
        points.append(point)
        if angle_deg == 0.0:
            continue
        angle = math.radians(angle_deg)
        phi = np.linspace(0.0, angle, max(2, math.ceil(abs(angle_deg) / ARC_STEP_DEG)) + 1)[1:]
        arc = point + radius * (np.sin(phi)[:, None] * tangent + (1.0 - np.cos(phi))[:, None] * side)
        middles.append(point + radius * (math.sin(angle / 2) * tangent + (1.0 - math.cos(angle / 2)) * side))
        points.extend(arc)
        tangent, side = math.cos(angle) * tangent + math.sin(angle) * side, -math.sin(angle) * tangent + math.cos(angle) * side
        point = arc[-1]
    return np.array(points), np.array(middles).reshape(-1, 3)


def standard_rod_points(curve: StandardCurve, proximal_extension_mm: float = 0.0, count: int = 4001) -> np.ndarray:
    """The standard rod's centre line (k, 3) mm: the curve, then the straight proximal extension
    along its end tangent."""
    points = curve.sample(count)
    if proximal_extension_mm > 0:
        end = curve(curve.domain[1], 1)
        end = end / np.linalg.norm(end)
        steps = np.linspace(0.0, proximal_extension_mm, max(2, math.ceil(proximal_extension_mm / COMPARE_STEP_MM)) + 1)[1:]
        points = np.vstack([points, points[-1] + steps[:, None] * end])
    return points


def deviation_mm(formed: np.ndarray, standard: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """How far the formed rod (k, 3) lies from the standard rod (m, 3), mm: start points made
    coincident, the formed rod turned about them onto the standard (the best rotation,
    :func:`prebent_cad.registration.align_direct`); then the largest distance of either rod's
    points from the other polyline (both resampled every COMPARE_STEP_MM), and the RMS of the
    formed rod's distances. Returns (max_mm, rms_mm, rotation (3, 3), translation (3,) mm): x -> R x + t
    moves the formed rod onto the standard."""
    rotation, translation, _ = align_direct(formed, standard)
    moved = formed @ rotation.T + translation
    a, b = resample(moved, COMPARE_STEP_MM), resample(standard, COMPARE_STEP_MM)
    d_ab = project_to_polyline(b, a)[2]
    d_ba = project_to_polyline(a, b)[2]
    return float(max(d_ab.max(), d_ba.max())), float(np.sqrt(np.mean(d_ab**2))), rotation, translation
