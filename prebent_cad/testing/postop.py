"""Post-operative CT phantoms with known answers: both rods in the body, screws, tulips, cross-links.

One patient is a posterior construct from the sacrum (S1) to beyond T10: two rods bent alike
(shapes from :mod:`prebent_cad.testing.synthetic`), about 40 mm apart; at each level a pedicle
screw per side converging medially into a vertebral body, its tulip head wrapping the rod and a
set screw closing it on top; one or two cross-links with their connectors; vertebral bodies,
pedicles and laminae; soft tissue and fat in a torso; air outside. Rod, tulips, set screws,
screws and connectors touch: the metal is one connected piece, as in a real scan.

The scanner side: metal at its true HU (8000-15000, far above the 12-bit clip), partial volume,
a Gaussian point spread, beam-hardening dark bands along the in-plane lines joining metal parts
of a slice (across the rods between tulips), radial streaks around metal, noise, then the clip
at 3071 HU (or an extended HU scale without it).

Frames: everything returned and written is patient LPS in millimetres, as DICOM and SimpleITK
use it. The scan grid has axial slices (direction identity); the construct sits in it with a
small random pose. Arc lengths ``s`` are measured along a rod's true axis from its caudal end.

Nothing here is used by the pipeline; it is test data, like :mod:`prebent_cad.testing.phantoms`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np
import SimpleITK as sitk
from scipy.ndimage import gaussian_filter, label
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from scipy.special import erfc

from ..curves import arc_length, point_at_arc_length
from .phantoms import METAL_HU, TubeAxis, write_dicom_series, write_nifti
from .synthetic import DEMO_FAMILIES, RodShape, make_cohort, write_centreline_csv

__all__ = [
    "Span", "Screw", "PostopRod", "PostopPhantom", "make_postop_phantom", "make_postop_cohort",
    "write_postop_study", "write_truth", "read_truth", "write_markups", "landmark_points",
]

#: Lowest value of the CT scale, HU (air).
AIR_HU = -1024.0
#: Largest value of the extended HU scale (signed 16 bits).
EXTENDED_MAX_HU = 32767.0


@dataclass(frozen=True)
class Span:
    """A stretch of a rod covered by other metal by design (bridged, not a clean section).

    ``kind`` is "tulip" or "connector"; ``s_start_mm`` < ``s_end_mm`` are arc lengths along the
    rod's true axis from its caudal end; ``start`` and ``end`` the (3,) LPS mm points there.
    The span is the implant's own extent along the rod (a tulip's width, a clamp's length);
    in the scan its blooming reaches a millimetre or two beyond.
    """

    kind: str
    s_start_mm: float
    s_end_mm: float
    start: np.ndarray
    end: np.ndarray


@dataclass(frozen=True)
class Screw:
    """One pedicle screw with its tulip head (LPS, mm).

    ``rod_point`` (3,) is the rod axis point at the tulip's centre (arc length ``s_mm``);
    ``head`` (3,) the centre of the screw's spherical head; ``tip`` (3,) the screw's tip;
    ``direction`` (3,) unit, head to tip; ``tulip_axis`` (3,) unit, the tulip's axis (posterior,
    across the rod); ``convergence_deg`` the medial angle of the screw from the sagittal plane
    of the construct; ``length_mm`` the shank length.
    """

    level: int
    side: str
    s_mm: float
    rod_point: np.ndarray
    head: np.ndarray
    tip: np.ndarray
    direction: np.ndarray
    tulip_axis: np.ndarray
    convergence_deg: float
    length_mm: float


@dataclass(frozen=True)
class PostopRod:
    """One rod of a post-op phantom and its known answers (LPS, mm).

    ``axis`` (N, 3) is the true centre polyline from the caudal cut end to the cranial one,
    0.25 mm apart; ``sacral_point`` and ``t10_point`` (3,) the fixation points on it (S1 and
    T10, at arc lengths ``sacral_s_mm`` and ``t10_s_mm``); ``interval`` (M, 3) the true I_e,
    the axis between them; ``spans`` the bridged-by-design stretches (tulips, connectors).
    """

    id: str
    patient: str
    side: str
    family: int
    diameter_mm: float
    axis: np.ndarray
    sacral_point: np.ndarray
    t10_point: np.ndarray
    sacral_s_mm: float
    t10_s_mm: float
    interval: np.ndarray
    spans: tuple[Span, ...]
    shape: RodShape


@dataclass(frozen=True)
class PostopPhantom:
    """One patient's post-op scan and its known answers.

    ``image`` is a SimpleITK sitkInt16 image of HU (LPS, mm, axial slices); ``rods`` its two
    rods (left, right); ``screws`` every screw; ``crosslinks`` the arc lengths (mm, on the left
    rod) of the cross-links' centres; ``settings`` the randomised scan and construct settings
    (spacing, PSF sigma, noise, metal HU, ...), plain numbers.
    """

    patient: str
    image: sitk.Image
    rods: tuple[PostopRod, ...]
    screws: tuple[Screw, ...]
    crosslinks: tuple[float, ...]
    settings: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Signed distances of the parts (body frame: +x left, +y posterior, +z cranial; mm).
# Negative inside. CSG by min/max gives lower bounds of the true distance, enough to find the
# voxels a surface may cross.

def _cylinder_sdf(p: np.ndarray, a: np.ndarray, w: np.ndarray, length: float, radius: float) -> np.ndarray:
    """Finite cylinder from ``a`` along unit ``w`` over ``length``, exact."""
    rel = p - a
    h = rel @ w
    rho = np.linalg.norm(rel - h[:, None] * w, axis=1)
    d0 = rho - radius
    d1 = np.abs(h - 0.5 * length) - 0.5 * length
    return np.hypot(np.maximum(d0, 0.0), np.maximum(d1, 0.0)) + np.minimum(np.maximum(d0, d1), 0.0)


def _screw_shank_sdf(p, a, w, length, radius, taper_mm, thread_mm=0.0, pitch_mm=2.8):
    """A screw's shank from ``a`` along unit ``w``: outer radius ``radius`` with a single
    helical thread ``thread_mm`` deep (triangular profile, ``pitch_mm``), its radius falling
    linearly to 0.3 mm over the last ``taper_mm`` (the tip)."""
    rel = p - a
    h = rel @ w
    radial = rel - h[:, None] * w
    rho = np.linalg.norm(radial, axis=1)
    r = radius - (radius - 0.3) * np.clip((h - (length - taper_mm)) / taper_mm, 0.0, 1.0)
    slope = (radius - 0.3) / taper_mm
    if thread_mm > 0.0:
        e1 = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        phi = np.arctan2(radial @ np.cross(w, e1), radial @ e1)
        turn = h / pitch_mm + phi / (2.0 * np.pi)
        r = r - thread_mm * np.abs(2.0 * (turn - np.floor(turn)) - 1.0)
        slope += 2.0 * thread_mm / pitch_mm
    d0 = (rho - r) / np.hypot(1.0, slope)
    d1 = np.abs(h - 0.5 * length) - 0.5 * length
    return np.hypot(np.maximum(d0, 0.0), np.maximum(d1, 0.0)) + np.minimum(np.maximum(d0, d1), 0.0)


def _box_sdf(p, centre, frame, half):
    """Box centred at ``centre`` with axes the columns of ``frame`` (3, 3) and half sizes (3,)."""
    q = np.abs((p - centre) @ frame) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _elliptic_cylinder_sdf(p, centre, frame, a, b, half_height):
    """Elliptic cylinder: semi-axes ``a`` (frame[:, 0]) and ``b`` (frame[:, 1]), axis frame[:, 2]."""
    q = (p - centre) @ frame
    rho = np.sqrt((q[:, 0] / a) ** 2 + (q[:, 1] / b) ** 2)
    grad = np.sqrt((q[:, 0] / a**2) ** 2 + (q[:, 1] / b**2) ** 2) / np.maximum(rho, 1e-9)
    d0 = np.where(rho > 1e-6, (rho - 1.0) / np.maximum(grad, 1e-9), -min(a, b))
    d1 = np.abs(q[:, 2]) - half_height
    return np.hypot(np.maximum(d0, 0.0), np.maximum(d1, 0.0)) + np.minimum(np.maximum(d0, d1), 0.0)


def _tube_sdf(samples: np.ndarray, tree: cKDTree, radius: float, p: np.ndarray) -> np.ndarray:
    """Flat-ended tube around a dense polyline (samples 0.05 mm apart)."""
    dist, idx = tree.query(p, workers=-1)
    sdf = dist - radius
    for end, before, at in ((samples[0], samples[1], idx == 0), (samples[-1], samples[-2], idx == len(samples) - 1)):
        if not np.any(at):
            continue
        out = (end - before) / np.linalg.norm(end - before)
        along = (p[at] - end) @ out
        radial = np.sqrt(np.maximum(dist[at] ** 2 - np.maximum(along, 0.0) ** 2, 0.0))
        d0, d1 = radial - radius, along
        sdf[at] = np.hypot(np.maximum(d0, 0.0), np.maximum(d1, 0.0)) + np.minimum(np.maximum(d0, d1), 0.0)
    return sdf


@dataclass
class _Part:
    """One piece of a solid: its signed distance (body-frame points (P, 3) -> (P,) mm) and
    anchor points (K, 3) such that the piece lies within ``reach_mm`` (K,) of them."""

    sdf: Callable[[np.ndarray], np.ndarray]
    anchors: np.ndarray
    reach_mm: np.ndarray


@dataclass
class _Solid:
    """A solid to voxelise: the union of its parts."""

    parts: list[_Part]

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.min(np.stack([part.sdf(p) for part in self.parts]), axis=0)

    @property
    def anchors(self) -> np.ndarray:
        return np.concatenate([part.anchors for part in self.parts])

    @property
    def reach_mm(self) -> np.ndarray:
        return np.concatenate([part.reach_mm for part in self.parts])


def _line_part(sdf, a, b, radius, pad):
    """A part around the segment a-b (body frame) within ``radius``: anchors along it."""
    n = int(np.ceil(np.linalg.norm(b - a) / max(radius, 1.0))) + 1
    lam = np.linspace(0.0, 1.0, n)[:, None]
    step = np.linalg.norm(b - a) / max(n - 1, 1)
    return _Part(sdf, a + lam * (b - a), np.full(n, np.hypot(0.5 * step, radius) + pad))


def _box_part(sdf, centre, frame, half, pad):
    """A part inside the box (centre, frame columns, half sizes): anchors on a grid filling it."""
    n = np.maximum(np.ceil(2.0 * half / 4.0).astype(int), 1)
    cell = 2.0 * half / n
    axes = [(np.arange(k) + 0.5) * c - h for k, c, h in zip(n, cell, half)]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return _Part(sdf, centre + local @ frame.T, np.full(len(local), 0.5 * float(np.linalg.norm(cell)) + pad))


def _frame(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(3, 3) columns (t, u, v): t and u made orthonormal, v = t x u."""
    t = t / np.linalg.norm(t)
    u = u - (u @ t) * t
    u /= np.linalg.norm(u)
    return np.stack([t, u, np.cross(t, u)], axis=1)


