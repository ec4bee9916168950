"""``lagnet inspect``: the physics a LagNetViP recovered, against the true system's.

A Lagrangian is defined up to a factor (``a L`` has the same motion as ``L``, with forces
``a tau``), and a joint model's coordinates are the true ones up to its encoder's chart: per
revolute joint a sign and an offset, per prismatic joint an offset (the decoder's fixed camera
scale and direction make the position metric). So the learned mass matrix ``D``, potential
``V`` and input matrix ``B`` can equal the true ones only after that gauge: with
``q = s theta + c`` (``S = diag(s)``, ``s = 1`` for a prismatic joint), ``S D(q) S = a D_true(theta)``,
``V(q) = a V_true(theta) + const`` and ``S B(q) = a B_true(theta)``.

:func:`physics_report` finds ``s`` and ``c`` from encoded frames of known configurations
(circular means, as :func:`world_model.evaluate.angle_recovery`), fits the one scale ``a`` on
``D`` (least squares), and reports, over the configurations, the median relative error of each
quantity under that common scale:

- ``D``: ``||S D S - a D_true||_F / ||a D_true||_F`` per configuration;
- ``V``: ``|V - mean V - a (V_true - mean V_true)| / (a (max V_true - min V_true))``
  (relative to the potential's range: a pointwise ratio is undefined where ``V_true`` is 0);
- ``B``: ``||S B - a B_true|| / ||a B_true||``.

Each quantity's own least-squares scale is reported beside ``a`` (they agree when the
learned Lagrangian is the true one up to its gauge), and so is the learned potential's
maximum (the goal of :mod:`world_model.control`) in true coordinates.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lagnet_envs import datasets, physics
from world_model.checkpoint import atomic_paths
from world_model.control import input_matrix, potential_maximum
from world_model.lagrangian import LagrangianDynamics
from world_model.model import LagNetViP

__all__ = ["joint_gauge", "learned_quantities", "physics_report", "plot_report", "inspect"]


def joint_gauge(q: np.ndarray, theta: np.ndarray, *, revolute: bool = True) -> tuple[float, float, float]:
    """Sign ``s`` and offset ``c`` with ``q ~ s theta + c`` on the circle, and the median error (rad).

    ``q``, ``theta``: one joint's model and true angles ``(N,)``. A prismatic joint
    (``revolute=False``): ``s = 1``, ``c`` the median of ``q - theta``, the median error in its units.
    """
    if not revolute:
        diff = q - theta
        offset = float(np.median(diff))
        return 1.0, offset, float(np.median(np.abs(diff - offset)))
    best: tuple[float, float, float] | None = None
    for sign in (1.0, -1.0):
        diff = q - sign * theta
        offset = float(np.arctan2(np.sin(diff).mean(), np.cos(diff).mean()))  # circular mean
        err = float(np.median(np.abs(np.angle(np.exp(1j * (diff - offset))))))
        if best is None or err < best[2]:
            best = (sign, offset, err)
    assert best is not None
    return best


@torch.no_grad()
def learned_quantities(model: LagNetViP, q: np.ndarray) -> dict[str, np.ndarray]:
    """The learned ``D (N, n, n)``, ``V (N,)`` and ``B (N, n, m)`` at model configurations ``q (N, n)``."""
    dyn = model.dynamics
    if not isinstance(dyn, LagrangianDynamics) or not model.angles:
        raise ValueError("inspect needs a Lagrangian angle model (coordinates='angles', transition='lagrangian')")
    qt = torch.as_tensor(q, dtype=torch.float32, device=next(model.parameters()).device)
    d, _ = dyn.inertia(qt)
    v, _ = dyn.potential(qt)
    b = input_matrix(model, qt)
    return {"D": d.double().cpu().numpy(), "V": v.double().cpu().numpy(), "B": b.double().cpu().numpy()}


def _lstsq_scale(learned: np.ndarray, true: np.ndarray) -> float:
    return float((learned * true).sum() / (true * true).sum())


def _to_model(theta: np.ndarray, sign: np.ndarray, offset: np.ndarray, revolute: tuple[bool, ...]) -> np.ndarray:
    q = sign * theta + offset
    return np.where(np.array(revolute), np.angle(np.exp(1j * q)), q)


def _in_true_frame(learned: dict[str, np.ndarray], sign: np.ndarray) -> dict[str, np.ndarray]:
    """``S D S``, ``V``, ``S B``: the learned quantities in the true coordinates' orientation."""
    s = np.diag(sign)
    return {"D": s @ learned["D"] @ s, "V": learned["V"], "B": s @ learned["B"]}


