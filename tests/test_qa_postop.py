"""prebent_cad.testing.postop as a user calls it: a wrong argument is refused before the work."""

from __future__ import annotations

import pytest

from prebent_cad.testing import postop


@pytest.mark.parametrize("markups", ["ras", "lps", "mrk.json", "FCSV"])
def test_write_postop_study_refuses_a_bad_markups_value_before_any_phantom(tmp_path, monkeypatch, markups):
    """markups="ras" was taken as a markups file in the frame "ras": the first patient's phantom
    (about a minute) and scan were made and written, then write_markups raised."""
    def no_phantoms(*args, **kwargs):
        raise AssertionError("phantoms made before the arguments were checked")

    monkeypatch.setattr(postop, "make_postop_cohort", no_phantoms)
    with pytest.raises(ValueError, match="markups must be"):
        postop.write_postop_study(tmp_path / "study", 2, markups=markups)
    assert not (tmp_path / "study").exists()