#: Margins of the parts' anchors, mm: the metal's edge voxels, the bone's blurred edges.
_METAL_PAD_MM = 1.0
_BONE_PAD_MM = 2.5


# --------------------------------------------------------------------------------------------
# The construct.

def _tulip_group(c, t, u, r, tulip_radius, head_radius, screw_dir, screw_len, screw_radius):
    """Tulip (U open along +u, the rod along t), set screw, spherical head and shank.

    Returns the metal solid and the head centre and tip (body frame).
    """
    fr = _frame(t, u)  # columns t, u, v
    uu = fr[:, 1]
    bottom = r + 6.5
    top = r + 6.0
    slot = r + 0.1
    pad = _METAL_PAD_MM

    def tulip(p):
        q = (p - c) @ fr
        outer = _cylinder_sdf(p, c - bottom * uu, uu, bottom + top, tulip_radius)
        # the U: a slot of the rod's width open to +u, and the rod's channel (a hair tighter)
        slot_sdf = np.maximum(np.abs(q[:, 2]) - slot, -q[:, 1])
        channel = np.hypot(q[:, 1], q[:, 2]) - 0.97 * r
        return np.maximum(outer, -np.minimum(slot_sdf, channel))

    def set_screw(p):
        return _cylinder_sdf(p, c + (r - 0.2) * uu, uu, top - r + 0.2, r + 1.0)

    head = c - (r + head_radius) * uu
    tip = head + screw_len * screw_dir
    parts = [
        _box_part(tulip, c + 0.5 * (top - bottom) * uu, fr, np.array([tulip_radius, 0.5 * (top + bottom), tulip_radius]), pad),
        _line_part(set_screw, c + (r - 0.2) * uu, c + top * uu, r + 1.0, pad),
        _Part(lambda p: np.linalg.norm(p - head, axis=1) - head_radius, head[None], np.array([head_radius + pad])),
        _line_part(lambda p: _screw_shank_sdf(p, head, screw_dir, screw_len, screw_radius, 5.0, 0.7), head, tip, screw_radius, pad),
    ]
    return _Solid(parts), head, tip


def _connector_group(cl, tl, cr, tr, p_dir, r, length, rng):
    """A cross-link: a clamp of ``length`` mm along each rod and an arched bar between them,
    posterior of the rods."""
    wall = 2.2
    bar_r = float(rng.uniform(2.0, 2.75))
    parts, tops = [], []
    for c, t in ((cl, tl), (cr, tr)):
        fr = _frame(t, p_dir)
        uu = fr[:, 1]
        block_c = c + 0.5 * (r + 4.5) * uu
        block_half = np.array([0.5 * length, 0.5 * (r + 4.5), r + wall])

        def clamp(p, c=c, fr=fr, block_c=block_c, block_half=block_half):
            q = (p - c) @ fr
            wrap = np.maximum(np.hypot(q[:, 1], q[:, 2]) - (r + wall), np.abs(q[:, 0]) - 0.5 * length)
            return np.minimum(wrap, _box_sdf(p, block_c, fr, block_half))

        lo_u, hi_u = -(r + wall), r + 4.5
        parts.append(_box_part(clamp, c + 0.5 * (lo_u + hi_u) * uu, fr,
                               np.array([0.5 * length, 0.5 * (hi_u - lo_u), r + wall]), _METAL_PAD_MM))
        tops.append(c + (r + 2.0) * uu)
    mid = 0.5 * (tops[0] + tops[1]) + float(rng.uniform(4.0, 10.0)) * p_dir
    lam = np.linspace(0.0, 1.0, 41)[:, None]
    bar = (1 - lam) ** 2 * tops[0] + 2 * lam * (1 - lam) * mid + lam**2 * tops[1]
    bar_axis = TubeAxis.from_polyline(bar, 2.0 * bar_r)
    bar_tree = cKDTree(bar_axis.samples)
    parts.append(_Part(lambda p: _tube_sdf(bar_axis.samples, bar_tree, bar_r, p), bar,
                       np.full(len(bar), bar_r + 1.0 + _METAL_PAD_MM)))
    return _Solid(parts)


