"""The model-based loop: act in the real env, fit the world model to everything seen, train the agent in the dream.

``lagnet mbrl pendulum --out runs/mbrl-pendulum`` runs :func:`run`. With ``--actor planner``
a controller of :mod:`world_model.control` on the current model acts on the pixels instead of
an agent, and there is no dream stage (as PETS). Iteration ``k``:

1. **collect**: ``episodes`` real episodes (``initial_episodes`` in iteration 0; or
   ``real_steps`` steps, the last episode cut short) in the real pixel env, through
   :class:`~world_model.dream.wrappers.EncodeObservation` with the current model; the actions
   come from the current agent (stochastic), or are random while there is no agent yet
   (i.i.d. uniform, or correlated over ``random_correlation`` s, the task's declared time: a
   pendulum's random torques then pump it round the circle). Each episode is stored whole, as a one-trajectory
   :class:`lagnet_envs.datasets.Dataset` (``data/real-KKK-EE.npz``). A planner run whose model's goal
   lies outside the data so far (:func:`~world_model.mbrl.checks.goal_outside_data`: its potential
   there is an extrapolation, which no fit mends) explores instead: it pumps energy at the full input
   until the motion reaches the goal (:func:`~world_model.mbrl.collection.explorer`; ``mbrl.csv``'s
   ``collect_explore``).
2. **model**: all real episodes so far are cut into sequences of ``sequence_length``
   observations (every ``stride``-th start) and the world model is optimised on them for
   ``model_steps`` steps by the one trainer of ``lagnet train``
   (:class:`~world_model.training.trainer.Trainer`: the config's terms, optimizer and learning
   rate schedule). A fresh model first trains from scratch for ``initial_model_steps``, split
   over the config's phases (auto-encoder warm-up, dynamics on frozen encodings, joint) in
   proportion to their epochs (see :mod:`world_model.mbrl.fit`). The tail of each episode is held
   out, and the fitted model is checked on the run's frames before it is used
   (:mod:`world_model.mbrl.checks`: the chart's coverage, plausible encoded velocities, one-step
   prediction against copying the last frame, the potential on the inertia's scale); the auto-encoder
   phase runs until the chart passes, and a model that fails trains on or restarts from a new
   initialisation, a bounded number of times (``mbrl.csv``'s ``check`` and ``model_restarts``
   columns, and the progress bar, say what happened).
3. **dream**: the agent (created in iteration 0) continues learning for ``dream_steps``
   steps in ``LagDream-v0`` (``obs_type="latent"``, the model object as ``checkpoint``), which
   represents the latent states of the real data so far: it ends where a latent leaves
   ``dream_margin`` times the largest encoded one (:func:`~world_model.mbrl.agents.dream_bound`;
   ``mbrl.csv``'s ``dream_bound``; leaving it is terminal, at the real reward's floor for ever), so
   the agent never learns from the reward head where the head has seen no reward. In the real env
   (collecting and evaluating) the agent acts only inside that bound: beyond it, where its policy never
   trained, the actor brakes (:class:`~world_model.mbrl.collection.BoundedAgent`).
4. **evaluate** (optional): ``eval_episodes`` held-out real episodes, the same seeds in every
   iteration, deterministic actions. Their steps are not counted as used: nothing learns
   from them.

Outputs in ``out``: ``mbrl.csv`` (one row per iteration: real steps used so far, the mean
return of the collected and of the held-out episodes, the model losses), ``mbrl.png`` (the
curve), ``timings.csv`` (wall-clock seconds per stage, kept apart so that ``mbrl.csv`` is
reproducible), ``model.safetensors`` and ``agent.safetensors`` (the latest: load them with
:func:`world_model.load` and :func:`world_model.mbrl.agent_checkpoint.load_agent`), and
``state.json``. The checkpoints of the last committed iteration are in ``ckpt/``: the model
(safetensors, with its optimizer), the agent (safetensors: its policy's and optimizers'
state dicts, with its constructor's arguments and training counters as JSON in the header)
and, for off-policy agents, the replay buffer (``.npz`` arrays). No SB3 zip is written.

**Nothing in a run directory executes code when loaded.** Every file is tensors, arrays or
JSON, read without pickle (``allow_pickle=False``; SB3's ``load`` and
``load_replay_buffer`` are never called): a file planted in a run directory can make a
resume fail, never run code (``docs/security.md``). A run directory of an older lagnet (an
SB3 ``agent-*.zip`` and a pickled ``replay-*.pkl``) is refused with a message saying so.

**Nothing outside a run directory is written, truncated or deleted** (:mod:`world_model.mbrl.rundir`):
a link at any of the run's names refuses the run; a new run starts only in a new or empty
directory or one of its own runs; ``overwrite`` replaces only an mbrl run, and only the files its
state names. A resumed run's files are checked against each other before any work
(:mod:`world_model.mbrl.state`, :func:`~world_model.mbrl.agents.load_run_agent`).

Exact resumption: every random draw of iteration ``k`` comes from seeds derived from
``(seed, k, stage)`` (:func:`stage_seed`), and each iteration starts from what is on disk
(model and optimizer, agent and replay buffer, the real episodes), in a fresh run as in a
resumed one, so there is no RNG state to carry: ``state.json``, written atomically, commits
an iteration and names its files. The other outputs (``mbrl.csv``, ``timings.csv``,
``mbrl.png``, the top-level model and agent) are derived from the committed state after it,
and again whenever a run starts on the directory, so after any interruption they are the
last committed iteration's. One process at a time: a run holds ``out/.lock`` (``flock``)
while it works, and another ``lagnet mbrl`` on the same directory is refused.
"""