def _errors(lq: dict[str, np.ndarray], tq: dict[str, np.ndarray]) -> dict[str, Any]:
    a = _lstsq_scale(lq["D"], tq["D"])
    v, vt = lq["V"] - lq["V"].mean(), tq["V"] - tq["V"].mean()
    norm = lambda x: np.sqrt((x * x).sum(axis=(-2, -1)))  # noqa: E731
    err = {
        "D": norm(lq["D"] - a * tq["D"]) / norm(a * tq["D"]),
        "V": np.abs(v - a * vt) / (a * (vt.max() - vt.min())),
        "B": norm(lq["B"] - a * tq["B"]) / norm(a * tq["B"]),
    }
    return {
        "scale": a,
        "median_relative_error": {k: float(np.median(e)) for k, e in err.items()},
        "p90_relative_error": {k: float(np.quantile(e, 0.9)) for k, e in err.items()},
        "own_scale_over_common": {
            "D": 1.0, "V": _lstsq_scale(v, vt) / a, "B": _lstsq_scale(lq["B"], tq["B"]) / a,
        },
    }


def true_quantities(theta: np.ndarray, params: physics.Params) -> dict[str, np.ndarray]:
    """``lagnet_envs.physics``' ``D``, ``V`` and ``B`` at true configurations ``theta (N, n)``."""
    return {"D": physics.mass_matrix(theta, params), "V": physics.potential(theta, params),
            "B": physics.input_matrix(theta, params)}


@torch.no_grad()
def physics_report(model: LagNetViP, *, configurations: int = 2000, seed: int = 0) -> dict[str, Any]:
    """The learned ``D``, ``V``, ``B`` against the true ones after the gauge (see the module docstring).

    The configurations are the first observations of ``configurations`` trajectories from the
    wide start distribution (all angles uniform), rendered and encoded to find the gauge.
    """
    system = model.config.system
    params = physics.params_for(system)
    n = model.config.q_dim
    data = datasets.generate(system, configurations, 2, policy="zero", init="wide", seed=seed)
    theta = data.states[:, 0, :n]
    obs = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0])).to(next(model.parameters()).device)
    q_enc = model.encode(obs)[:, :n].double().cpu().numpy()
    revolute = model.revolute
    gauge = [joint_gauge(q_enc[:, i], theta[:, i], revolute=revolute[i]) for i in range(n)]
    sign = np.array([g[0] for g in gauge])
    offset = np.array([g[1] for g in gauge])
    lq = _in_true_frame(learned_quantities(model, _to_model(theta, sign, offset, revolute)), sign)
    report = _errors(lq, true_quantities(theta, params))
    report.update({
        "system": system,
        "configurations": configurations,
        "seed": seed,
        "gauge": {"sign": sign.tolist(), "offset_rad": offset.tolist(),
                  "median_encoder_error_deg": [float(np.degrees(g[2])) for g, r in zip(gauge, revolute, strict=True)
                                               if r]},
        "potential_maximum": _potential_maximum(model, params, sign, offset),
    })
    if not all(revolute):  # the positions' offsets and errors in their units (m)
        report["gauge"]["median_encoder_error_m"] = [g[2] for g, r in zip(gauge, revolute, strict=True) if not r]
    report["_gauge_arrays"] = (sign, offset)  # for plot_report; dropped from the JSON
    return report


