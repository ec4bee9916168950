"""Evaluation on held-out trajectories: per-step pixel error, energy drift, latent quality.

Every figure the README quotes comes from :func:`evaluate` (``lagnet evaluate``), written as
JSON with a PNG plot of error against rollout step and a GIF of true and predicted frames.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lagnet_envs import datasets, systems
from world_model.model.checkpoint import atomic_paths
from world_model.model.coordinates import configuration_features
from world_model.model.joints import joint_layout
from world_model.model.lagnetvip import LagNetViP
from world_model.model.presets import evaluation

__all__ = [
    "EvalConfig", "evaluate", "rollout_errors", "energy_drift", "angle_r2", "angle_recovery", "valid_horizon",
    "eval_data", "encode_observations", "HORIZONS", "WINDOWS", "plot_error_curves", "write_gif",
]

#: Rollout steps evaluated per system (:func:`world_model.model.presets.evaluation`).
HORIZONS = systems.view(lambda s: evaluation(s.name).horizon)
#: Reported windows of rollout steps per system, ``(first, last)`` inclusive.
WINDOWS = systems.view(lambda s: evaluation(s.name).windows)
#: The valid prediction horizon counts the steps before the per-step MSE first exceeds this.
VALID_MSE = 1e-2
EVAL_SEED_OFFSET = 10_000  # evaluation data never shares a seed with training data


@dataclass(frozen=True)
class EvalConfig:
    num_trajectories: int = 1000
    horizon: int | None = None  # rollout steps; None: HORIZONS[system]
    energy_steps: int = 100
    batch_size: int = 250
    gif_trajectories: int = 4


def eval_data(
    model: LagNetViP, *, num_trajectories: int, horizon: int, init: str | None = None
) -> datasets.Dataset:
    """Held-out trajectories of ``horizon + 1`` observations, from the training distribution.

    They are generated like the model's training data (policy, start states) but from the
    seed ``data.seed + 10,000``, so no trajectory was seen in training, and long enough for
    rollouts beyond the training horizon. ``init="env"`` draws the start states from the
    real environment's own reset distribution instead (what the dream resets into).
    """
    d = model.run_config.data
    return datasets.generate(
        model.config.system, num_trajectories, horizon + 1, policy=d.policy, init=init or d.init, task=d.task,
        seed=d.seed + EVAL_SEED_OFFSET,
    )


def _device(model: LagNetViP) -> torch.device:
    """Where ``model`` runs (the evaluation follows it); the CPU for a stand-in without parameters."""
    params = getattr(model, "parameters", None)
    first = next(iter(params()), None) if params is not None else None
    return torch.device("cpu") if first is None else first.device


def _tensor(model: LagNetViP, x: np.ndarray) -> torch.Tensor:
    """``x`` as a tensor on ``model``'s device (the evaluation runs where the model is)."""
    return torch.from_numpy(np.ascontiguousarray(x)).to(_device(model))


def valid_horizon(curve: np.ndarray, threshold: float = VALID_MSE) -> int:
    """Steps before the per-step error ``curve (K,)`` (step 1 first) first exceeds ``threshold``
    (``K`` if it never does)."""
    over = np.flatnonzero(np.asarray(curve) > threshold)
    return int(over[0]) if len(over) else len(curve)


#: Trajectories encoded at once by :func:`encode_observations` (bounds its memory).
ENCODE_TRAJECTORIES = 50


@torch.no_grad()
def encode_observations(model: LagNetViP, data: datasets.Dataset, *, fit: bool = True) -> torch.Tensor:
    """``model.encode`` of every observation of ``data``, ``(N, T, L)``: what encoding
    ``data.obs.reshape(N * T, ...)`` gives, but each frame encoded once.

    A joint model encodes frames one at a time, and the ``T`` observations of a trajectory
    (windows of ``data.frames``) hold only ``T + 2`` distinct frames: each is encoded once and
    each window's latent formed from them (:meth:`LagNetViP.window_latents`, no torques, as
    :meth:`LagNetViP.encode` assumes). ``fit=False`` skips the ``fitted`` velocity's refinement
    (for a caller that reads only ``q``). A euclidean model encodes each observation whole.
    """
    obs = data.obs
    n, t = obs.shape[:2]
    if not model.angles:
        flat = np.ascontiguousarray(obs.reshape(-1, *obs.shape[2:]))
        z = torch.cat([model.encode(_tensor(model, flat[i : i + 1000])) for i in range(0, len(flat), 1000)])
        return z.view(n, t, -1)
    return _window_latents(model, _frame_codes(model, data), fit=fit)


