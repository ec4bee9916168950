"""The run directory of ``lagnet mbrl``: its lock (one process per run) and its committed ``state.json``
(format, version, the files it names), read and checked as untrusted input."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

from world_model.checkpoint import CheckpointError
from world_model.mbrl.config import MBRLConfig

__all__ = ["RunDirectoryError", "RunInUseError", "lock_run", "check_not_in_use", "read_state", "check_resumable"]

STATE_FORMAT = "lagnet-mbrl"
#: 2: agent and replay buffer as safetensors and .npz; 1 (refused): an SB3 zip and a pickle.
STATE_VERSION = 2
#: The latest model and agent, copied from ``ckpt/`` after each commit.
MODEL_OUT, AGENT_OUT = "model.safetensors", "agent.safetensors"
#: Held (``flock``) by the process running in a directory.
LOCK_NAME = ".lock"
#: Files of an iteration, by kind: where they live and how they end.
_FILE_KINDS = {"model": ("ckpt", ".safetensors"), "agent": ("ckpt", ".safetensors"),
               "replay_buffer": ("ckpt", ".npz"), "data": ("data", ".npz")}


class RunDirectoryError(ValueError):
    """A run directory that cannot be used as asked: a missing, truncated, tampered or old-format
    file (``path`` names it), or a run that cannot be resumed with these options."""

    def __init__(self, message: str, *, path: os.PathLike | str | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else Path(path)


class RunInUseError(RunDirectoryError):
    """Another process is running in the directory (it holds ``out/.lock``)."""


@contextlib.contextmanager
def lock_run(out: str | os.PathLike) -> Iterator[None]:
    """Hold ``out/.lock`` (``flock``, created with ``out`` if need be) for the block: one process per run.

    Raises:
        RunInUseError: another process holds it (the lock is not waited for).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no flock on this platform (Windows): runs are not locked there
        yield
        return
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use(out, fd) from None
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
    """Raise :class:`RunInUseError` if a process is running in ``out`` (nothing is created)."""
    if (Path(out) / LOCK_NAME).is_file():
        with lock_run(out):
            pass


def state_error(path: Path, message: str) -> RunDirectoryError:
    return RunDirectoryError(f"{path} {message}; restore it, or start the run again with --overwrite (or another "
                             "--out)", path=path)


_OLD_FORMAT = (
    "is the state of a run of an older lagnet (state version 1), which kept the agent as an SB3 zip and the replay "
    "buffer as a pickle. lagnet no longer loads either from a run directory: a planted file of that kind runs "
    "code when it is loaded (docs/security.md). Start the run again with --overwrite (or another --out)"
)


def _check_files(path: Path, files: Any, *, actor: str) -> None:
    """``files`` names the iteration's files, each a relative path of its kind inside the run directory
    (an agent's only if the ``actor`` is one)."""
    if not isinstance(files, dict) or not isinstance(files.get("data"), list):
        raise state_error(path, f"has no valid 'files' entry: {files!r}")
    names = [(k, v) for k, v in files.items() if k != "data"] + [("data", v) for v in files["data"]]
    for kind in ("model", "agent") if actor == "agent" else ("model",):
        if kind not in files:
            raise state_error(path, f"names no {kind} file")
    for kind, name in names:
        if kind not in _FILE_KINDS or not isinstance(name, str):
            raise state_error(path, f"has an unknown file entry {kind}: {name!r}")
        if name.endswith((".zip", ".pkl")):
            raise RunDirectoryError(f"{path} names {name}, an SB3 zip or a pickle; lagnet never loads those from a "
                                    "run directory, because a planted one runs code when it is loaded "
                                    "(docs/security.md). Start the run again with --overwrite (or another --out)",
                                    path=path)
        folder, suffix = _FILE_KINDS[kind]
        parts = PurePosixPath(name).parts
        if len(parts) != 2 or parts[0] != folder or not name.endswith(suffix) or ".." in parts:
            raise state_error(path, f"names {kind} file {name!r}, not a {folder}/*{suffix} file of the run")


