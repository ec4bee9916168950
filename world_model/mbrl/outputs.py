"""What follows from a committed iteration: ``state.json`` written atomically, then ``mbrl.csv``,
``timings.csv``, ``mbrl.png`` and the top-level model and agent derived from it.

Every output is written atomically (a temporary file renamed over it) and compared first only if it
is a regular file, so an output is never written through a link (:mod:`world_model.mbrl.rundir`).
"""

from __future__ import annotations

import csv
import io
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from world_model.mbrl import agent_checkpoint
from world_model.mbrl.config import MBRLConfig
from world_model.mbrl.rundir import (
    AGENT_OUT,
    MODEL_OUT,
    STATE_NAME,
    check_regular_file,
    drop_unnamed,
    lock_run,
    reading,
)
from world_model.mbrl.state import read_state, saved_config, write_state
from world_model.model import checkpoint

__all__ = ["sync_outputs", "plot_curve", "run_label"]


def _csv_text(rows: list[dict[str, Any]]) -> str:
    """The rows as CSV; the columns of every row, in the order they first appear (a run resumed by a
    newer lagnet may add columns: its earlier rows leave them empty)."""
    f = io.StringIO(newline="")
    writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
    writer.writeheader()
    writer.writerows(rows)
    return f.getvalue()


def _holds(path: Path, data: bytes) -> bool:
    """Whether ``path`` is a regular file (not a link) holding ``data``."""
    try:
        check_regular_file(path)
    except (OSError, ValueError):
        return False
    return path.stat().st_size == len(data) and path.read_bytes() == data


def _write_text(path: Path, text: str) -> bool:
    """Write ``text`` atomically unless ``path`` already holds it; whether it was written."""
    if _holds(path, text.encode()):
        return False
    with checkpoint.atomic_paths(path) as (tmp,):
        with open(tmp, "w", newline="") as f:
            f.write(text)
    return True


def _copy(src: Path, dst: Path) -> None:
    """Copy atomically unless ``dst`` already holds the same bytes."""
    check_regular_file(src)
    if _holds(dst, src.read_bytes()):
        return
    with checkpoint.atomic_paths(dst) as (tmp,):
        shutil.copyfile(src, tmp)


def run_label(config: MBRLConfig) -> str:
    """Who acted in the run: the agent's algorithm, or the planner's controller."""
    if config.actor == "planner":
        return f"planner {config.planner_controller}"
    return config.algo


def plot_curve(path: Path, history: list[dict[str, Any]], *, title: str) -> None:
    """A PNG of real return against real environment steps used (collected and held-out episodes)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - matplotlib is an install requirement
        raise ImportError("plotting the curve needs matplotlib: pip install matplotlib") from e
    steps = [row["real_steps"] for row in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, [row["collect_return"] for row in history], marker="o", ms=3, label="collected episodes")
    if any(np.isfinite(row["eval_return"]) for row in history):
        ax.errorbar(steps, [row["eval_return"] for row in history], yerr=[row["eval_return_std"] for row in history],
                    marker="s", ms=3, capsize=2, label="held-out episodes (after the iteration)")
    ax.set_xlabel("real environment steps used")
    ax.set_ylabel("mean real return")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    with checkpoint.atomic_paths(path) as (tmp,):
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def derived_outputs(out: Path, config: MBRLConfig, state: dict[str, Any]) -> None:
    """Write what follows from the committed ``state``: the CSVs, the curve, the top-level model and agent;
    and drop the checkpoints and episodes of the run's names that no committed iteration names (an
    interrupted one's)."""
    files = state["files"]
    for src, dst in ((files["model"], MODEL_OUT), (files.get("agent"), AGENT_OUT)):
        if src is None:  # a planner run has no agent
            continue
        with reading(out / src):
            _copy(out / src, out / dst)
    changed = _write_text(out / "mbrl.csv", _csv_text(state["history"]))
    _write_text(out / "timings.csv", _csv_text(state["timings"]))
    if changed or not (out / "mbrl.png").is_file():
        plot_curve(out / "mbrl.png", state["history"],
                   title=f"lagnet mbrl {config.system} ({run_label(config)}, seed {config.seed})")
    drop_unnamed(out, {*files["data"], *(v for k, v in files.items() if k != "data")})


def sync_outputs(out: str | os.PathLike) -> None:
    """Make the outputs of the run in ``out`` those of its last committed iteration (a process
    killed after committing an iteration, before copying its outputs, left older ones).

    Raises:
        FileNotFoundError: no ``state.json``.
        RunInUseError: a process is running in ``out``.
        RunDirectoryError: an unusable state, or a committed file that is missing or unreadable.
    """
    out = Path(out)
    read_state(out)  # before the lock creates anything
    with lock_run(out):
        state = read_state(out)
        config = saved_config(out / STATE_NAME, state)
        check_committed_files(out, state["files"])
        derived_outputs(out, config, state)


def check_committed_files(out: Path, files: dict[str, Any]) -> None:
    """Every file the state names is a regular file of the run (not a link), and the committed model's
    and agent's headers read (before they are copied to the top level)."""
    for rel in [*files["data"], *(v for k, v in files.items() if k != "data")]:
        with reading(out / rel):
            check_regular_file(out / rel)
    with reading(out / files["model"]):
        checkpoint.read_metadata(out / files["model"])
    if "agent" in files:
        with reading(out / files["agent"]):
            agent_checkpoint.agent_header(out / files["agent"])


def commit(out: Path, config: MBRLConfig, k: int, *, files: dict[str, Any], history: list[dict[str, Any]],
           timings: list[dict[str, Any]]) -> None:
    """Commit iteration ``k`` (its ``files``, and ``history`` and ``timings`` up to it): write
    ``state.json`` atomically, then the outputs that follow from it."""
    state = write_state(out, config, k, files=files, history=history, timings=timings)
    derived_outputs(out, config, state)
