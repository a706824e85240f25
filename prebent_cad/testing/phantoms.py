"""CT-like test data with known answers: voxelised flat-ended rods, written as DICOM, NIfTI and meshes.

All coordinates are patient LPS physical coordinates in millimetres, as DICOM and
SimpleITK use them. Volumes are SimpleITK images of signed 16-bit Hounsfield units.
"""

from __future__ import annotations

import locale
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import SimpleITK as sitk
import trimesh
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from ..centreline.volume import volume_surface
from ..curves import arc_length, point_at_arc_length, resample

__all__ = [
    "TubeAxis", "planar_arc", "s_curve", "rod_volume", "write_dicom_series",
    "write_nifti", "rod_mesh", "axis_errors", "write_scan_study",
]

#: Metal in 12-bit CT is clipped here.
METAL_HU = 3071.0
#: Axis samples used for distances, mm (distance error below 1e-4 mm at rod radii).
_AXIS_SAMPLE_MM = 0.05


def planar_arc(length_mm: float = 300.0, radius_mm: float = 150.0, *, step_mm: float = 0.5,
               start_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A circular arc in the x-z plane, running mostly along +z (cranio-caudal, across slices).

    Returns
    -------
    points : (N, 3) array, mm, LPS, ordered, spaced ``step_mm`` apart along the arc.
    """
    n = int(np.ceil(length_mm / step_mm)) + 1
    s = np.linspace(0.0, length_mm, n)
    phi = s / radius_mm - 0.5 * length_mm / radius_mm
    x = radius_mm * (1.0 - np.cos(phi))
    z = radius_mm * np.sin(phi)
    pts = np.stack([x - x[0], np.zeros(n), z - z[0]], axis=1)
    return pts + np.asarray(start_mm, dtype=float)


def s_curve(length_mm: float = 300.0, *, amplitude_x_mm: float = 12.0, amplitude_y_mm: float = 18.0,
            step_mm: float = 0.5, start_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A spatial S-curve (coronal S plus sagittal lordosis/kyphosis), mostly along +z.

    The default amplitudes keep the smallest radius of curvature above 100 mm.

    Returns
    -------
    points : (N, 3) array, mm, LPS, ordered, resampled ``step_mm`` apart along the curve
    (the last spacing may be shorter so that the curve is exactly ``length_mm`` long).
    """
    t = np.linspace(0.0, 1.0, 20001)
    zspan = length_mm * 0.95
    for _ in range(30):  # scale the z span until the arc length matches
        x = amplitude_x_mm * np.sin(2.0 * np.pi * t)
        y = amplitude_y_mm * np.sin(np.pi * t)
        z = zspan * t
        dense = np.stack([x, y, z], axis=1)
        arc = arc_length(dense)[-1]
        zspan *= length_mm / arc
    s = arc_length(dense)
    pts = point_at_arc_length(dense, np.append(np.arange(0.0, s[-1], step_mm), s[-1]))
    return pts + np.asarray(start_mm, dtype=float)


@dataclass(frozen=True)
class TubeAxis:
    """A flat-ended tube: its centre polyline densely resampled, and its radius.

    ``samples`` is (M, 3) mm, spaced at most ``_AXIS_SAMPLE_MM`` apart.
    """

    samples: np.ndarray
    radius_mm: float

    @classmethod
    def from_polyline(cls, points_mm: np.ndarray, diameter_mm: float) -> "TubeAxis":
        pts = np.asarray(points_mm, dtype=float)
        return cls(resample(pts, _AXIS_SAMPLE_MM), 0.5 * float(diameter_mm))

    def inside(self, points_mm: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
        """(P,) bool: which of the (P, 3) mm points lie inside the flat-ended tube."""
        tree = tree or cKDTree(self.samples)
        dist, idx = tree.query(points_mm, workers=-1)
        inside = dist <= self.radius_mm
        a = self.samples
        out0 = a[0] - a[1]
        out1 = a[-1] - a[-2]
        at0 = idx == 0
        at1 = idx == len(a) - 1
        inside[at0] &= (points_mm[at0] - a[0]) @ out0 <= 0.0
        inside[at1] &= (points_mm[at1] - a[-1]) @ out1 <= 0.0
        return inside


def _grid_geometry(axes: Sequence[TubeAxis], spacing: np.ndarray, direction: np.ndarray,
                   margin_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) mm and size (3,) voxels (x, y, z) of a grid covering all tubes plus a margin."""
    pts = np.concatenate([a.samples for a in axes])
    local = pts @ direction  # coordinates along the grid axes (direction columns)
    r = max(a.radius_mm for a in axes)
    lo = local.min(axis=0) - r - margin_mm
    hi = local.max(axis=0) + r + margin_mm
    size = np.ceil((hi - lo) / spacing).astype(int) + 1
    origin = direction @ lo
    return origin, size


def rod_volume(centrelines_mm: Sequence[np.ndarray], *, diameter_mm: float = 5.5,
               spacing_mm: Sequence[float] = (0.68, 0.68, 1.0), direction: np.ndarray | None = None,
               margin_mm: float = 4.0, supersample: int = 4, blur_sigma_mm: float = 0.4,
               noise_hu: float = 20.0, metal_hu: float = METAL_HU, background_hu: float = 0.0,
               specks: int = 3, seed: int = 0) -> sitk.Image:
    """Voxelise flat-ended rods around centre polylines into a CT-like volume.

    Each voxel takes the metal fraction of its cell (``supersample``³ jittered sub-samples,
    one per sub-cell: partial volume without the bias of a regular sub-grid), the volume is blurred with a Gaussian point-spread function, Gaussian noise
    is added and the values are clipped to [-1024, 3071] HU, as in 12-bit CT.

    Parameters
    ----------
    centrelines_mm : sequence of (N_i, 3) arrays, mm, LPS: the rods' true centre polylines.
    diameter_mm : rod diameter, mm.
    spacing_mm : voxel spacing (x, y, z), mm.
    direction : (3, 3) orthonormal direction matrix (columns: grid axes in LPS), identity if None.
    margin_mm : background margin around the rods, mm (the volume is cropped to the rods).
    supersample : sub-samples per voxel and axis for partial volume.
    blur_sigma_mm : Gaussian point-spread sigma, mm (isotropic in physical space).
    noise_hu : standard deviation of the added noise, HU.
    metal_hu, background_hu : values of fully metal and empty voxels before blur, HU.
    specks : number of small metal specks (< 10 mm³) scattered near the rods.
    seed : random seed; the same arguments give the same volume.

    Returns
    -------
    SimpleITK image, sitkInt16 HU, with spacing, origin and direction set (LPS, mm).
    """
    rng = np.random.default_rng(seed)
    spacing = np.asarray(spacing_mm, dtype=float)
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    axes = [TubeAxis.from_polyline(c, diameter_mm) for c in centrelines_mm]
    origin, size = _grid_geometry(axes, spacing, direction, margin_mm)
    frac = np.zeros(size[::-1], dtype=np.float32)  # (z, y, x)

    def to_phys(ijk: np.ndarray) -> np.ndarray:
        return origin + (ijk * spacing) @ direction.T

    half_diag = 0.5 * float(np.linalg.norm(spacing))
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    sub_offsets = np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), axis=-1).reshape(-1, 3)
    for axis in axes:
        tree = cKDTree(axis.samples)
        # Candidate voxels: index boxes around axis samples every ~0.5 mm.
        coarse = axis.samples[:: max(1, int(0.5 / _AXIS_SAMPLE_MM))]
        reach = axis.radius_mm + 2.0 * half_diag
        centre_idx = np.rint(((coarse - origin) @ direction) / spacing).astype(int)
        span = np.ceil(reach / spacing).astype(int)
        box = np.stack(np.meshgrid(*[np.arange(-s, s + 1) for s in span], indexing="ij"), -1).reshape(-1, 3)
        cand = (centre_idx[:, None, :] + box[None, :, :]).reshape(-1, 3)
        cand = cand[np.all((cand >= 0) & (cand < size), axis=1)]
        flat = np.unique(np.ravel_multi_index(cand.T[::-1], size[::-1]))
        kji = np.stack(np.unravel_index(flat, size[::-1]), axis=1)
        ijk = kji[:, ::-1].astype(float)
        centres = to_phys(ijk)
        dist, idx = tree.query(centres, workers=-1)
        near_end = (idx * _AXIS_SAMPLE_MM < reach) | ((len(axis.samples) - 1 - idx) * _AXIS_SAMPLE_MM < reach)
        boundary = (np.abs(dist - axis.radius_mm) < half_diag) | (near_end & (dist < reach))
        value = axis.inside(centres, tree).astype(np.float32)
        # Partial volume: supersample the voxels the surface may cross.
        bidx = ijk[boundary]
        jitter = rng.uniform(-0.5, 0.5, (len(bidx), len(sub_offsets), 3)) / supersample
        subpts = to_phys((bidx[:, None, :] + sub_offsets[None, :, :] + jitter).reshape(-1, 3))
        value[boundary] = axis.inside(subpts, tree).reshape(len(bidx), -1).mean(axis=1)
        k, j, i = kji.T
        frac[k, j, i] = np.maximum(frac[k, j, i], value)

    # Specks: tiny metal balls away from the rods (binary, the blur makes them round).
    all_samples = np.concatenate([a.samples for a in axes])
    all_tree = cKDTree(all_samples)
    speck_rng = np.random.default_rng([seed, 1])  # independent of the rods' jitter
    placed, attempts = 0, 0
    while placed < specks and attempts < 1000 * max(specks, 1):
        attempts += 1
        p = all_samples[speck_rng.integers(len(all_samples))] + speck_rng.uniform(-1.0, 1.0, 3) * (margin_mm + 8.0)
        if all_tree.query(p)[0] < axes[0].radius_mm + 3.0:
            continue
        ijk = np.rint(((p - origin) @ direction) / spacing).astype(int)
        if np.any(ijk < 2) or np.any(ijk >= size - 2):
            continue
        rad = speck_rng.uniform(0.9, 1.3)
        box = np.stack(np.meshgrid(*[np.arange(-3, 4)] * 3, indexing="ij"), -1).reshape(-1, 3) + ijk
        box = box[np.all((box >= 0) & (box < size), axis=1)]
        inside = np.linalg.norm(to_phys(box.astype(float)) - p, axis=1) <= rad
        frac[box[inside, 2], box[inside, 1], box[inside, 0]] = 1.0
        placed += 1

    hu = background_hu + frac.astype(np.float64) * (metal_hu - background_hu)
    sigma_vox = blur_sigma_mm / spacing[::-1]  # (z, y, x)
    hu = gaussian_filter(hu, sigma=sigma_vox, mode="nearest")
    hu += rng.normal(0.0, noise_hu, hu.shape)
    hu = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)
    image = sitk.GetImageFromArray(hu)
    image.SetSpacing(tuple(float(s) for s in spacing))
    image.SetOrigin(tuple(float(o) for o in origin))
    image.SetDirection(tuple(float(d) for d in direction.ravel()))
    return image


#: Synthetic, non-identifying DICOM attributes written on every slice.
_SYNTHETIC_TAGS = {
    "0008|0060": "CT",                 # Modality
    "0008|0008": "DERIVED\\SECONDARY",  # Image Type
    "0008|0020": "20000101",           # Study Date (synthetic)
    "0008|0030": "000000",             # Study Time
    "0008|0021": "20000101",           # Series Date
    "0008|0031": "000000",             # Series Time
    "0008|103e": "prebent-cad phantom",  # Series Description
    "0010|0010": "PHANTOM^ROD",        # Patient Name (synthetic)
    "0010|0020": "PHANTOM",            # Patient ID (synthetic)
    "0018|0015": "SPINE",              # Body Part Examined
    "0028|1052": "0",                  # Rescale Intercept
    "0028|1053": "1",                  # Rescale Slope
    "0028|1054": "HU",                 # Rescale Type
}


def write_dicom_series(image: sitk.Image, folder: str | Path, *, uid_root: str = "1.2.826.0.1.3680043.10.543",
                       seed: int = 0, skip_slices: Sequence[int] = (), slice_shift_mm: dict[int, float] | None = None) -> list[Path]:
    """Write a 3-D image as a DICOM CT series, one file per slice (``slice_0000.dcm`` ...).

    Every slice gets its Image Position (Patient), Image Orientation, Instance Number,
    Slice Thickness and the same synthetic study/series UIDs; patient attributes are
    fixed placeholders. ``skip_slices`` and ``slice_shift_mm`` make broken series for tests
    (missing slices; a slice moved along the slice normal by the given mm).

    Returns
    -------
    The written file paths, in slice order.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = image.GetDirection()
    orientation = "\\".join(f"{v:.6f}" for v in (d[0], d[3], d[6], d[1], d[4], d[7]))
    normal = np.array([d[2], d[5], d[8]])
    study_uid = f"{uid_root}.1.{seed}"
    series_uid = f"{uid_root}.2.{seed}"
    frame_uid = f"{uid_root}.3.{seed}"
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    shifts = slice_shift_mm or {}
    paths = []
    for k in range(image.GetDepth()):
        if k in skip_slices:
            continue
        sl = image[:, :, k]
        for tag, value in _SYNTHETIC_TAGS.items():
            sl.SetMetaData(tag, value)
        pos = np.array(image.TransformIndexToPhysicalPoint((0, 0, k))) + shifts.get(k, 0.0) * normal
        sl.SetMetaData("0020|000d", study_uid)
        sl.SetMetaData("0020|000e", series_uid)
        sl.SetMetaData("0020|0052", frame_uid)
        sl.SetMetaData("0008|0018", f"{uid_root}.4.{seed}.{k + 1}")  # SOP Instance UID
        sl.SetMetaData("0020|0037", orientation)
        sl.SetMetaData("0020|0032", "\\".join(f"{v:.6f}" for v in pos))
        sl.SetMetaData("0020|0013", str(k + 1))
        sl.SetMetaData("0018|0050", f"{image.GetSpacing()[2]:.6f}")
        path = folder / f"slice_{k:04d}.dcm"
        writer.SetFileName(str(path))
        ctype = locale.setlocale(locale.LC_CTYPE)
        try:
            writer.Execute(sl)
        finally:  # GDCM's writer leaves the process in the "C" locale (ASCII text I/O after it)
            locale.setlocale(locale.LC_CTYPE, ctype)
        paths.append(path)
    return paths


def write_nifti(image: sitk.Image, path: str | Path) -> Path:
    """Write the image as NIfTI (``.nii`` or ``.nii.gz``); ITK stores LPS as the file's RAS."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(image, str(path))
    return path


def rod_mesh(centreline_mm: np.ndarray, *, diameter_mm: float = 5.5, threshold_hu: float = 1500.0,
             seed: int = 0, **volume_options) -> trimesh.Trimesh:
    """Marching-cubes surface (trimesh, mm, LPS) of one voxelised rod (no specks).

    ``volume_options`` go to :func:`rod_volume`.
    """
    volume_options.setdefault("specks", 0)
    image = rod_volume([centreline_mm], diameter_mm=diameter_mm, seed=seed, **volume_options)
    return volume_surface(image, threshold_hu)


def axis_errors(points_mm: np.ndarray, truth_mm: np.ndarray) -> tuple[float, float, float]:
    """How far an extracted centre line is from the known one.

    Parameters
    ----------
    points_mm : (N, 3) mm, extracted centre points in either order.
    truth_mm : (M, 3) mm, the true centre polyline the phantom was made from.

    Returns
    -------
    mean and largest distance of the points to the true axis, and the larger distance of
    the two ends from the true ends (all mm).
    """
    tree = cKDTree(TubeAxis.from_polyline(truth_mm, 1.0).samples)
    dist = tree.query(points_mm)[0]
    if np.linalg.norm(points_mm[0] - truth_mm[0]) > np.linalg.norm(points_mm[0] - truth_mm[-1]):
        points_mm = points_mm[::-1]
    end = max(np.linalg.norm(points_mm[0] - truth_mm[0]), np.linalg.norm(points_mm[-1] - truth_mm[-1]))
    return float(dist.mean()), float(dist.max()), float(end)


def _pair_frame(curves: Sequence[np.ndarray]) -> np.ndarray:
    """(3, 3) right-handed direction matrix along the principal axes of the curves (longest last).

    A scan grid in this frame holds a patient's rods in a small box whatever their pose.
    """
    pts = np.concatenate(curves)
    _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
    frame = vt[::-1].T  # columns: least, middle, most spread
    if np.linalg.det(frame) < 0:
        frame[:, 0] = -frame[:, 0]
    return frame


def write_scan_study(folder: str | Path, rods: Sequence, *, source: str = "mesh", name: str = "synthetic-scans",
                     rod_diameter_mm: float = 5.5, tolerance_mm: float = 6.0, threshold_hu: float = 1500.0,
                     specks: int = 2, seed: int = 0, mesh_suffix: str = ".stl") -> Path:
    """Write a study whose rods come from CT-like scans, one scan per patient.

    Parameters
    ----------
    folder : the study folder (created): ``study.toml`` and ``scans/``.
    rods : synthetic rods (``prebent_cad.testing.synthetic.SyntheticRod``: id, patient, side,
        true_curve, sacral_point, t10_point); each patient's rods share one scan.
    source : "mesh" (one STL per patient), "dicom" (a DICOM series folder per patient),
        "nifti" (``.nii.gz`` per patient) or "mixed" (DICOM and NIfTI alternately).
    threshold_hu : isosurface level for the meshes.
    mesh_suffix : mesh file format for source "mesh": ".stl" or ".ply" (binary PLY keeps
        shared vertices: less than half the size).
    specks, seed : noise specks per scan; random seed.

    The scan grid follows each patient's rods (principal axes), so rods in any pose stay
    in a small, oblique volume. Returns the path of ``study.toml``.
    """
    if source not in ("mesh", "dicom", "nifti", "mixed"):
        raise ValueError(f"source must be mesh, dicom, nifti or mixed, got {source!r}")
    folder = Path(folder)
    (folder / "scans").mkdir(parents=True, exist_ok=True)
    fmt = lambda p: "[" + ", ".join(f"{v:.3f}" for v in p) + "]"  # noqa: E731
    lines = ["# Generated by prebent_cad.testing.phantoms: CT-like scans of a synthetic cohort.", "[study]",
             f'name = "{name}"', 'units = "mm"', f"rod_diameter_mm = {rod_diameter_mm}",
             f"tolerance_mm = {tolerance_mm}", "min_cluster_size = 2",
             f"ct_threshold_hu = {threshold_hu}", "source_date_epoch = 1767225600", ""]
    patients = list(dict.fromkeys(r.patient for r in rods))
    for number, patient in enumerate(patients):
        pair = [r for r in rods if r.patient == patient]
        curves = [r.true_curve for r in pair]
        image = rod_volume(curves, diameter_mm=rod_diameter_mm, direction=_pair_frame(curves),
                           specks=specks, seed=seed + number)
        kind = source if source != "mixed" else ("dicom", "nifti")[number % 2]
        if kind == "mesh":
            volume_surface(image, threshold_hu).export(folder / "scans" / f"{patient}{mesh_suffix}")
            key, rel = "mesh", f"scans/{patient}{mesh_suffix}"
        elif kind == "dicom":
            write_dicom_series(image, folder / "scans" / patient, seed=seed + number)
            key, rel = "ct", f"scans/{patient}"
        else:
            write_nifti(image, folder / "scans" / f"{patient}.nii.gz")
            key, rel = "ct", f"scans/{patient}.nii.gz"
        for rod in pair:
            lines += ["[[rods]]", f'id = "{rod.id}"', f'patient = "{rod.patient}"', f'side = "{rod.side}"',
                      f'{key} = "{rel}"', f"sacral_point = {fmt(rod.sacral_point)}",
                      f"t10_point = {fmt(rod.t10_point)}", ""]
    path = folder / "study.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def end_axis_distances(points_mm: np.ndarray, truth_mm: np.ndarray) -> tuple[float, float]:
    """How far the two end points of an extracted centre line are from the true axis.

    Parameters
    ----------
    points_mm : (N, 3) mm, extracted centre points in either order.
    truth_mm : (M, 3) mm, the true centre polyline the phantom was made from.

    Returns
    -------
    The distances (mm) of the end points at ``truth_mm[0]`` and at ``truth_mm[-1]`` from the
    true axis line at that end (through the end point, along the end segment): the end
    point's offset across the axis, whatever its position along it (which the end error of
    :func:`axis_errors` includes).
    """
    if np.linalg.norm(points_mm[0] - truth_mm[0]) > np.linalg.norm(points_mm[0] - truth_mm[-1]):
        points_mm = points_mm[::-1]
    out = []
    for point, end, before in ((points_mm[0], truth_mm[0], truth_mm[1]), (points_mm[-1], truth_mm[-1], truth_mm[-2])):
        along = (end - before) / np.linalg.norm(end - before)
        rel = point - end
        out.append(float(np.linalg.norm(rel - (rel @ along) * along)))
    return out[0], out[1]
