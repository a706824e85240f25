"""Start-anchored ICP (section 3.3) and the curve dissimilarity D_rms.

Frames: every curve is an (N, 3) array in mm, ordered from its start point (the sacral
fixation point). The alignment moves the source so that its start point coincides with
the target's and rotates it about that common point.

Two forms are implemented:

* ``align_mirrored``: the method's form. Both point sets are reflected through their
  start points (p' = 2 p_1 - p), so that the centroid of each merged set is its start point,
  and ordinary rigid ICP (rotation and translation) aligns the merged sets.
* ``align_direct``: the equivalent direct form. By the symmetry of the merged sets the
  translation of the method's ICP is zero about the common start point, so each iteration
  is a best rotation about that point (Kabsch without centring) against the same
  correspondences. Both forms give the same D (a test shows it to 1e-6 mm).

Closest points are taken on the target polyline's segments, not only its samples, so D
does not depend on how densely the target is sampled; the source is resampled at a fixed
arc-length step, so D does not depend on its sampling either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .curves import arc_length, chord_length, point_at_arc_length, project_to_polyline, resample

#: Arc-length step mm at which source curves are resampled before alignment.
SOURCE_STEP_MM = 1.0
_MAX_ITERATIONS = 200
_RMS_TOLERANCE_MM = 1e-10


@dataclass(frozen=True)
class Dissimilarity:
    """Result of aligning two rods' evaluation intervals."""

    rms_mm: float  #: D_rms: RMS of the source's closest-point distances to the target
    max_mm: float  #: largest of those distances
    target: int  #: 0 if the first curve given was the target (the longer chord), else 1
    rotation: np.ndarray  #: (3, 3) rotation of the source about its start point
    translation: np.ndarray  #: (3,) so that x -> R x + t maps source onto target (mm)
    iterations: int

    def __float__(self) -> float:
        return self.rms_mm

    def apply(self, source_points: np.ndarray) -> np.ndarray:
        """Move source points (N, 3) mm onto the target."""
        return source_points @ self.rotation.T + self.translation


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum |R src_i - dst_i|^2 (no centring: rotation about the origin)."""
    h = src.T @ dst
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _kabsch_rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising sum |R src_i + t - dst_i|^2 (centred Kabsch)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    r = _kabsch(src - cs, dst - cd)
    return r, cd - r @ cs


def _mirrored(polyline: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The polyline and its reflection through ``start`` joined into one polyline through it."""
    return np.concatenate([(2.0 * start - polyline)[:0:-1], polyline])


