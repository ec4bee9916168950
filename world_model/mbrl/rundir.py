"""The run directory of ``lagnet mbrl``: the names of its files, its lock (one process per run), and
the rules that keep every write, truncation and deletion inside it.

A run directory is untrusted input. Every name the run writes (``RUN_FILES``, the folders
``RUN_FOLDERS`` and the files in them) is checked with ``lstat`` before it is used: a symbolic
link, or anything but a regular file (a real folder), at one of them refuses the run, so no
write, truncation or deletion can reach a file outside the directory through a link. The lock
file is opened with ``O_NOFOLLOW``. Deletions go by the exact names the run writes
(:func:`episode_name`, :func:`checkpoint_names`), never by a whole folder.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import zipfile
from collections.abc import Iterator
from pathlib import Path

from world_model.model.checkpoint import CheckpointError

__all__ = ["RunDirectoryError", "RunInUseError", "lock_run", "check_not_in_use"]

STATE_NAME = "state.json"
#: The latest model and agent, copied from ``ckpt/`` after each commit.
MODEL_OUT, AGENT_OUT = "model.safetensors", "agent.safetensors"
#: Held (``flock``) by the process running in a directory.
LOCK_NAME = ".lock"
#: The outputs derived from the committed state (an older lagnet's ``agent.zip`` too, which is only deleted).
DERIVED_FILES = ("mbrl.csv", "timings.csv", "mbrl.png", MODEL_OUT, AGENT_OUT, "agent.zip")
#: Every top-level file a run writes.
RUN_FILES = (STATE_NAME, LOCK_NAME, *DERIVED_FILES)
#: The folders of a run: the real episodes and the checkpoints of the last committed iteration.
RUN_FOLDERS = ("data", "ckpt")
#: The files a run writes in its folders (and their temporary files of an interrupted write).
_WRITTEN = {
    "data": re.compile(r"real-\d{3,}-\d{2,}\.npz"),
    "ckpt": re.compile(r"(model|agent)-\d{3,}\.safetensors|replay-\d{3,}\.npz"),
}
#: Temporary files of an interrupted write of NAME: ``checkpoint.atomic_paths``'s ``.NAME.XXXXXXXX.tmpSUFFIX``
#: and ``Dataset.save``'s ``NAMEXXXXXXXX.tmp`` (``tempfile``'s 8 random characters).
_TEMPORARY = (re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp(\.\w+)?"),
              re.compile(r"(?P<name>.+\.npz)[a-z0-9_]{8}\.tmp"))


class RunDirectoryError(ValueError):
    """A run directory that cannot be used as asked: a missing, truncated, tampered or old-format
    file (``path`` names it), or a run that cannot be resumed with these options."""

    def __init__(self, message: str, *, path: os.PathLike | str | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else Path(path)


class RunInUseError(RunDirectoryError):
    """Another process is running in the directory (it holds ``out/.lock``)."""


# --------------------------------------------------------------------------- names


def episode_name(iteration: int, episode: int) -> str:
    """The file of real episode ``episode`` of iteration ``iteration`` (0-based), relative to the run."""
    return f"data/real-{iteration:03d}-{episode:02d}.npz"


def checkpoint_names(iteration: int) -> dict[str, str]:
    """The checkpoints of iteration ``iteration`` (0-based), by kind, relative to the run."""
    return {"model": f"ckpt/model-{iteration:03d}.safetensors", "agent": f"ckpt/agent-{iteration:03d}.safetensors",
            "replay_buffer": f"ckpt/replay-{iteration:03d}.npz"}


def state_error(path: Path, message: str) -> RunDirectoryError:
    return RunDirectoryError(f"{path} {message}; restore it, or start the run again with --overwrite (or another "
                             "--out)", path=path)


# --------------------------------------------------------------------------- what is in the directory


def _kind(path: Path) -> str | None:
    """``"file"``, ``"folder"``, ``"link"``, ``"other"``, or ``None`` if nothing is there (``lstat``: a link
    is not followed)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISLNK(mode):
        return "link"
    return "file" if stat.S_ISREG(mode) else "folder" if stat.S_ISDIR(mode) else "other"


def _not_own(path: Path, kind: str, expected: str) -> RunDirectoryError:
    what = "a symbolic link" if kind == "link" else f"not a regular {expected}"
    return RunDirectoryError(f"{path} is {what}; a run directory holds only the run's own files, so lagnet never "
                             "writes or deletes through it: remove it, or pass another --out", path=path)


def check_layout(out: Path) -> None:
    """Every name the run writes in ``out`` is absent, a regular file, or (``data``, ``ckpt``) a real folder
    whose entries of the run's names are regular files: no symbolic link anywhere on the run's paths.

    Raises:
        RunDirectoryError: naming the first offending path.
    """
    for name in RUN_FILES:
        kind = _kind(out / name)
        if kind not in (None, "file"):
            raise _not_own(out / name, kind, "file")
    for folder in RUN_FOLDERS:
        kind = _kind(out / folder)
        if kind is None:
            continue
        if kind != "folder":
            raise _not_own(out / folder, kind, "folder")
        for entry in os.scandir(out / folder):
            if _WRITTEN[folder].fullmatch(entry.name) and _kind(Path(entry.path)) != "file":
                raise _not_own(Path(entry.path), _kind(Path(entry.path)) or "other", "file")


def check_regular_file(path: Path) -> None:
    """``path`` (a file the state names) is a regular file, not a link (``FileNotFoundError`` if absent)."""
    kind = _kind(path)
    if kind is None:
        raise FileNotFoundError(f"{path} is missing")
    if kind != "file":
        raise _not_own(path, kind, "file")