from __future__ import annotations

import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from lagnet_envs import datasets
from world_model.device import resolve_device
from world_model.mbrl import checks
from world_model.mbrl.agents import dream_bound, load_run_agent, save_run_agent, train_agent
from world_model.mbrl.collection import EXPLORE_SPEEDUP, PLANNER_CHECKS, check_planner, collect, evaluate_agent
from world_model.mbrl.config import MBRLConfig
from world_model.mbrl.fit import fit_checked, fresh_model, new_trainer, run_model_config
from world_model.mbrl.outputs import check_committed_files, commit, derived_outputs, run_label
from world_model.mbrl.rundir import (
    AGENT_OUT,
    MODEL_OUT,
    STATE_NAME,
    RunDirectoryError,
    check_fresh,
    check_layout,
    checkpoint_names,
    clear_run,
    episode_name,
    lock_run,
    reading,
)
from world_model.mbrl.state import check_resumable, holds_run, read_state, saved_config
from world_model.model import checkpoint
from world_model.model.checkpoint import CheckpointError
from world_model.model.lagnetvip import LagNetViP
from world_model.training.trainer import Trainer

__all__ = ["run", "load_run", "MBRLResult", "check_start"]


@dataclass
class MBRLResult:
    """What :func:`run` leaves: the rows of ``mbrl.csv`` and the latest model and agent (safetensors
    files; ``agent_path`` is ``None`` for a planner run, which has no agent)."""

    history: list[dict[str, Any]]
    model_path: Path
    agent_path: Path | None
    out: Path


@dataclass
class _State:
    """What an iteration starts from (everything read from ``out``)."""

    iteration: int
    model: LagNetViP
    trainer: Trainer  # the model's, with its optimizer
    agent: Any  # an SB3 algorithm, or None before the first dream stage
    episodes: list[datasets.Dataset]
    history: list[dict[str, Any]]
    timings: list[dict[str, Any]]
    files: dict[str, Any]
    fresh: bool  # the model has not been trained yet


def _load_model(path: Path, config: MBRLConfig) -> tuple[LagNetViP, Trainer]:
    """The committed model and its trainer (with the optimizer restored); its config must be the run's
    (its preset's, or its starting checkpoint's), checked from the header before any weight is read."""
    expected = run_model_config(config)
    with reading(path):
        run_config, training = checkpoint.read_metadata(path)
        if run_config != expected:
            diff = [s for s in ("name", "model", "data", "train") if getattr(run_config, s) != getattr(expected, s)]
            raise CheckpointError(f"{path} is a model of config {run_config.name!r}, not of this run's "
                                  f"{expected.name!r} (they differ in {', '.join(diff)})")
        model = LagNetViP(run_config.model, run_config=run_config, training_meta=training)
        trainer = new_trainer(model)
        checkpoint.load(path, optimizer=trainer.optimizer, model=model)
    return model, trainer


