"""The `prebent` command line: parsing, progress, exit codes. No geometry here.

Exit status: 0 success; 1 a CAD check failed (everything else was written); 2 bad input
(or an output folder that cannot be written); 3 a stage after the dissimilarity matrix failed
(the results computed before it are in OUT, summary.json's failed_stage says which and why);
130 interrupted (Ctrl-C), 143 terminated (SIGTERM): nothing is written to OUT.
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn

from . import __version__, resources
from .errors import StageFailed, StudyError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Standardized pre-bent spinal rods from the centre lines of rods used in surgery.\n\n"
         "Example: prebent run                  (the bundled demo study)\n\n"
         "Example: prebent run my-study/ -o out/ --tolerance 5",
)
# soft_wrap: a line is never broken at the console's width (80 columns when the output is not
# a terminal): scripts read the ``results:`` line and the error line whole.
err = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)
_state = {"quiet": False}


def _print_warnings(warnings) -> None:
    """One ``warning:`` line on stderr per message, printed as it is (``rods[id=P01-L]`` is not
    rich markup)."""
    for w in warnings:
        err.print(f"[yellow]warning[/]: {escape(w)}", highlight=False)

# The demo study and the study template ship inside the package (prebent_cad.resources).
DEMO_CSV_STUDY = resources.DEMO_CSV_STUDY  # test data, in a source checkout only


class _RichProgress:
    """Adapter from the pipeline's Progress hooks to rich progress bars on stderr."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar: RichProgress | None = None
        self.task = None

    def start(self, stage: str, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        _active.append(self)
        self.bar = RichProgress(TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), console=err, transient=False)
        self.bar.start()
        self.task = self.bar.add_task(stage, total=total)

    def advance(self, count: int = 1) -> None:
        if self.bar is not None:
            self.bar.advance(self.task, count)

    def end(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
        if self in _active:
            _active.remove(self)


_active: list[_RichProgress] = []  # bars to stop before an error line is printed


def _stop_bars() -> None:
    """Stop and erase the running bar, so that the error line printed next is seen."""
    for progress in list(_active):
        if progress.bar is not None:
            progress.bar.live.transient = True
        progress.end()


def _cap_jobs(jobs: int) -> int:
    """--jobs: -1 (all cores) or 1..the cores this process may use; more are capped, with a note."""
    if jobs == -1:
        return jobs
    if jobs < 1:
        raise StudyError(None, "--jobs", f"must be -1 (all cores) or a positive number of workers, got {jobs}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if jobs > cores:
        err.print(f"note: --jobs {jobs} capped at the {cores} cores available", markup=False)
        return cores
    return jobs


@app.callback()
def _global(
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print only errors and the final result line."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Add the traceback to an error (read by main())."),
    version: bool = typer.Option(False, "--version", help="Print the version and exit."),
) -> None:
    if version:
        out.print(f"prebent-cad {__version__}")
        raise typer.Exit(0)
    _state["quiet"] = quiet


@app.command()
def run(
    study: Optional[Path] = typer.Argument(None, help="Study folder or its study.toml (default: the bundled demo study)."),
    output: Path = typer.Option(Path("prebent-out"), "--output", "-o", help="Output folder."),
    tolerance: Optional[float] = typer.Option(None, "--tolerance", help="Override study.tolerance_mm (mm)."),
    force: bool = typer.Option(False, "--force", help="Write into an existing output folder."),
    jobs: int = typer.Option(-1, "--jobs", "-j", help="Parallel workers (default -1: all cores)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", envvar="PREBENT_SCHEDULER",
                                            help="Dask scheduler address (tcp://host:8786): the dissimilarity "
                                                 "matrix runs on that cluster (needs the 'dask' extra)."),
    method: Optional[str] = typer.Option(None, "--method", help="linkage or cover: override select.method."),
    no_loo: bool = typer.Option(False, "--no-leave-one-out", help="Skip the leave-one-out coverage (select.leave_one_out = false)."),
) -> None:
    """Run the method on a study: centre lines, dissimilarity, clusters, standard rods, CAD, report.

    Example: prebent run fixtures/demo -o demo-out --force
    """
    from .pipeline import run_study

    progress = _RichProgress(enabled=not _state["quiet"])
    jobs = _cap_jobs(jobs)
    result = run_study(study or resources.demo_study(), output, force=force, tolerance_mm=tolerance,
                       jobs=jobs, progress=progress, scheduler=scheduler, method=method,
                       leave_one_out=False if no_loo else None)
    s = result.summary
    _print_warnings(result.warnings)
    rods = len(s["rods"])
    k = len(s["clusters"])
    n_std = len(s["standard_rods"])
    if not _state["quiet"]:
        timing = ", ".join(f"{name} {secs:.1f} s" for name, secs in result.timings_s.items())
        memory = result.peak_memory_mb
        if memory:
            timing += f"; peak memory {memory['main']:.0f} MB"
            if memory["workers"] > 0:  # 0: the run used no worker processes
                timing += f" (largest worker {memory['workers']:.0f} MB)"
        err.print(f"timings: {timing}")
        verdict = "all checks passed" if result.checks_passed else "[red]CHECKS FAILED[/] (see summary.json)"
        sel = s["selection"]
        out.print(f"{rods} rods -> {k} clusters at {s['parameters']['tolerance_mm']:g} mm -> "
                  f"{n_std} standard rods; {verdict}")
        out.print(f"selection: {sel['method']}; linkage {sel['linkage_standard_rods']}, cover "
                  f"{sel['cover_standard_rods']} standard rods (lower bound {sel['lower_bound']}); "
                  f"{len(sel['uncovered'])} rod(s) uncovered")
        postop = [rid for rid, r in s["rods"].items() if isinstance(r.get("extraction"), dict)]
        if postop:
            out.print(f"post-operative CT: {len(postop)} rod(s) separated from screws, tulip heads and cross-links "
                      "(summary.json rods[].extraction, figures in extraction/)", markup=False)
    out.print(f"results: {result.out}")
    raise typer.Exit(result.exit_code)


@app.command()
def init(
    folder: Path = typer.Argument(..., help="Folder for the new study (created if missing)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing study.toml."),
) -> None:
    """Write a commented study.toml template into FOLDER.

    Example: prebent init my-study
    """
    target = folder / "study.toml"
    if target.exists() and not force:
        raise StudyError(target, None, "already exists; use --force to overwrite it")
    for path, is_folder in ((folder, True), (folder / "rods", True), (target, False)):
        if path.exists() and path.is_dir() != is_folder:
            raise StudyError(path, None, "exists and is not a folder" if is_folder else "is a folder")
    template = resources.study_template().read_text(encoding="utf-8")  # before creating anything
    try:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "rods").mkdir(exist_ok=True)
        target.write_text(template, encoding="utf-8")
    except OSError as exc:  # a file in place of a parent folder, a read-only disk
        raise StudyError(folder, None, f"cannot write the study here: {exc.strerror or exc}") from None
    out.print(f"wrote {target}; put the rods' centre lines (CSV x,y,z), meshes or CT volumes under {folder / 'rods'}")


