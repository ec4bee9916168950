"""The loop on every system and task (world_model.mbrl): the tiny options run and resume exactly on the
acrobot and on both cartpole tasks; real episodes train only their own task's heads; the goal the loop
checks and explores towards is the task's declared one where it has one."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open

import world_model as wm
from world_model import mbrl
from world_model.control import energy
from world_model.mbrl import checks
from world_model.mbrl.collection import EpisodeRecorder, to_sequences
from world_model.model.lagnetvip import LagNetViP
from world_model.training.data import TensorData, observed_targets, task_targets
from world_model.training.trainer import fit_reward_scale

#: Lenient checks: the tiny models fail the real ones (a restart each time), which only costs time here.
LENIENT = checks.Thresholds(max_gap=2 * np.pi, spike=1e9, max_one_step=np.inf, v_scale=np.inf,
                            max_unexplained=np.inf, max_multi_step=np.inf, max_multi_step_copy=np.inf)


def _rows(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((out / "mbrl.csv").read_text())))


def _tensors(path: Path) -> dict[str, np.ndarray]:
    with safe_open(str(path), "np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


# (system, task, actor): every system but the pendulum (tests/world_model/test_wm_mbrl.py has it), both
# cartpole tasks, the planner and an agent of each action space (the acrobot's and the balance's Discrete
# actions, the swing-up's Box). Few real steps per iteration and short evaluations keep each run small.
CASES = [
    ("acrobot", "", "planner", {"eval_episodes": 0}),  # a planner's 500-step acrobot evaluation is slow
    ("acrobot", "", "agent", {}),
    ("cartpole", "balance", "planner", {}),
    ("cartpole", "swingup", "planner", {}),
    ("cartpole", "swingup", "agent", {"eval_episodes": 0}),  # 500 steps of encoding and acting: slow
]


@pytest.mark.parametrize(("system", "task", "actor", "extra"), CASES,
                         ids=[f"{s}-{t or 'default'}-{a}" for s, t, a, _ in CASES])
def test_tiny_loop_runs_and_resumes_exactly(system, task, actor, extra, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(checks, "DEFAULT_THRESHOLDS", LENIENT)
    config = mbrl.default_config(system, "tiny", actor=actor, task=task, **extra)
    assert config.task == (task or config.task_class.name) and config.env_id == config.task_class.env_ids[0]
    full = mbrl.run(config, tmp_path / "full", progress=False)
    rows = _rows(tmp_path / "full")
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert rows[0]["collect_policy"] == "random"
    assert rows[1]["collect_policy"] in ({"planner", "unplannable"} if actor == "planner" else {config.algo})
    assert np.isfinite(float(rows[-1]["eval_return"])) == bool(config.eval_episodes)
    assert np.isfinite(float(rows[-1]["model_total"])) and int(rows[-1]["real_steps"]) == 2 * config.real_steps
    episodes = sorted((tmp_path / "full" / "data").glob("*.npz"))
    from lagnet_envs import datasets

    assert {datasets.load(p).meta["task"] for p in episodes} == {config.task}
    # the same run, stopped after one iteration and resumed
    mbrl.run(config, tmp_path / "resumed", progress=False, stop_after=1)
    mbrl.run(config, tmp_path / "resumed", resume=True, progress=False)
    assert (tmp_path / "resumed" / "mbrl.csv").read_text() == (tmp_path / "full" / "mbrl.csv").read_text()
    ta, tb = _tensors(full.model_path), _tensors(tmp_path / "resumed" / "model.safetensors")
    assert ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta)


def test_a_planner_whose_model_fails_the_multi_step_check_acts_in_every_second_episode(tmp_path: Path,
                                                                                       monkeypatch) -> None:
    """A balance run whose first model predicts near the goal no better than no dynamics: in its second
    iteration every second episode takes random actions, it says so, and the run resumes exactly."""
    monkeypatch.setattr(checks, "DEFAULT_THRESHOLDS", LENIENT)
    real_check = checks.check_model

    def check_model(model, episodes, held_out, *, thresholds):
        result = real_check(model, episodes, held_out, thresholds=thresholds)
        assert "explained" in result.checked  # the task declares its goal (40 steps hold out no episode)
        return checks.CheckResult(result.figures, ("multi_step",), result.checked)

    monkeypatch.setattr(checks, "check_model", check_model)
    config = mbrl.default_config("cartpole", "tiny", actor="planner", task="balance", eval_episodes=0)
    said: list[str] = []
    monkeypatch.setattr("world_model.mbrl.loop._say", said.append)
    mbrl.run(config, tmp_path / "full", progress=True)
    rows = _rows(tmp_path / "full")
    assert [r["collect_policy"] for r in rows] == ["random", "planner+random"]
    from lagnet_envs import datasets

    second = [datasets.load(p) for p in sorted((tmp_path / "full" / "data").glob("real-001-*.npz"))]
    assert len(second) >= 2 and {ep.meta["policy"] for ep in second} == {"planner+random"}
    assert [r["check"] for r in rows] == ["multi_step", "multi_step"]
    assert any("failed its multi_step check; every second episode of this iteration takes random" in m for m in said)
    mbrl.run(config, tmp_path / "resumed", progress=False, stop_after=1)
    mbrl.run(config, tmp_path / "resumed", resume=True, progress=False)
    assert (tmp_path / "resumed" / "mbrl.csv").read_text() == (tmp_path / "full" / "mbrl.csv").read_text()


def test_an_unknown_task_names_the_field() -> None:
    with pytest.raises(mbrl.MBRLConfigError, match="task: unknown cartpole task 'spin'.*balance.*swingup"):
        mbrl.MBRLConfig(system="cartpole", task="spin", algo="DQN")
    assert mbrl.MBRLConfig(system="cartpole", algo="DQN").task == "balance"
    swingup = mbrl.default_config("cartpole", task="swingup")
    assert swingup.env_id == "LagCartPoleSwingupPixel-v0" and swingup.algo == "SAC"  # its actions are a Box
    assert mbrl.default_config("cartpole", actor="planner", task="swingup").planner_controller == "energy"


def _cartpole_episode(task: str, steps: int, seed: int = 0):
    env_id = {"balance": "LagCartPolePixel-v0", "swingup": "LagCartPoleSwingupPixel-v0"}[task]
    env = EpisodeRecorder(gym.make(env_id))
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    ep = env.episode({"policy": "random"})
    env.close()
    return ep


def test_real_episodes_train_only_their_own_tasks_heads() -> None:
    """A swing-up episode holds the swing-up's rewards only: the balance's columns are unknown (NaN) and
    give the balance head no gradient, while the swing-up's equal what the env paid."""
    ep = _cartpole_episode("swingup", 30)
    assert ep.meta["task"] == "swingup"
    seqs = to_sequences([ep], 4, 4)
    tasks = LagNetViP(wm.preset("tiny-cartpole").model).tasks
    rewards, terminated = observed_targets(seqs, tasks, "swingup")
    i = tasks.index("swingup")
    np.testing.assert_array_equal(rewards[..., i], seqs.rewards)
    np.testing.assert_array_equal(terminated[..., i], seqs.terminated.astype(np.float32))
    assert np.isnan(np.delete(rewards, i, -1)).all() and np.isnan(np.delete(terminated, i, -1)).all()
    # the states' columns (what offline training computes) agree on the observed task
    np.testing.assert_allclose(task_targets(seqs, tasks)[0][..., i], seqs.rewards, rtol=1e-6)
    with pytest.raises(ValueError, match="'spin' is not one of the model's tasks"):
        observed_targets(seqs, tasks, "spin")

    torch.manual_seed(0)
    model = LagNetViP(wm.preset("tiny-cartpole").model)
    data = TensorData(seqs, tasks=tasks, observed="swingup")
    fit_reward_scale(model, data)
    assert model.reward_mean[1 - i] == 0 and model.reward_std[1 - i] == 1  # nothing seen: left as it was
    assert torch.isfinite(model.reward_mean).all() and model.reward_mean[i] != 0
    batch = data.batch(torch.arange(len(data)))
    losses = model.losses(batch, terms=("ae", "dyn", "lat"), gamma=1.0, reward_weight=1.0)
    assert torch.isfinite(losses.total) and losses.reward > 0
    losses.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    last = [m for m in model.reward_head.modules() if isinstance(m, torch.nn.Linear)][-1]
    assert torch.count_nonzero(last.bias.grad[1 - i]) == 0 and torch.count_nonzero(last.bias.grad[i]) == 1


