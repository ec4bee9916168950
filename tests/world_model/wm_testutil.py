"""Helpers for the world-model tests (not a test module)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

import world_model as wm
from lagnet_envs import physics
from world_model.cli import commands as cli
from world_model.model import checkpoint

SYSTEMS = ("pendulum", "acrobot")
REPO = Path(__file__).resolve().parents[2]

# Both checkers advise normalised actions / finite bounds / >= 36 px images for SB3's default
# CnnPolicy; the spaces are the real environments' on purpose, so only those advisories are silenced.
CHECKER_WARNINGS = [
    "ignore:.*symmetric and normalized.*:UserWarning",
    "ignore:.*Box observation space (minimum|maximum) value is.*infinity.*:UserWarning",
    "ignore:.*minimal resolution for an image is 36x36.*:UserWarning",
]


def interruptible() -> None:
    """``preexec_fn`` of a child that a test sends SIGINT: the default disposition, so the child's
    Python raises KeyboardInterrupt even when this process was started in the background (a shell
    starts background jobs with SIGINT ignored, and children inherit that)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def subprocess_env() -> dict[str, str]:
    """The environment for a child python: the repository importable, one thread."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}


# --------------------------------------------------------------------------- analytic Lagrangians


def torch_mass_matrix(q: Tensor, params: physics.Params) -> Tensor:
    """:func:`lagnet_envs.physics.mass_matrix` written in torch (differentiable): ``(B, n) -> (B, n, n)``."""
    if isinstance(params, physics.PendulumParams):
        return params.m * params.l**2 / 3.0 * torch.ones_like(q)[..., None]
    if isinstance(params, physics.CartPoleParams):  # docs/cartpole.md: a uniform rod hinged on the cart
        p = params
        d12 = p.m_pole * p.l * torch.cos(q[..., 1])
        d11 = torch.full_like(d12, p.m_cart + p.m_pole)
        d22 = torch.full_like(d12, 4.0 / 3.0 * p.m_pole * p.l**2)
        return torch.stack([torch.stack([d11, d12], -1), torch.stack([d12, d22], -1)], -2)
    p = params
    c2 = torch.cos(q[..., 1])
    d11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.i1 + p.i2
    d12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.i2
    d22 = torch.full_like(c2, p.m2 * p.lc2**2 + p.i2)
    return torch.stack([torch.stack([d11, d12], -1), torch.stack([d12, d22], -1)], -2)


def torch_potential(q: Tensor, params: physics.Params) -> Tensor:
    """:func:`lagnet_envs.physics.potential` written in torch: ``(B, n) -> (B,)``."""
    if isinstance(params, physics.PendulumParams):
        return params.m * params.g * params.l / 2.0 * torch.cos(q[..., 0])
    if isinstance(params, physics.CartPoleParams):
        return params.m_pole * params.g * params.l * torch.cos(q[..., 1])
    p = params
    t1, t2 = q[..., 0], q[..., 1]
    return -p.g * ((p.m1 * p.lc1 + p.m2 * p.l1) * torch.cos(t1) + p.m2 * p.lc2 * torch.cos(t1 + t2))


def analytic_dynamics(system: str) -> tuple[wm.LagrangianDynamics, physics.Params]:
    """:class:`LagrangianDynamics` with the true ``D``, ``V`` and ``tau = B u`` of ``system`` (float64)."""
    params = physics.params_for(system)
    n = params.q_dim
    b = torch.from_numpy(physics.input_matrix(np.zeros(n), params))  # (n, 1), constant for every system

    def forces(q: Tensor, u: Tensor) -> Tensor:
        return (b @ u.unsqueeze(-1)).squeeze(-1)

    dyn = wm.LagrangianDynamics(
        n,
        1,
        inertia=lambda q: torch_mass_matrix(q, params),
        potential=lambda q: torch_potential(q, params),
        forces=forces,
    )
    return dyn, params


def random_states(params: physics.Params, n: int, rng: np.random.Generator, *, qd_max: float) -> np.ndarray:
    """``(n, state_dim)``: angles uniform in ``+-pi``, velocities in ``+-qd_max`` (rad/s)."""
    q = rng.uniform(-np.pi, np.pi, size=(n, params.q_dim))
    qd = rng.uniform(-qd_max, qd_max, size=(n, params.q_dim))
    return np.concatenate([q, qd], axis=1)


# --------------------------------------------------------------------------- checkpoints


def break_checkpoint(src: Path, dst: Path, scale: float) -> Path:
    """Save ``src`` with the output layers of the potential and forces networks times ``scale``.

    Scaling every dynamics weight would saturate the tanh units (and so *flatten* V); the
    output layers scale ``dV/dq`` and ``B(q)`` directly, so the latent accelerations blow up.
    """
    model = wm.load(src)
    with torch.no_grad():
        for net in (model.dynamics.potential.net, model.dynamics.forces.net):
            net.linears[-1].weight.mul_(scale)
            net.linears[-1].bias.mul_(scale)
    return checkpoint.save(dst, model, model.run_config, training=model.training_meta)


def overflow_checkpoint(src: Path, dst: Path) -> Path:
    """Save ``src`` with the inertia network's output bias at float32's largest finite value.

    Every weight is finite, so the checkpoint loads (a NaN or inf weight is refused), but
    ``D = J^T J + lambda I`` overflows to inf and the first latent step is NaN.
    """
    model = wm.load(src)
    with torch.no_grad():
        model.dynamics.inertia.net.linears[-1].bias.fill_(torch.finfo(torch.float32).max)
    return checkpoint.save(dst, model, model.run_config, training=model.training_meta)


def state_dicts_equal(a: dict[str, Tensor], b: dict[str, Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def max_abs_diff(a: dict[str, Tensor], b: dict[str, Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def usage_error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    """Run the CLI, expect exit status 2; the message printed to stderr."""
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "usage: lagnet" in err
    return err