@app.command()
def check(
    path: Path = typer.Argument(..., help="A standard rod's .step or .json file, a die curve (dies/S1-die.step, "
                                          "standard_rods/S1-die.json) or a die half (dies/S1-upper.step)."),
    as_json: bool = typer.Option(False, "--json", help="Print the checks as JSON."),
    diameter: Optional[float] = typer.Option(None, "--diameter", help="Rod diameter mm (default: a .json's rod_diameter_mm, a .step's from the area of its two end caps)."),
    min_bend_radius: Optional[float] = typer.Option(None, "--min-bend-radius", help="Fail below this bend radius (mm)."),
) -> None:
    """Check a standard rod's solid, a die curve or a die pair.

    A rod: validity, self-intersection, thickness, mesh overlap.
    A die curve: release, fit, curvature, draft.
    A die pair (both halves): validity, groove volume, overlap, rod clearance, undercut, wall.

    Exit 0 when every check passes, 1 when one fails, 2 on bad input.
    Example: prebent check prebent-out/standard_rods/S1.step --json
    """
    from .cad import check_command

    raise typer.Exit(check_command(path, as_json, diameter_mm=diameter, min_bend_radius_mm=min_bend_radius))


@app.command()
def report(
    output: Path = typer.Argument(Path("prebent-out"), help="An existing output folder of `prebent run`."),
) -> None:
    """Rebuild report.html from an existing output folder, without recomputing.

    Example: prebent report prebent-out
    """
    from .report import rebuild_report

    path = rebuild_report(output)
    out.print(f"report: {path}")