@pytest.fixture(scope="module")
def cartpole() -> LagNetViP:
    return wm.load_pretrained("cartpole")


def test_the_goal_is_the_tasks_declared_one_not_the_potentials_maximum(cartpole, monkeypatch) -> None:
    """Balance episodes stay near the upright: their goal (the declared goal state, encoded) is in the data,
    whatever the potential says; swing-up episodes hang down, half a turn from it."""
    balance, swingup = _cartpole_episode("balance", 40), _cartpole_episode("swingup", 40)
    near = checks.goal_gap(cartpole, [balance])
    far = checks.goal_gap(cartpole, [swingup])
    assert near < 0.1 and far > 2.5
    assert checks.goal_gap(cartpole, [balance], task="swingup") == pytest.approx(near)  # the same declared goal
    assert not checks.goal_outside_data(cartpole, [balance]).outside
    assert checks.goal_outside_data(cartpole, [swingup]).outside
    # a potential whose maximum is a quarter turn off does not move a declared goal
    wrong = energy.Goal(torch.tensor([0.0, np.pi / 2]), 1.0, 1.0)
    monkeypatch.setattr(energy, "potential_maximum", lambda model, **kw: wrong)
    assert checks.goal_gap(cartpole, [balance]) == pytest.approx(near)
    pendulum = wm.load_pretrained("pendulum")  # no declared goal: the potential's maximum, as before
    assert checks.controller_goal(pendulum, []).tolist() == wrong.q.tolist()


def test_short_episodes_are_held_out_whole() -> None:
    """Random balance episodes end after a few dozen steps, too short to spare a tail: every tenth is held
    out whole instead, so that one-step prediction is still checked; long ones keep their tails."""
    drawn = (_cartpole_episode("balance", 500, seed=s) for s in range(100))
    short = [ep for ep in drawn if checks.split_held_out(ep)[1] is None][:20]
    assert len(short) == 20
    long = _cartpole_episode("swingup", 99)
    heads, tails = checks.split_episodes([*short[:12], long, *short[12:]])
    assert len(tails) == 3
    assert tails[0] is short[9] and tails[2] is short[19] and tails[1].horizon == 11  # the long one's tail
    assert len(heads) == 21 - 2 and all(h is not short[9] and h is not short[19] for h in heads)


def test_an_unknown_task_is_a_usage_error(tmp_path: Path, capsys, no_work) -> None:
    from wm_testutil import usage_error

    out = tmp_path / "run"
    err = usage_error(["mbrl", "cartpole", "--task", "spin", "--out", str(out)], capsys)
    assert "--task" in err and "'spin'" in err and "swingup" in err
    assert not out.exists()
