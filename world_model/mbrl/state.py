"""The committed ``state.json`` of a run: what it holds, how it is written, and how it is read back
as untrusted input (format, version, counts, and the files it names, all checked against each other)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from world_model.mbrl.config import ON_POLICY, STAGES, MBRLConfig, stage_seed
from world_model.mbrl.rundir import (
    STATE_NAME,
    RunDirectoryError,
    check_regular_file,
    checkpoint_names,
    episode_name,
    state_error,
)
from world_model.model import checkpoint

__all__ = ["read_state", "check_resumable"]

STATE_FORMAT = "lagnet-mbrl"
#: 2: agent and replay buffer as safetensors and .npz; 1 (refused): an SB3 zip and a pickle.
STATE_VERSION = 2
#: The numbers of every history row (the loop writes them; the curve plots them).
_NUMBERS = ("iteration", "real_steps", "episodes", "collect_return", "collect_return_std", "eval_return",
            "eval_return_std", "dream_steps", "sequences")
#: The largest state.json read (a run of thousands of iterations is a few MB).
MAX_STATE_BYTES = 64 * 2**20

_OLD_FORMAT = (
    "is the state of a run of an older lagnet (state version 1), which kept the agent as an SB3 zip and the replay "
    "buffer as a pickle. lagnet no longer loads either from a run directory: a planted file of that kind runs "
    "code when it is loaded (docs/security.md). Start the run again with --overwrite (or another --out)"
)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def write_state(out: Path, config: MBRLConfig, k: int, *, files: dict[str, Any], history: list[dict[str, Any]],
                timings: list[dict[str, Any]]) -> dict[str, Any]:
    """Commit iteration ``k`` (0-based): write ``state.json`` atomically; the state written."""
    state = {"format": STATE_FORMAT, "version": STATE_VERSION, "config": config.to_dict(), "iteration": k + 1,
             "real_steps": history[-1]["real_steps"], "seeds": {s: stage_seed(config.seed, k, s) for s in STAGES},
             "files": files, "history": history, "timings": timings}
    with checkpoint.atomic_paths(out / STATE_NAME) as (tmp,):
        tmp.write_text(json.dumps(state, indent=1))
    return state


# --------------------------------------------------------------------------- checks


def _check_version(path: Path, version: Any) -> None:
    if _is_int(version) and version == 1:
        raise RunDirectoryError(f"{path} {_OLD_FORMAT}", path=path)
    if _is_int(version) and version > STATE_VERSION:
        raise RunDirectoryError(f"{path} has state version {version}; this lagnet reads version {STATE_VERSION}: "
                                "upgrade lagnet to continue this run", path=path)
    if not _is_int(version) or version != STATE_VERSION:
        raise state_error(path, f"has an unknown state version {version!r} (this lagnet writes {STATE_VERSION})")


def _check_rows(path: Path, state: dict[str, Any], iteration: int) -> None:
    """``history`` and ``timings``: one row per iteration, each of the same keys and scalar values;
    the history's counts (iteration, episodes, real steps) rise as the loop writes them."""
    for key in ("history", "timings"):
        rows = state.get(key)
        if not isinstance(rows, list) or len(rows) != iteration or not all(isinstance(r, dict) and r for r in rows):
            raise state_error(path, f"has no valid {key!r}: {iteration} rows expected")
        if any(r.keys() != rows[0].keys() for r in rows) or not all(
                v is None or isinstance(v, (str, int, float)) for r in rows for v in r.values()):
            raise state_error(path, f"has {key!r} rows of other keys or non-scalar values")
    history = state["history"]
    for key in _NUMBERS:
        if not all(isinstance(r.get(key), (int, float)) and not isinstance(r.get(key), bool) for r in history):
            raise state_error(path, f"has history rows whose {key!r} is not a number")
    before = {"episodes": 0, "real_steps": 0}
    for i, row in enumerate(history):
        if row.get("iteration") != i + 1 or isinstance(row.get("iteration"), bool):
            raise state_error(path, f"has history row {i} of iteration {row.get('iteration')!r}, not {i + 1}")
        for key in ("episodes", "real_steps"):
            value = row.get(key)
            if not _is_int(value) or value <= before[key]:
                raise state_error(path, f"has history row {i} with {key} {value!r}: an integer above "
                                        f"{before[key]} expected (each iteration collects)")
        before = row
    if state.get("real_steps") != history[-1]["real_steps"] or not _is_int(state.get("real_steps")):
        raise state_error(path, f"counts {state.get('real_steps')!r} real steps, its history "
                                f"{history[-1]['real_steps']!r}")


def expected_files(history: list[dict[str, Any]], *, actor: str, replay_buffer: bool) -> dict[str, Any]:
    """The files of the run whose ``history`` this is: the episodes each iteration collected, then the last
    iteration's checkpoints (the agent's with an agent, its replay buffer if it has one)."""
    data: list[str] = []
    before = 0
    for k, row in enumerate(history):
        data += [episode_name(k, e) for e in range(row["episodes"] - before)]
        before = row["episodes"]
    names = checkpoint_names(len(history) - 1)
    files: dict[str, Any] = {"data": data, "model": names["model"]}
    if actor == "agent":
        files["agent"] = names["agent"]
        if replay_buffer:
            files["replay_buffer"] = names["replay_buffer"]
    return files


