"""``lagnet inspect``: the physics a LagNetViP recovered, against the true system's.

A Lagrangian is defined up to a factor (``a L`` has the same motion as ``L``, with forces
``a tau``), and an angle model's coordinates are the true joint coordinates up to a sign and an
offset per joint (its encoder's chart; on the circle for a revolute joint, on the line for a
prismatic one such as a cart's position). So the learned mass matrix ``D``, potential ``V`` and
input matrix ``B`` can equal the true ones only after that gauge: with ``q = s theta + c``
(``S = diag(s)``), ``S D(q) S = a D_true(theta)``, ``V(q) = a V_true(theta) + const`` and
``S B(q) = a B_true(theta)``.

:func:`physics_report` finds ``s`` and ``c`` from encoded frames of known configurations
(circular means for revolute joints, as :func:`world_model.training.evaluate.angle_recovery`;
plain means for prismatic ones), fits the one scale ``a`` on
``D`` (least squares), and reports, over the configurations, the median relative error of each
quantity under that common scale:

- ``D``: ``||S D S - a D_true||_F / ||a D_true||_F`` per configuration;
- ``V``: ``|V - mean V - a (V_true - mean V_true)| / (a (max V_true - min V_true))``
  (relative to the potential's range: a pointwise ratio is undefined where ``V_true`` is 0);
- ``B``: ``||S B - a B_true|| / ||a B_true||``.

Each quantity's own least-squares scale is reported beside ``a`` (they agree when the
learned Lagrangian is the true one up to its gauge), and so is the learned potential's
maximum (the goal of :mod:`world_model.control.controllers`) in true coordinates.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lagnet_envs import datasets, physics
from world_model.control.controllers import input_matrix, potential_maximum
from world_model.model.checkpoint import atomic_paths
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["joint_gauge", "learned_quantities", "physics_report", "plot_report", "inspect", "MIN_CONFIGURATIONS",
           "memory_bytes"]

#: The fewest configurations a report is made from: the gauge is fitted and the errors' medians
#: and 90th percentiles taken over them (one point fits any gauge and has no potential range).
MIN_CONFIGURATIONS = 100
#: Configurations encoded and evaluated at once (the activations of one chunk are what they cost).
CHUNK = 4096


def memory_bytes(system: str, configurations: int) -> int:
    """About the most memory :func:`physics_report` holds at once for ``configurations`` (bytes): the
    generated frames and states, one float copy of the first observations' frames, and the per
    configuration arrays; the chunks' activations and the potential's grid are fixed costs."""
    from lagnet_envs import physics as phys

    n = phys.params_for(system).q_dim
    frames = 4 * 32 * 32  # uint8 frames of two observations (T + 2 = 4)
    first = 3 * 32 * 32  # the first observations, copied
    arrays = 8 * (2 * n + 4 * n + 6 * n * n + 8)  # states, angles, D / B / V learned and true, errors (float64)
    return configurations * (frames + first + arrays) + 512 * 2**20


def joint_gauge(q: np.ndarray, theta: np.ndarray, *, revolute: bool = True) -> tuple[float, float, float]:
    """Sign ``s`` and offset ``c`` with ``q ~ s theta + c``, and the median error (rad, or the joint's
    units if prismatic): on the circle for a revolute joint, on the line for a prismatic one.

    ``q``, ``theta``: one joint's model and true coordinates ``(N,)``.
    """
    best: tuple[float, float, float] | None = None
    for sign in (1.0, -1.0):
        diff = q - sign * theta
        if revolute:
            offset = float(np.arctan2(np.sin(diff).mean(), np.cos(diff).mean()))  # circular mean
            err = float(np.median(np.abs(np.angle(np.exp(1j * (diff - offset))))))
        else:
            offset = float(diff.mean())
            err = float(np.median(np.abs(diff - offset)))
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
    device = next(model.parameters()).device
    parts: dict[str, list[np.ndarray]] = {"D": [], "V": [], "B": []}
    for chunk in np.array_split(q, max(1, -(-len(q) // CHUNK))):
        qt = torch.as_tensor(chunk, dtype=torch.float32, device=device)
        d, _ = dyn.inertia(qt)
        v, _ = dyn.potential(qt)
        b = input_matrix(model, qt)
        for name, value in (("D", d), ("V", v), ("B", b)):
            parts[name].append(value.double().cpu().numpy())
    return {name: np.concatenate(values) for name, values in parts.items()}


def _lstsq_scale(learned: np.ndarray, true: np.ndarray) -> np.float64:
    return np.float64((learned * true).sum()) / np.float64((true * true).sum())


def _revolute(params: physics.Params) -> np.ndarray:
    return np.array([j == physics.REVOLUTE for j in params.joints])


def _to_model(theta: np.ndarray, sign: np.ndarray, offset: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """True configurations ``(N, n)`` -> the model's, ``s theta + c`` (revolute coordinates wrapped)."""
    q = sign * theta + offset
    return np.where(revolute, np.angle(np.exp(1j * q)), q)