def _frame_codes(model: LagNetViP, data: datasets.Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """A joint model's coordinates and features of every frame of ``data``, ``(N, T + 2, n)``, ``(N, T + 2, e)``."""
    qs, extras = [], []
    for lo in range(0, len(data), ENCODE_TRAJECTORIES):
        frames = data.frames[lo : lo + ENCODE_TRAJECTORIES]  # (b, T + 2, H, W)
        x = _tensor(model, frames).float() / 255.0
        if x.shape[-1] != model.config.image_size:
            raise ValueError(f"frames of {x.shape[-1]} px, the model reads {model.config.image_size} px")
        q, extra = model.encode_frames(x)
        qs.append(q)
        extras.append(extra)
    return torch.cat(qs), torch.cat(extras)


def _window_latents(model: LagNetViP, codes: tuple[torch.Tensor, torch.Tensor], *, fit: bool) -> torch.Tensor:
    q, extra = codes
    return torch.cat([model.window_latents(q[lo : lo + ENCODE_TRAJECTORIES], extra[lo : lo + ENCODE_TRAJECTORIES],
                                           fit=fit) for lo in range(0, len(q), ENCODE_TRAJECTORIES)])


def _flat_latents(model: LagNetViP, data: datasets.Dataset, z: torch.Tensor | None, *, fit: bool) -> torch.Tensor:
    z = encode_observations(model, data, fit=fit) if z is None else z
    return z.reshape(-1, z.shape[-1])


@torch.no_grad()
def angle_recovery(
    model: LagNetViP, data: datasets.Dataset, *, z: torch.Tensor | None = None
) -> dict[str, list[float]]:
    """How well a joint model's ``z = (q, q_dot)`` recovers the true joint coordinates and velocities.

    For each revolute joint, over all observations of ``data``: the sign ``s`` and offset ``c``
    that best align ``q`` with the true angle ``theta`` (``q ~ s theta + c`` on the circle), the
    median of ``|wrap(q - s theta - c)|`` in degrees (``median_angle_error_deg``), and the
    correlation of ``q_dot`` with ``s theta_dot``. For each prismatic joint (whose ``q`` is
    metric, the camera fixing its scale and direction) the offset ``c`` (the median of ``q - x``)
    and the median of ``|q - x - c|`` in cm (``median_position_error_cm``). ``velocity_corr`` and
    ``sign`` have one entry per joint, in the order of ``q``.

    ``z``: the latents of ``data``'s observations, ``(N, T, L)``, if already encoded
    (:func:`encode_observations`).
    """
    z = _flat_latents(model, data, z, fit=True).double().cpu().numpy()
    n = model.config.q_dim
    states = data.states.reshape(-1, data.states.shape[-1])
    out: dict[str, list[float]] = {"median_angle_error_deg": [], "velocity_corr": [], "sign": []}
    revolute = model.revolute
    for i in range(n):
        q, qd, theta, theta_dot = z[:, i], z[:, n + i], states[:, i], states[:, n + i]
        if not revolute[i]:
            diff = q - theta
            err = float(np.median(np.abs(diff - np.median(diff))))  # the offset: a median, robust to folds
            out.setdefault("median_position_error_cm", []).append(100 * err)
            out["velocity_corr"].append(float(np.corrcoef(qd, theta_dot)[0, 1]) if qd.std() > 0 else 0.0)
            out["sign"].append(1.0)
            continue
        best = None
        for sign in (1.0, -1.0):
            diff = q - sign * theta
            offset = np.arctan2(np.sin(diff).mean(), np.cos(diff).mean())  # circular mean
            err = np.abs(np.angle(np.exp(1j * (diff - offset))))
            if best is None or np.median(err) < best[0]:
                best = (float(np.median(err)), sign)
        err, sign = best
        corr = float(np.corrcoef(qd, sign * theta_dot)[0, 1]) if qd.std() > 0 else 0.0
        out["median_angle_error_deg"].append(float(np.degrees(err)))
        out["velocity_corr"].append(corr)
        out["sign"].append(sign)
    return out


@torch.no_grad()
def rollout_errors(model: LagNetViP | None, data: datasets.Dataset, *, batch_size: int = 250) -> np.ndarray:
    """Mean squared pixel error (images in [0, 1], mean per pixel) at rollout steps 1..K.

    ``model=None`` is the baseline that copies the first observation.

    Returns:
        ``(K,)``.
    """
    return _step_errors(model, data, batch_size=batch_size)[1:]


def _step_errors(model: LagNetViP | None, data: datasets.Dataset, *, batch_size: int) -> np.ndarray:
    """:func:`rollout_errors` from step 0 on, ``(K + 1,)``: step 0 is the reconstruction of the
    first observation (0 for the copying baseline)."""
    obs, actions = data.obs, data.actions  # (N, K+1, 3, H, W), (N, K, 1)
    sums = np.zeros(obs.shape[1])
    for lo in range(0, len(data), batch_size):
        if getattr(model, "angles", False):  # a joint model (not a stand-in with only predict)
            sums += _joint_step_errors(model, data.frames[lo : lo + batch_size], actions[lo : lo + batch_size])
            continue
        if model is None:
            sums += _copy_step_errors(data.frames[lo : lo + batch_size], frames_per_obs=obs.shape[2])
            continue
        o = torch.from_numpy(np.ascontiguousarray(obs[lo : lo + batch_size])).float().to(_device(model)) / 255.0
        pred = model.predict(o[:, 0], _tensor(model, actions[lo : lo + batch_size]))
        sums += ((pred - o) ** 2).mean(dim=(2, 3, 4)).sum(0).cpu().numpy()
    return sums / len(data)


#: Trajectories whose per-frame errors are computed at once (each row's mean does not depend on it;
#: 10 trajectories of 103 frames keep the differences in cache: 4x faster than a batch of 250).
ERROR_TRAJECTORIES = 10


def _copy_step_errors(frames: np.ndarray, *, frames_per_obs: int = 3) -> np.ndarray:
    """:func:`_step_errors`' sums for the baseline that copies the first observation, from the
    trajectory's frames ``(b, K + 3, H, W)``: observation ``k`` against observation 0 is the mean
    over its ``j``-th frames of frame ``k + j`` against frame ``j``."""
    rows = []
    for lo in range(0, len(frames), ERROR_TRAJECTORIES):  # a few MB at a time: in cache, not paged in
        f = torch.from_numpy(np.ascontiguousarray(frames[lo : lo + ERROR_TRAJECTORIES])).float() / 255.0
        steps = f.shape[1] - frames_per_obs + 1  # K + 1
        rows.append(sum((f[:, j : j + steps] - f[:, j : j + 1]).square_().mean(dim=(2, 3))
                        for j in range(frames_per_obs)) / frames_per_obs)  # (b, K + 1)
    return torch.cat(rows).sum(0).double().numpy()


def _joint_step_errors(model: LagNetViP, frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """:func:`_step_errors`' sums for a joint model, frame by frame: its predicted observation
    ``k`` holds the drawings of configurations ``k - 2 .. k``, each frame of a trajectory appears in
    three observations, so each frame's error is computed once and an observation's is the mean
    of its three frames' (equal to the whole observation's mean up to float rounding)."""
    f = _tensor(model, frames).float() / 255.0  # (b, K + 3, H, W)
    pred = model.predict(f[:, : model.config.frames], _tensor(model, actions))  # (b, K + 1, 3, H, W)
    drawn = torch.cat([pred[:, :, 0], pred[:, -1, 1:]], dim=1)  # (b, K + 3, H, W)
    per_frame = torch.cat([(d - x).square_().mean(dim=(2, 3)) for d, x in  # (b, K + 3), in cache
                           zip(drawn.split(ERROR_TRAJECTORIES), f.split(ERROR_TRAJECTORIES), strict=True)])
    per_obs = per_frame.unfold(1, model.config.frames, 1).mean(-1)  # (b, K + 1)
    return per_obs.sum(0).double().cpu().numpy()


@torch.no_grad()
def energy_drift(
    model: LagNetViP, data: datasets.Dataset, *, steps: int = 100, method: str | None = None,
    z0: torch.Tensor | None = None,
) -> float:
    """Relative energy drift of free (zero-torque) latent rollouts of the learned Lagrangian.

    ``mean_i |E_i(steps) - E_i(0)| / std_i E_i(0)``: the drift after ``steps`` periods in
    units of the spread of energies over the start states (0 is perfect conservation).
    ``z0``: the encoded first observations, if already encoded.
    """
    from world_model.model.integrators import integrate

    z = model.encode(_tensor(model, data.obs[:, 0])) if z0 is None else z0
    e0 = model.energy(z)
    method = method or model.config.integrator
    for _ in range(steps):
        z = integrate(model.dynamics, z, None, model.config.dt, method=method)
    e1 = model.energy(z)
    drift = (e1 - e0).abs()
    drift = torch.where(torch.isfinite(drift), drift, torch.full_like(drift, float("inf")))
    return float(drift.mean() / e0.std().clamp_min(1e-12))


@torch.no_grad()
def angle_r2(model: LagNetViP, data: datasets.Dataset, *, z: torch.Tensor | None = None) -> float:
    """R^2 of the best linear map from the learned ``q`` (an angle model's ``(cos q, sin q)``, and
    positions as they are) to ``(cos, sin)`` of the true angles (and the true positions).

    Fitted by least squares on the first half of the observations, scored on the second.
    ``z``: as :func:`angle_recovery`'s (only its ``q`` is read).
    """
    z = _flat_latents(model, data, z, fit=False)
    # An angle model's q is a point on the circle: its linear features are (cos q, sin q); a
    # position's is itself.
    n_q = data.states.shape[-1] // 2
    angles = data.states[..., :n_q].reshape(-1, n_q)
    revolute = joint_layout(data.system).revolute  # the true coordinates' kinds
    q_dim = model.config.q_dim
    if all(revolute):
        q = (model.latent_observation(z)[:, : 2 * q_dim] if model.angles else z[:, :q_dim])
        target = np.concatenate([np.cos(angles), np.sin(angles)], axis=1)
    else:
        q = configuration_features(z[:, :q_dim], model.revolute) if model.angles else z[:, :q_dim]
        target = configuration_features(angles, revolute)
    q = q.double().cpu().numpy()
    features = np.concatenate([q, np.ones((len(q), 1))], axis=1)
    half = len(q) // 2
    coef, *_ = np.linalg.lstsq(features[:half], target[:half], rcond=None)
    resid = target[half:] - features[half:] @ coef
    total = target[half:] - target[half:].mean(0)
    return float(1.0 - (resid**2).sum() / (total**2).sum())


def _curves(
    models: dict[str, LagNetViP], data: datasets.Dataset, batch_size: int
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Each model's rollout errors (and the copying baseline's) and reconstruction error, from one
    rollout each (step 0 of a rollout is the reconstruction)."""
    steps = {name: _step_errors(m, data, batch_size=batch_size) for name, m in models.items()}
    curves = {name: e[1:] for name, e in steps.items()}
    curves["copy_last"] = rollout_errors(None, data, batch_size=batch_size)
    return curves, {name: float(e[0]) for name, e in steps.items()} | {"copy_last": 0.0}


def plot_error_curves(path: Path, curves: dict[str, np.ndarray], *, train_horizon: int, system: str) -> None:
    """A PNG of pixel MSE against rollout step, one curve per model, the training horizon dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curve in curves.items():
        ax.plot(np.arange(1, len(curve) + 1), curve, marker="o", ms=3, label=name)
    ax.axvline(train_horizon + 0.5, color="gray", ls="--", lw=1)
    ax.set_xlabel("rollout step")
    ax.set_ylabel("pixel MSE")
    ax.set_yscale("log")
    ax.set_title(f"{system}: prediction error vs step (dashed: training horizon)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


_plot = plot_error_curves  # the name it had before it was public


def write_gif(path: Path, rows: list[np.ndarray], *, scale: int = 4, fps: int = 5) -> None:
    """Write a GIF whose frames stack the given sequences side by side.

    Args:
        rows: each ``(T, H, W)`` float in [0, 1] or uint8; shown left to right, 2 px apart.
    """
    import imageio.v2 as imageio

    seqs = [np.asarray(r, dtype=np.float32) / (255.0 if np.asarray(r).dtype == np.uint8 else 1.0) for r in rows]
    t = min(len(s) for s in seqs)
    h = seqs[0].shape[1]
    gap = np.full((t, h, 2), 0.5, np.float32)
    strip = np.concatenate([x for s in seqs for x in (s[:t], gap)][:-1], axis=2)
    frames = (np.clip(strip, 0, 1) * 255).astype(np.uint8)
    frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)


@torch.no_grad()
def evaluate(
    model: LagNetViP,
    out_dir: str | os.PathLike | None = None,
    *,
    config: EvalConfig = EvalConfig(),
    baselines: dict[str, LagNetViP] | None = None,
) -> dict[str, Any]:
    """Evaluate ``model`` (and ``baselines``, e.g. the latent MLP) on held-out trajectories.

    Writes ``metrics.json``, ``error_vs_step.png`` and ``rollout.gif`` into ``out_dir``.

    Returns:
        The metrics: per-step MSE for each model and for copying the last observation,
        their means in range / extrapolated, energy drift per integrator, angle R^2.
    """
    model.eval()
    system = model.config.system
    for name, other in (baselines or {}).items():
        if other.config.system != system:
            raise ValueError(f"baseline {name!r} is a model of the {other.config.system}, not the {system}")
    horizon = config.horizon or HORIZONS[system]
    train_horizon = model.run_config.data.horizon - 1  # steps seen in training
    models = {"lagnetvip": model, **{name: other.eval() for name, other in (baselines or {}).items()}}
    data = eval_data(model, num_trajectories=config.num_trajectories, horizon=horizon)
    curves, recon = _curves(models, data, config.batch_size)
    windows = [(lo, min(hi, horizon)) for lo, hi in WINDOWS[system] if lo <= horizon]

    def summary(curve: np.ndarray, recon: float) -> dict[str, Any]:
        s = {"per_step": [float(x) for x in curve], "mean": float(curve.mean()),
             "mean_in_range": float(curve[:train_horizon].mean()), "reconstruction": recon,
             "valid_horizon": valid_horizon(curve),
             "windows": {f"{lo}-{hi}": float(curve[lo - 1 : hi].mean()) for lo, hi in windows}}
        if horizon > train_horizon:
            s["mean_extrapolated"] = float(curve[train_horizon:].mean())
        return s

    metrics: dict[str, Any] = {
        "system": system,
        "checkpoint_config": model.run_config.name,
        "coordinates": model.config.coordinates,
        "num_trajectories": config.num_trajectories,
        "horizon": horizon,
        "train_horizon": train_horizon,
        "valid_mse": VALID_MSE,
        "mse": {name: summary(c, recon[name]) for name, c in curves.items()},
    }
    if model.angles:  # each frame encoded once for both measures; velocities refined only where read
        codes = _frame_codes(model, data)
        metrics["angle_r2"] = angle_r2(model, data, z=_window_latents(model, codes, fit=False))
        first = tuple(c[:200] for c in codes)
        metrics["angle_recovery"] = angle_recovery(model, data.subset(slice(0, 200)),
                                                   z=_window_latents(model, first, fit=True))
    else:
        metrics["angle_r2"] = angle_r2(model, data)
    # The real environment's own reset distribution (what LagDream-v0 resets into).
    reset = eval_data(model, num_trajectories=config.num_trajectories, horizon=horizon, init="env")
    reset_curves, reset_recon = _curves(models, reset, config.batch_size)
    metrics["env_reset"] = {"mse": {name: summary(c, reset_recon[name]) for name, c in reset_curves.items()}}
    if model.angles:
        metrics["env_reset"]["angle_recovery"] = angle_recovery(model, reset.subset(slice(0, 200)))
    if model.config.transition == "lagrangian":
        with torch.no_grad():  # the start states, encoded once for the three integrators
            z0 = model.encode(_tensor(model, data.obs[:, 0]))
        metrics["energy_drift"] = {
            # null for a single trajectory: the drift is in units of the spread of start energies
            m: energy_drift(model, data, steps=config.energy_steps, method=m, z0=z0) if len(data) > 1 else None
            for m in ("euler", "semi_implicit", "rk4")
        }
        metrics["energy_steps"] = config.energy_steps
    if out_dir is not None:
        out = Path(out_dir)
        k = min(config.gif_trajectories, len(data))
        pred = model.predict(_tensor(model, np.array(data.obs[:k, 0])),  # a copy: obs may be read-only
                             _tensor(model, data.actions[:k])).cpu().numpy()  # (k, K+1, 3, H, W)
        rows = []
        for i in range(k):  # the newest frame of each observation: truth above, prediction below
            rows += [data.obs[i, :, -1], pred[i, :, -1]]
        # All three or none, each replaced atomically (a failure leaves earlier results intact).
        with atomic_paths(out / "metrics.json", out / "error_vs_step.png", out / "rollout.gif") as (js, png, gif):
            js.write_text(json.dumps(metrics, indent=2))
            _plot(png, curves, train_horizon=train_horizon, system=system)
            write_gif(gif, rows)
    return metrics


def summary_lines(metrics: dict[str, Any]) -> list[str]:
    """The headline numbers of :func:`evaluate`'s metrics, one line each (``lagnet evaluate``/``demo``)."""
    lines = [f"held-out trajectories: {metrics['num_trajectories']}, {metrics['horizon']} rollout steps "
             f"(trained on {metrics['train_horizon']}); pixel MSE per pixel; horizon: steps until the "
             f"per-step MSE first exceeds {metrics['valid_mse']:g}"]
    for label, block in (("wide starts", metrics), ("the env's reset distribution", metrics["env_reset"])):
        lines.append(f"{label}:")
        for name, s in block["mse"].items():
            windows = "  ".join(f"steps {w} {v:.2e}" for w, v in s["windows"].items())
            recon = f"recon {s['reconstruction']:.2e}  " if name != "copy_last" else ""
            lines.append(f"  {name:>10}: {recon}{windows}  horizon {s['valid_horizon']}")
        if "angle_recovery" in block:
            rec = block["angle_recovery"]
            position = "".join(f"{x:.2f} cm, " for x in rec.get("median_position_error_cm", []))
            lines.append(("  coordinates" if position else "  angles") + ": median error " + position
                         + ", ".join(f"{x:.2f}" for x in rec["median_angle_error_deg"])
                         + " deg; q_dot correlation " + ", ".join(f"{x:.4f}" for x in rec["velocity_corr"]))
    lines.append(f"angle R^2 of a linear map of q: {metrics['angle_r2']:.3f}")
    if "energy_drift" in metrics:
        lines.append(f"energy drift of free rollouts ({metrics['energy_steps']} steps): " + ", ".join(
            f"{k} {'n/a' if v is None else f'{v:.4f}'}" for k, v in metrics["energy_drift"].items()))
    return lines


def save_frames_png(path: str | os.PathLike, frames: np.ndarray, *, scale: int = 3) -> None:
    """A grid picture of frames ``(rows, cols, H, W)`` uint8, one trajectory per row."""
    import imageio.v2 as imageio

    rows, cols, h, w = frames.shape
    grid = np.full((rows * (h + 2), cols * (w + 2)), 128, np.uint8)
    for r in range(rows):
        for c in range(cols):
            grid[r * (h + 2) : r * (h + 2) + h, c * (w + 2) : c * (w + 2) + w] = frames[r, c]
    imageio.imwrite(path, grid.repeat(scale, 0).repeat(scale, 1))