def _check_files(path: Path, state: dict[str, Any]) -> None:
    """``files`` names exactly the files the run wrote, as its history counts them."""
    files = state.get("files")
    if not isinstance(files, dict) or not isinstance(files.get("data"), list):
        raise state_error(path, f"has no valid 'files' entry: {str(files)[:200]!r}")
    for name in [v for k, v in files.items() if k != "data"]:
        if isinstance(name, str) and name.endswith((".zip", ".pkl")):
            raise RunDirectoryError(f"{path} names {name}, an SB3 zip or a pickle; lagnet never loads those from a "
                                    "run directory, because a planted one runs code when it is loaded "
                                    "(docs/security.md). Start the run again with --overwrite (or another --out)",
                                    path=path)
    actor = state["config"].get("actor", "agent")
    expected = expected_files(state["history"], actor=actor,
                              replay_buffer=state["config"].get("algo") not in ON_POLICY)
    for kind in expected:
        if kind != "data" and files.get(kind) != expected[kind]:
            raise state_error(path, f"names {kind} file {files.get(kind)!r}; the run's is {expected[kind]!r}")
    unknown = sorted(set(files) - set(expected))
    if unknown:
        raise state_error(path, f"has unknown file entries {unknown}")
    if files["data"] != expected["data"]:
        bad = next((n for n in files["data"] if n not in expected["data"]), None)
        detail = f"names episode {bad!r}, not one of the run's" if bad is not None else "lists its episodes otherwise"
        raise state_error(path, f"{detail}: its history counts {len(expected['data'])} episodes "
                                f"({expected['data'][0]} ... {expected['data'][-1]}), files.data holds "
                                f"{len(files['data'])}")


def check_state(path: Path, state: Any) -> None:
    """``state`` (the JSON of ``path``) is a committed state of this lagnet, consistent in itself.

    Raises:
        RunDirectoryError: naming ``path`` and what is wrong.
    """
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise RunDirectoryError(f"{path} is not the state of a lagnet mbrl run", path=path)
    _check_version(path, state.get("version"))
    iteration = state.get("iteration")
    if not _is_int(iteration) or iteration < 1:
        raise state_error(path, f"has no valid iteration count: {iteration!r}")
    if not isinstance(state.get("config"), dict):
        raise state_error(path, "has no valid 'config' object")
    _check_rows(path, state, iteration)
    _check_files(path, state)


def read_state(out: str | os.PathLike) -> dict[str, Any]:
    """The committed ``state.json`` of a run directory (its config, iteration, history and files), validated.

    Raises:
        FileNotFoundError: no ``state.json`` in ``out``.
        RunDirectoryError: a link, unreadable, truncated, too deep or too large, of another format or
            version, or inconsistent (files that its history does not count, an old run's SB3 zip or pickle).
    """
    path = Path(out) / STATE_NAME
    if not os.path.lexists(path):
        raise FileNotFoundError(f"no mbrl run in {out} (no {STATE_NAME})")
    check_regular_file(path)
    try:
        if path.stat().st_size > MAX_STATE_BYTES:
            raise ValueError(f"{path.stat().st_size} bytes, more than the {MAX_STATE_BYTES} a state may have")
        state = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:  # a truncated file is a JSONDecodeError, a ValueError
        raise state_error(path, f"cannot be read (truncated or corrupt?): {e}") from e
    except RecursionError:
        raise state_error(path, "cannot be read: its JSON is nested too deeply") from None
    check_state(path, state)
    return state


def holds_run(out: Path) -> bool:
    """Whether ``out`` holds an mbrl run: a ``state.json`` of this format, even a damaged one
    (``--overwrite`` replaces it; it replaces nothing else)."""
    path = out / STATE_NAME
    try:
        check_regular_file(path)
    except (OSError, RunDirectoryError):
        return False
    with open(path, "rb") as f:
        head = f.read(256)
    return f'"format": "{STATE_FORMAT}"'.encode() in head


def check_resumable(out: str | os.PathLike, config: MBRLConfig) -> dict[str, Any]:
    """The run in ``out`` can continue with ``config`` (only ``iterations`` may change); its state.

    Raises:
        FileNotFoundError: no committed iteration in ``out``.
        RunDirectoryError: an unusable state, another config, or already ``config.iterations`` iterations done.
    """
    path = Path(out) / STATE_NAME
    if not os.path.lexists(path):
        raise FileNotFoundError(f"no mbrl run to resume in {out} (no {STATE_NAME}); drop --resume to start one")
    state = read_state(out)
    if any("check" not in row for row in state["history"]):
        raise RunDirectoryError(f"the run in {out} was started by an older lagnet, whose iterations did not check "
                                "their models; start it again with --overwrite (or another --out)", path=path)
    saved = saved_config(path, state)
    if dataclasses.replace(saved, iterations=config.iterations) != config:
        diff = [f"{k} {v!r} vs {getattr(config, k)!r}" for k, v in state["config"].items()
                if k != "iterations" and getattr(config, k) != v]
        raise RunDirectoryError(f"the run in {out} was started with other options ({'; '.join(diff)}); "
                                "only iterations may change on resume", path=path)
    if state["iteration"] >= config.iterations:
        raise RunDirectoryError(f"the run in {out} already has {state['iteration']} iterations; "
                                f"pass more than {state['iteration']} iterations to continue it", path=path)
    return state


def saved_config(path: Path, state: dict[str, Any]) -> MBRLConfig:
    """The options a checked ``state`` (of ``path``) was written with."""
    try:
        config = MBRLConfig(**state["config"])
    except (TypeError, ValueError) as e:
        raise state_error(path, f"has an invalid config: {e}") from e
    per_iteration = config.dream_steps if config.actor == "agent" else 0
    if any(row.get("dream_steps") != (i + 1) * per_iteration for i, row in enumerate(state["history"])):
        raise state_error(path, f"counts other dream steps than {per_iteration} per iteration")
    return config