def _to_true(q: np.ndarray, sign: np.ndarray, offset: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """The model's configurations ``(..., n)`` -> the true ones (the inverse of :func:`_to_model`)."""
    theta = sign * (q - offset)
    return np.where(revolute, np.angle(np.exp(1j * theta)), theta)


def _in_true_frame(learned: dict[str, np.ndarray], sign: np.ndarray) -> dict[str, np.ndarray]:
    """``S D S``, ``V``, ``S B``: the learned quantities in the true coordinates' orientation."""
    s = np.diag(sign)
    return {"D": s @ learned["D"] @ s, "V": learned["V"], "B": s @ learned["B"]}


@np.errstate(divide="ignore", invalid="ignore")  # a degenerate model's 0 / 0: NaN, then None in the report
def _errors(lq: dict[str, np.ndarray], tq: dict[str, np.ndarray]) -> dict[str, Any]:
    a = np.float64(_lstsq_scale(lq["D"], tq["D"]))
    v, vt = lq["V"] - lq["V"].mean(), tq["V"] - tq["V"].mean()
    norm = lambda x: np.sqrt((x * x).sum(axis=(-2, -1)))  # noqa: E731
    err = {
        "D": norm(lq["D"] - a * tq["D"]) / norm(a * tq["D"]),
        "V": np.abs(v - a * vt) / (a * (vt.max() - vt.min())),
        "B": norm(lq["B"] - a * tq["B"]) / norm(a * tq["B"]),
    }
    return {
        "scale": float(a),
        "median_relative_error": {k: float(np.median(e)) for k, e in err.items()},
        "p90_relative_error": {k: float(np.quantile(e, 0.9)) for k, e in err.items()},
        "own_scale_over_common": {
            "D": 1.0, "V": float(_lstsq_scale(v, vt) / a), "B": float(_lstsq_scale(lq["B"], tq["B"]) / a),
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
    wide start distribution (all angles uniform; a cart within its dataset range), rendered and
    encoded to find the gauge. ``gauge`` holds per joint its type, sign, offset (rad or m) and the
    encoder's median error (``error_units``: deg or m).
    A figure that is not finite (a degenerate model: a zero mass matrix has no scale) is
    ``None`` in the report, and ``report["warnings"]`` names it.

    Raises:
        ValueError: fewer than :data:`MIN_CONFIGURATIONS` configurations.
    """
    if not isinstance(configurations, int) or isinstance(configurations, bool) \
            or configurations < MIN_CONFIGURATIONS:
        raise ValueError(f"configurations must be an integer >= {MIN_CONFIGURATIONS} (the gauge and the error "
                         f"percentiles are fitted over them), got {configurations!r}")
    system = model.config.system
    params = physics.params_for(system)
    n = model.config.q_dim
    data = datasets.generate(system, configurations, 2, policy="zero", init="wide", seed=seed)
    theta = data.states[:, 0, :n]
    device = next(model.parameters()).device
    first = np.ascontiguousarray(data.obs[:, 0])
    del data  # the frames of the second observations are not needed
    q_enc = np.concatenate([model.encode(torch.from_numpy(part).to(device))[:, :n].double().cpu().numpy()
                            for part in np.array_split(first, -(-len(first) // CHUNK))])
    revolute = _revolute(params)
    gauge = [joint_gauge(q_enc[:, i], theta[:, i], revolute=bool(revolute[i])) for i in range(n)]
    sign = np.array([g[0] for g in gauge])
    offset = np.array([g[1] for g in gauge])
    lq = _in_true_frame(learned_quantities(model, _to_model(theta, sign, offset, revolute)), sign)
    report = _errors(lq, true_quantities(theta, params))
    report.update({
        "system": system,
        "configurations": configurations,
        "seed": seed,
        "gauge": {"sign": sign.tolist(), "offset": offset.tolist(), "joints": list(params.joints),
                  "median_encoder_error": [float(np.degrees(g[2])) if rev else float(g[2])
                                           for g, rev in zip(gauge, revolute, strict=True)],
                  "error_units": ["deg" if rev else "m" for rev in revolute]},
        "potential_maximum": _potential_maximum(model, params, sign, offset, revolute),
    })
    report["warnings"] = _finite_or_none(report)
    # for plot_report; dropped from the JSON
    report["_gauge_arrays"] = (sign, offset, revolute, theta.min(0), theta.max(0))
    return report


def _finite_or_none(report: dict[str, Any], prefix: str = "") -> list[str]:
    """Replace every non-finite float in ``report`` (nested dicts and lists) by None, in place; their names."""
    bad = []
    items = report.items() if isinstance(report, dict) else enumerate(report)
    for key, value in list(items):
        name = f"{prefix}{key}"
        if isinstance(value, (dict, list)):
            bad += _finite_or_none(value, f"{name}.")
        elif isinstance(value, float) and not np.isfinite(value):
            report[key] = None
            bad.append(f"{name} is not finite ({value}): the model is degenerate there")
    return bad


def _slices(revolute: np.ndarray, low: np.ndarray, high: np.ndarray) -> list[tuple[str, int, np.ndarray]]:
    """Configurations to plot along, ``(label, joint, theta (K, n))``: each joint over its range (a
    revolute one around the circle, a prismatic one over the data's ``low`` to ``high``), the others at 0."""
    n = len(revolute)
    out = []
    for i in range(n):
        theta = np.zeros((181, n))
        theta[:, i] = np.linspace(-np.pi, np.pi, 181) if revolute[i] else np.linspace(low[i], high[i], 181)
        unit = "rad" if revolute[i] else "m"
        label = f"q ({unit})" if n == 1 else f"q{i + 1} ({unit}; the others 0)"
        out.append((label, i, theta))
    return out


def _potential_maximum(model: LagNetViP, params: physics.Params, sign: np.ndarray, offset: np.ndarray,
                       revolute: np.ndarray) -> dict[str, Any] | None:
    """Where the learned potential is highest over the revolute joints (the swing-up's goal), in true
    coordinates, and the true potential there over its maximum; None for a system without a
    revolute joint (a potential on a line has no maximum to find)."""
    r = int(revolute.sum())  # gravity's potential depends on the revolute joints only
    if r == 0:
        return None
    goal = potential_maximum(model)
    goal_theta = _to_true(goal.q.double().cpu().numpy(), sign, offset, revolute)
    v_true = physics.potential(goal_theta, params)
    grid = np.stack(np.meshgrid(*([np.linspace(-np.pi, np.pi, 721 if r == 1 else 181)] * r), indexing="ij"), -1)
    top = np.zeros((grid[..., 0].size, len(revolute)))
    top[:, revolute] = grid.reshape(-1, r)
    v_max = physics.potential(top, params).max()
    return {"q": goal_theta.tolist(), "true_potential_there_over_true_maximum": float(v_true / v_max)}


def plot_report(path: str | os.PathLike, model: LagNetViP, report: dict[str, Any]) -> None:
    """PNG: learned (divided by the common scale) against true ``V``, ``B`` and ``D`` along each slice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system = report["system"]
    params = physics.params_for(system)
    sign, offset, revolute, low, high = report["_gauge_arrays"]
    a = report["scale"] or 1.0  # a degenerate model's (None or 0): plotted unscaled
    slices = _slices(revolute, low, high)
    fig, axes = plt.subplots(len(slices), 3, figsize=(12, 3.2 * len(slices)), squeeze=False)
    for row, (label, joint, theta) in zip(axes, slices, strict=True):
        lq = _in_true_frame(learned_quantities(model, _to_model(theta, sign, offset, revolute)), sign)
        tq = true_quantities(theta, params)
        x = theta[:, joint]
        v_shift = (lq["V"] / a - tq["V"]).mean()
        curves = {
            "V (J)": (lq["V"] / a - v_shift, tq["V"]),
            "B (per unit u)": (lq["B"].reshape(len(x), -1) / a, tq["B"].reshape(len(x), -1)),
            "D entries (kg m^2)": (lq["D"].reshape(len(x), -1) / a, tq["D"].reshape(len(x), -1)),
        }
        for ax, (name, (learned, true)) in zip(row, curves.items(), strict=True):
            ax.plot(x, true, color="k", lw=1.5, label="true")
            ax.plot(x, learned, "--", color="tab:orange", lw=1.5, label="learned / a")
            ax.set_xlabel(label)
            ax.set_title(name)
        row[0].legend(loc="best", fontsize=8)
    err = report["median_relative_error"]
    pct = {k: "n/a" if v is None else f"{100 * v:.2f} %" for k, v in err.items()}
    fig.suptitle(f"{system}: learned vs true after the gauge (a = {a:.3g}); median errors "
                 f"D {pct['D']}, V {pct['V']}, B {pct['B']}")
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
        tmp.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")  # valid JSON: no NaN
    return report