def _bone_group(m, fr, a, b, half_h, pedicles, lamina):
    """Vertebral body (elliptic cylinder), pedicles (cylinders), lamina and a short spinous process.

    ``fr`` columns: lateral (+x), posterior, cranial; ``pedicles`` list of (start, dir, length,
    radius); ``lamina`` (centre, half sizes).
    """
    pad = _BONE_PAD_MM
    parts = [_box_part(lambda p: _elliptic_cylinder_sdf(p, m, fr, a, b, half_h), m, fr, np.array([a, b, half_h]), pad)]
    for start, d, length, radius in pedicles:
        parts.append(_line_part(lambda p, s=start, d=d, L=length, rr=radius: _cylinder_sdf(p, s, d, L, rr),
                                start, start + length * d, radius, pad))
    lc, lh = lamina
    parts.append(_box_part(lambda p: _box_sdf(p, lc, fr, lh), lc, fr, lh, pad))
    spin_half = np.array([3.0, 5.0, 0.7 * lh[2]])
    spin_c = lc + (lh[1] + spin_half[1]) * fr[:, 1]
    parts.append(_box_part(lambda p: _box_sdf(p, spin_c, fr, spin_half), spin_c, fr, spin_half, pad))
    return _Solid(parts)


def _level_positions(s0: float, s1: float, total: float, rng: np.random.Generator,
                     levels: int | None, spacing_mm: tuple[float, float], other_interval_mm: float) -> np.ndarray:
    """Arc lengths of the levels on one rod: S1 at ``s0``, T10 at ``s1``, evenly between
    (jittered), and on above T10 while the rod lasts (at least 8 mm of rod beyond the last
    tulip). The other rod takes the same levels over its own interval ``other_interval_mm``:
    the spacing must suit both."""
    interval = s1 - s0
    if levels is None:
        mean = 0.5 * (interval + other_interval_mm)
        levels = int(np.clip(round(mean / 32.0), np.ceil(mean / spacing_mm[1]), np.floor(mean / spacing_mm[0]))) + 1
    if levels < 2:
        raise ValueError(f"levels must be at least 2 (S1 and T10), got {levels}")
    steps = np.array([interval, other_interval_mm]) / (levels - 1)
    if steps.min() < spacing_mm[0] - 1e-9 or steps.max() > spacing_mm[1] + 1e-9:
        raise ValueError(f"{levels} levels over intervals of {interval:.1f} and {other_interval_mm:.1f} mm are "
                         f"{steps.min():.1f}-{steps.max():.1f} mm apart, outside level_spacing_mm {spacing_mm}")
    s = s0 + steps[0] * np.arange(levels)
    # jitter (the same share on both rods) that keeps both rods' spacing in range
    room = min(3.0, steps.min() - spacing_mm[0], spacing_mm[1] - steps.max()) / 2.0
    jitter = rng.uniform(-1.0, 1.0, levels) * max(0.0, room) / steps.max() * steps[0]
    jitter[[0, -1]] = 0.0
    s = s + jitter
    above = []
    nxt = s1
    while True:
        nxt = nxt + float(rng.uniform(max(spacing_mm[0], 25.0), min(spacing_mm[1], 28.0)))
        if nxt > total - 8.0 - 6.5:
            break
        above.append(nxt)
    return np.concatenate([s, above])


def _tangent(curve: np.ndarray, s_curve: np.ndarray, s: float) -> np.ndarray:
    a = point_at_arc_length(curve, np.array([max(s - 1.0, 0.0)]))[0]
    b = point_at_arc_length(curve, np.array([min(s + 1.0, s_curve[-1])]))[0]
    return (b - a) / np.linalg.norm(b - a)


# --------------------------------------------------------------------------------------------
# Voxelisation.

@dataclass
class _Grid:
    origin: np.ndarray  # (3,) LPS mm of voxel (0, 0, 0)
    spacing: np.ndarray  # (3,) mm (x, y, z)
    size: np.ndarray  # (3,) voxels (x, y, z)
    rotation: np.ndarray  # (3, 3) body -> LPS
    offset: np.ndarray  # (3,) body origin in LPS

    def body(self, ijk: np.ndarray) -> np.ndarray:
        """Body-frame mm of voxel centres (P, 3) (indices x, y, z, float)."""
        return ((self.origin + ijk * self.spacing) - self.offset) @ self.rotation

    def index(self, body_pts: np.ndarray) -> np.ndarray:
        return ((body_pts @ self.rotation.T + self.offset) - self.origin) / self.spacing


def _candidates(grid: _Grid, part: _Part) -> np.ndarray:
    """(P, 3) int voxel indices (x, y, z) within reach of a part's anchors."""
    idx = np.rint(grid.index(part.anchors)).astype(int)
    span = np.ceil((part.reach_mm[:, None] + grid.spacing.max()) / grid.spacing).astype(int)
    lo = np.maximum(idx - span, 0)
    hi = np.minimum(idx + span + 1, grid.size)
    keep = np.all(hi > lo, axis=1)
    if not np.any(keep):
        return np.zeros((0, 3), dtype=int)
    lo, hi = lo[keep], hi[keep]
    base = lo.min(axis=0)
    mask = np.zeros(hi.max(axis=0) - base, dtype=bool)  # (x, y, z)
    for a, b in zip(lo - base, hi - base):
        mask[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = True
    return np.argwhere(mask) + base


def _signed_distance(grid: _Grid, solid: _Solid) -> tuple[np.ndarray, np.ndarray]:
    """The solid's signed distance at the voxels near it: (P, 3) indices (x, y, z), (P,) mm.

    Each part is evaluated near its own anchors only; the union is the minimum.
    """
    found = [(ijk, part.sdf(grid.body(ijk.astype(float)))) for part in solid.parts
             for ijk in [_candidates(grid, part)] if len(ijk)]
    if not found:
        return np.zeros((0, 3), dtype=int), np.zeros(0)
    every = np.concatenate([ijk for ijk, _ in found])
    base = every.min(axis=0)
    shape = every.max(axis=0) - base + 1
    dense = np.full(int(np.prod(shape)), np.inf)
    for ijk, d in found:
        flat = np.ravel_multi_index((ijk - base).T, shape)
        dense[flat] = np.minimum(dense[flat], d)
    flat = np.flatnonzero(np.isfinite(dense))
    return np.stack(np.unravel_index(flat, shape), axis=1) + base, dense[flat]


def _metal_fraction(grid: _Grid, solid: _Solid, rng: np.random.Generator, supersample: int):
    """Partial-volume fraction of a solid: (P, 3) voxel indices and (P,) fractions in (0, 1]."""
    ijk, sdf = _signed_distance(grid, solid)
    if len(ijk) == 0:
        return ijk, np.zeros(0)
    half_diag = 0.5 * float(np.linalg.norm(grid.spacing))
    value = (sdf < 0).astype(float)
    edge = np.flatnonzero(np.abs(sdf) <= half_diag)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    offsets = np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3)
    for start in range(0, len(edge), 20000):
        chunk = edge[start:start + 20000]
        jitter = rng.uniform(-0.5, 0.5, (len(chunk), len(offsets), 3)) / supersample
        pts = (ijk[chunk].astype(float)[:, None, :] + offsets[None] + jitter).reshape(-1, 3)
        value[chunk] = (solid.sdf(grid.body(pts)) < 0).reshape(len(chunk), -1).mean(axis=1)
    keep = value > 0
    return ijk[keep], value[keep]