#: The largest episode file read (its members' sizes as the archive's directory states them, before
#: anything is decompressed); a real episode of 32 x 32 frames takes well under 1 MB.
MAX_EPISODE_BYTES = 64 * 2**20


def _load_episode(path: Path, config: MBRLConfig) -> datasets.Dataset:
    with reading(path):
        with zipfile.ZipFile(path) as archive:
            size = sum(info.file_size for info in archive.infolist())
        if size > MAX_EPISODE_BYTES:
            raise ValueError(f"holds {size} bytes of arrays, more than the {MAX_EPISODE_BYTES} of an episode")
        episode = datasets.load(path)
        if episode.system != config.system or len(episode) != 1:
            raise ValueError(f"holds {len(episode)} {episode.system} trajectories, not one {config.system} episode")
    return episode


def _load_episodes(out: Path, config: MBRLConfig, saved: dict[str, Any]) -> list[datasets.Dataset]:
    """The committed episodes; their steps must add up to the real steps each iteration counted."""
    episodes = [_load_episode(out / name, config) for name in saved["files"]["data"]]
    before = 0
    for row in saved["history"]:
        got = episodes[before : row["episodes"]]
        before = row["episodes"]
        steps = sum(ep.horizon - 1 for ep in episodes[:before])
        if steps != row["real_steps"]:
            raise RunDirectoryError(f"the episodes of {out} up to iteration {row['iteration']} "
                                    f"({', '.join(saved['files']['data'][before - len(got):before])}) hold {steps} "
                                    f"real steps; the state counts {row['real_steps']}: restore them, or start the "
                                    "run again with --overwrite (or another --out)", path=out / STATE_NAME)
    return episodes


def _place(model: LagNetViP, trainer: Trainer, device: torch.device | None) -> None:
    """Move ``model`` and its optimizer's state to ``device`` (None: leave them where they are)."""
    if device is None:
        return
    model.to(device)
    for state in trainer.optimizer.state.values():
        for key, value in state.items():
            if isinstance(value, torch.Tensor) and key != "step":  # Adam keeps its step count on the CPU
                state[key] = value.to(device)


def _load_state(out: Path, config: MBRLConfig, device: torch.device | None = None) -> _State:
    if not os.path.lexists(out / STATE_NAME):
        model = fresh_model(config)
        trainer = new_trainer(model)
        _place(model, trainer, device)
        return _State(0, model, trainer, None, [], [], [], {"data": []}, fresh=not config.checkpoint)
    saved = read_state(out)
    files = saved["files"]
    model, trainer = _load_model(out / files["model"], config)
    _place(model, trainer, device)
    agent = load_run_agent(out, files, config, model, saved["iteration"]) if config.actor == "agent" else None
    episodes = _load_episodes(out, config, saved)
    return _State(saved["iteration"], model, trainer, agent, episodes, saved["history"], saved["timings"], files,
                  fresh=False)


def load_run(out: str | os.PathLike) -> tuple[LagNetViP, Any, MBRLConfig]:
    """The last committed iteration's model and agent (``None`` for a planner run) and the run's options.

    Raises:
        FileNotFoundError, RunDirectoryError: as :func:`read_state`, or a committed file unusable.
    """
    out = Path(out)
    state = read_state(out)
    config = saved_config(out / STATE_NAME, state)
    check_committed_files(out, state["files"])
    st = _load_state(out, config)
    return st.model, st.agent, config