def _potential_maximum(model: LagNetViP, params: physics.Params, sign: np.ndarray, offset: np.ndarray) -> dict:
    """Where the learned potential is highest, in true coordinates, and the true potential there
    over its maximum (1: the learned maximum is the true one). A chain with prismatic joints is
    searched over its angles on a grid, its positions at their true origin."""
    revolute = model.revolute
    n = len(revolute)
    grid = np.linspace(-np.pi, np.pi, 721)
    if all(revolute):
        goal = potential_maximum(model)
        goal_theta = np.angle(np.exp(1j * sign * (goal.q.double().cpu().numpy() - offset)))
        v_max = physics.potential(np.stack(np.meshgrid(*([grid] * n), indexing="ij"), -1).reshape(-1, n),
                                  params).max()
    else:
        angles = [i for i in range(n) if revolute[i]]
        mesh = np.stack(np.meshgrid(*([grid] * len(angles)), indexing="ij"), -1).reshape(-1, len(angles))
        theta = np.zeros((len(mesh), n))
        theta[:, angles] = mesh
        learned = learned_quantities(model, _to_model(theta, sign, offset, revolute))["V"]
        goal_theta = theta[int(np.argmax(learned))]
        v_max = physics.potential(theta, params).max()
    v_true = physics.potential(goal_theta, params)
    return {"theta_rad": goal_theta.tolist(), "true_potential_there_over_true_maximum": float(v_true / v_max)}


def _slices(system: str) -> list[tuple[str, np.ndarray]]:
    """Configurations to plot along, ``(label, theta (K, n))``: the pendulum's angle; the acrobot's
    ``theta1`` at ``theta2 = 0`` and ``theta2`` at ``theta1 = 0``; the cartpole's ``x`` at
    ``theta = 0`` and ``theta`` at ``x = 0``."""
    grid = np.linspace(-np.pi, np.pi, 181)
    if system == "pendulum":
        return [("theta", grid[:, None])]
    zero = np.zeros_like(grid)
    if system == "cartpole":
        rail = np.linspace(-1.0, 1.0, 181)  # the wide starts' positions (m)
        return [("x (theta = 0)", np.stack([rail, zero], -1)), ("theta (x = 0)", np.stack([zero, grid], -1))]
    return [("theta1 (theta2 = 0)", np.stack([grid, zero], -1)), ("theta2 (theta1 = 0)", np.stack([zero, grid], -1))]


def plot_report(path: str | os.PathLike, model: LagNetViP, report: dict[str, Any]) -> None:
    """PNG: learned (divided by the common scale) against true ``V``, ``B`` and ``D`` along each slice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system = report["system"]
    params = physics.params_for(system)
    sign, offset = report["_gauge_arrays"]
    a = report["scale"]
    slices = _slices(system)
    fig, axes = plt.subplots(len(slices), 3, figsize=(12, 3.2 * len(slices)), squeeze=False)
    for row, (label, theta) in zip(axes, slices, strict=True):
        lq = _in_true_frame(learned_quantities(model, _to_model(theta, sign, offset, model.revolute)), sign)
        tq = true_quantities(theta, params)
        x = theta[:, 0] if label.startswith(("theta1", "x")) or system == "pendulum" else theta[:, 1]
        v_shift = (lq["V"] / a - tq["V"]).mean()
        curves = {
            "V (J)": (lq["V"] / a - v_shift, tq["V"]),
            "B (per unit u)": (lq["B"].reshape(len(x), -1) / a, tq["B"].reshape(len(x), -1)),
            "D entries (kg m^2)": (lq["D"].reshape(len(x), -1) / a, tq["D"].reshape(len(x), -1)),
        }
        for ax, (name, (learned, true)) in zip(row, curves.items(), strict=True):
            ax.plot(x, true, color="k", lw=1.5, label="true")
            ax.plot(x, learned, "--", color="tab:orange", lw=1.5, label="learned / a")
            ax.set_xlabel(f"{label} ({'m' if label.startswith('x') else 'rad'})")
            ax.set_title(name)
        row[0].legend(loc="best", fontsize=8)
    err = report["median_relative_error"]
    fig.suptitle(f"{system}: learned vs true after the gauge (a = {a:.3g}); median errors "
                 f"D {100 * err['D']:.2f} %, V {100 * err['V']:.2f} %, B {100 * err['B']:.2f} %")
    fig.tight_layout()
    with atomic_paths(path) as (tmp,):
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def inspect(model: LagNetViP, out: str | os.PathLike, *, configurations: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Write ``out/inspect.json`` and ``out/inspect.png``; the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = physics_report(model, configurations=configurations, seed=seed)
    plot_report(out / "inspect.png", model, report)
    report.pop("_gauge_arrays")
    with atomic_paths(out / "inspect.json") as (tmp,):
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    return report