@app.command()
def match(
    new_study: Path = typer.Argument(..., help="Study folder (or study.toml) of the new patients' rods."),
    against: Path = typer.Option(..., "--against", help="Output folder of a finished `prebent run`."),
    output: Path = typer.Option(Path("prebent-match"), "--output", "-o", help="Output folder."),
    tolerance: Optional[float] = typer.Option(None, "--tolerance", help="Tolerance mm (default: the run's)."),
    force: bool = typer.Option(False, "--force", help="Write into an existing output folder."),
    jobs: int = typer.Option(-1, "--jobs", "-j", help="Parallel workers for centre-line extraction."),
) -> None:
    """Pick the nearest standard rod of a finished run for each rod of a new study.

    Exit 0 when every rod is within the tolerance, 1 when some are not, 2 on bad input.
    Example: prebent match new-patients/ --against prebent-out -o match-out
    """
    from .match import run_match

    result = run_match(new_study, against, output, tolerance_mm=tolerance, force=force, jobs=jobs,
                       progress=_RichProgress(enabled=not _state["quiet"]))
    _print_warnings(result.warnings + tuple(w for m in result.matches for w in m.warnings))
    if not _state["quiet"]:
        for m, ok in zip(result.matches, result.within):
            out.print(f"{m.rod_id}: {m.standard_rod} at {m.d_rms_mm[m.standard_rod]:.2f} mm "
                      f"({'within' if ok else 'BEYOND'} {result.tolerance_mm:g} mm)", markup=False)
    out.print(f"{sum(result.within)} of {len(result.matches)} rods within the tolerance; results: {result.out}")
    raise typer.Exit(result.exit_code)


_GLOBAL_FLAGS = ("--quiet", "-q", "--verbose", "-v")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the temporary folder and the workers are cleaned up."""


def _terminate(signum, frame) -> None:
    _state["terminated"] = True  # a library may re-raise the interrupt as another type
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Entry point: one clear line and exit 2 for bad input; --verbose adds the traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv in (["--version"], ["-V"]):
        out.print(f"prebent-cad {__version__}", markup=False, highlight=False)
        return 0
    import threading

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return _main(argv)
    finally:
        if main_thread and previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str]) -> int:
    # The global flags may stand anywhere on the line: move them before the subcommand.
    flags = [a for a in argv if a in _GLOBAL_FLAGS]
    argv = flags + [a for a in argv if a not in _GLOBAL_FLAGS]
    verbose = "--verbose" in argv or "-v" in argv
    try:
        code = app(args=argv, standalone_mode=False)
        if code == 130:  # typer turns Ctrl-C (and our SIGTERM) into a returned 130
            return _interrupted()
        return int(code or 0)
    except (StudyError, StageFailed) as exc:
        _stop_bars()
        if verbose:
            traceback.print_exc()
        err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        return 2 if isinstance(exc, StudyError) else 3
    except typer.Exit as exc:
        return exc.exit_code
    except (typer.Abort, KeyboardInterrupt):
        return _interrupted()
    except typer.TyperException as exc:  # usage errors: print typer's own message
        show = getattr(exc, "show", None)
        if show:
            show()
        else:
            err.print(f"error: {exc}", markup=False)
        return int(getattr(exc, "exit_code", 2) or 2)
    except Exception as exc:
        interrupt = exc.__context__
        if not isinstance(interrupt, KeyboardInterrupt):
            raise
        return _interrupted()  # Ctrl-C or SIGTERM while a library was starting its workers


def _interrupted() -> int:
    """Ctrl-C (exit 130) or SIGTERM (exit 143): the bar stopped, one line."""
    _stop_bars()
    terminated = _state.pop("terminated", False)
    err.print("terminated (SIGTERM)" if terminated else "aborted", markup=False)
    return 143 if terminated else 130


if __name__ == "__main__":
    sys.exit(main())