def _smooth_fraction(sdf: np.ndarray, sigma_mm: float) -> np.ndarray:
    """Inside fraction of a surface blurred by a Gaussian of ``sigma_mm`` (a half-space edge)."""
    out = (sdf < 0).astype(float)
    band = np.abs(sdf) < 6.0 * sigma_mm  # beyond, erfc is 0 or 2 to 1e-9
    out[band] = 0.5 * erfc(sdf[band] / (np.sqrt(2.0) * sigma_mm))
    return out


# --------------------------------------------------------------------------------------------
# Streaks.

def _slice_streaks(metal: np.ndarray, xy: tuple[np.ndarray, np.ndarray], pixel_mm: float,
                   band_hu: float, radial_angles: np.ndarray, radial_hu: np.ndarray) -> np.ndarray | None:
    """Additive streaks (ny, nx) HU of one axial slice from its metal fraction (ny, nx).

    Beam hardening: a dark band along the line through every pair of metal blobs, as wide as
    the smaller blob, strongest between them and fading beyond, with bright fringes beside it
    (the ramp filter's side lobes). Radial streaks: lines through each blob at the patient's
    streak angles, alternating dark and bright, fading with distance.
    """
    lab, n = label(metal > 0.5)
    if n == 0:
        return None
    x, y = xy
    out = np.zeros(metal.shape, dtype=np.float32)
    blobs = []
    for k in range(1, n + 1):
        sel = lab == k
        area = float(sel.sum()) * pixel_mm**2
        if area < 3.0:
            continue
        blobs.append((np.array([x[sel].mean(), y[sel].mean()]), np.sqrt(4.0 * area / np.pi), area))
    for i in range(len(blobs)):
        for j in range(i + 1, len(blobs)):
            (ci, wi, ai), (cj, wj, aj) = blobs[i], blobs[j]
            vec = cj - ci
            length = float(np.linalg.norm(vec))
            if length < 1e-6:
                continue
            e = vec / length
            along = (x - ci[0]) * e[0] + (y - ci[1]) * e[1]
            across = -(x - ci[0]) * e[1] + (y - ci[1]) * e[0]
            width = 0.45 * min(wi, wj)
            outside = np.maximum(np.maximum(-along, along - length), 0.0)
            strength = band_hu * min(1.0, min(ai, aj) / 30.0) * np.exp(-outside / 60.0)
            g = (across / width) ** 2
            out -= (strength * (1.0 - g) * np.exp(-0.5 * g)).astype(np.float32)
    for c, w, a in blobs:
        dx, dy = x - c[0], y - c[1]
        dist = np.hypot(dx, dy)
        fade = w / (w + np.maximum(dist - 0.5 * w, 0.0))
        for ang, amp in zip(radial_angles, radial_hu):
            across = -dx * np.sin(ang) + dy * np.cos(ang)
            out += (amp * min(1.0, a / 30.0) * fade * np.exp(-0.5 * (across / 0.8) ** 2)).astype(np.float32)
    return out


# --------------------------------------------------------------------------------------------
# One patient.

def _draw(value, rng, low, high):
    """``value`` if given, else uniform in [low, high)."""
    return float(rng.uniform(low, high)) if value is None else float(value)