def _initial_rotations(source: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
    """Starting rotations about the origin for the ICP search.

    Kabsch on arc-length correspondences (same arc length, and proportional arc length)
    recovers any rotation of a similar curve, up to 180 degrees, in closed form; the identity
    covers curves that are already aligned.
    """
    s_src = arc_length(source)
    len_t = arc_length(target)[-1]
    same = point_at_arc_length(target, np.minimum(s_src, len_t))
    prop = point_at_arc_length(target, s_src * (len_t / max(s_src[-1], 1e-12)))
    return [_kabsch(source, same), _kabsch(source, prop), np.eye(3)]


def _icp_direct(source: np.ndarray, match_line: np.ndarray, tree: cKDTree, rotation: np.ndarray):
    """Rotation-only ICP about the origin against a polyline. Returns (R, iterations)."""
    previous = np.inf
    for iteration in range(1, _MAX_ITERATIONS + 1):
        moved = source @ rotation.T
        _, foot, dist = project_to_polyline(match_line, moved, tree)
        rms = float(np.sqrt(np.mean(dist**2)))
        rotation = _kabsch(source, foot)
        if previous - rms < _RMS_TOLERANCE_MM:
            break
        previous = rms
    return rotation, iteration


def _prepare(curve: np.ndarray) -> np.ndarray:
    curve = np.asarray(curve, dtype=float)
    if curve.ndim != 2 or curve.shape[1] != 3 or len(curve) < 2:
        raise ValueError("a curve must be an (N, 3) array with N >= 2")
    if not np.all(np.isfinite(curve)):
        raise ValueError("a curve must not contain NaN or infinite coordinates")
    return curve


def _order_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(source, target, index of target): the longer chord is the target (ties: a)."""
    if chord_length(b) > chord_length(a):
        return a, b, 1
    return b, a, 0


def _residuals(source_moved: np.ndarray, target: np.ndarray) -> np.ndarray:
    return project_to_polyline(target, source_moved)[2]


@dataclass(frozen=True)
class PreparedCurve:
    """A curve made ready for many alignments (built once per rod, reused for every pair).

    All arrays are mm with the start point moved to the origin.
    """

    start: np.ndarray  #: (3,) the start point in the input frame
    chord_mm: float
    line: np.ndarray  #: (L, 3) the curve resampled at TARGET_STEP_MM, as a target polyline
    mirrored: np.ndarray  #: (2L - 1, 3) the line and its reflection through the start
    fine: np.ndarray  #: (F, 3) resampled at SOURCE_STEP_MM, as a source
    coarse: np.ndarray  #: (C, 3) resampled at COARSE_STEP_MM, for the search over starts


#: Step mm of the target polyline (closest points are taken on its segments).
TARGET_STEP_MM = 0.5
#: Step mm of the source points used to search the starting rotations.
COARSE_STEP_MM = 6.0


def prepare_curve(curve: np.ndarray) -> PreparedCurve:
    """Resample an ordered curve (N, 3) mm for :func:`align_prepared`."""
    curve = _prepare(curve)
    rel = curve - curve[0]
    line = resample(rel, TARGET_STEP_MM)
    return PreparedCurve(curve[0].copy(), chord_length(curve), line, _mirrored(line, np.zeros(3)),
                         resample(rel, SOURCE_STEP_MM), resample(rel, COARSE_STEP_MM))


def _pad(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (m_j, 3) arrays into (J, m, 3), padding with each array's last point; weights (J, m)."""
    m = max(len(a) for a in arrays)
    out = np.empty((len(arrays), m, 3))
    weight = np.zeros((len(arrays), m))
    for j, a in enumerate(arrays):
        out[j, : len(a)] = a
        out[j, len(a):] = a[-1]
        weight[j, : len(a)] = 1.0 / len(a)
    return out, weight


def _closest_batch(line: np.ndarray, tree: cKDTree, points: np.ndarray):
    """Closest points on a polyline (L, 3) to points (J, m, 3), on its segments.

    Returns the foot points (J, m, 3) and the unit directions of their segments (J, m, 3),
    zero where the foot is an end of the polyline (there the whole distance counts).
    """
    flat = points.reshape(-1, 3)
    s, foot, _ = project_to_polyline(line, flat, tree)
    seg = np.clip(np.searchsorted(tree.arc_mm, s, side="right") - 1, 0, len(line) - 2)
    direction = line[seg + 1] - line[seg]
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    at_end = (s <= 0.0) | (s >= tree.arc_mm[-1])
    direction[at_end] = 0.0
    return foot.reshape(points.shape), direction.reshape(points.shape)


class _LineTree(cKDTree):
    """A KD-tree of a polyline's vertices that also keeps their arc lengths (mm)."""

    def __init__(self, line: np.ndarray):
        super().__init__(line)
        self.arc_mm = arc_length(line)


def _kabsch_batch(src: np.ndarray, dst: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Rotations (J, 3, 3) about the origin minimising sum w |R src - dst|^2 per row."""
    h = np.einsum("jm,jmk,jml->jkl", weight, src, dst)
    u, _, vt = np.linalg.svd(h)
    fix = np.ones((len(h), 3))
    fix[:, 2] = np.where(np.linalg.det(u) * np.linalg.det(vt) < 0, -1.0, 1.0)  # no reflections
    return np.einsum("jkl,jk,jmk->jlm", vt, fix, u)  # V diag(1, 1, d) U^T


def _rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    return np.einsum("jkl,jml->jmk", rotation, points)


def align_prepared(target: PreparedCurve, sources: list[PreparedCurve]) -> tuple[np.ndarray, np.ndarray]:
    """Align many sources onto one target, start points coincident (direct form, batched).

    The starting rotations (see :func:`_initial_rotations`) get two rounds of rotation-only ICP
    on the coarse source points; the best goes on for six more and is then polished on the fine points by Gauss-Newton on
    the point-to-segment distances (which converges to the same minimum as ICP, quadratically),
    with correspondences on the target and its reflection through the start point, as in the
    method's mirrored ICP.

    Returns
    -------
    rotations : (J, 3, 3) about the common start point.
    rms_mm : (J,) D_rms of each source against the target polyline.
    """
    line, mirrored = target.line, target.mirrored
    mirrored_tree, line_tree = _LineTree(mirrored), _LineTree(line)
    coarse, w_coarse = _pad([s.coarse for s in sources])
    fine, w_fine = _pad([s.fine for s in sources])
    starts = [np.stack(r) for r in zip(*[_initial_rotations(s.fine, line) for s in sources])]

    def icp(rotation, iterations):
        for _ in range(iterations):
            foot, _ = _closest_batch(mirrored, mirrored_tree, _rotate(coarse, rotation))
            rotation = _kabsch_batch(coarse, foot, w_coarse)
        return rotation

    def coarse_rms(rotation):
        # Scored against the target alone: against the merged target, a source laid along the
        # reflected copy scores as well as one laid along the target itself.
        moved = _rotate(coarse, rotation)
        foot, _ = _closest_batch(line, line_tree, moved)
        return np.sqrt(np.einsum("jm,jm->j", w_coarse, np.sum((moved - foot) ** 2, -1)))

    # Each start gets two ICP rounds; the best start per pair goes on.
    candidates = [icp(r, 2) for r in starts]
    scores = np.stack([coarse_rms(r) for r in candidates])  # (starts, J)
    rotation = np.stack(candidates)[np.argmin(scores, axis=0), np.arange(len(sources))]
    rotation = icp(rotation, 6)
    for _ in range(20):
        x = _rotate(fine, rotation)
        foot, tangent = _closest_batch(mirrored, mirrored_tree, x)
        # Point-to-segment residual r = (I - t t^T)(x - foot); for a small rotation omega,
        # d x = omega cross x. Normal equations: A = sum w (|x|^2 I - x x^T - c c^T) with
        # c = x cross t, and b = -sum w (x cross r).
        e = x - foot
        r = e - tangent * np.sum(e * tangent, axis=-1)[..., None]
        c = np.cross(x, tangent)
        xx = np.einsum("jm,jmk,jmk->j", w_fine, x, x)
        a = (xx[:, None, None] * np.eye(3) - np.einsum("jm,jmk,jml->jkl", w_fine, x, x)
             - np.einsum("jm,jmk,jml->jkl", w_fine, c, c) + 1e-12 * np.eye(3))
        b = -np.einsum("jm,jmk->jk", w_fine, np.cross(x, r))
        omega = np.linalg.solve(a, b[..., None])[..., 0]
        rotation = np.einsum("jkl,jlm->jkm", _rotvec_matrices(omega), rotation)
        if np.max(np.abs(omega)) < 1e-9:  # D is stationary here: its error is ~|omega|^2
            break
    x = _rotate(fine, rotation)
    # D against the target alone (the mirrored copy removed)
    foot, _ = _closest_batch(line, line_tree, x)
    rms = np.sqrt(np.einsum("jm,jm->j", w_fine, np.sum((x - foot) ** 2, -1)))
    return rotation, rms


def _rotvec_matrices(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices (J, 3, 3) of rotation vectors (J, 3) (Rodrigues)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix().reshape(len(omega), 3, 3)


def align_direct(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Best rotation of ``source`` about its start point onto ``target`` (start points coincident).

    Parameters
    ----------
    source, target : (N, 3), (M, 3) mm, ordered from their start points.

    Returns
    -------
    rotation (3, 3), translation (3,) such that x -> R x + t maps the source onto the target
    (t = p1_T - R p1_S), and 0 (iterations are not counted in the batched form).
    """
    s, t = prepare_curve(source), prepare_curve(target)
    rotation, _ = align_prepared(t, [s])
    return rotation[0], t.start - rotation[0] @ s.start, 0


def align_mirrored(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The method's alignment: reflect both sets through their start points, then rigid ICP.

    The source is first translated so that its start point lies on the target's (without
    that, the start points drift apart). Rigid ICP (rotation and translation, centred Kabsch)
    then aligns the merged source ``Q_S = P_S ∪ P'_S`` to the merged target ``Q_T``, whose
    centroids are the start points. Same return values as :func:`align_direct`.
    """
    source, target = _prepare(source), _prepare(target)
    t0 = target[0]
    target = resample(target - t0, TARGET_STEP_MM) + t0  # the same target polyline as the direct form
    src = resample(source, SOURCE_STEP_MM) - source[0] + t0
    q_source = np.concatenate([src, 2.0 * t0 - src])
    q_target = _mirrored(target, t0)
    tree = cKDTree(q_target)
    best = None
    for r0 in _initial_rotations(src - t0, target - t0):
        rotation, translation = r0, t0 - r0 @ t0
        previous = np.inf
        for iteration in range(1, _MAX_ITERATIONS + 1):
            moved = q_source @ rotation.T + translation
            _, foot, dist = project_to_polyline(q_target, moved, tree)
            rms = float(np.sqrt(np.mean(dist**2)))
            rotation, translation = _kabsch_rigid(q_source, foot)
            if previous - rms < _RMS_TOLERANCE_MM:
                break
            previous = rms
        # Remove the mirrored copies and measure against the target alone.
        d = _residuals(src @ rotation.T + translation, target)
        rms = float(np.sqrt(np.mean(d**2)))
        if best is None or rms < best[0] - 1e-12:
            best = (rms, rotation, translation, iteration)
    _, rotation, translation, iterations = best
    # Combine the initial translation (source start onto target start) with the ICP motion.
    return rotation, translation + rotation @ (t0 - source[0]), iterations


def dissimilarity(a: np.ndarray, b: np.ndarray, *, method: str = "direct") -> Dissimilarity:
    """D_rms between two rods' evaluation intervals (section 3.3, equation 3.1).

    Parameters
    ----------
    a, b : (N, 3), (M, 3) mm, ordered centre points from the start (sacral) point.
    method : "direct" (rotation about the common start point) or "mirrored" (the method's
        reflected-copy ICP); both give the same D.

    The curve with the longer chord is the target; the other (the source) is resampled at
    1 mm and aligned with its start point on the target's. D_rms is the RMS of the distances
    from the aligned source points to the target polyline. Symmetric: D(a, b) == D(b, a).
    """
    a, b = _prepare(a), _prepare(b)
    source, target, target_index = _order_pair(a, b)
    if method == "direct":
        s, t = prepare_curve(source), prepare_curve(target)
        rotations, _ = align_prepared(t, [s])
        rotation, iterations = rotations[0], 0
        translation = t.start - rotation @ s.start
    elif method == "mirrored":
        rotation, translation, iterations = align_mirrored(source, target)
    else:
        raise ValueError(f"method must be 'direct' or 'mirrored', got {method!r}")
    tgt = resample(target - target[0], TARGET_STEP_MM) + target[0]
    d = _residuals(resample(source, SOURCE_STEP_MM) @ rotation.T + translation, tgt)
    return Dissimilarity(float(np.sqrt(np.mean(d**2))), float(d.max()), target_index,
                         rotation, translation, iterations)
