"""The latent step's fast paths: numpy copies of the weights for small batches, the same expressions
as the torch path (``world_model.model.lagrangian``), against ``model.step`` on the shipped models.

Tolerances: float32 evaluation of the same formula in another order of operations (numpy's stack
versus torch's per-network products) agrees to about 1e-6 relative; stated per assertion.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import world_model as wm
from world_model.model import lagnetvip as model_mod
from world_model.model.lagrangian import LagrangianDynamics, integrate

SYSTEMS = ("pendulum", "acrobot")


def states(model, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Latents over the whole circle with velocities up to 6 rad/s, and actions in the action range."""
    g = torch.Generator().manual_seed(seed)
    n = model.config.q_dim
    z = torch.cat([torch.rand(batch, n, generator=g) * 2 * np.pi - np.pi, torch.randn(batch, n, generator=g) * 3], 1)
    return z, torch.rand(batch, model.config.action_dim, generator=g) * 2 - 1


@pytest.fixture(scope="module", params=SYSTEMS)
def shipped(request):
    return wm.load_pretrained(request.param)


@torch.inference_mode()
def test_numpy_step_equals_torch_step(shipped) -> None:
    """numpy in, numpy out; within 2e-5 absolute + 1e-5 relative of the torch path on 256 states
    (accelerations reach ~100 rad/s^2 on the acrobot)."""
    z, u = states(shipped, 256)
    ref = shipped.step(z, u)  # 256 rows: the torch path
    got = shipped.step(z.numpy(), u.numpy())
    assert isinstance(got, np.ndarray) and got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_allclose(got, ref.numpy(), rtol=1e-5, atol=2e-5)


@torch.inference_mode()
def test_small_tensor_batches_take_the_numpy_path_and_agree(shipped, monkeypatch) -> None:
    """Tensors of up to SMALL_BATCH rows step on numpy (same numbers as numpy in), and give tensors."""
    z, u = states(shipped, model_mod.SMALL_BATCH)
    small = shipped.step(z, u)
    assert isinstance(small, torch.Tensor)
    np.testing.assert_array_equal(small.numpy(), shipped.step(z.numpy(), u.numpy()))
    monkeypatch.setattr(model_mod, "SMALL_BATCH", 0)  # force the torch path
    np.testing.assert_allclose(small.numpy(), shipped.step(z, u).numpy(), rtol=1e-5, atol=2e-5)


@torch.inference_mode()
def test_heads_and_energy_on_numpy(shipped) -> None:
    """reward, termination_logit, energy and latent_observation accept numpy (within 1e-5 relative)."""
    z, u = states(shipped, 64)
    zn, un = z.numpy(), u.numpy()
    np.testing.assert_allclose(shipped.reward(zn, un), shipped.reward(z, u).numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(shipped.energy(zn), shipped.energy(z).numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(shipped.latent_observation(zn), shipped.latent_observation(z).numpy(), atol=1e-6)
    logit = shipped.termination_logit(zn)
    assert isinstance(logit, np.ndarray) and logit.shape == (64,)
    np.testing.assert_allclose(logit, shipped.termination_logit(z).numpy(), rtol=1e-5, atol=1e-4)


def test_a_step_with_gradient_stays_on_torch() -> None:
    """Training steps small batches too: with parameters that require grad, the step is differentiable."""
    model = wm.LagNetViP(wm.preset("pendulum-angles").model)
    z, u = states(model, 2)
    loss = model.step(z, u).square().sum()
    loss.backward()
    assert model.dynamics.potential.net.linears[0].weight.grad is not None


def test_numpy_copy_follows_the_weights() -> None:
    """The numpy copy is rebuilt after an optimizer step, load_state_dict and a dtype change."""
    model = wm.LagNetViP(wm.preset("pendulum-angles").model).eval()
    z, u = states(model, 4)
    before = model.step(z.numpy(), u.numpy())
    opt = torch.optim.SGD(model.dynamics.parameters(), lr=0.5)
    model.step(z, u).square().sum().backward()
    opt.step()
    after = model.step(z.numpy(), u.numpy())
    assert not np.allclose(before, after)
    with torch.no_grad():
        np.testing.assert_allclose(after, model.step(z, u).numpy(), rtol=1e-5, atol=2e-5)
    fresh = wm.LagNetViP(wm.preset("pendulum-angles").model).eval()
    fresh.load_state_dict(model.state_dict())
    np.testing.assert_allclose(fresh.step(z.numpy(), u.numpy()), after, rtol=1e-6, atol=1e-6)
    fresh.load_state_dict(wm.LagNetViP(wm.preset("pendulum-angles").model).state_dict())
    assert not np.allclose(fresh.step(z.numpy(), u.numpy()), after)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_float64_numpy_field_equals_torch_field(n: int) -> None:
    """The same expressions on numpy and torch: to 1e-12 in float64 (any joint count, with forces)."""
    torch.manual_seed(n)
    dyn = LagrangianDynamics(n, 1, hidden=16, periodic=True).double()
    z = torch.randn(5, 2 * n, dtype=torch.float64) * 2
    u = torch.randn(5, 1, dtype=torch.float64)
    with torch.no_grad():
        ref = integrate(dyn, z, u, 0.1, method="rk4")
    got = integrate(dyn, z.numpy(), u.numpy(), 0.1, method="rk4")
    np.testing.assert_allclose(got, ref.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(dyn.energy(z.numpy()), dyn.energy(z).detach().numpy(), rtol=0, atol=1e-12)


def test_given_functions_refuse_numpy() -> None:
    from wm_testutil import analytic_dynamics

    dyn, _ = analytic_dynamics("pendulum")
    with pytest.raises(TypeError, match="runs on torch tensors only"):
        dyn(np.zeros((1, 2)), None)
