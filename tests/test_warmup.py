"""The kernels compiled ahead on two cores when numba's cache is cold (prebent_cad._warmup).

Each test runs Python in a subprocess with its own NUMBA_CACHE_DIR (numba reads it at import),
so a cold cache is really empty; the cold ones compile every kernel (seconds), hence slow.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import small_study

ROOT = Path(__file__).resolve().parent.parent


def python(code: str, cache: Path, cwd: Path) -> str:
    """Run code in a fresh interpreter with this numba cache; its stdout."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def cached_functions(cache: Path) -> set[str]:
    """Names (module.function) of the functions numba's cache holds, from its index files."""
    return {p.name.split("-")[0] for p in cache.rglob("*.nbi")}


STATS = """
    from prebent_cad import _kernels, _fit_kernels
    def stats():
        out = {}
        for module in (_kernels, _fit_kernels):
            for name in dir(module):
                f = getattr(module, name)
                if hasattr(f, "stats") and f.signatures:
                    out[f"{module.__name__.split('.')[-1]}.{name}"] = (
                        len(f.signatures), sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values()))
        return out
"""


@pytest.mark.slow
def test_background_compiles_what_the_alignment_loads_and_nothing_the_foreground_compiles(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    # 1. the background process alone, in an empty cache: what it writes
    python("from prebent_cad._warmup import background; background()", cache, tmp_path)
    background = cached_functions(cache)
    assert {"_kernels._fine_newton", "_kernels._target_score", "_kernels._coarse_newton"} <= background
    # 2. the foreground's share, then align_batch, then the calls the run makes, in that cache
    out = python(textwrap.dedent(STATS) + textwrap.dedent("""
        import json
        import numpy as np
        from prebent_cad import _warmup
        from prebent_cad.testing import synthetic
        from prebent_cad.bspline import fit_bspline, project_to_curve
        from prebent_cad.registration import align_prepared, prepare_curve
        for module, name, sig in _warmup.FOREGROUND:
            getattr(module, name).compile(sig)
        foreground = stats()
        _kernels.align_batch.compile(_warmup.ALIGN_BATCH)
        ahead = stats()
        rods = synthetic.make_cohort([("P1", 0, 1)], seed=0)
        a, b = (prepare_curve(r.points[:400]) for r in rods)
        align_prepared(a, [b])
        fit = fit_bspline(rods[0].points[::10], control_points=6)
        project_to_curve(fit.curve, rods[1].points[:50])
        print(json.dumps({"foreground": foreground, "ahead": ahead, "after": stats(),
                          "missing": _warmup.missing_entry_points()}))
    """), cache, tmp_path)
    result = json.loads(out.splitlines()[-1])
    touched = {name for name in result["foreground"]}
    # the foreground neither compiled nor loaded anything the background wrote: no function
    # is written by both processes
    assert not touched & background, touched & background
    assert {"_kernels.prepare", "_kernels._kabsch", "_kernels.line_arrays", "_fit_kernels.foot_points",
            "_fit_kernels.normal_equations"} <= touched
    # align_batch compiled here and found the background's functions in the cache
    for name in ("_kernels._fine_newton", "_kernels._target_score", "_kernels._coarse_newton"):
        assert result["ahead"][name] == [1, 1, 0], name
    assert result["ahead"]["_kernels.line_arrays"] == [1, 0, 1]  # compiled by the foreground
    assert result["ahead"]["_kernels.align_batch"] == [1, 0, 1]
    # the run's own calls used the versions compiled ahead: no second version, nothing compiled
    for name in ("_kernels.prepare", "_kernels.align_batch", "_fit_kernels.foot_points",
                 "_fit_kernels.normal_equations"):
        assert result["after"][name] == result["ahead"][name], name
    assert result["missing"] == []


def test_the_background_signatures_take_line_arrays_compiled_result():
    """The background compiles the Newton loops for LINES without compiling line_arrays (the
    foreground does): LINES must be the type line_arrays returns, or align_batch would compile
    the loops again for the real type."""
    from numba import types

    from prebent_cad import _kernels, _warmup

    assert (_kernels, "line_arrays", (_warmup._F2,)) in _warmup.FOREGROUND
    assert all(name != "line_arrays" for _, name, _ in _warmup.background_signatures())
    _kernels.line_arrays.compile((types.float64[:, ::1],))
    assert _kernels.line_arrays.overloads[(types.float64[:, ::1],)].signature.return_type == _warmup.LINES


RUN = """
    import json, sys
    from prebent_cad import _warmup
    from prebent_cad.pipeline import run_study
    if sys.argv[1] == "failing":
        _warmup.background_command = lambda: [sys.executable, "-c", "raise SystemExit(3)"]
    elif sys.argv[1] == "none":
        def refuse():
            raise AssertionError("a warm run started the background process")
        _warmup.background_command = refuse
    missing = _warmup.missing_entry_points()
    calls = []
    compile_missing = _warmup.compile_missing
    def recorded(**options):
        calls.append(compile_missing(**options))
        return calls[-1]
    import prebent_cad.pipeline
    prebent_cad.pipeline.compile_missing = recorded
    result = run_study(sys.argv[2], sys.argv[3], cad=False, report=False, jobs=int(sys.argv[4]))
    print(json.dumps({"missing": missing, "compiled": calls, "files": result.summary["file_sha256"]}))
"""


def run_in(cache: Path, mode: str, study: Path, out: Path, jobs: int = 2) -> dict:
    """run_study in a fresh interpreter with this numba cache; mode "failing": its background
    process fails, "none": starting one fails the run, "normal". Returns the entry points
    missing at its start, what compile_missing returned, and summary.json's file hashes."""
    code = textwrap.dedent(RUN)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code, mode, str(study), str(out), str(jobs)], env=env, cwd=out.parent,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.slow
def test_cold_runs_with_a_failing_or_no_background_give_the_same_outputs_and_a_warm_run_starts_none(tmp_path):
    study = small_study(tmp_path / "study", extra="[select]\nleave_one_out = false")
    cache = tmp_path / "cache"
    cache.mkdir()
    cold = run_in(cache, "failing", study, tmp_path / "cold")
    assert set(cold["missing"]) == {"align_batch", "prepare", "foot_points", "normal_equations"}
    assert len(cold["compiled"]) == 1 and cold["compiled"][0]["background_status"] == 3.0
    warm = run_in(cache, "none", study, tmp_path / "warm")  # the failed background left it complete
    assert warm["missing"] == [] and warm["compiled"] == [{}]
    assert cold["files"] == warm["files"]
    # --jobs 1: everything compiled in the run's process, no background process
    serial_cache = tmp_path / "serial-cache"
    serial_cache.mkdir()
    serial = run_in(serial_cache, "none", study, tmp_path / "serial", jobs=1)
    assert serial["compiled"][0]["background_status"] == -1.0
    assert serial["files"] == warm["files"]
    # a run whose NUMBA_CACHE_DIR cannot be used (a file): numba falls back to another cache
    # folder, the background process gets the same, and the outputs are the same
    not_a_folder = tmp_path / "not-a-folder"
    not_a_folder.write_text("")
    fallback = run_in(not_a_folder, "normal", study, tmp_path / "fallback")
    assert fallback["files"] == warm["files"]