def make_postop_phantom(left, right, *, seed: int = 0, levels: int | None = None,
                        level_spacing_mm: tuple[float, float] = (25.0, 40.0),
                        convergence_deg: tuple[float, float] = (10.0, 25.0),
                        screw_length_mm: tuple[float, float] = (40.0, 50.0),
                        crosslinks: int | None = None, connector_length_mm: tuple[float, float] = (8.0, 10.0),
                        pixel_mm: float | None = None,
                        slice_mm: float | None = None, hu_scale: Literal["clipped", "extended"] = "clipped",
                        rod_diameter_mm: float = 5.5, psf_sigma_mm: float | None = None,
                        noise_hu: float | None = None, streaks: bool = True, full_size: bool = False,
                        margin_mm: float = 12.0, supersample: int = 3) -> PostopPhantom:
    """A post-op CT phantom of one patient from the two rods of a synthetic patient.

    Parameters
    ----------
    left, right : ``synthetic.SyntheticRod`` of one patient made with ``random_pose=False`` and
        no landmark noise (as :func:`make_postop_cohort` makes them): ``true_curve`` in the
        patient frame (+x left, +y anterior, +z cranial), the sacral and T10 points on it.
    seed : random seed; the same arguments give the same phantom (and the same voxels).
    levels : number of instrumented levels from S1 to T10 (both included), default from the
        interval so that they are about 32 mm apart; more levels follow above T10 while the rod
        lasts. ValueError if they would not be ``level_spacing_mm`` apart.
    level_spacing_mm : allowed spacing of the levels along the rod, mm.
    convergence_deg : range of the screws' medial angles, deg (each screw draws one; limited so
        that a tip stays about 3 mm off the midline).
    screw_length_mm : range of the shank lengths, mm (6.5 mm diameter).
    crosslinks : number of cross-links (default: 1 or 2 at random), each at a random gap between
        two tulips.
    connector_length_mm : range of a cross-link clamp's length along each rod, mm (a long
        side-by-side connector, 40 mm and more, reaches over the tulips on either side: a long
        stretch of rod with no clean section).
    pixel_mm, slice_mm : in-plane pixel and slice spacing, mm (default: uniform in 0.6-1.0 and
        0.6-1.25).
    hu_scale : "clipped" (12-bit CT: clipped to [-1024, 3071] HU) or "extended" (no clip at 3071).
    rod_diameter_mm : rod diameter, mm.
    psf_sigma_mm : in-plane sigma of the scanner's Gaussian point spread, mm (default uniform in
        0.4-0.7; along z the slice profile is wider, at least 0.4 x the slice spacing).
    noise_hu : standard deviation of the noise, HU (default uniform in 10-30).
    streaks : add beam-hardening bands and radial streaks.
    full_size : pad the field of view to 512 x 512 pixels and at least 400 slices (a benchmark).
    margin_mm : margin of the cropped field of view around the construct, mm.
    supersample : sub-samples per voxel and axis for the metal's partial volume.

    Returns
    -------
    PostopPhantom, everything in LPS mm.
    """
    if hu_scale not in ("clipped", "extended"):
        raise ValueError(f"hu_scale must be 'clipped' or 'extended', got {hu_scale!r}")
    rng = np.random.default_rng([seed, 20])
    r = 0.5 * float(rod_diameter_mm)
    pixel = _draw(pixel_mm, rng, 0.6, 1.0)
    slice_ = _draw(slice_mm, rng, 0.6, 1.25)
    sigma = _draw(psf_sigma_mm, rng, 0.4, 0.7)
    noise = _draw(noise_hu, rng, 10.0, 30.0)
    rod_hu = float(rng.uniform(11000.0, 15000.0))  # CoCr or stainless rods
    ti_hu = float(rng.uniform(8000.0, 10500.0))  # titanium screws, tulips, cross-links
    n_cross = int(rng.integers(1, 3)) if crosslinks is None else int(crosslinks)

    # Body frame (LPS axes before the pose): patient y (anterior) becomes -y (posterior +).
    flip = np.diag([1.0, -1.0, 1.0])
    sides = {}
    for rod in (left, right):
        curve = rod.true_curve @ flip
        s0 = float(rod.shape.overhang_mm)
        sides[rod.side] = (rod, curve, arc_length(curve), s0, s0 + float(rod.shape.interval_mm))
    lrod, lcurve, ls, l_s0, l_s1 = sides["left"]
    rrod, rcurve, rs, r_s0, r_s1 = sides["right"]
    s_levels_l = _level_positions(l_s0, l_s1, ls[-1], rng, levels, level_spacing_mm, r_s1 - r_s0)
    n_int = int(np.sum(s_levels_l <= l_s1 + 1e-9))
    frac = (s_levels_l[:n_int] - l_s0) / (l_s1 - l_s0)
    s_levels_r = np.concatenate([r_s0 + frac * (r_s1 - r_s0), s_levels_l[n_int:] - l_s1 + r_s1])
    keep = s_levels_r <= rs[-1] - 8.0 - 6.5
    s_levels_l, s_levels_r = s_levels_l[keep], s_levels_r[keep]

    metal_solids: list[tuple[_Solid, float]] = []
    bone_solids: list[tuple[_Solid, float, float, float]] = []
    screws: list[Screw] = []
    spans = {"left": [], "right": []}
    tulip_radius = float(rng.uniform(6.0, 6.5))
    head_radius = 4.0
    for lev, (sl, sr) in enumerate(zip(s_levels_l, s_levels_r)):
        cl = point_at_arc_length(lcurve, np.array([sl]))[0]
        cr = point_at_arc_length(rcurve, np.array([sr]))[0]
        tl, tr = _tangent(lcurve, ls, sl), _tangent(rcurve, rs, sr)
        t = (tl + tr) / np.linalg.norm(tl + tr)
        lat = cl - cr
        half_sep = 0.5 * float(np.linalg.norm(lat))
        lat = lat - (lat @ t) * t
        lat /= np.linalg.norm(lat)
        post = np.cross(t, lat)
        if post[1] < 0:
            post = -post
        lat = np.cross(post, t)
        depth = float(rng.uniform(36.0, 42.0))
        mid = 0.5 * (cl + cr)
        body_c = mid - depth * post
        b_ap = float(rng.uniform(14.0, 17.0))
        a_lat = float(rng.uniform(17.0, 24.0))
        step = np.diff(s_levels_l)
        local = float(step[min(lev, len(step) - 1)]) if len(step) else 30.0
        half_h = max(8.0, 0.36 * local)
        pedicles = []
        for side, c, tan, s_here, medial in (("left", cl, tl, sl, -lat), ("right", cr, tr, sr, lat)):
            length = float(rng.uniform(*screw_length_mm))
            # the medial angle, limited so that the tip stays about 3 mm off the midline
            reach = r + head_radius + length
            limit = np.degrees(np.arcsin(np.clip((half_sep - 3.0) / reach, 0.0, 1.0)))
            conv = min(float(rng.uniform(*convergence_deg)), float(limit))
            tilt = np.radians(float(rng.uniform(-5.0, 5.0)))  # cranio-caudal
            ant = -post * np.cos(tilt) + t * np.sin(tilt)
            d = ant * np.cos(np.radians(conv)) + medial * np.sin(np.radians(conv))
            d /= np.linalg.norm(d)
            u = -d - (-d @ tan) * tan
            u /= np.linalg.norm(u)
            solid, head, tip = _tulip_group(c, tan, u, r, tulip_radius, head_radius, d, length, 3.25)
            metal_solids.append((solid, ti_hu))
            screws.append(Screw(lev, side, float(s_here), c, head, tip, d, u, conv, length))
            spans[side].append(("tulip", float(s_here) - tulip_radius, float(s_here) + tulip_radius))
            # the pedicle: from under the head to the body's posterior wall
            start = head + 2.0 * d
            ped_len = max(8.0, float((start - body_c) @ post) - b_ap + 4.0)
            pedicles.append((start, d, ped_len / max(float(-d @ post), 0.3), float(rng.uniform(4.5, 6.0))))
        lam_c = mid - 11.0 * post
        lam_half = np.array([half_sep + 3.0, 3.0, 0.3 * local])
        fr = np.stack([lat, post, t], axis=1)
        bone_solids.append((_bone_group(body_c, fr, a_lat, b_ap, half_h, pedicles, (lam_c, lam_half)),
                            float(rng.uniform(700.0, 1000.0)), float(rng.uniform(150.0, 320.0)), 1.2))

    # Cross-links: at distinct random gaps between neighbouring tulips (not at S1).
    gaps = rng.permutation(np.arange(1, max(1, len(s_levels_l) - 1)))[:n_cross]
    crosslinks = []
    for g in sorted(int(x) for x in gaps):
        length = float(rng.uniform(*connector_length_mm))
        free = min(s_levels_l[g + 1] - s_levels_l[g], s_levels_r[g + 1] - s_levels_r[g]) - 2.0 * tulip_radius
        shift = float(rng.uniform(-1.0, 1.0)) * max(0.0, 0.5 * (free - length) - 0.5)
        sl = float(0.5 * (s_levels_l[g] + s_levels_l[g + 1]) + shift)
        sr = float(0.5 * (s_levels_r[g] + s_levels_r[g + 1]) + shift)
        cl = point_at_arc_length(lcurve, np.array([sl]))[0]
        cr = point_at_arc_length(rcurve, np.array([sr]))[0]
        tl, tr = _tangent(lcurve, ls, sl), _tangent(rcurve, rs, sr)
        t = (tl + tr) / np.linalg.norm(tl + tr)
        lat = (cl - cr) - ((cl - cr) @ t) * t
        post = np.cross(t, lat / np.linalg.norm(lat))
        post = post if post[1] > 0 else -post
        solid = _connector_group(cl, tl, cr, tr, post, r, length, rng)
        metal_solids.append((solid, ti_hu))
        spans["left"].append(("connector", sl - 0.5 * length, sl + 0.5 * length))
        spans["right"].append(("connector", sr - 0.5 * length, sr + 0.5 * length))
        crosslinks.append(float(sl))

    for curve in (lcurve, rcurve):
        ax = TubeAxis.from_polyline(curve, 2.0 * r)
        tree = cKDTree(ax.samples)
        solid = _Solid([_Part(lambda p, a=ax.samples, tr=tree: _tube_sdf(a, tr, r, p), ax.samples[::10],
                              np.full(len(ax.samples[::10]), r + _METAL_PAD_MM))])
        metal_solids.append((solid, rod_hu))

    # Pose in the scanner and the grid.
    pose = Rotation.from_euler("xyz", rng.uniform(-4.0, 4.0, 3), degrees=True).as_matrix()
    offset = np.array([rng.uniform(-20, 20), rng.uniform(40, 80), rng.uniform(-700, -300)])
    spacing = np.array([pixel, pixel, slice_])
    anchors = np.concatenate([sol.anchors for sol, *_ in metal_solids + bone_solids]) @ pose.T + offset
    reach = np.concatenate([sol.reach_mm for sol, *_ in metal_solids + bone_solids])[:, None]
    lo = (anchors - reach).min(axis=0) - margin_mm
    hi = (anchors + reach).max(axis=0) + margin_mm
    size = np.ceil((hi - lo) / spacing).astype(int) + 1
    if full_size:
        target = np.maximum(size, [512, 512, 400])
        lo = lo - 0.5 * (target - size) * spacing
        size = target
    grid = _Grid(lo, spacing, size, pose, offset)
    shape = tuple(int(v) for v in size[::-1])  # (z, y, x)

    # Soft tissue: a torso (muscle 40 HU inside a fat layer, -100 HU) following the construct,
    # its posterior skin 30-45 mm behind the rods. Edges blurred like the point spread.
    skin = float(rng.uniform(30.0, 45.0))
    fat = float(rng.uniform(8.0, 18.0))
    semi_a = float(rng.uniform(150.0, 175.0))
    semi_b = float(rng.uniform(105.0, 125.0))
    zz = lcurve[:, 2]  # rising: the rods run cranially
    yy = np.maximum(lcurve[:, 1], np.interp(zz, rcurve[:, 2], rcurve[:, 1]))
    tissue_hu = float(rng.uniform(35.0, 50.0))
    vol = np.empty(shape, dtype=np.float32)
    # body-frame coordinates of a slice's voxel centres: an affine map of (i, j, k)
    ii, jj = np.meshgrid(np.arange(size[0], dtype=np.float32), np.arange(size[1], dtype=np.float32), indexing="xy")
    base = (grid.origin - offset) @ pose
    step = spacing[:, None] * pose  # row c: one voxel along LPS axis c, in the body frame
    plane = [base[c] + ii * step[0, c] + jj * step[1, c] for c in range(3)]
    for k in range(shape[0]):
        bx, by, bz = (plane[c] + k * step[2, c] for c in range(3))
        qx = bx
        qy = by - (np.interp(bz, zz, yy) + skin - semi_b)
        val = np.full(qx.shape, AIR_HU, dtype=np.float32)
        for a, b, hu_in in ((semi_a, semi_b, -100.0), (semi_a - fat, semi_b - fat, tissue_hu)):  # fat, then muscle
            rho = np.sqrt((qx / a) ** 2 + (qy / b) ** 2)
            grad = np.sqrt((qx / a**2) ** 2 + (qy / b**2) ** 2) / np.maximum(rho, 1e-9)
            f = _smooth_fraction((rho - 1.0) / np.maximum(grad, 1e-9), sigma)
            val = val * (1 - f) + hu_in * f
        vol[k] = val

    # Bone: cortical shell and cancellous core, blurred edges.
    for solid, cortical, cancellous, shell in bone_solids:
        ijk, sdf = _signed_distance(grid, solid)
        f_out = _smooth_fraction(sdf, sigma)
        f_in = _smooth_fraction(sdf + shell, sigma)
        sel = f_out > 1e-3
        k_, j_, i_ = ijk[sel, 2], ijk[sel, 1], ijk[sel, 0]
        old = vol[k_, j_, i_]
        vol[k_, j_, i_] = old * (1 - f_out[sel]) + cortical * (f_out[sel] - f_in[sel]) + cancellous * f_in[sel]

    # Metal: partial volume, true HU, the point spread, added on top of what it displaces.
    parts = [(*_metal_fraction(grid, solid, rng, supersample), hu) for solid, hu in metal_solids]
    every = np.concatenate([ijk for ijk, _, _ in parts])
    sigma_vox = np.array([max(sigma, 0.4 * slice_), sigma, sigma]) / spacing[::-1]  # (z, y, x)
    pad = np.ceil(4.0 * sigma_vox).astype(int)[::-1] + 1  # (x, y, z)
    b_lo = np.maximum(every.min(axis=0) - pad, 0)
    b_hi = np.minimum(every.max(axis=0) + pad + 1, size)
    box = tuple(slice(int(a), int(b)) for a, b in zip(b_lo[::-1], b_hi[::-1]))  # (z, y, x)
    sub = tuple(int(v) for v in (b_hi - b_lo)[::-1])
    frac = np.zeros(int(np.prod(sub)))
    weighted = np.zeros(int(np.prod(sub)))
    for ijk, f, hu in parts:
        flat = np.ravel_multi_index((ijk - b_lo).T[::-1], sub)
        frac += np.bincount(flat, weights=f, minlength=len(frac))
        weighted += np.bincount(flat, weights=f * hu, minlength=len(frac))
    del parts, every
    over = frac > 1.0
    weighted[over] /= frac[over]
    frac = np.minimum(frac, 1.0).reshape(sub).astype(np.float32)
    delta = weighted.reshape(sub).astype(np.float32) - frac * vol[box]
    del weighted
    vol[box] += gaussian_filter(delta, sigma=sigma_vox, mode="nearest")
    del delta

    # Streaks, per axial slice; the patient's radial streak directions favour the lateral
    # (longest) paths through the body.
    band_hu = float(rng.uniform(150.0, 450.0))
    angles = np.concatenate([rng.normal(0.0, 0.25, 3), rng.uniform(0.0, np.pi, 5)])
    amps = rng.uniform(60.0, 160.0, len(angles)) * rng.choice([-1.0, 1.0], len(angles))
    # Streaks are computed within 80 mm of the metal (beyond, they have faded to a few HU).
    reach = [int(np.ceil(80.0 / pixel))] * 2
    win = tuple(slice(max(bx.start - w, 0), min(bx.stop + w, n)) for bx, w, n in zip(box[1:], reach, shape[1:]))
    metal_area = frac.sum(axis=(1, 2)) * pixel**2  # mm^2 per slice of the metal box
    if streaks:
        xs = grid.origin[0] + np.arange(win[1].start, win[1].stop) * pixel
        ys = grid.origin[1] + np.arange(win[0].start, win[0].stop) * pixel
        X, Y = np.meshgrid(xs, ys, indexing="xy")
        metal = np.zeros(X.shape, dtype=np.float32)
        inner = (slice(box[1].start - win[0].start, box[1].stop - win[0].start),
                 slice(box[2].start - win[1].start, box[2].stop - win[1].start))
        for k in range(box[0].start, box[0].stop):
            metal[inner] = frac[k - box[0].start]
            streak = _slice_streaks(metal, (X, Y), pixel, band_hu, angles, amps)
            if streak is not None:
                vol[k][win] += streak

    # Noise, slightly correlated in-plane as from a reconstruction kernel, stronger in slices
    # through much metal (photon starvation): up to 1.8 x in the slices of the tulips.
    noise_rng = np.random.default_rng([seed, 21])
    delta_img = np.zeros((9, 9))
    delta_img[4, 4] = 1.0
    gain = float(np.linalg.norm(gaussian_filter(delta_img, 0.5)))  # std of filtered unit white noise
    for k in range(shape[0]):
        area = metal_area[k - box[0].start] if box[0].start <= k < box[0].stop else 0.0
        factor = 1.0 + 0.8 * min(1.0, area / 200.0)
        n = gaussian_filter(noise_rng.standard_normal(shape[1:]).astype(np.float32), 0.5)
        vol[k] += n * (noise * factor / gain)
    top = METAL_HU if hu_scale == "clipped" else EXTENDED_MAX_HU
    hu16 = np.clip(np.rint(vol), AIR_HU, top).astype(np.int16)
    del vol
    image = sitk.GetImageFromArray(hu16)
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetOrigin(tuple(float(v) for v in grid.origin))
    image.SetDirection(tuple(float(v) for v in np.eye(3).ravel()))

    to_lps = lambda pts: np.asarray(pts) @ pose.T + offset  # noqa: E731
    rods = []
    for side, rod, curve, s_curve, s0, s1 in (("left", lrod, lcurve, ls, l_s0, l_s1),
                                             ("right", rrod, rcurve, rs, r_s0, r_s1)):
        axis = to_lps(curve)
        inside = (s_curve > s0) & (s_curve < s1)
        marks = point_at_arc_length(axis, np.array([s0, s1]))
        interval = np.concatenate([[marks[0]], axis[inside], [marks[1]]])
        sp = tuple(Span(kind, a, b, *point_at_arc_length(axis, np.array([max(a, 0.0), min(b, s_curve[-1])])))
                   for kind, a, b in sorted(spans[side], key=lambda x: x[1]))
        rods.append(PostopRod(rod.id, rod.patient, side, rod.family, float(rod_diameter_mm), axis,
                              marks[0], marks[1], float(s0), float(s1), interval, sp, rod.shape))
    screws_lps = tuple(Screw(s.level, s.side, s.s_mm, to_lps(s.rod_point), to_lps(s.head), to_lps(s.tip),
                             s.direction @ pose.T, s.tulip_axis @ pose.T, float(s.convergence_deg), float(s.length_mm))
                       for s in screws)
    settings = {"pixel_mm": pixel, "slice_mm": slice_, "psf_sigma_mm": sigma, "noise_hu": noise,
                "rod_hu": rod_hu, "implant_hu": ti_hu, "hu_scale": hu_scale, "streak_band_hu": band_hu,
                "tulip_width_mm": 2.0 * tulip_radius, "levels": int(len(s_levels_l)),
                "rod_diameter_mm": float(rod_diameter_mm), "full_size": bool(full_size)}
    return PostopPhantom(left.patient, image, tuple(rods), screws_lps, tuple(crosslinks), settings)


