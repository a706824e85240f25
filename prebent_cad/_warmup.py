"""numba's kernels compiled ahead of a run, on two cores, when the cache does not hold them.

The kernels (:mod:`prebent_cad._kernels`, :mod:`prebent_cad._fit_kernels`) are compiled with
``cache=True``: the first run after an install (or after the sources change) compiles them
(seconds each), later processes load them from numba's cache. Left to themselves they compile
one after the other, on one core, when the run first calls them. :func:`compile_missing`
instead compiles them before the dissimilarity matrix, split in two *disjoint* sets of
compiled functions:

* a background process (:func:`background`) compiles the alignment's inner loops: the
  callees of :func:`~prebent_cad._kernels.align_batch` that :func:`background_signatures`
  lists, and everything they call;
* meanwhile this process compiles the rest: the curve preparation, the fit's kernels, the
  closed-form start and the target line's arrays (FOREGROUND; the two shares take about as
  long, some 5 s each on the 2-core development machine);
* then, once the background process has exited, ``align_batch`` itself, which loads the
  background's functions from the cache instead of compiling them.

Why disjoint, and why wait for the exit: numba's cache is a per-function index file and
numbered data files, each replaced atomically, but a writer saves the index before the data,
and two writers of one function can give two signatures the same data file. So no function
is ever compiled by both processes, and this process reads what the background wrote only
after it has exited (``tests/test_warmup.py`` checks that the two sets share no compiled
function, and that ``align_batch`` then finds the background's functions in the cache).

A warm run (every entry point's signature in the cache index) pays one small file read per
entry point and starts no process. If the background process fails or runs past
BACKGROUND_TIMEOUT_S, it is ended and this process compiles what is missing itself, as
without this module: slower, never wrong. With ``background=False`` (the run's ``jobs=1``, or
a one-core machine) everything is compiled here.

The signatures are those the run calls with (C-contiguous float64 arrays, int64 offsets,
Python ints and floats): :func:`prebent_cad.registration.prepare_curve` and
:func:`~prebent_cad.registration.align_prepared`, :func:`prebent_cad.bspline.project_to_curve`
and the fit's normal equations. A call with other types compiles its own version, as before.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numba
from numba import types

from . import _fit_kernels, _kernels

#: Seconds this process waits for the background compile (a few seconds on 2 cores) before it
#: ends it and compiles the rest itself.
BACKGROUND_TIMEOUT_S = 300.0

_F1 = types.float64[::1]  # C-contiguous float64 (K,)
_F2 = types.float64[:, ::1]  # C-contiguous float64 (K, 3)
_I1 = types.int64[::1]
_B1 = types.boolean[::1]
_F, _I = types.float64, types.int64

#: The type of _kernels._scratch()'s result, the Newton loops' scratch arrays.
WORK = types.Tuple((_F1, _F1, _F2, _F1, _F1))
#: The type of _kernels.line_arrays()'s result (a target line's arrays), which the Newton loops
#: take: written out, so that the background process need not compile line_arrays to learn it
#: (tests/test_warmup.py checks it against line_arrays' compiled signature).
LINES = types.Tuple((_F2, _F2, _F2, _F2, _F1, _F2, _F, _F2, _F2, types.int64[:, ::1], _F2))
#: The signature of align_batch as registration.align_prepared calls it.
ALIGN_BATCH = (_F2, _I, _F2, _I1, _F2, _I1)
#: Compiled here while the background process compiles its share: (module, function, signature).
FOREGROUND = (
    (_kernels, "prepare", (_F2, _F, _F, _F)),
    (_fit_kernels, "foot_points", (_F1, _F2, _I, _F2, _F1, _B1, _F, _F, _I, _F)),
    (_fit_kernels, "normal_equations", (_F1, _I, _I, _F1, _F2, _F2)),
    (_kernels, "_kabsch", (_F2, _F2, _F2)),
    (_kernels, "line_arrays", (_F2,)),
)
#: What a warm run must find in the cache: every entry point the run calls (_kabsch and
#: line_arrays are align_batch's callees, compiled into it).
ENTRY_POINTS = ((_kernels, "align_batch", ALIGN_BATCH),) + FOREGROUND[:3]


def background_signatures() -> list[tuple[object, str, tuple]]:
    """The background set, (module, function, signature) in compile order: the callees of
    align_batch that are not in FOREGROUND (``lines`` is line_arrays' result, LINES)."""
    return [
        (_kernels, "_fine_newton", (_F2, _F2, _I1, LINES, _I, _F2, _F1, WORK)),
        (_kernels, "_target_score", (_F2, _F2, _I1, LINES, _I, WORK, _F)),
        (_kernels, "_coarse_newton", (_F2, _F2, _I1, LINES, WORK)),
    ]


def is_cached(dispatcher, signature: tuple) -> bool:
    """Whether numba's cache index holds this function compiled for this signature (and this
    machine, numba and source); reads the function's index file only."""
    cache = dispatcher._cache
    key = cache._index_key(signature, dispatcher.targetctx.codegen())
    return key in cache._cache_file._load_index()


def missing_entry_points() -> list[str]:
    """Names of the run's entry points not in numba's cache; empty where the cache cannot be
    read this way (caching off, numba's internals changed): then nothing is compiled ahead."""
    try:
        return [name for module, name, sig in ENTRY_POINTS if not is_cached(getattr(module, name), sig)]
    except (AttributeError, OSError, EOFError, ValueError, TypeError, pickle.UnpicklingError):
        return []


def background_command() -> list[str]:
    """The background process: this interpreter, importing this module of this package's
    folder without running the package's ``__init__`` (its imports, scipy's among them, would
    cost the background process most of a second; this module needs numba only)."""
    package = str(Path(__file__).resolve().parent)
    code = ("import sys, types; package = types.ModuleType('prebent_cad'); "
            f"package.__path__ = [{package!r}]; sys.modules['prebent_cad'] = package; "
            "from prebent_cad._warmup import background; background()")
    return [sys.executable, "-c", code]


def background() -> None:
    """The background process's work: compile the functions of :func:`background_signatures`,
    which writes them to numba's cache."""
    for module, name, sig in background_signatures():
        getattr(module, name).compile(sig)


def _compile(module, name: str, signature: tuple) -> None:
    """Compile one function for one signature (loaded instead when the cache holds it). A
    signature the function no longer accepts (its arguments changed) is skipped: the run's own
    call then compiles what it needs, as without this module (tests/test_warmup.py fails on it)."""
    try:
        getattr(module, name).compile(signature)
    except numba.core.errors.NumbaError:
        pass


def _finish(process: subprocess.Popen | None) -> int:
    """Wait for the background process (at most BACKGROUND_TIMEOUT_S, then end it): its exit
    status, -1 when there was none. After this, nothing writes the background's functions."""
    if process is None:
        return -1
    try:
        return process.wait(timeout=BACKGROUND_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def background_for(jobs: int | None) -> bool:
    """Whether a command run with ``--jobs`` = jobs compiles on two cores: not when it was asked
    for one (``jobs`` 1) or the machine has one."""
    return jobs != 1 and (os.cpu_count() or 1) > 1


#: The progress bar's label while the kernels compile: the bar would otherwise stand still.
COMPILE_STAGE = "compiling kernels (first run only)"


def compile_missing(*, background: bool = True, progress=None) -> dict[str, float]:
    """Compile the run's kernels missing from numba's cache, on two cores (see the module
    docstring; ``background=False``: all in this process, on one). Returns {} when nothing
    was missing, else the seconds spent here
    (``"compile_s"``) and the background process's exit status (``"background_status"``:
    0 done, -1 none started, anything else failed or ended; then align_batch's compile here
    compiled the background's share too). ``progress`` (the pipeline's Progress hooks) shows
    a COMPILE_STAGE bar, one step per function compiled here."""
    missing = missing_entry_points()
    if not missing:
        return {}
    start = time.perf_counter()
    env = dict(os.environ)
    if numba.config.CACHE_DIR:
        env["NUMBA_CACHE_DIR"] = numba.config.CACHE_DIR  # the cache this process uses
    process = None
    if background and "align_batch" in missing:
        try:
            process = subprocess.Popen(background_command(), env=env, stdin=subprocess.DEVNULL,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError:
            process = None
    if progress is not None:
        progress.start(COMPILE_STAGE, len(FOREGROUND) + 1)
    try:
        for module, name, sig in FOREGROUND:
            _compile(module, name, sig)
            if progress is not None:
                progress.advance(1)
    finally:
        status = _finish(process)
    _compile(_kernels, "align_batch", ALIGN_BATCH)
    if progress is not None:
        progress.advance(1)
        progress.end()
    return {"compile_s": time.perf_counter() - start, "background_status": float(status)}