def _iteration(out: Path, config: MBRLConfig, st: _State, note, say=lambda message: None,
               ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run iteration ``st.iteration`` from ``st`` (``note(stage)`` as each stage starts, ``say(message)``
    for what the model's check decided): its ``mbrl.csv`` row and its timings, committed."""
    k = st.iteration
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 3)

    note("collecting real episodes")
    explore = None
    if config.actor == "planner" and st.episodes:  # the goal outside the data: no fit mends that, exploring does
        goal = checks.goal_outside_data(st.model, st.episodes, task=config.task)
        if goal.outside:
            explore = EXPLORE_SPEEDUP * goal.max_speed
            say(f"mbrl iteration {k + 1}: the goal is {math.degrees(goal.gap):.0f} deg from every frame so far; "
                f"this iteration's episodes explore (full input, adding energy, until they reach the goal; below "
                f"{explore:.1f} rad/s)")
    trained_in = st.history[-1].get("dream_bound") if st.history and st.agent is not None else None
    failed = tuple(st.history[-1]["check"].split("+")) if st.history else ()
    if config.actor == "planner" and set(failed) & set(PLANNER_CHECKS) and explore is None:
        say(f"mbrl iteration {k + 1}: the model failed its {'+'.join(failed)} check; every second episode of "
            "this iteration takes random actions instead of the planner's")
    got = collect(st.model, st.agent, config, k, explore=explore, bound=trained_in, failed=failed)
    data_files = list(st.files["data"])
    for e, ep in enumerate(got.episodes):
        name = episode_name(k, e)
        ep.save(out / name)
        data_files.append(name)
    st.episodes += got.episodes
    t_collect = lap()
    note("training the world model")
    fitted = fit_checked(st.trainer, st.episodes, config, k, fresh=st.fresh, explored=got.explore,
                         note=lambda message: say(f"mbrl iteration {k + 1}: {message}"))
    st.model, st.trainer, st.fresh, losses = fitted.model, fitted.trainer, False, fitted.losses
    model_file = checkpoint_names(k)["model"]
    sequences = fitted.sequences
    training = {"epoch": 0, "history": [], "mbrl_iteration": k + 1, "sequences": sequences,
                "check": fitted.check.row()}
    st.trainer.save(out / model_file, training)
    t_model = lap()
    files = {"data": data_files, "model": model_file}
    dream: dict[str, float] = {}
    if config.actor == "agent":
        note("training the agent in the dream")
        dream["dream_bound"] = dream_bound(st.model, st.episodes, config)
        st.agent = train_agent(st.agent, st.model, config, k, bound=dream["dream_bound"])
        files.update(save_run_agent(st.agent, out, config, k))
    t_dream = lap()
    note("evaluating")
    evals = evaluate_agent(st.model, st.agent, config, bound=dream.get("dream_bound")) if config.eval_episodes else []
    t_eval = lap()
    real_steps = sum(ep.horizon - 1 for ep in st.episodes)
    row: dict[str, Any] = {
        "iteration": k + 1, "real_steps": real_steps, "episodes": len(st.episodes),
        "collect_policy": got.policy, "collect_explore": int(got.explore),
        "collect_return": float(np.mean(got.returns)) if got.returns else float("nan"),
        "collect_return_std": float(np.std(got.returns)) if got.returns else float("nan"),
        "eval_return": float(np.mean(evals)) if evals else float("nan"),
        "eval_return_std": float(np.std(evals)) if evals else float("nan"),
        "dream_steps": (k + 1) * config.dream_steps if config.actor == "agent" else 0, **dream,
        "sequences": sequences,
        **{f"model_{name}": value for name, value in losses.items()}, **fitted.row(),
    }
    timing = {"iteration": k + 1, "collect_s": t_collect, "model_s": t_model, "dream_s": t_dream, "eval_s": t_eval,
              "total_s": round(clock[-1] - clock[0], 3)}
    st.history.append(row)
    st.timings.append(timing)
    commit(out, config, k, files=files, history=st.history, timings=st.timings)
    st.files = files
    return row, timing


def _say(message: str) -> None:
    """A line above the progress bar, on stderr (stdout holds the command's result)."""
    tqdm.write(message, file=sys.stderr)


def check_start(out: Path, config: MBRLConfig, *, resume: bool, overwrite: bool) -> None:
    """``out`` can be used as asked, before anything is created or deleted in it."""
    if os.path.isdir(out):
        check_layout(out)
    if resume:
        check_resumable(out, config)
    elif os.path.lexists(out / STATE_NAME):
        if not overwrite:
            raise RunDirectoryError(f"{out} already holds an mbrl run; pass resume=True to continue it or "
                                    "overwrite=True", path=out / STATE_NAME)
        if not holds_run(out):
            raise RunDirectoryError(f"{out / STATE_NAME} is not the state of an mbrl run, and overwrite replaces "
                                    "only an mbrl run: pass another --out", path=out / STATE_NAME)
        check_fresh(out)  # nothing but the run's own files, so that clearing them leaves a fresh directory
    else:
        check_fresh(out)


def _clear(out: Path) -> None:
    """Delete the run in ``out`` (``overwrite``): what its state names, the derived outputs, the state."""
    try:
        files = read_state(out)["files"]
    except (OSError, RunDirectoryError):  # a damaged state names nothing that can be trusted
        files = {"data": []}
    clear_run(out, [*files["data"], *(v for k, v in files.items() if k != "data")])


def run(
    config: MBRLConfig, out_dir: str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
    progress: bool = True, stop_after: int | None = None, device: str | torch.device | None = None,
) -> MBRLResult:
    """Run the model-based loop of ``config`` in ``out_dir`` (see the module docstring).

    Nothing that ``out_dir`` holds executes code when it is loaded: the model, the agent and
    the replay buffer are read as tensors, arrays and JSON, never unpickled.

    Args:
        config: the options.
        out_dir: run directory.
        resume: continue the committed run in ``out_dir``; the result is that of an
            uninterrupted run (only ``config.iterations`` may differ from the first call's).
        overwrite: replace a run already in ``out_dir`` (its files are deleted first).
        progress: a tqdm bar over the iterations.
        stop_after: return after this many iterations of this call (for tests).
        device: where the world model fits, plans and dreams (:func:`world_model.device.resolve_device`;
            None: the CPU). The files it writes hold CPU tensors, so a run resumes on any device.

    Raises:
        FileNotFoundError: ``resume`` without a run in ``out_dir``.
        RunInUseError: another process is running in ``out_dir`` (nothing is touched).
        RunDirectoryError: a run exists and neither ``resume`` nor ``overwrite``; it cannot be
            resumed with ``config``; or one of its files is missing, truncated, tampered with or
            of an older lagnet (named in the message).
        TrainingDiverged: the world model's loss became NaN/inf (the last committed iteration is kept).
    """
    out = Path(out_dir)
    where = None if device is None else resolve_device(device)  # ValueError before anything is touched
    check_planner(config)
    check_start(out, config, resume=resume, overwrite=overwrite)  # before anything is created
    with lock_run(out):
        check_start(out, config, resume=resume, overwrite=overwrite)  # no other process can change it now
        if resume:
            state = read_state(out)
            check_committed_files(out, state["files"])
            derived_outputs(out, config, state)  # as committed, whatever an interruption left
        elif overwrite and os.path.lexists(out / STATE_NAME):
            _clear(out)
        st = _load_state(out, config, where)
        end = config.iterations if stop_after is None else min(config.iterations, st.iteration + stop_after)
        with tqdm(range(st.iteration, end), desc=f"mbrl {config.system} ({run_label(config)})",
                  disable=not progress, unit="iter") as bar:  # closed before an interruption is reported
            for _ in bar:
                row, timing = _iteration(out, config, st, lambda stage: bar.set_postfix_str(stage),
                                         say=_say if progress else (lambda message: None))
                st.iteration += 1
                bar.set_postfix(real_steps=row["real_steps"], ret=f"{row['collect_return']:.0f}",
                                eval=f"{row['eval_return']:.0f}", check=row["check"],
                                restarts=row["model_restarts"], s=f"{timing['total_s']:.0f}")
                if st.iteration < end:  # the next iteration starts from what is on disk, as a resumed one does
                    st = _load_state(out, config, where)
    return MBRLResult(st.history, out / MODEL_OUT, out / AGENT_OUT if config.actor == "agent" else None, out)