def make_postop_cohort(patients: int | Sequence[tuple[str, int, int]] = 3, *, families=DEMO_FAMILIES,
                       seed: int = 0, lateral_mm: float | None = None, **options) -> list[PostopPhantom]:
    """Post-op phantoms of several patients.

    Parameters
    ----------
    patients : a count (patients P01, P02, ... with both rods of family ``i % len(families)``)
        or a sequence of (patient id, left family, right family) as in ``synthetic.make_cohort``.
    families : shape families (``synthetic.RodShape``), default the demo cohort's.
    seed : random seed of the shapes and of every scan.
    lateral_mm : half the distance between the rods, mm (default 18-22 per patient).
    options : passed to :func:`make_postop_phantom` (levels, spacing, hu_scale, ...).

    Returns
    -------
    One PostopPhantom per patient, in order.
    """
    if isinstance(patients, (int, np.integer)):
        patients = [(f"P{i + 1:02d}", i % len(families), i % len(families)) for i in range(int(patients))]
    rng = np.random.default_rng([seed, 22])
    out = []
    for number, entry in enumerate(patients):
        lat = float(rng.uniform(18.0, 22.0)) if lateral_mm is None else float(lateral_mm)
        left, right = make_cohort([entry], families, seed=int(seed) * 1000 + number, landmark_noise_mm=0.0,
                                  point_noise_mm=0.0, random_pose=False, lateral_mm=lat)
        out.append(make_postop_phantom(left, right, seed=int(seed) * 1000 + number, **options))
    return out


