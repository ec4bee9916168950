"""The cartpole's data-collection policy ``"centred"``: random forces with a weak pull of the cart
towards the rail's centre, which keeps the cart in the camera's view."""

from __future__ import annotations

import numpy as np
import pytest

from lagnet_envs import datasets, physics
from lagnet_envs.systems.cartpole import CENTRING_GAINS

#: The whole cart is in view while ``|x| <= 2.5`` m (docs/cartpole.md, "The camera").
IN_VIEW = 2.5


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_the_centred_policy_keeps_the_cart_in_view(task: str) -> None:
    """Wide starts, 100 steps: under the random policy at least 5 % of the carts leave the view;
    under the centred one, with the swing-up's forces none does, with the balance's stronger
    +-10 N pushes fewer than 1 % of the frames lose it; and the carts still spread (the
    positions' spread at the end is above 0.4 m)."""
    kw = dict(num_trajectories=300, horizon=101, task=task, seed=3)
    random = datasets.generate("cartpole", policy="random", **kw).states[..., 0]
    centred = datasets.generate("cartpole", policy="centred", **kw).states[..., 0]
    assert (np.abs(random) > IN_VIEW).any(axis=1).mean() > 0.05
    in_view = (np.abs(centred) <= IN_VIEW).mean()
    assert in_view == 1.0 if task == "swingup" else in_view > 0.99
    assert centred[:, -1].std() > 0.4


def test_centred_forces_are_exact_env_actions() -> None:
    """Box forces lie on the action grid times max_force (they replay exactly); discrete ones are +-max_force."""
    swing = datasets.generate("cartpole", 50, 20, policy="centred", task="swingup", seed=1)
    grid = swing.actions.astype(np.float64) / physics.CartPoleParams().max_force / datasets.NORMALIZED_ACTION_GRID
    np.testing.assert_array_equal(grid, np.round(grid))
    assert np.abs(swing.actions).max() <= 10.0
    balance = datasets.generate("cartpole", 50, 20, policy="centred", task="balance", seed=1)
    assert set(np.unique(balance.actions)) <= {-10.0, 10.0}


def test_the_centred_pull_is_the_mean_force() -> None:
    """The mean force in a state is the PD pull -(kp x + kd x_dot): a regression of the discrete
    forces on (x, x_dot) recovers the gains within 20 %."""
    data = datasets.generate("cartpole", 2000, 11, policy="centred", task="balance", seed=2)
    s, u = data.states[:, :-1].reshape(-1, 4), data.actions[..., 0].reshape(-1)
    inside = np.abs(CENTRING_GAINS[0] * s[:, 0] + CENTRING_GAINS[1] * s[:, 2]) < 10
    coef, *_ = np.linalg.lstsq(s[inside][:, [0, 2]], u[inside], rcond=None)
    np.testing.assert_allclose(-coef, CENTRING_GAINS, rtol=0.2)
