"""CT-like phantoms: geometry of the volume, the DICOM series and the meshes."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial import cKDTree

from prebent_cad.testing import phantoms as ph
from prebent_cad.centreline.volume import read_volume, volume_surface


def _min_radius_of_curvature(points: np.ndarray) -> float:
    d1 = np.gradient(points, axis=0)
    d2 = np.gradient(d1, axis=0)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3
    return float(1.0 / kappa[2:-2].max())


@pytest.mark.parametrize("curve", [ph.planar_arc(300.0, 150.0), ph.s_curve(300.0)])
def test_test_curves_are_realistic_rods(curve):
    length = np.sum(np.linalg.norm(np.diff(curve, axis=0), axis=1))
    assert 250.0 <= length <= 330.0
    assert _min_radius_of_curvature(curve) >= 100.0


@pytest.fixture(scope="module")
def short_volume():
    rotation = sitk.VersorTransform((1.0, 0.0, 0.0), np.deg2rad(10.0)).GetMatrix()
    centre = ph.planar_arc(60.0, 120.0, start_mm=(-20.0, 30.0, -100.0))
    image = ph.rod_volume([centre], direction=np.reshape(rotation, (3, 3)), specks=2, seed=3)
    return centre, image


def test_volume_puts_metal_on_the_axis_in_lps(short_volume):
    centre, image = short_volume
    assert image.GetSpacing() == pytest.approx((0.68, 0.68, 1.0))
    mid = centre[len(centre) // 2]
    inside = image.EvaluateAtPhysicalPoint(tuple(mid), sitk.sitkNearestNeighbor)
    outside = image.EvaluateAtPhysicalPoint(tuple(mid + np.array([6.0, 0.0, 0.0])), sitk.sitkNearestNeighbor)
    assert inside > 2900 and abs(outside) < 150
    arr = sitk.GetArrayViewFromImage(image)
    assert arr.max() <= 3071 and arr.dtype == np.int16


def test_surface_has_the_rod_and_specks(short_volume):
    centre, image = short_volume
    mesh = volume_surface(image, 1500.0)
    parts = sorted(mesh.split(only_watertight=False), key=lambda m: -m.volume)
    assert len(parts) == 3
    expected = np.pi * 2.75 ** 2 * 60.0
    assert parts[0].volume == pytest.approx(expected, rel=0.04)
    assert all(p.volume < 10.0 for p in parts[1:])
    tree = cKDTree(ph.TubeAxis.from_polyline(centre, 5.5).samples)
    dist, idx = tree.query(parts[0].vertices)
    away_from_ends = (idx > 100) & (idx < tree.n - 101)  # 5 mm from the flat ends
    assert np.abs(dist[away_from_ends] - 2.75).max() < 0.15


def test_dicom_series_round_trip_keeps_geometry_and_no_patient_data(short_volume, tmp_path):
    _, image = short_volume
    files = ph.write_dicom_series(image, tmp_path / "ct", seed=7)
    assert len(files) == image.GetDepth()
    back = read_volume(tmp_path / "ct")
    assert back.GetSize() == image.GetSize()
    assert np.allclose(back.GetOrigin(), image.GetOrigin(), atol=1e-4)
    assert np.allclose(back.GetDirection(), image.GetDirection(), atol=1e-5)
    assert np.allclose(back.GetSpacing(), image.GetSpacing(), atol=1e-5)
    assert np.array_equal(sitk.GetArrayViewFromImage(back), sitk.GetArrayViewFromImage(image).astype(np.float32))
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(files[0]))
    reader.ReadImageInformation()
    assert reader.GetMetaData("0010|0010").strip() == "PHANTOM^ROD"
    assert reader.GetMetaData("0008|0060").strip() == "CT"


def test_nifti_round_trip_keeps_lps_geometry(short_volume, tmp_path):
    _, image = short_volume
    path = ph.write_nifti(image, tmp_path / "ct.nii.gz")
    back = read_volume(path)
    assert np.allclose(back.GetOrigin(), image.GetOrigin(), atol=1e-3)
    assert np.allclose(back.GetDirection(), image.GetDirection(), atol=1e-5)
    assert np.array_equal(sitk.GetArrayViewFromImage(back), sitk.GetArrayViewFromImage(image).astype(np.float32))


def test_writing_a_dicom_series_keeps_the_process_locale(tmp_path):
    """GDCM's DICOM writer sets the C locale to "C"; after it, Python's text files without an
    encoding would be ASCII. The writer puts the locale back."""
    import locale

    import SimpleITK as sitk

    before = locale.setlocale(locale.LC_CTYPE)
    image = sitk.Image(8, 8, 3, sitk.sitkInt16)
    ph.write_dicom_series(image, tmp_path / "series")
    assert locale.setlocale(locale.LC_CTYPE) == before