# --------------------------------------------------------------------------------------------
# Files.

def landmark_points(phantom: PostopPhantom) -> dict[str, np.ndarray]:
    """The fixation points as markups labels: {"S1-L", "T10-L", "S1-R", "T10-R"} -> (3,) LPS mm."""
    out = {}
    for rod in phantom.rods:
        tag = rod.side[0].upper()
        out[f"S1-{tag}"] = rod.sacral_point
        out[f"T10-{tag}"] = rod.t10_point
    return out


def write_markups(path: str | Path, points: dict[str, np.ndarray], coordinate_system: str = "LPS") -> Path:
    """Write landmarks as a 3D Slicer markups file.

    Parameters
    ----------
    path : ``*.mrk.json`` (Slicer's markups JSON: one "Fiducial" markup, its control points with
        "label", "position" and "positionStatus") or ``*.fcsv`` (Slicer's legacy CSV, with its
        ``# CoordinateSystem = RAS`` or ``LPS`` header line).
    points : labels (e.g. "S1-L") -> (3,) LPS mm points, in the order to write them.
    coordinate_system : "LPS" or "RAS": the frame the file states and its numbers are in
        (``write_postop_study`` writes its ``.fcsv`` files in RAS, as older Slicer versions did).

    Returns the path written.
    """
    path = Path(path)
    if coordinate_system not in ("LPS", "RAS"):
        raise ValueError(f"coordinate_system must be LPS or RAS, got {coordinate_system!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    flip = np.array([-1.0, -1.0, 1.0]) if coordinate_system == "RAS" else np.ones(3)
    values = {lab: [float(v) for v in np.asarray(p, dtype=float) * flip] for lab, p in points.items()}
    if path.name.endswith(".fcsv"):
        lines = ["# Markups fiducial file version = 4.11", f"# CoordinateSystem = {coordinate_system}",
                 "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"]
        lines += [f"vtkMRMLMarkupsFiducialNode_{n},{x:.6f},{y:.6f},{z:.6f},0,0,0,1,1,1,0,{lab},,"
                  for n, (lab, (x, y, z)) in enumerate(values.items())]
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path
    control = [{"id": str(n + 1), "label": lab, "description": "", "associatedNodeID": "",
                "position": [round(v, 6) for v in p],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
               for n, (lab, p) in enumerate(values.items())]
    doc = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
           "markups": [{"type": "Fiducial", "coordinateSystem": coordinate_system, "coordinateUnits": "mm",
                        "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
                        "lastUsedControlPointNumber": len(control), "controlPoints": control}]}
    path.write_text(json.dumps(doc, indent=4) + "\n", encoding="utf-8")
    return path


def _fmt(p) -> str:
    return "[" + ", ".join(f"{float(v):.6f}" for v in p) + "]"


def write_truth(folder: str | Path, phantom: PostopPhantom) -> list[Path]:
    """Write the known answers of one patient under ``folder``.

    ``<rod id>.csv`` the true axis (x, y, z LPS mm, caudal end first) per rod,
    ``<rod id>.interval.csv`` its true I_e (the axis from the S1 point to the T10 point), and
    ``<patient>.json`` the landmarks, I_e length, diameter, bridged spans, screws, cross-links
    and scan settings (sorted keys, fixed decimals).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    r6 = lambda p: [round(float(v), 6) for v in p]  # noqa: E731
    doc = {"patient": phantom.patient, "settings": phantom.settings, "crosslinks_s_mm": [round(s, 6) for s in phantom.crosslinks],
           "rods": [], "screws": []}
    for rod in phantom.rods:
        path = folder / f"{rod.id}.csv"
        write_centreline_csv(path, rod.axis)
        write_centreline_csv(folder / f"{rod.id}.interval.csv", rod.interval)
        paths += [path, folder / f"{rod.id}.interval.csv"]
        doc["rods"].append({
            "id": rod.id, "side": rod.side, "family": rod.family, "diameter_mm": rod.diameter_mm,
            "axis_csv": path.name, "interval_csv": f"{rod.id}.interval.csv", "sacral_point": r6(rod.sacral_point), "t10_point": r6(rod.t10_point),
            "sacral_s_mm": round(rod.sacral_s_mm, 6), "t10_s_mm": round(rod.t10_s_mm, 6),
            "interval_length_mm": round(float(arc_length(rod.interval)[-1]), 6),
            "length_mm": round(float(arc_length(rod.axis)[-1]), 6),
            "spans": [{"kind": s.kind, "s_start_mm": round(s.s_start_mm, 6), "s_end_mm": round(s.s_end_mm, 6),
                       "start": r6(s.start), "end": r6(s.end)} for s in rod.spans]})
    for s in phantom.screws:
        doc["screws"].append({"level": s.level, "side": s.side, "s_mm": round(s.s_mm, 6), "rod_point": r6(s.rod_point),
                              "head": r6(s.head), "tip": r6(s.tip), "direction": r6(s.direction),
                              "convergence_deg": round(s.convergence_deg, 6), "length_mm": round(s.length_mm, 6)})
    path = folder / f"{phantom.patient}.json"
    path.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    paths.append(path)
    return paths


def read_truth(folder: str | Path, patient: str) -> dict:
    """The known answers :func:`write_truth` wrote for one patient, as numpy arrays.

    Returns
    -------
    The ``<patient>.json`` document, with each rod's ``axis`` (N, 3) and ``interval`` (M, 3)
    read from its CSV files and its points as (3,) arrays (LPS mm).
    """
    folder = Path(folder)
    doc = json.loads((folder / f"{patient}.json").read_text(encoding="utf-8"))
    for rod in doc["rods"]:
        for key, name in (("axis", rod["axis_csv"]), ("interval", rod["interval_csv"])):
            rod[key] = np.loadtxt(folder / name, delimiter=",", skiprows=1, ndmin=2)
        for key in ("sacral_point", "t10_point"):
            rod[key] = np.asarray(rod[key], dtype=float)
    return doc


def write_postop_study(folder: str | Path, patients: int | Sequence[tuple[str, int, int]] | Sequence[PostopPhantom] = 3,
                       *, seed: int = 0, source: Literal["nifti", "dicom", "mixed"] = "nifti",
                       markups: Literal["LPS", "RAS", "fcsv"] | None = None, name: str = "postop-phantoms",
                       tolerance_mm: float = 6.0, threshold_hu: float = 1500.0, **options) -> Path:
    """Write a study of post-op scans with known answers.

    Layout under ``folder``: ``study.toml`` (two [[rods]] per scan, ``ct`` source, landmarks as
    LPS numbers, or with ``markups`` references to the markups files), ``scans/<patient>.nii.gz`` or ``scans/<patient>/slice_NNNN.dcm``,
    ``truth/<rod id>.csv`` (true axes), ``truth/<rod id>.interval.csv`` (true I_e) and
    ``truth/<patient>.json`` (see :func:`write_truth`), and with ``markups``
    ``landmarks/<patient>.mrk.json`` (in LPS or RAS) or ``landmarks/<patient>.fcsv`` (in RAS),
    labels "S1-L", "T10-L", "S1-R", "T10-R".

    ``patients`` is a count, (id, left family, right family) tuples, or ready phantoms;
    ``options`` go to :func:`make_postop_cohort` / :func:`make_postop_phantom`. The study's
    ``rod_diameter_mm`` is the phantoms'. Returns the path of ``study.toml``.
    """
    if source not in ("nifti", "dicom", "mixed"):
        raise ValueError(f"source must be nifti, dicom or mixed, got {source!r}")
    if markups not in (None, "LPS", "RAS", "fcsv"):  # before minutes of phantoms, not after the first scan is written
        raise ValueError(f"markups must be None, 'LPS', 'RAS' or 'fcsv', got {markups!r}")
    folder = Path(folder)
    if isinstance(patients, (int, np.integer)) or (len(patients) and not isinstance(patients[0], PostopPhantom)):
        phantoms = make_postop_cohort(patients, seed=seed, **options)
    else:
        phantoms = list(patients)
    if not phantoms:
        raise ValueError("write_postop_study needs at least one patient")
    diameters = {rod.diameter_mm for ph in phantoms for rod in ph.rods}
    if len(diameters) != 1:
        raise ValueError(f"a study has one rod diameter; the phantoms have {sorted(diameters)} mm")
    diameter = diameters.pop()
    lines = ["# Generated by prebent_cad.testing.postop: post-operative CT phantoms with known answers",
             "# (true axes and spans in truth/).", "[study]", f'name = "{name}"', 'units = "mm"',
             f"rod_diameter_mm = {diameter}", f"tolerance_mm = {tolerance_mm}", "min_cluster_size = 2",
             f"ct_threshold_hu = {threshold_hu}", "source_date_epoch = 1767225600", ""]
    for number, ph in enumerate(phantoms):
        kind = source if source != "mixed" else ("nifti", "dicom")[number % 2]
        if kind == "dicom":
            write_dicom_series(ph.image, folder / "scans" / ph.patient, seed=seed * 1000 + number)
            rel = f"scans/{ph.patient}"
        else:
            write_nifti(ph.image, folder / "scans" / f"{ph.patient}.nii.gz")
            rel = f"scans/{ph.patient}.nii.gz"
        write_truth(folder / "truth", ph)
        suffix = ".fcsv" if markups == "fcsv" else ".mrk.json"
        if markups is not None:
            write_markups(folder / "landmarks" / f"{ph.patient}{suffix}", landmark_points(ph),
                          coordinate_system="RAS" if markups == "fcsv" else markups)
        for rod in ph.rods:
            if markups is None:
                sacral, t10 = _fmt(rod.sacral_point), _fmt(rod.t10_point)
            else:
                ref = f'markups = "landmarks/{ph.patient}{suffix}", label = '
                side = rod.side[0].upper()
                sacral, t10 = f'{{ {ref}"S1-{side}" }}', f'{{ {ref}"T10-{side}" }}'
            lines += ["[[rods]]", f'id = "{rod.id}"', f'patient = "{rod.patient}"', f'side = "{rod.side}"',
                      f'ct = "{rel}"', f"sacral_point = {sacral}", f"t10_point = {t10}", ""]
    path = folder / "study.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
