"""Defects found by QA on data no other test was shaped for (each test failed before its fix)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from prebent_cad.centreline.volume import read_volume
from prebent_cad.errors import StudyError
from prebent_cad.testing import phantoms as ph

# a short bent rod, 40 mm, in LPS mm
SHORT = np.column_stack([3.0 * np.sin(np.linspace(0, 2, 81)), np.zeros(81), np.linspace(0, 40, 81)])


@pytest.fixture(scope="module")
def small_image():
    return ph.rod_volume([SHORT], diameter_mm=5.5, specks=0, seed=7005)


@pytest.mark.parametrize("which, keep_bytes", [(0, 2000), (-1, 2000), (-1, 0), (15, 600)])
def test_truncated_dicom_slice_is_named(tmp_path, small_image, which, keep_bytes):
    """GDCM leaves a slice it cannot parse out of the series: a truncated middle slice was
    reported as 'slice(s) missing between' its neighbours (the file is there), and a truncated
    first or last slice was dropped without a word (a shorter volume, exit 0)."""
    paths = ph.write_dicom_series(small_image, tmp_path / "ct", seed=7005)
    broken = paths[which]
    with open(broken, "r+b") as fh:
        fh.truncate(keep_bytes)
    with pytest.raises(StudyError) as info:
        read_volume(tmp_path / "ct", field="rods[id=A]")
    err = info.value
    assert Path(err.file).name == broken.name, str(err)
    assert err.field == "rods[id=A]"
    assert "truncated" in err.reason


def test_dicom_folder_with_other_files_still_reads(tmp_path, small_image):
    """What a DICOM export holds beside the slices (a DICOMDIR, a text file) is not a slice."""
    paths = ph.write_dicom_series(small_image, tmp_path / "ct", seed=7005)
    (tmp_path / "ct" / "DICOMDIR").write_bytes(b"\0" * 128 + b"DICM" + b"\0" * 64)
    (tmp_path / "ct" / "README.txt").write_text("exported by the PACS\n")
    (tmp_path / "ct" / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    image = read_volume(tmp_path / "ct", field="rods[id=A]")
    assert image.GetDepth() == len(paths)