def _check_state(path: Path, state: Any) -> None:
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise RunDirectoryError(f"{path} is not the state of a lagnet mbrl run", path=path)
    version = state.get("version")
    if version == 1:
        raise RunDirectoryError(f"{path} {_OLD_FORMAT}", path=path)
    if isinstance(version, int) and not isinstance(version, bool) and version > STATE_VERSION:
        raise RunDirectoryError(f"{path} has state version {version}; this lagnet reads version {STATE_VERSION}: "
                                "upgrade lagnet to continue this run", path=path)
    if version != STATE_VERSION:
        raise state_error(path, f"has an unknown state version {version!r} (this lagnet writes {STATE_VERSION})")
    iteration = state.get("iteration")
    if not isinstance(iteration, int) or isinstance(iteration, bool) or iteration < 1:
        raise state_error(path, f"has no valid iteration count: {iteration!r}")
    for key in ("history", "timings"):
        rows = state.get(key)
        if not isinstance(rows, list) or len(rows) != iteration or not all(isinstance(r, dict) and r for r in rows):
            raise state_error(path, f"has no valid {key!r}: {iteration} rows expected")
    if not isinstance(state.get("config"), dict):
        raise state_error(path, "has no valid 'config' object")
    _check_files(path, state.get("files"), actor=state["config"].get("actor", "agent"))


def read_state(out: str | os.PathLike) -> dict[str, Any]:
    """The committed ``state.json`` of a run directory (its config, iteration, history and files), validated.

    Raises:
        FileNotFoundError: no ``state.json`` in ``out``.
        RunDirectoryError: unreadable, truncated, of another format or version, or naming files
            that are not the run's (an old run's SB3 zip or pickle, a path outside ``out``).
    """
    path = Path(out) / "state.json"
    if not path.is_file():
        raise FileNotFoundError(f"no mbrl run in {out} (no state.json)")
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:  # a truncated file is a JSONDecodeError, a ValueError
        raise state_error(path, f"cannot be read (truncated or corrupt?): {e}") from e
    _check_state(path, state)
    return state


def check_resumable(out: str | os.PathLike, config: MBRLConfig) -> dict[str, Any]:
    """The run in ``out`` can continue with ``config`` (only ``iterations`` may change); its state.

    Raises:
        FileNotFoundError: no committed iteration in ``out``.
        RunDirectoryError: an unusable state, another config, or already ``config.iterations`` iterations done.
    """
    path = Path(out) / "state.json"
    if not path.is_file():
        raise FileNotFoundError(f"no mbrl run to resume in {out} (no state.json); drop --resume to start one")
    state = read_state(out)
    try:
        saved = MBRLConfig(**state["config"])
    except (TypeError, ValueError) as e:
        raise state_error(path, f"has an invalid config: {e}") from e
    if dataclasses.replace(saved, iterations=config.iterations) != config:
        diff = [f"{k} {v!r} vs {getattr(config, k)!r}" for k, v in state["config"].items()
                if k != "iterations" and getattr(config, k) != v]
        raise RunDirectoryError(f"the run in {out} was started with other options ({'; '.join(diff)}); "
                                "only iterations may change on resume", path=path)
    if state["iteration"] >= config.iterations:
        raise RunDirectoryError(f"the run in {out} already has {state['iteration']} iterations; "
                                f"pass more than {state['iteration']} iterations to continue it", path=path)
    return state


@contextlib.contextmanager
def reading(path: Path) -> Iterator[None]:
    """Any failure to read the run file ``path`` as a :class:`RunDirectoryError` naming it."""
    try:
        yield
    except RunDirectoryError:
        raise
    except (CheckpointError, OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
        text = str(e) if str(path) in str(e) else f"{path}: {e}"
        raise RunDirectoryError(f"cannot continue the run: {text}; restore the file, or start the run again with "
                                "--overwrite (or another --out)", path=path) from e

