"""The check a fitted model passes before the loop uses it, from the run's own frames and no true state.

A model fitted on a few hundred frames can look trained (its losses fell) and still be unusable:
its chart may cover only part of the circle, jump, or not follow the angle at all, and its
potential may sit on another scale than its inertia, so that an energy controller's goal and its
swing-up disagree. :func:`check_model` measures four things on the real episodes the loop
collected, reading only frames, actions and the model:

- ``coverage`` (the chart): per revolute joint, the widest arc of the circle that no encoded frame
  falls in. It fails only where the data has frames there: the motion is continuous, so if the
  encoded angles of consecutive frames keep stepping over the arc, the true motion passes through
  it and the chart has squeezed those frames elsewhere (an arc the motion never enters, such as
  the top for a pendulum that only swings, is the data's own).
- ``velocity`` (plausible encoded velocities): a physical velocity changes by at most its
  acceleration times ``dt`` per step, so an encoded velocity that leaves its neighbours' mean by
  far more than the data's typical step does is a chart's jump. The figure is the fraction of
  such spikes.
- ``explained`` (the chart draws the frames' motion, where the task declares it: :func:`task_thresholds`):
  the frames' deviations from their mean image against the drawings' deviations from theirs (each frame
  drawn from its encoded configuration): the mean squared difference over the frames' own mean squared
  deviation. Frames that differ by about a pixel (a pole balanced within 12 degrees at 32 x 32) are
  drawn well by the learned background alone, so the reconstruction error alone looks small; a chart
  that has not yet learnt the motion draws it shrunk and noisy (coordinates that follow the true ones
  with slopes 0.3-0.5, docs/experiments.md). The auto-encoder phase trains on while it fails
  (:func:`world_model.mbrl.fit.train_model`); unlike ``coverage`` and ``velocity`` it does not stop the
  dynamics from training.
- ``one_step`` (prediction): the mean squared error of the newest frame predicted one step ahead
  on held-out frames (the tail of each episode, which the fits never train on), over the error
  of copying the last frame, on the steps that move visibly (a pendulum held still is copied
  exactly, and no drawing beats that). It must be below 1.
- ``multi_step`` (the learned dynamics over a longer horizon, where the task declares it:
  :func:`task_thresholds`): the newest frame predicted 1 to ``k`` steps ahead (``k`` steps span
  ``Thresholds.multi_step_time`` seconds) from every held-out observation, with the episode's real
  actions, against the model's own chart drifting at the encoded velocity (no acceleration), on the
  pairs that move visibly from the start (``Thresholds.multi_moving``). A task whose goal is held
  (a cartpole's balanced pole moves under a pixel per step) gives ``one_step`` no visible step, so a
  model whose dynamics learned no gravity and no input passes every other check; over a few tenths of
  a second its prediction is no better than the drift (the figure, about 1 for such a model), while
  the falling pole's accelerations make good dynamics beat it. It must be below
  ``Thresholds.max_multi_step``, and the prediction must also beat copying the start frame
  (``multi_step_copy``); a stacked-frame (euclidean) latent has no configuration to drift, so for it
  only ``multi_step_copy`` applies. A planner run acts with a model that fails it in every second episode only
  (:data:`world_model.mbrl.collection.PLANNER_CHECKS`).
- ``reward`` (the reward head): the mean squared error of the reward head's prediction of the real
  rewards on the held-out tails (encoded as the agent and the dream encode them), over the variance of
  the real rewards it was fitted on. The agent observes the real rewards, so this needs no true state.
  An agent that learns to do something the first data never did (a pendulum spinning faster than any
  random episode) brings rewards far outside what the head was fitted on; a head still on the old
  range tells the dream that the new behaviour pays what it never does. It must be below
  ``Thresholds.max_reward_error``; a model that fails it has its reward head refitted
  (:func:`world_model.mbrl.fit.refit_reward_head`).
- ``v_scale`` (the potential on the inertia's scale): along the collected episodes the learned
  energy changes by the learned input's work, ``T(t+k) - T(t) + V(t+k) - V(t) = W``. The least
  squares fit of ``dT = -c_V dV + c_B W`` gives the potential's scale relative to the inertia's
  (1 for a Lagrangian that is the true one up to its gauge); ``c_B`` is reported beside it.

``coverage``, ``velocity`` and ``v_scale`` apply to Lagrangian angle models; ``one_step`` and ``reward`` to every model.

Beside the checks, :func:`goal_gap` measures what no fit can mend: how far the goal of the energy-based
controllers (the learned potential's maximum over the revolute joints) lies from every encoded frame.
Where the data has no frames, the learned potential is an extrapolation: a pendulum whose first random
episodes swing only +-65 deg about the bottom learns a flat top, its energy goal falls short of the true
top's, and an energy controller swings to where the flat top begins and never reaches the goal, while
every check above passes (they see only where the data is). A model whose goal lies outside the data
(``goal_gap`` above ``Thresholds.max_goal_gap``) is not failed: the loop's next episodes explore there
instead (:func:`world_model.mbrl.collection.explorer`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from lagnet_envs import datasets
from world_model.model.coordinates import wrap_angle
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["CheckResult", "Thresholds", "DEFAULT_THRESHOLDS", "check_model", "check_chart", "split_held_out",
           "split_episodes", "task_thresholds", "GOAL_MULTI_STEP_TIME", "CHECKS", "CHART_CHECKS", "HELD_OUT_CHECKS",
           "OPTIONAL_CHECKS", "goal_gap", "goal_outside_data", "GoalGap",
           "controller_goal", "episodes_task", "observed_task", "encoded_rewards"]

#: The checks, in the order they are reported; the chart's come first (they need only the encoder and decoder).
#: A fit that diverged fails ``"diverged"`` instead (see :func:`world_model.mbrl.fit.fit_checked`).
CHECKS = ("coverage", "velocity", "explained", "one_step", "multi_step", "reward", "v_scale")
#: The checks of every model (with held-out data); the others apply to Lagrangian angle models only.
HELD_OUT_CHECKS = ("one_step", "multi_step", "reward")
#: The checks that run only where the thresholds switch them on (:func:`task_thresholds`).
OPTIONAL_CHECKS = ("explained", "multi_step")
CHART_CHECKS = ("coverage", "velocity")
#: The share of each episode's observations held out for ``one_step`` (its tail), and the fewest held out.
HELD_OUT_FRACTION = 0.1
MIN_HELD_OUT = 5


@dataclass(frozen=True)
class Thresholds:
    """Where each check fails.

    Attributes:
        max_gap: ``coverage`` fails if an arc this wide (rad) holds no encoded frame while more than
            ``max_crossings`` of the steps between consecutive frames pass through it.
        max_crossings: see ``max_gap``.
        spike: an encoded velocity is a spike if it leaves the mean of its two neighbours by more than
            ``spike`` times the median of that difference over the data, and by more than ``spike_floor``.
        spike_floor: rad/s; see ``spike``.
        max_spikes: ``velocity`` fails above this fraction of spikes.
        max_one_step: ``one_step`` fails at or above this ratio to copying the last frame.
        moving: ``one_step`` counts the held-out steps whose newest frame changes by more than this
            (per-pixel mean squared change, frames in [0, 1]).
        max_reward_error: ``reward`` fails at or above this ratio of the held-out reward error to the
            variance of the rewards fitted on.
        v_scale: ``v_scale`` fails outside ``[1 - v_scale, 1 + v_scale]``, and only if it is also more than
            ``v_scale_sigmas`` standard errors from 1 (a motion that hardly changes the potential, such as
            a pole balanced within a few degrees, does not determine its scale).
        v_scale_sigmas: see ``v_scale``.
        energy_lag: steps between the two ends of each energy difference, at least ``energy_time``
            seconds (a short control period, such as a cartpole's 0.02 s, would otherwise compare
            energies too close in time for the potential to change beyond the velocities' noise).
        energy_time: see ``energy_lag``.
        max_goal_gap: :func:`goal_outside_data` holds when the goal is farther than this (rad, on every
            revolute joint's circle) from every encoded frame.
        max_unexplained: ``explained`` fails at or above this share of the frames' motion that the chart
            does not draw (0: the check is off, as by default).
        multi_step_time: the horizon of ``multi_step`` (s; 0: the check is off, as by default:
            :func:`task_thresholds` switches it on for a task that declares a goal state).
        max_multi_step: ``multi_step`` fails at or above this ratio to the chart's drift at constant
            velocity, or at or above ``max_multi_step_copy`` times copying the start frame.
        max_multi_step_copy: see ``max_multi_step``.
        multi_moving: ``multi_step`` counts the (start, lag) pairs whose frame changes by more than this
            (per-pixel mean squared change) from the start's.
    """

    max_gap: float = math.pi / 6
    max_crossings: float = 0.01
    spike: float = 10.0
    spike_floor: float = 3.0
    max_spikes: float = 0.01
    max_one_step: float = 1.0
    moving: float = 1e-3
    max_reward_error: float = 0.1
    v_scale: float = 0.1
    energy_lag: int = 5
    v_scale_sigmas: float = 3.0
    energy_time: float = 0.25
    max_goal_gap: float = math.pi / 6
    max_unexplained: float = 0.0
    multi_step_time: float = 0.0
    max_multi_step: float = 0.9
    max_multi_step_copy: float = 1.0
    multi_moving: float = 1e-4


DEFAULT_THRESHOLDS = Thresholds()
#: ``multi_step``'s horizon (s) and ``explained``'s bound for a task that declares a goal state
#: (:func:`task_thresholds`).
GOAL_MULTI_STEP_TIME = 0.2
GOAL_MAX_UNEXPLAINED = 0.1


def task_thresholds(task: Any, base: Thresholds | None = None) -> Thresholds:
    """The thresholds of the loop's checks in ``task`` (a :class:`lagnet_envs.tasks.Task`): ``base``, with
    ``explained`` (``GOAL_MAX_UNEXPLAINED``) and ``multi_step`` (``GOAL_MULTI_STEP_TIME``) switched on where
    the task declares a ``goal_state`` and ``base`` leaves them off. Such a goal is a state the controllers
    hold (a balanced pole), near which the frames change by under a pixel per step: the chart must
    resolve that, and ``one_step`` sees no motion. A task without one (the pendulum's, the acrobot's) is
    checked as before. ``base`` None: :data:`DEFAULT_THRESHOLDS`."""
    base = DEFAULT_THRESHOLDS if base is None else base
    if getattr(task, "goal_state", None) is None:
        return base
    return dataclasses.replace(base, max_unexplained=base.max_unexplained or GOAL_MAX_UNEXPLAINED,
                               multi_step_time=base.multi_step_time or GOAL_MULTI_STEP_TIME)


@dataclass(frozen=True)
class CheckResult:
    """What :func:`check_model` found.

    Attributes:
        figures: the measured numbers (``coverage``: 1 minus the widest empty arc over the circle;
            ``gap_crossings``: the share of steps between consecutive frames that pass over it;
            ``spikes``; ``max_speed`` (rad/s); ``one_step``; ``v_scale``, ``b_scale`` and ``energy_r2``,
            the energy fit's explained variance; ``goal_gap``, :func:`goal_gap` (rad), not a check).
        failed: the checks that failed (a subset of ``CHECKS``, in their order).
        checked: the checks that applied to the model.
        detail: more about a failure (a fit that diverged: the trainer's message).
    """

    figures: dict[str, float]
    failed: tuple[str, ...]
    checked: tuple[str, ...] = field(default=CHECKS)
    detail: str = ""

    @property
    def passed(self) -> bool:
        return not self.failed

    @property
    def chart_ok(self) -> bool:
        return not set(self.failed) & set(CHART_CHECKS)

    def reason(self) -> str:
        """One line: what failed and by how much (``"passed"`` if nothing did)."""
        if self.passed:
            return "passed"
        f = self.figures
        text = {
            "diverged": "its fit diverged (non-finite losses or weights)",
            "coverage": f"the chart leaves {360 * (1 - f.get('coverage', 0)):.0f} deg of the circle empty where the "
                        "data has frames",
            "velocity": f"{100 * f.get('spikes', 0):.1f} % of the encoded velocities jump (max "
                        f"{f.get('max_speed', 0):.0f} rad/s)",
            "explained": f"the chart does not draw {100 * f.get('unexplained', float('nan')):.0f} % of the frames' "
                         "motion about their mean image",
            "one_step": f"one-step prediction is {f.get('one_step', float('nan')):.2f} x copying the last frame",
            "multi_step": f"prediction up to {f.get('multi_step_steps', 0):.0f} steps ahead is "
                          f"{f.get('multi_step', float('nan')):.2f} x the chart's drift at constant velocity and "
                          f"{f.get('multi_step_copy', float('nan')):.2f} x copying the start frame",
            "reward": f"the reward head's held-out error is {f.get('reward', float('nan')):.2f} x the rewards' "
                      "variance",
            "v_scale": f"V is on {f.get('v_scale', float('nan')):.2f} x D's scale",
        }
        return "; ".join(text[name] for name in self.failed)

    def row(self) -> dict[str, Any]:
        """The columns of ``mbrl.csv`` (``check``: ``"pass"`` or the failed checks joined by ``+``)."""
        f = self.figures
        ran = set(self.checked)  # the optional checks' columns only where they ran
        names = ("coverage", "spikes", *(("unexplained",) if "explained" in ran else ()), "one_step",
                 *(("multi_step",) if "multi_step" in ran else ()), "reward", "v_scale", "goal_gap")
        return {"check": "pass" if self.passed else "+".join(self.failed),
                **{f"check_{k}": float(f.get(k, float("nan"))) for k in names}}


def split_held_out(episode: datasets.Dataset) -> tuple[datasets.Dataset, datasets.Dataset | None]:
    """An episode's first observations (trained on) and its tail (held out for ``one_step``); the tail is
    ``HELD_OUT_FRACTION`` of the observations, at least ``MIN_HELD_OUT``, and ``None`` (nothing held out)
    when the episode is too short to spare it (fewer than ``4 * MIN_HELD_OUT`` observations)."""
    t = episode.horizon
    held = max(MIN_HELD_OUT, int(round(HELD_OUT_FRACTION * t)))
    if t < 4 * MIN_HELD_OUT:
        return episode, None
    cut = t - held  # observations [0, cut) trained on, [cut - 1, t) held out: their transitions are unseen
    head = _slice(episode, 0, cut)
    tail = _slice(episode, cut - 1, t)
    return head, tail


#: Of the episodes too short to spare a tail, every ``SHORT_HELD_OUT``-th is held out whole.
SHORT_HELD_OUT = 10


def split_episodes(episodes: list[datasets.Dataset]) -> tuple[list[datasets.Dataset], list[datasets.Dataset]]:
    """The run's episodes trained on and held out for ``one_step``: each episode's tail
    (:func:`split_held_out`), and of the episodes too short for that (a task whose episodes end after a
    few dozen steps, such as a pole that falls) every :data:`SHORT_HELD_OUT`-th whole, counted in the
    order of the run, so that an episode is held out in every later fit too."""
    heads, tails, short = [], [], 0
    for ep in episodes:
        head, tail = split_held_out(ep)
        if tail is None:
            short += 1
            if short % SHORT_HELD_OUT == 0 and ep.horizon >= 2:
                tails.append(ep)
                continue
        heads.append(head)
        if tail is not None:
            tails.append(tail)
    return heads, tails


def _slice(ep: datasets.Dataset, start: int, stop: int) -> datasets.Dataset:
    """Observations ``[start, stop)`` of a one-trajectory episode, as a Dataset."""
    return datasets.Dataset(ep.frames[:, start : stop + 2], ep.actions[:, start : stop - 1],
                            ep.rewards[:, start : stop - 1], ep.terminated[:, start : stop - 1],
                            ep.states[:, start:stop], meta=dict(ep.meta))


class _Encoded:
    """Every frame of the episodes encoded once: angles per frame, latents per observation."""

    def __init__(self, model: LagNetViP, episodes: list[datasets.Dataset]) -> None:
        self.q: list[torch.Tensor] = []  # per episode (T + 2, n)
        self.z: list[torch.Tensor] = []  # per episode (T, 2n)
        self.frames: list[torch.Tensor] = []  # per episode (T + 2, H, W) float
        device = _device(model)
        for ep in episodes:
            for i in range(len(ep)):
                x = torch.from_numpy(np.ascontiguousarray(ep.frames[i])).float()[None].to(device) / 255.0
                q, extra = model.encode_frames(x)
                acts = torch.from_numpy(np.ascontiguousarray(ep.actions[i])).float()[None].to(device)
                torques = torch.cat([acts.new_zeros(1, 2, acts.shape[2]), acts], dim=1)
                self.q.append(q[0].cpu())
                self.z.append(model.window_latents(q, extra, torques)[0])
                self.frames.append(x[0])


def _device(model: LagNetViP) -> torch.device:
    return next(model.parameters()).device


def _widest_gap(q: np.ndarray) -> tuple[float, float]:
    """The widest arc of the circle holding none of the angles ``q (N,)``: its width and its midpoint (rad)."""
    a = np.sort(np.mod(q, 2 * math.pi))
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * math.pi]))
    i = int(np.argmax(gaps))
    return float(gaps[i]), float(a[i] + gaps[i] / 2)


def _crossings(q: torch.Tensor, mid: float) -> tuple[int, int]:
    """How many steps between consecutive frames ``q (F,)`` (one joint, one episode) pass over the angle
    ``mid`` on their shorter way, and how many steps there are."""
    d = wrap_angle(q[1:] - q[:-1])
    rel = wrap_angle(torch.as_tensor(mid, dtype=q.dtype) - q[:-1])
    over = ((d > 0) & (rel > 0) & (rel < d)) | ((d < 0) & (rel < 0) & (rel > d))
    return int(over.sum()), len(d)


def _coverage(model: LagNetViP, enc: _Encoded, th: Thresholds, figures: dict[str, float]) -> bool:
    """Whether every revolute joint's chart covers the circle as far as the data does: its widest empty
    arc is narrow, or the episodes' motion never passes through it (the data has no frames there)."""
    from world_model.control.base import revolute_joints

    q = torch.cat(enc.q)  # (F, n)
    ok, coverage, crossing = True, 1.0, 0.0
    for j, revolute in enumerate(revolute_joints(model)):
        if not revolute:
            continue
        gap, mid = _widest_gap(q[:, j].double().numpy())
        coverage = min(coverage, 1.0 - gap / (2 * math.pi))
        counts = [_crossings(e[:, j].double(), mid) for e in enc.q]
        share = sum(c for c, _ in counts) / max(1, sum(t for _, t in counts))
        crossing = max(crossing, share)
        if gap > th.max_gap and share > th.max_crossings:
            ok = False
    figures.update(coverage=coverage, gap_crossings=crossing)
    return ok


def _explained(model: LagNetViP, enc: _Encoded, th: Thresholds, figures: dict[str, float]) -> bool:
    """How much of the frames' motion the chart does not draw (see the module docstring): the mean squared
    difference of each frame's and its drawing's deviations from their means over the data, over the mean
    squared deviation of the frames (0: every change of the frames drawn; 1: a chart that draws them all
    alike). A static error of the drawing (a template slightly off) cancels in the difference."""
    frames = torch.cat(enc.frames)
    drawn = torch.cat([model.codec.decode_configurations(q[None].to(x.device))[0]
                       for q, x in zip(enc.q, enc.frames, strict=True)])
    moved = frames - frames.mean(0)
    variance = float(moved.square().mean())
    ratio = float((moved - (drawn - drawn.mean(0))).square().mean()) / max(variance, 1e-12)
    figures["unexplained"] = ratio if math.isfinite(ratio) else float("inf")
    return math.isfinite(ratio) and ratio < th.max_unexplained


def _velocity(model: LagNetViP, enc: _Encoded, th: Thresholds, figures: dict[str, float]) -> bool:
    n = model.config.q_dim
    residuals = [qd[1:-1] - 0.5 * (qd[:-2] + qd[2:]) for qd in (z[:, n:] for z in enc.z) if len(qd) >= 3]
    speeds = torch.cat([z[:, n:] for z in enc.z]).abs()
    figures["max_speed"] = float(speeds.max()) if len(speeds) else 0.0
    if not residuals:
        figures["spikes"] = 0.0
        return True
    r = torch.cat(residuals).abs()
    if not bool(torch.isfinite(r).all()):
        figures["spikes"] = 1.0
        return False
    limit = max(th.spike * float(r.median()), th.spike_floor)
    spikes = float((r > limit).any(dim=-1).float().mean())
    figures["spikes"] = spikes
    return spikes <= th.max_spikes


@torch.no_grad()
def _one_step(model: LagNetViP, held_out: list[datasets.Dataset], th: Thresholds, figures: dict[str, float]) -> bool:
    """Predicted newest frame one step ahead against copying the last frame, on the held-out tails' steps
    that move visibly (copying errs by more than ``th.moving`` per pixel: a pendulum held still is
    copied exactly, and no drawing beats that)."""
    model_err = copy_err = 0.0
    moving = total = 0
    for ep in held_out:
        for i in range(len(ep)):
            obs = torch.from_numpy(np.ascontiguousarray(ep.obs[i])).to(_device(model))  # (T, 3, H, W)
            acts = torch.from_numpy(np.ascontiguousarray(ep.actions[i])).float()[:, None].to(obs.device)  # (T-1, 1, m)
            pred = model.predict(obs[:-1], acts)[:, 1, -1]  # (T - 1, H, W)
            target = obs[1:, -1].float() / 255.0
            last = obs[:-1, -1].float() / 255.0
            per_model = (pred - target).square().flatten(1).mean(1)
            per_copy = (last - target).square().flatten(1).mean(1)
            keep = per_copy > th.moving
            model_err += float(per_model[keep].sum())
            copy_err += float(per_copy[keep].sum())
            moving += int(keep.sum())
            total += len(keep)
    figures["moving_steps"] = moving / max(1, total)
    if not moving:  # nothing moves in the held-out frames: copying them is exact, and nothing is to be learnt
        figures["one_step"] = float("nan")
        return True
    ratio = model_err / copy_err
    figures["one_step"] = ratio if math.isfinite(ratio) else float("inf")
    return math.isfinite(ratio) and ratio < th.max_one_step


@torch.no_grad()
def _multi_step(model: LagNetViP, held_out: list[datasets.Dataset], th: Thresholds, figures: dict[str, float]) -> bool:
    """The newest frame predicted 1 to ``k`` steps ahead from every held-out observation (the episode's real
    actions) against the model's own chart drifting at the encoded velocity (no acceleration) and against
    copying the start's newest frame, on the pairs that move visibly (see the module docstring)."""
    k_max = max(1, math.ceil(th.multi_step_time / model.config.dt - 1e-9))
    figures["multi_step_steps"] = k_max
    err = {"model": 0.0, "copy": 0.0, "drift": 0.0}
    moving = 0
    device = _device(model)
    n, dt = model.config.q_dim, model.config.dt
    for ep in held_out:
        for i in range(len(ep)):
            obs = torch.from_numpy(np.ascontiguousarray(ep.obs[i])).to(device)  # (T, 3, H, W)
            acts = torch.from_numpy(np.ascontiguousarray(ep.actions[i])).float().reshape(len(obs) - 1, -1).to(device)
            if len(obs) < 2:
                continue
            z, history = model.encode_window(obs[:-1])  # every start at once: (S, L), (S, 2, n)
            for s in range(len(obs) - 1):
                k = min(k_max, len(obs) - 1 - s)
                zs = model.rollout(z[s : s + 1], acts[None, s : s + k])
                pred = model.codec.decode_rollout(zs, history[s : s + 1])[0, 1:, -1]  # (k, H, W)
                lags = torch.arange(1, k + 1, dtype=z.dtype, device=device)[:, None]
                free = z[s : s + 1]
                if model.angles:  # the chart's configuration at constant velocity
                    drifting = torch.cat([free[:, :n] + lags * dt * free[:, n:], free[:, n:].expand(k, n)], dim=1)
                    drift = model.codec.decode_rollout(torch.cat([free, drifting])[None], history[s : s + 1])[0, 1:, -1]
                else:  # a euclidean latent has no configuration to drift: only copying is the reference
                    drift = None
                target = obs[s + 1 : s + 1 + k, -1].float() / 255.0
                start = obs[s, -1].float() / 255.0
                e_copy = (start - target).square().flatten(1).mean(1)
                keep = e_copy > th.multi_moving
                moving += int(keep.sum())
                err["copy"] += float(e_copy[keep].sum())
                err["model"] += float((pred - target).square().flatten(1).mean(1)[keep].sum())
                if drift is not None:
                    err["drift"] += float((drift - target).square().flatten(1).mean(1)[keep].sum())
    figures["multi_step_pairs"] = moving
    if not moving:  # nothing moves visibly over the horizon either
        figures.update(multi_step=float("nan"), multi_step_copy=float("nan"))
        return True
    copy = err["model"] / err["copy"]
    figures["multi_step_copy"] = copy if math.isfinite(copy) else float("inf")
    copy_ok = math.isfinite(copy) and copy < th.max_multi_step_copy
    if not model.angles:
        figures["multi_step"] = float("nan")
        return copy_ok
    ratio = err["model"] / max(err["drift"], 1e-30)
    figures["multi_step"] = ratio if math.isfinite(ratio) else float("inf")
    return math.isfinite(ratio) and ratio < th.max_multi_step and copy_ok


def encoded_rewards(model: LagNetViP, episodes: list[datasets.Dataset]) -> tuple[torch.Tensor, torch.Tensor,
                                                                                   torch.Tensor]:
    """Every step of ``episodes`` as the reward head reads it: the encoded latent of the observation the
    step starts from (``model.encode_window``, as the agent and the dream encode it), its input and the
    real reward the episode holds (its own task's, :func:`observed_task`): ``z (S, L)``, ``u (S, m)``,
    ``r (S,)``, on the model's device."""
    device = _device(model)
    zs, us, rs = [], [], []
    for ep in episodes:
        for i in range(len(ep)):
            obs = torch.from_numpy(np.ascontiguousarray(ep.obs[i][:-1])).to(device)  # (T - 1, 3, H, W)
            zs.append(model.encode_window(obs)[0])
            us.append(torch.from_numpy(np.ascontiguousarray(ep.actions[i])).float().reshape(len(obs), -1).to(device))
        rs.append(_episode_rewards(ep).to(device))
    latent = model.config.latent_dim
    if not zs:
        return torch.zeros(0, latent), torch.zeros(0, model.config.action_dim), torch.zeros(0)
    return torch.cat(zs), torch.cat(us), torch.cat(rs)


def _episode_rewards(ep: datasets.Dataset) -> torch.Tensor:
    """The real rewards of ``ep``'s steps, trajectory after trajectory (the first column of per-task
    rewards: a loop's episode holds its own task's alone): ``(S,)``."""
    r = torch.from_numpy(np.ascontiguousarray(ep.rewards)).float()
    return r.reshape(r.shape[0] * r.shape[1], -1)[:, 0]


def _reward(model: LagNetViP, episodes: list[datasets.Dataset], held_out: list[datasets.Dataset], th: Thresholds,
            figures: dict[str, float]) -> bool:
    """The reward head's mean squared error on the held-out tails' real rewards, over the variance of the
    real rewards of ``episodes`` (what the head was fitted on)."""
    z, u, r = encoded_rewards(model, held_out)
    task = observed_task(model, held_out)
    fitted = [_episode_rewards(ep) for ep in episodes]
    fitted = torch.cat(fitted) if fitted else torch.zeros(0)
    if not len(r) or len(fitted) < 2:
        figures["reward"] = float("nan")
        return True
    error = float((model.reward(z, u, task=task) - r).square().mean())
    variance = max(float(fitted.double().var()), 1e-12)
    ratio = error / variance
    figures["reward"] = ratio if math.isfinite(ratio) else float("inf")
    return math.isfinite(ratio) and ratio < th.max_reward_error


def _energy_scale(model: LagNetViP, enc: _Encoded, episodes: list[datasets.Dataset], th: Thresholds,
                  figures: dict[str, float]) -> bool:
    """The potential's scale relative to the inertia's, from the learned energy balance along the episodes."""
    from world_model.control.energy import input_matrix

    dyn = model.dynamics
    n, k = model.config.q_dim, max(th.energy_lag, math.ceil(th.energy_time / model.config.dt - 1e-9))
    d_kin, d_pot, work = [], [], []
    actions = [torch.from_numpy(np.ascontiguousarray(ep.actions[i])).float().to(_device(model))
               for ep in episodes for i in range(len(ep))]
    for z, u in zip(enc.z, actions, strict=True):
        if len(z) <= k:
            continue
        q, qd = z[:, :n], z[:, n:]
        d, _ = dyn.inertia(q)
        v, _ = dyn.potential(q)
        kin = 0.5 * torch.einsum("bi,bij,bj->b", qd, d, qd)
        # the work of the learned input over each step: B(q) u at the step's mean configuration times dq
        dq = model.wrap(q[1:] - q[:-1])  # revolute coordinates' differences on the circle
        b = input_matrix(model, q[:-1] + 0.5 * dq)  # (T - 1, n, m), at each step's mean configuration
        step_work = torch.einsum("bi,bim,bm->b", dq, b, u)
        cum = torch.cat([step_work.new_zeros(1), torch.cumsum(step_work, 0)])
        d_kin.append(kin[k:] - kin[:-k])
        d_pot.append(v[k:] - v[:-k])
        work.append(cum[k:] - cum[:-k])
    if not d_kin:
        figures.update(v_scale=float("nan"), b_scale=float("nan"), energy_r2=float("nan"))
        return True
    y = torch.cat(d_kin).double().cpu().numpy()
    x = np.stack([-torch.cat(d_pot).double().cpu().numpy(), torch.cat(work).double().cpu().numpy()], axis=1)
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        figures.update(v_scale=float("nan"), b_scale=float("nan"), energy_r2=0.0)
        return False
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    rss = float((resid * resid).sum())
    r2 = 1.0 - rss / max(float((y * y).sum()), 1e-30)
    # the standard error of c_V; each difference over k steps overlaps its k - 1 neighbours, which
    # inflates the least squares variance about k-fold. A fit the data do not determine (a motion that
    # hardly changes V) cannot fail the check.
    sigma2 = rss / max(len(y) - 2, 1)
    se = math.sqrt(max(k * sigma2 * float(np.linalg.pinv(x.T @ x)[0, 0]), 0.0))
    figures.update(v_scale=float(coef[0]), b_scale=float(coef[1]), energy_r2=r2, v_scale_se=se)
    off = abs(float(coef[0]) - 1.0)
    return off <= th.v_scale or off <= th.v_scale_sigmas * se


def observed_task(model: LagNetViP, episodes: list[datasets.Dataset]) -> str | None:
    """The model's task whose rewards ``episodes`` hold (their ``meta["task"]``), for its heads' ``task=``:
    None (the first) for a model of one task."""
    return episodes_task(model, episodes).name if len(model.tasks) > 1 else None


def episodes_task(model: LagNetViP, episodes: list[datasets.Dataset], task: str | None = None):
    """The task of the episodes (a :class:`lagnet_envs.tasks.Task` of the model's system): ``task`` by name,
    else the one the episodes' ``meta["task"]`` names (a loop's episodes record it), else the system's first."""
    from lagnet_envs.tasks import task_for

    if task is None:
        named = {ep.meta.get("task") for ep in episodes} - {None}
        task = named.pop() if len(named) == 1 else None
    return task_for(model.config.system, task=task)


def controller_goal(model: LagNetViP, episodes: list[datasets.Dataset], task: str | None = None) -> torch.Tensor:
    """The configuration the task's controllers drive to (:func:`world_model.control.energy.task_goal`): the
    task's declared ``goal_state`` rendered and encoded, else the learned potential's maximum. ``(n,)``"""
    from world_model.control.energy import task_goal

    return task_goal(model, episodes_task(model, episodes, task)).q


def _goal_gap(model: LagNetViP, enc: _Encoded, goal: torch.Tensor) -> float:
    from world_model.control.base import revolute_joints

    revolute = torch.tensor(revolute_joints(model))
    q = torch.cat(enc.q)  # (F, n): every frame's configuration
    if not bool(revolute.any()) or not len(q):
        return float("nan")
    goal = goal.cpu().to(q.dtype)
    apart = wrap_angle(q[:, revolute] - goal[revolute]).abs().amax(-1)  # the farthest revolute joint, per frame
    return float(apart.min()) if bool(torch.isfinite(apart).any()) else float("inf")


@torch.no_grad()
def goal_gap(model: LagNetViP, episodes: list[datasets.Dataset], *, task: str | None = None) -> float:
    """How far the goal of the task's controllers (:func:`controller_goal`: the task's declared goal state
    as the chart encodes its image, else the learned potential's maximum over the revolute joints) lies
    from the nearest encoded frame of ``episodes``: the smallest over the frames of the largest revolute
    joint's angle to the goal (rad, in ``[0, pi]``; prismatic joints, whose goal the controllers' position
    terms reach, are not compared). ``task``: by name (None: :func:`episodes_task`). NaN for a model
    without an angle chart, a Lagrangian or a revolute joint, or without frames; reads frames only, no
    true state."""
    return goal_outside_data(model, episodes, task=task).gap


class GoalGap(NamedTuple):
    """What :func:`goal_outside_data` found: ``outside`` (the gap exceeds the threshold), the ``gap`` (rad) and
    the fastest encoded revolute speed of the data (``max_speed``, rad/s; NaN where the gap is)."""

    outside: bool
    gap: float
    max_speed: float


@torch.no_grad()
def goal_outside_data(model: LagNetViP, episodes: list[datasets.Dataset], *,
                      thresholds: Thresholds = DEFAULT_THRESHOLDS, task: str | None = None) -> GoalGap:
    """Whether the :func:`goal_gap` of ``model`` on ``episodes`` exceeds ``thresholds.max_goal_gap`` (the
    learned potential there is an extrapolation: the data must go there), the gap, and the data's fastest
    encoded revolute speed."""
    from world_model.control.base import revolute_joints

    if not _applies(model) == CHECKS or not episodes:
        return GoalGap(False, float("nan"), float("nan"))
    model.eval()
    enc = _Encoded(model, episodes)
    gap = _goal_gap(model, enc, controller_goal(model, episodes, task))
    n = model.config.q_dim
    revolute = torch.tensor(revolute_joints(model))
    speeds = torch.cat([z[:, n:][:, revolute] for z in enc.z]).abs()
    speed = float(speeds.max()) if speeds.numel() else float("nan")
    return GoalGap(bool(gap > thresholds.max_goal_gap), gap, speed)


def _applies(model: LagNetViP) -> tuple[str, ...]:
    if model.angles and isinstance(model.dynamics, LagrangianDynamics):
        return CHECKS
    return HELD_OUT_CHECKS


@torch.no_grad()
def check_chart(model: LagNetViP, episodes: list[datasets.Dataset], *,
                thresholds: Thresholds = DEFAULT_THRESHOLDS) -> CheckResult:
    """The chart's checks alone (``coverage``, ``velocity``, and ``explained`` where the thresholds switch it
    on): what an auto-encoder phase trains towards; the dynamics never train on a chart that fails
    ``coverage`` or ``velocity`` (:attr:`CheckResult.chart_ok`). A model without an angle chart passes
    (nothing applies)."""
    if not _applies(model) == CHECKS:
        return CheckResult({}, (), ())
    enc = _Encoded(model, episodes)
    figures: dict[str, float] = {}
    explained = thresholds.max_unexplained > 0
    failed = [name for name, ok in (("coverage", _coverage(model, enc, thresholds, figures)),
                                    ("velocity", _velocity(model, enc, thresholds, figures)),
                                    ("explained", _explained(model, enc, thresholds, figures) if explained else True))
              if not ok]
    return CheckResult(figures, tuple(failed), CHART_CHECKS + (("explained",) if explained else ()))


@torch.no_grad()
def check_model(model: LagNetViP, episodes: list[datasets.Dataset], held_out: list[datasets.Dataset], *,
                thresholds: Thresholds = DEFAULT_THRESHOLDS) -> CheckResult:
    """Check a fitted ``model`` on the run's own episodes, with no true state (see the module docstring).

    Args:
        model: the fitted model (left in eval mode).
        episodes: the episodes it was fitted on (their frames and actions are read; their states are not).
        held_out: episodes (tails) it never trained on, for ``one_step`` and ``reward``; none: those are not
            checked.
        thresholds: where each check fails.

    Raises:
        ValueError: ``episodes`` is empty.
    """
    if not episodes:
        raise ValueError("check_model needs at least one episode of the run's frames")
    model.eval()
    applies = _applies(model)
    figures: dict[str, float] = {}
    failed: list[str] = []
    if applies == CHECKS:
        enc = _Encoded(model, episodes)
        if not _coverage(model, enc, thresholds, figures):
            failed.append("coverage")
        if not _velocity(model, enc, thresholds, figures):
            failed.append("velocity")
        if thresholds.max_unexplained > 0 and not _explained(model, enc, thresholds, figures):
            failed.append("explained")
    if held_out and not _one_step(model, held_out, thresholds, figures):
        failed.append("one_step")
    if held_out and thresholds.multi_step_time > 0 and not _multi_step(model, held_out, thresholds, figures):
        failed.append("multi_step")
    if held_out and not _reward(model, episodes, held_out, thresholds, figures):
        failed.append("reward")
    if applies == CHECKS and not _energy_scale(model, enc, episodes, thresholds, figures):
        failed.append("v_scale")
    if applies == CHECKS:
        figures["goal_gap"] = _goal_gap(model, enc, controller_goal(model, episodes))
    on = {"explained": thresholds.max_unexplained > 0, "multi_step": thresholds.multi_step_time > 0}
    checked = tuple(c for c in applies if (c not in HELD_OUT_CHECKS or held_out) and on.get(c, True))
    return CheckResult(figures, tuple(failed), checked)