def _is_run_entry(folder: str | None, name: str) -> bool:
    """Whether ``name`` (in ``folder``, or at the top level) is a name a run writes, or a temporary file of one."""
    names = _WRITTEN[folder].fullmatch if folder else (lambda n: n in RUN_FILES or n in RUN_FOLDERS)
    if names(name):
        return True
    return any((m := pattern.fullmatch(name)) is not None and bool(names(m["name"])) for pattern in _TEMPORARY)


def foreign_entries(out: Path) -> list[str]:
    """The entries of ``out`` that no mbrl run writes (``[]`` for a new, empty or mbrl directory)."""
    if _kind(out) is None:
        return []
    found = []
    for entry in sorted(os.scandir(out), key=lambda e: e.name):
        if not _is_run_entry(None, entry.name):
            found.append(entry.name)
        elif entry.name in RUN_FOLDERS and _kind(Path(entry.path)) == "folder":
            found += [f"{entry.name}/{e.name}" for e in sorted(os.scandir(entry.path), key=lambda e: e.name)
                      if not _is_run_entry(entry.name, e.name)]
    return found


def check_fresh(out: Path) -> None:
    """A new run may start in ``out``: it is new, empty, or holds only what an mbrl run writes
    (an interrupted first iteration's files): nothing of the user's is overwritten.

    Raises:
        RunDirectoryError: ``out`` holds other files (the first few are named).
    """
    check_layout(out)
    foreign = foreign_entries(out)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise RunDirectoryError(f"{out} holds files that are not an mbrl run's ({shown}); lagnet mbrl starts a run "
                                "only in a new or empty directory, or one of its own runs: pass another --out",
                                path=out)


def clear_run(out: Path, named: list[str]) -> None:
    """Delete the run in ``out`` for ``--overwrite``: the files its state names (``named``, relative
    paths), the derived outputs, then ``state.json`` last, so that an interrupted overwrite leaves a
    state that can be overwritten again. Nothing else is deleted; no folder is removed with its contents.

    The caller has checked :func:`check_layout` (no links) and holds the lock.
    """
    for rel in [*DERIVED_FILES, *named]:
        path = out / rel
        if _kind(path) == "file":
            path.unlink()
    for folder in RUN_FOLDERS:
        with contextlib.suppress(OSError):  # not empty (an interrupted iteration's files), or absent
            (out / folder).rmdir()
    if _kind(out / STATE_NAME) == "file":
        (out / STATE_NAME).unlink()


def drop_unnamed(out: Path, named: set[str]) -> None:
    """Delete the files of the run's names in ``data/`` and ``ckpt/`` that the committed state does not
    name (an interrupted iteration's); a folder that is a link is never entered."""
    for folder in RUN_FOLDERS:
        if _kind(out / folder) != "folder":
            continue
        for entry in os.scandir(out / folder):
            rel = f"{folder}/{entry.name}"
            if _WRITTEN[folder].fullmatch(entry.name) and rel not in named and _kind(Path(entry.path)) == "file":
                os.unlink(entry.path)


# --------------------------------------------------------------------------- the lock


def _open_lock(out: Path) -> int:
    """The lock file's descriptor, opened without following a link and without blocking on a FIFO."""
    path = out / LOCK_NAME
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) \
        | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as e:  # ELOOP: a symbolic link
        kind = _kind(path) or "other"
        raise _not_own(path, kind, "file") from e
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise _not_own(path, "other", "file")
    return fd


@contextlib.contextmanager
def lock_run(out: str | os.PathLike) -> Iterator[None]:
    """Hold ``out/.lock`` (``flock``, created with ``out`` if need be) for the block: one process per run.

    The run's names are checked (:func:`check_layout`) before the lock file is opened and again once it is
    held; the lock file is never opened through a link.

    Raises:
        RunInUseError: another process holds it (the lock is not waited for).
        RunDirectoryError: a link or a foreign kind of file at one of the run's names.
    """
    out = Path(out)
    if _kind(out) not in (None, "folder", "link"):  # a link named by the user as --out is their choice
        raise RunDirectoryError(f"{out} is not a directory", path=out)
    out.mkdir(parents=True, exist_ok=True)
    check_layout(out)
    try:
        import fcntl
    except ImportError:  # no flock on this platform (Windows): runs are not locked there
        yield
        return
    fd = _open_lock(out)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use(out, fd) from None
        check_layout(out)  # no other lagnet process can change it now
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)  # releases the lock


def _in_use(out: Path, fd: int) -> RunInUseError:
    holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
    who = f"process {holder}" if holder.isdigit() else "another process"
    return RunInUseError(f"{out} is in use: {who} is running lagnet mbrl there (it holds {out / LOCK_NAME}); "
                         "wait for it to finish, or pass another --out", path=out / LOCK_NAME)


def check_not_in_use(out: str | os.PathLike) -> None:
    """Raise :class:`RunInUseError` if a process is running in ``out`` (nothing is created), or
    :class:`RunDirectoryError` if its lock file is a link or not a regular file."""
    out = Path(out)
    kind = _kind(out / LOCK_NAME)
    if kind is None:
        return
    if kind != "file":
        raise _not_own(out / LOCK_NAME, kind, "file")
    with lock_run(out):
        pass


# --------------------------------------------------------------------------- reading run files


@contextlib.contextmanager
def reading(path: Path) -> Iterator[None]:
    """Any failure to read the run file ``path`` as a :class:`RunDirectoryError` naming it."""
    try:
        yield
    except RunDirectoryError:
        raise
    except (CheckpointError, OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile,
            RecursionError) as e:
        text = str(e) if str(path) in str(e) else f"{path}: {e}"
        raise RunDirectoryError(f"cannot continue the run: {text}; restore the file, or start the run again with "
                                "--overwrite (or another --out)", path=path) from e
