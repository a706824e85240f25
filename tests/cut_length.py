"""An independent computation of D to a standard rod cut to length (for the tests only).

Nothing here uses the package's registration: the cut is linear interpolation along the
curve's arc length, the rotation about the common start point is found by plain ICP (closest
points on a target resampled every 0.02 mm with scipy's cKDTree, then scipy's best rotation onto
them), from a few starts.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation


def arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def at_arc(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    sv = arc(points)
    return np.stack([np.interp(s, sv, points[:, k]) for k in range(3)], axis=1)


def cut_to_length_d(curve: np.ndarray, interval: np.ndarray, slack_mm: float) -> tuple[float, float]:
    """(D_rms, largest distance) mm of a rod's I_e (K, 3) against a standard curve (M, 3) cut at
    the rod's arc length L + slack_mm (the whole curve when it is shorter): the I_e resampled
    every 1 mm as the source, start points coincident, the best rotation about them."""
    length = arc(interval)[-1]
    total = arc(curve)[-1]
    cut = min(length + slack_mm, total)
    target = at_arc(curve, np.linspace(0.0, cut, int(np.ceil(cut / 0.02)) + 1)) - curve[0]  # every 0.02 mm
    source = at_arc(interval, np.linspace(0.0, length, int(np.ceil(length - 1e-9)) + 1)) - interval[0]
    tree = cKDTree(target)

    def icp(rotation: Rotation) -> tuple[float, Rotation]:
        """Closest points, then the best rotation about the origin onto them, until D settles."""
        previous = np.inf
        for _ in range(500):
            d, idx = tree.query(rotation.apply(source))
            rms = float(np.sqrt(np.mean(d**2)))
            if previous - rms < 1e-10:
                break
            previous = rms
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                rotation = Rotation.align_vectors(target[idx], source)[0]
        return rms, rotation

    # starts: the identity, and the rotation taking the source's points onto the target's at
    # the same and at proportional arc lengths
    starts = [Rotation.identity()]
    s_src = arc(source)
    for scale in (1.0, cut / max(length, 1e-9)):
        same = at_arc(target, np.clip(s_src * scale, 0.0, cut))
        with warnings.catch_warnings():  # a straight source: the rotation about its line is free
            warnings.simplefilter("ignore", UserWarning)
            starts.append(Rotation.align_vectors(same[1:], source[1:])[0])
    _, best = min((icp(r) for r in starts), key=lambda x: x[0])
    d, _ = tree.query(best.apply(source))
    return float(np.sqrt(np.mean(d**2))), float(d.max())


def reach_fall_mm(points: np.ndarray) -> float:
    """How far the distance from the first point falls below the most it reached before, mm."""
    distance = np.linalg.norm(points - points[0], axis=1)
    return float(np.max(np.maximum.accumulate(distance) - distance))
