"""OUT, the output folder: checks, a lock, a temporary folder beside it, the move into place.

Rules (README, "Reading the results"):

- OUT is resolved first (symbolic links followed), so that every later step works on the real
  folder: its temporary folder is made beside the real OUT, on the same filesystem.
- OUT must not hold an input (OUT equal to the study folder, or a folder around it, is refused).
- One run at a time writes one OUT: a lock file ``.<OUT>.prebent-lock`` in OUT's parent is
  held with ``fcntl.flock`` for the whole run; a second run gets one line and exit 2.
- Temporary folders are ``.<OUT>.prebent-tmp-*`` holding a marker file; those left by killed
  runs are removed by the next run into the same OUT (under the lock, so none is in use).
- ``--force`` writes into an existing OUT and removes only files the previous run wrote:
  listed in its summary.json ``file_sha256`` with the same content now (a file edited or
  put there by somebody else is kept), then the folders that this leaves empty.
- Folders and files get the modes the umask gives (0777 / 0666 & ~umask), as ``mkdir`` and
  ``open`` would, not the private modes of ``tempfile``.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from .errors import StudyError

__all__ = ["OutputFolder", "resolve_out", "file_sha256_map", "umask", "apply_umask"]

LOCK_SUFFIX = ".prebent-lock"
TMP_INFIX = ".prebent-tmp-"
TMP_MARK = ".prebent-tmp"  #: marker file inside a temporary folder (removed before the move)
_MARK_TEXT = "prebent-cad temporary output folder\n"
#: Subfolders of OUT the pipeline writes; a symbolic link in their place is refused.
KNOWN_FOLDERS = ("centrelines", "intervals", "figures", "standard_rods", "standard_rods/aligned")


def umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def apply_umask(path: Path) -> None:
    """Give ``path`` and everything under it the modes the umask gives new files and folders."""
    mask = umask()
    for p in [path, *path.rglob("*")] if path.is_dir() else [path]:
        if p.is_symlink():
            continue
        os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~mask)


def resolve_out(out: str | Path) -> Path:
    """OUT as an absolute path with every symbolic link resolved; StudyError for a link loop."""
    try:
        return Path(os.path.realpath(Path(out).absolute(), strict=False))
    except (OSError, RuntimeError) as exc:
        raise StudyError(out, None, f"cannot resolve the output path: {exc}") from None


def file_sha256_map(folder: Path) -> dict[str, str]:
    """SHA-256 of every regular file under ``folder``, keyed by its POSIX path relative to it."""
    result = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink():
            result[p.relative_to(folder).as_posix()] = _sha256(p)
    return result


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


class OutputFolder:
    """The output folder of one run: checked and locked on creation, written through ``tmp``.

    Use::

        folder = OutputFolder(out, force=force, inputs=[study.path, ...])
        try:
            ...write into folder.tmp...
            folder.commit()
        finally:
            folder.close()      # removes tmp unless committed, releases the lock

    Raises StudyError (one line, exit 2) for an OUT that is not a folder, is not empty without
    ``force``, would hold an input, is being written by another run, or cannot be written.
    """

    def __init__(self, out: str | Path, *, force: bool, inputs: list[Path] = (), manifest: str = "summary.json"):
        self.given = Path(out).absolute()
        self.manifest = manifest  #: the JSON file whose ``file_sha256`` lists what a run wrote
        self.out = resolve_out(out)
        self.tmp: Path | None = None
        self._lock_fd: int | None = None
        self._lock_path = self.out.parent / f".{self.out.name}{LOCK_SUFFIX}"
        self._check(force, inputs)
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self._lock()
            self._clean_stale()
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}{TMP_INFIX}", dir=self.out.parent))
            apply_umask(self.tmp)
            (self.tmp / TMP_MARK).write_text(_MARK_TEXT, encoding="utf-8")
        except OSError as exc:
            self.close()
            raise StudyError(self.out.parent, None, f"cannot write the output folder here: {exc.strerror or exc}") from None

    # -- checks --------------------------------------------------------------------------

    def _check(self, force: bool, inputs: list[Path]) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise StudyError(self.given, None, "output path exists and is not a folder")
        for src in inputs:
            real = Path(os.path.realpath(src))
            if _inside(real, out):
                raise StudyError(self.given, None, f"the output folder would hold the input {src}; choose another folder")
        if out.is_dir() and any(out.iterdir()) and not force:
            raise StudyError(self.given, None, "output folder exists; use --force to write into it (files the tool did not write are kept)")
        for rel in KNOWN_FOLDERS:
            if (out / rel).is_symlink():
                raise StudyError(out / rel, None, "is a symbolic link; the tool writes only inside OUT")

    # -- lock and stale temporary folders ------------------------------------------------

    def _lock(self) -> None:
        while True:
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise StudyError(self.given, None, "another prebent run is writing this output folder "
                                 f"(it holds {self._lock_path.name}); wait for it to finish") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self._lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file that its holder removed while we opened it
                self._lock_fd = fd
                return
            os.close(fd)

    def _clean_stale(self) -> None:
        """Remove temporary folders of earlier runs into this OUT that were killed (we hold the lock)."""
        for p in self.out.parent.glob(f".{self.out.name}{TMP_INFIX}*"):
            mark = p / TMP_MARK
            try:
                ours = (p.is_dir() and not p.is_symlink() and p.stat().st_uid == os.getuid()
                        and mark.is_file() and not mark.is_symlink()
                        and mark.read_text(encoding="utf-8") == _MARK_TEXT)
            except (OSError, UnicodeDecodeError):
                ours = False
            if ours:
                shutil.rmtree(p, ignore_errors=True)

    # -- the move into place -------------------------------------------------------------

    def commit(self) -> None:
        """Move the finished run from ``tmp`` into OUT. A new OUT is one rename; an existing
        one (--force) gets the new files and loses only unchanged files of the previous run."""
        tmp = self.tmp
        (tmp / TMP_MARK).unlink()
        try:
            apply_umask(tmp)  # tempfile makes 0700 folders and 0600 files
            if not self.out.exists():
                os.replace(tmp, self.out)
            else:
                self._merge(tmp)
        except OSError as exc:
            raise StudyError(self.out, None, f"cannot write the output folder: {exc.strerror or exc}") from None
        self.tmp = None

    def _merge(self, tmp: Path) -> None:
        out = self.out
        previous = self._previous_files()
        new = {p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file()}
        for rel in sorted(new):
            target = out / rel
            for parent in reversed(target.relative_to(out).parents[:-1]):
                d = out / parent
                if d.is_symlink() or (d.exists() and not d.is_dir()):
                    raise StudyError(d, None, "is in the way of an output folder (a symbolic link or a file)")
                if not d.exists():
                    d.mkdir()
                    os.chmod(d, 0o777 & ~umask())
            try:
                os.replace(tmp / rel, target)
            except OSError as exc:
                if exc.errno != errno.EXDEV:
                    raise
                shutil.move(tmp / rel, target)  # OUT is a mount point of its own
        emptied: set[Path] = set()
        for rel, sha in previous.items():
            if rel in new or not isinstance(sha, str) or rel.startswith("/") or ".." in rel.split("/"):
                continue
            stale = out / rel
            try:
                if stale.is_symlink() or not stale.is_file() or out not in stale.resolve().parents:
                    continue
                if _sha256(stale) == sha:
                    stale.unlink()
                    emptied.update(p for p in stale.parents if _inside(p, out) and p != out)
            except OSError:
                continue
        for d in sorted(emptied, key=lambda p: len(p.parts), reverse=True):
            try:
                d.rmdir()  # only when empty
            except OSError:
                pass
        shutil.rmtree(tmp, ignore_errors=True)

    def _previous_files(self) -> dict[str, str]:
        """The previous run's ``file_sha256`` (its files and their content), or {}."""
        path = self.out / self.manifest
        if path.is_symlink() or not path.is_file():
            return {}
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return {}
        files = data.get("file_sha256") if isinstance(data, dict) else None
        return {k: v for k, v in files.items() if isinstance(k, str)} if isinstance(files, dict) else {}

    def close(self) -> None:
        """Remove the temporary folder unless committed; release and remove the lock."""
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
        if self._lock_fd is not None:
            try:
                os.unlink(self._lock_path)
            except OSError:
                pass
            os.close(self._lock_fd)
            self._lock_fd = None
