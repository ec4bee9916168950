"""The check a fitted model passes before the loop uses it (world_model.mbrl.checks), and the loop's
retries when it fails (world_model.mbrl.fit.fit_checked)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import world_model as wm
from lagnet_envs import datasets
from world_model import mbrl
from world_model.mbrl import checks, fit
from world_model.mbrl.collection import EpisodeRecorder, to_sequences
from world_model.model.lagrangian import wrap_angle
from world_model.training.data import TensorData
from world_model.training.schedule import phase_plan
from world_model.training.trainer import TrainingDiverged


def _episodes(n: int, seed: int, steps: int = 200) -> list:
    """Random-torque real pendulum episodes, as the loop's first iteration collects them."""
    env = EpisodeRecorder(gym.make("LagPendulumPixel-v0"))
    env.action_space.seed(seed)
    out = []
    for i in range(n):
        env.reset(seed=seed + i)
        for _ in range(steps):
            env.step(env.action_space.sample())
        out.append(env.episode({"policy": "random"}))
    env.close()
    return out


@pytest.fixture(scope="module")
def split() -> tuple[list, list]:
    parts = [checks.split_held_out(ep) for ep in _episodes(2, 0)]
    return [h for h, _ in parts], [t for _, t in parts]


@pytest.fixture()
def shipped() -> wm.LagNetViP:
    return wm.load_pretrained("pendulum")


def _scramble(model: wm.LagNetViP, chart) -> None:
    """Replace the model's chart ``q`` by ``chart(q)`` (the encoder's output, before any velocity is formed)."""
    encode = model.codec.encode_frames

    def scrambled(frames, **options):
        q, extra = encode(frames, **options)
        return chart(q), extra

    model.codec.encode_frames = scrambled


def test_held_out_tail_is_the_last_tenth_of_each_episode_and_overlaps_by_one_observation() -> None:
    ep = _episodes(1, 3, steps=99)[0]  # 100 observations
    head, tail = checks.split_held_out(ep)
    assert (head.horizon, tail.horizon) == (90, 11)
    np.testing.assert_array_equal(head.frames[0], ep.frames[0, :92])
    np.testing.assert_array_equal(tail.frames[0], ep.frames[0, 89:])
    np.testing.assert_array_equal(tail.actions[0], ep.actions[0, 89:])  # the transitions the head never holds
    assert head.actions.shape[1] == 89
    short = _episodes(1, 4, steps=10)[0]
    assert checks.split_held_out(short) == (short, None)


def test_a_good_model_passes_with_its_figures(shipped, split) -> None:
    heads, tails = split
    result = checks.check_model(shipped, heads, tails)
    assert result.passed, result.reason()
    assert result.reason() == "passed" and result.row()["check"] == "pass"
    f = result.figures
    assert f["coverage"] > 0.95 and f["spikes"] == 0.0
    assert f["one_step"] < 0.05  # the shipped model: 0.004 of copying the last frame
    assert abs(f["v_scale"] - 1.0) < 0.02 and abs(f["b_scale"] - 1.0) < 0.05  # 1.0004 and 1.002 measured
    assert checks.check_chart(shipped, heads).passed


@pytest.mark.parametrize("name, chart, expected", [
    ("squeezed to +-2.1 rad", lambda q: 0.67 * q, {"coverage", "velocity", "one_step", "v_scale"}),
    ("a jump", lambda q: torch.where((q > 0) & (q < 1.5), wrap_angle(q + 2.0), q), {"coverage", "velocity"}),
    ("folded onto a half circle", lambda q: torch.where(q > 0, -q, q), {"velocity", "v_scale"}),
    ("twice around the circle", lambda q: wrap_angle(2 * q), {"one_step", "v_scale"}),
])
def test_a_scrambled_chart_fails(shipped, split, name, chart, expected) -> None:
    heads, tails = split
    _scramble(shipped, chart)
    result = checks.check_model(shipped, heads, tails)
    assert not result.passed
    assert expected <= set(result.failed), (name, result.failed, result.figures)
    assert result.row()["check"] == "+".join(result.failed)
    assert not checks.check_chart(shipped, heads).passed or not ({"coverage", "velocity"} & expected)


def test_a_potential_off_the_inertias_scale_fails(shipped, split) -> None:
    heads, tails = split
    with torch.no_grad():
        for p in list(shipped.dynamics.potential.parameters())[-2:]:  # the output layer: V -> 0.85 V
            p.mul_(0.85)
    result = checks.check_model(shipped, heads, tails)
    assert result.failed == ("v_scale",)
    assert result.figures["v_scale"] == pytest.approx(1 / 0.85, rel=0.03)
    assert "V is on 1.1" in result.reason()


def _negate_reward_head(model: wm.LagNetViP) -> None:
    with torch.no_grad():  # the head's output layer: every predicted reward mirrored about the mean
        model.reward_head[-1].weight.mul_(-1)


def test_a_scrambled_reward_head_fails_its_check_and_a_refit_of_the_head_alone_mends_it(shipped, split) -> None:
    heads, tails = split
    assert checks.check_model(shipped, heads, tails).figures["reward"] < 0.02  # the shipped model: 0.006
    _negate_reward_head(shipped)
    result = checks.check_model(shipped, heads, tails)
    assert result.failed == ("reward",)
    assert result.figures["reward"] > 1.0  # 4.2 measured: worse than predicting the mean reward
    assert "the reward head's held-out error is" in result.reason()
    assert result.row()["check"] == "reward" and result.row()["check_reward"] == result.figures["reward"]
    before = {k: v.clone() for k, v in shipped.state_dict().items()}
    mse = fit.refit_reward_head(shipped, heads, seed=0)
    assert mse < 0.05
    again = checks.check_model(shipped, heads, tails)
    assert again.passed and again.figures["reward"] < 0.02, again.figures
    changed = {k for k, v in shipped.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith(("reward_head.", "reward_mean", "reward_std")) for k in changed), changed


def test_a_refit_moves_the_reward_normalisation_to_the_data_keeping_the_heads_predictions(shipped, split) -> None:
    heads, _ = split
    z, u, r = checks.encoded_rewards(shipped, heads)
    with torch.no_grad():
        before = shipped.reward(z, u)
    fit._renormalise_reward(shipped, float(r.mean()), float(r.std()))
    assert float(shipped.reward_mean) == pytest.approx(float(r.mean()))
    assert float(shipped.reward_std) == pytest.approx(float(r.std()))
    with torch.no_grad():
        torch.testing.assert_close(shipped.reward(z, u), before, rtol=1e-4, atol=1e-4)


def test_the_reward_check_of_constant_fitted_rewards_reads_the_spread_of_all_rewards(shipped, split) -> None:
    """An acrobot pays -1 a step until its goal: episodes that never reached it have no reward variance,
    and the held-out goal step's 0 would read as 1e10 x none. The spread of every real reward is the scale."""
    heads, tails = split

    def paid(ep, value: float, goal: bool = False):
        rewards = np.full_like(ep.rewards, value)
        if goal:
            rewards[0, -1] = 0.0
        return datasets.Dataset(ep.frames, ep.actions, rewards, ep.terminated, ep.states, meta=ep.meta)

    figures: dict[str, float] = {}
    ok = checks._reward(shipped, [paid(h, -1.0) for h in heads], [paid(t, -1.0, goal=True) for t in tails],
                        checks.DEFAULT_THRESHOLDS, figures)
    z, u, r = checks.encoded_rewards(shipped, [paid(t, -1.0, goal=True) for t in tails])
    fitted = torch.cat([checks._episode_rewards(paid(h, -1.0)) for h in heads])
    error = float((shipped.reward(z, u) - r).square().mean())
    assert figures["reward"] == pytest.approx(error / float(torch.cat([fitted, r]).double().var()), rel=1e-4)
    assert figures["reward"] < 1e6 and ok == (figures["reward"] < checks.DEFAULT_THRESHOLDS.max_reward_error)


def test_a_model_whose_reward_head_fails_is_refitted_not_restarted(monkeypatch, shipped, split) -> None:
    heads, _ = split
    config = mbrl.default_config("pendulum", "tiny")
    _negate_reward_head(shipped)
    monkeypatch.setattr(fit, "fresh_model", lambda *args, **kwargs: pytest.fail("restarted"))
    monkeypatch.setattr(fit, "train_model", lambda *args, **kwargs: {"total": 0.0, "skipped": 0, "ae_steps": 0})
    notes: list[str] = []
    out = fit.fit_checked(fit.new_trainer(shipped), heads, config, 0, fresh=True, note=notes.append)
    assert out.model is shipped and out.restarts == 0 and out.train_on == 0 and out.check.passed
    assert out.reward_refits == 1 and out.row()["model_reward_refits"] == 1
    assert "refitting its reward head to the real rewards (1 of 2)" in notes[0]


def test_a_chart_that_the_data_does_not_cover_is_not_failed(shipped) -> None:
    """Frames of small swings about the bottom leave most of the circle empty: so may the chart."""
    data = datasets.generate("pendulum", 200, 40, policy="zero", init="wide", seed=0)
    off_bottom = np.abs(np.angle(np.exp(1j * (data.states[..., 0] - np.pi)))).max(1)
    keep = np.flatnonzero(off_bottom < 0.9)[:4]  # swings within 0.9 rad of the bottom (by the true state)
    assert len(keep) == 4
    episodes = [datasets.Dataset(data.frames[keep], data.actions[keep], data.rewards[keep], data.terminated[keep],
                                 data.states[keep], meta=data.meta)]
    result = checks.check_chart(shipped, episodes)
    assert result.figures["coverage"] < 0.75  # under 1 - 1.8 / 2 pi of the circle holds frames
    assert result.passed, result.figures


def _bottom_swings(limit: float = 0.9) -> list:
    """Episodes of small swings within ``limit`` rad of the bottom (chosen by the true state, for the test only)."""
    data = datasets.generate("pendulum", 200, 40, policy="zero", init="wide", seed=0)
    off_bottom = np.abs(np.angle(np.exp(1j * (data.states[..., 0] - np.pi)))).max(1)
    keep = np.flatnonzero(off_bottom < limit)[:4]
    assert len(keep) == 4
    return [datasets.Dataset(data.frames[keep], data.actions[keep], data.rewards[keep], data.terminated[keep],
                             data.states[keep], meta=data.meta)]


def test_the_goal_inside_the_data_is_not_flagged(shipped, split) -> None:
    """Random-torque episodes that reach the top: the shipped model's goal (the top) is among the frames."""
    heads, tails = split
    outside, gap, speed = checks.goal_outside_data(shipped, heads)
    assert not outside and gap < 0.05, gap
    assert 3.0 < speed < 20.0  # random torques from anywhere on the circle: falls from near the top
    result = checks.check_model(shipped, heads, tails)
    assert result.figures["goal_gap"] == pytest.approx(gap) and result.row()["check_goal_gap"] == pytest.approx(gap)


def test_a_goal_the_data_never_reaches_is_flagged_without_failing_the_model(shipped) -> None:
    """Swings within 0.9 rad of the bottom: the goal is more than pi - 0.9 rad from every frame; the model is
    still a good one (the checks pass): the data, not the fit, must change."""
    episodes = _bottom_swings(0.9)
    outside, gap, speed = checks.goal_outside_data(shipped, episodes)
    assert outside and np.pi - 0.9 - 0.05 < gap <= np.pi, gap
    assert speed < 2 * np.sqrt(5 / 0.333 * (1 - np.cos(0.9)))  # at most a swing of 0.9 rad's (true D, V)
    assert checks.check_model(shipped, episodes, []).passed
    assert not checks.goal_outside_data(shipped, episodes, thresholds=checks.Thresholds(max_goal_gap=np.pi))[0]


def test_a_chart_with_a_hole_at_the_goal_is_flagged(shipped, split) -> None:
    """A chart scrambled on purpose: the frames within 0.8 rad of the top are pushed out to 0.8 rad, so no
    encoded frame lies near the potential's maximum although the motion passes the top."""
    heads, _ = split
    _scramble(shipped, lambda q: torch.where(q.abs() < 0.8, 0.8 * torch.where(q < 0, -1.0, 1.0), q))
    outside, gap, _ = checks.goal_outside_data(shipped, heads)
    assert outside and gap > 0.6, gap


def test_goal_gap_does_not_apply_without_an_angle_chart(split) -> None:
    from world_model.model.lagnetvip import build

    heads, _ = split
    baseline = build(wm.preset("tiny-pendulum"))  # euclidean coordinates: no angle, no goal on the circle
    assert np.isnan(checks.goal_gap(baseline, heads))
    assert not checks.goal_outside_data(baseline, heads).outside


def test_the_explorer_pumps_at_the_full_input_until_it_reaches_the_goal(shipped) -> None:
    """At the bottom the explorer pushes with the full input in the direction of the motion (the energy
    controller would too, but less once its energy is near the goal's); within reach of the goal, and
    from then on in the episode, it acts as the energy controller; above max_speed it does not pump."""
    from world_model.control import make_controller
    from world_model.mbrl import collection

    explorer = collection.explorer(shipped, seed=0)
    plain = make_controller("energy", shipped, seed=0)
    assert explorer.reach == checks.DEFAULT_THRESHOLDS.max_goal_gap
    goal = float(plain.goal.q[0])
    bottom = wrap_angle(torch.tensor(goal + np.pi)).item()
    # at the bottom with 1 % of V's range less energy than the goal's: the plain controller hardly pumps
    q = torch.tensor([[bottom]])
    with torch.no_grad():
        d, v = shipped.dynamics.inertia(q)[0][0, 0, 0], shipped.dynamics.potential(q)[0][0]
    g = plain.goal
    speed = float(torch.sqrt(2 * (g.energy - 0.01 * g.energy_scale - v) / d))
    z = torch.tensor([[bottom, speed], [bottom, -speed]])
    explorer.reset()
    pump = explorer.act(z)
    assert torch.equal(pump.abs(), torch.full_like(pump, float(explorer.high[0])))
    assert torch.sign(pump[0]) == -torch.sign(pump[1])
    assert (plain.act(z).abs() < pump.abs()).all()
    near = torch.tensor([[goal + 0.1, 0.0], [bottom, speed]])
    torch.testing.assert_close(explorer.act(near)[0], plain.act(near)[0])  # reached: the energy controller
    torch.testing.assert_close(explorer.act(z)[0], plain.act(z)[0])  # and it stays so in the episode
    assert torch.equal(explorer.act(z)[1], pump[1])  # the other env has not reached the goal
    explorer.reset()
    assert torch.equal(explorer.act(z), pump)  # a new episode pumps again
    slow = collection.explorer(shipped, seed=0, max_speed=0.5 * speed)
    torch.testing.assert_close(slow.act(z), plain.act(z))


def test_a_planner_loop_explores_when_its_goal_is_outside_the_data(monkeypatch, tmp_path: Path) -> None:
    """The loop asks goal_outside_data before a planner collects: the episodes are the explorer's, and the
    csv and the episodes say so; a resumed run decides the same from what is on disk."""
    from world_model.mbrl import collection

    asked = []

    def outside(model, episodes, **kwargs):
        asked.append(len(episodes))
        return checks.GoalGap(True, 3.0, 1.5)

    monkeypatch.setattr(checks, "goal_outside_data", outside)
    made = []
    real_explorer = collection.explorer
    monkeypatch.setattr(collection, "explorer",
                        lambda model, seed, **kw: made.append(kw["max_speed"]) or real_explorer(model, seed, **kw))
    config = mbrl.default_config("pendulum", "tiny", actor="planner", controller="energy", iterations=3)
    lenient = checks.Thresholds(max_gap=2 * np.pi, spike=1e9, max_one_step=np.inf, max_reward_error=np.inf,
                               v_scale=np.inf)
    monkeypatch.setattr(checks, "DEFAULT_THRESHOLDS", lenient)
    straight = mbrl.run(config, tmp_path / "straight", progress=False)
    rows = _rows(tmp_path / "straight")
    assert [r["collect_policy"] for r in rows] == ["random", "planner", "planner"]
    assert [r["collect_explore"] for r in rows] == ["0", "1", "1"]
    assert asked == [1, 2] and made == [2 * 1.5, 2 * 1.5]
    # after exploring the model is fine-tuned first: passing its (lenient) check, it is kept
    assert [r["model_restarts"] for r in rows] == ["0", "0", "0"] and {r["model_train_on"] for r in rows} == {"0"}
    from lagnet_envs import datasets

    assert datasets.load(tmp_path / "straight" / "data" / "real-001-00.npz").meta["explore"] is True
    mbrl.run(config, tmp_path / "resumed", progress=False, stop_after=2)
    resumed = mbrl.run(config, tmp_path / "resumed", resume=True, progress=False)
    assert resumed.history == straight.history


def _restarts_to(monkeypatch, good: wm.LagNetViP) -> list[tuple[int, int]]:
    """Make every new initialisation ``good`` and every fit a no-op; the (iteration, attempt) of each
    new initialisation is appended to the list returned."""
    made: list[tuple[int, int]] = []

    def fresh_model(config, *, iteration=0, attempt=0):
        made.append((iteration, attempt))
        return good

    monkeypatch.setattr(fit, "fresh_model", fresh_model)
    monkeypatch.setattr(fit, "train_model", lambda *args, **kwargs: {"total": 0.0, "skipped": 0, "ae_steps": 0})
    return made


def test_a_scrambled_first_model_is_caught_and_restarted(monkeypatch, shipped, split) -> None:
    """fit_checked on a model whose chart is scrambled: the check fails, a new initialisation is fitted."""
    heads, _ = split
    config = mbrl.default_config("pendulum", "tiny", actor="planner")
    good = wm.load_pretrained("pendulum")
    _scramble(shipped, lambda q: 0.67 * q)
    made = _restarts_to(monkeypatch, good)
    notes: list[str] = []
    out = fit.fit_checked(fit.new_trainer(shipped), heads, config, 0, fresh=True, note=notes.append)
    assert made == [(0, 1)] and out.model is good and out.restarts == 1 and out.check.passed
    assert f"restarting from a new initialisation (1 of {fit.MAX_RESTARTS})" in notes[0]
    assert "the chart leaves" in notes[0]
    assert out.row()["model_restarts"] == 1 and out.row()["check"] == "pass"


def test_after_exploring_a_model_is_fine_tuned_first_and_restarted_only_if_it_fails(monkeypatch, shipped,
                                                                                   split) -> None:
    """The explorer's episodes lie where the model's chart was an extrapolation. The model that passed
    before is fine-tuned on them first (an acrobot's: kept); only if it then fails its check is a new
    initialisation fitted to all the data (a pendulum's, whose chart over the new arc stays wrong)."""
    heads, _ = split
    config = mbrl.default_config("pendulum", "tiny", actor="planner")
    good = wm.load_pretrained("pendulum")
    made = _restarts_to(monkeypatch, good)
    notes: list[str] = []
    kept = fit.fit_checked(fit.new_trainer(shipped), heads, config, 1, fresh=False, explored=True, note=notes.append)
    assert made == [] and kept.model is shipped and kept.restarts == 0 and kept.check.passed
    assert "fine-tuning the model on them" in notes[0]
    monkeypatch.setattr(fit.Trainer, "fit_steps", lambda self, *args, **kwargs: {"total": 0.0, "skipped": 0})
    _scramble(shipped, lambda q: 0.67 * q)  # its chart no longer follows the angle: training on cannot mend it
    out = fit.fit_checked(fit.new_trainer(shipped), heads, config, 1, fresh=False, explored=True, note=notes.append)
    assert made == [(1, 1)] and out.model is good and out.restarts == 1 and out.check.passed


def test_a_restart_draws_a_new_initialisation_from_the_runs_seed() -> None:
    config = mbrl.default_config("pendulum", "tiny", actor="planner")
    first = [p.detach().clone() for p in fit.fresh_model(config).parameters()]
    again = [p.detach() for p in fit.fresh_model(config, iteration=0, attempt=0).parameters()]
    other = [p.detach() for p in fit.fresh_model(config, iteration=0, attempt=1).parameters()]
    same = [p.detach() for p in fit.fresh_model(config, iteration=0, attempt=1).parameters()]
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(first, other, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(other, same, strict=True))


def test_a_fit_that_diverges_every_time_stops_the_loop_saying_why(monkeypatch, tmp_path: Path) -> None:
    calls = {"n": 0}

    def diverging(*args, **kwargs):
        calls["n"] += 1
        raise TrainingDiverged("loss is nan at step 3 of 8 of the dynamics phase")

    monkeypatch.setattr(fit, "train_model", diverging)
    config = mbrl.default_config("pendulum", "tiny", actor="planner")
    with pytest.raises(TrainingDiverged, match=f"diverged in each of its {1 + fit.MAX_RESTARTS} attempts; the last: "
                                               "loss is nan"):
        mbrl.run(config, tmp_path / "run", progress=False)
    assert calls["n"] == 1 + fit.MAX_RESTARTS
    assert not (tmp_path / "run" / "state.json").exists()  # nothing committed


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "mbrl.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_the_loop_records_its_checks_and_resumes_exactly_through_restarts(monkeypatch, tmp_path: Path) -> None:
    """A tiny loop whose first model's chart is scrambled: the restart is in mbrl.csv, and a run stopped
    after its first iteration and resumed equals one that ran straight through."""
    real_fresh = fit.fresh_model

    def scrambled_first(config, *, iteration=0, attempt=0):
        model = real_fresh(config, iteration=iteration, attempt=attempt)
        if attempt == 0:
            _scramble(model, lambda q: wrap_angle(q + 3.0 * (q > 0)))
        return model

    # Tiny models are not good models: thresholds that only a scrambled chart fails.
    lenient = checks.Thresholds(max_gap=2 * np.pi, spike=1e9, max_one_step=np.inf, max_reward_error=np.inf,
                               v_scale=np.inf)
    real_check = checks.check_model
    calls = []

    def check_model(model, episodes, held_out, *, thresholds):
        result = real_check(model, episodes, held_out, thresholds=thresholds)
        scrambled = model.codec.encode_frames.__name__ == "scrambled"
        calls.append(scrambled)
        return checks.CheckResult(result.figures, ("coverage",) if scrambled else (), result.checked)

    monkeypatch.setattr(fit, "fresh_model", scrambled_first)
    monkeypatch.setattr("world_model.mbrl.loop.fresh_model", scrambled_first)
    monkeypatch.setattr(checks, "check_model", check_model)
    monkeypatch.setattr(checks, "DEFAULT_THRESHOLDS", lenient)
    config = mbrl.default_config("pendulum", "tiny", actor="agent", model_preset="tiny-pendulum-angles")
    straight = mbrl.run(config, tmp_path / "straight", progress=False)
    rows = _rows(tmp_path / "straight")
    assert [r["model_restarts"] for r in rows] == ["1", "0"]
    assert [r["check"] for r in rows] == ["pass", "pass"]
    assert calls[:2] == [True, False]
    mbrl.run(config, tmp_path / "resumed", progress=False, stop_after=1)
    resumed = mbrl.run(config, tmp_path / "resumed", resume=True, progress=False)
    assert resumed.history == straight.history
    a, b = wm.load(straight.model_path), wm.load(resumed.model_path)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


def test_a_run_of_an_older_lagnet_without_checks_is_refused_on_resume(tmp_path: Path) -> None:
    import json

    config = mbrl.default_config("pendulum", "tiny")
    out = tmp_path / "run"
    mbrl.run(config, out, progress=False, stop_after=1)
    state = json.loads((out / "state.json").read_text())
    for row in state["history"]:
        for key in [k for k in row if k == "check" or k.startswith("check_")]:
            del row[key]
    (out / "state.json").write_text(json.dumps(state))
    with pytest.raises(mbrl.RunDirectoryError, match="started by an older lagnet, whose iterations did not check"):
        mbrl.run(config, out, resume=True, progress=False)


def test_the_reward_check_and_refit_read_the_head_of_the_episodes_own_task() -> None:
    """A two-task model (the cartpole's) checked on swing-up episodes compares its swing-up head; refitting
    moves that head's column and normalisation alone."""
    from lagnet_envs import datasets

    model = wm.load_pretrained("cartpole")
    data = datasets.generate("cartpole", 6, 40, policy="centred", task="swingup", seed=21)
    episodes = [data.subset(slice(i, i + 1)) for i in range(len(data))]
    fitted, held = episodes[:4], episodes[4:]
    figures: dict[str, float] = {}
    assert checks._reward(model, fitted, held, checks.DEFAULT_THRESHOLDS, figures)
    own = figures["reward"]
    relabelled = [datasets.Dataset(ep.frames, ep.actions, ep.rewards, ep.terminated, ep.states,
                                   {**ep.meta, "task": "balance"}) for ep in held]
    checks._reward(model, fitted, relabelled, checks.DEFAULT_THRESHOLDS, figures)
    assert figures["reward"] > 10 * own  # the balance head does not predict swing-up rewards
    z = torch.zeros(8, model.config.latent_dim)
    u = torch.zeros(8, 1)
    balance = model.reward(z, u, task="balance").detach().clone()
    std = model.reward_std.clone()
    fit.refit_reward_head(model, fitted, seed=0, steps=20)
    torch.testing.assert_close(model.reward(z, u, task="balance").detach(), balance, atol=0.05, rtol=0.0)
    assert model.reward_std[0] == std[0] and model.reward_std[1] != std[1]


def _balance_episodes(n: int, seed: int) -> list:
    """Random-force real cartpole balance episodes (each ends when the pole passes 12 degrees, ~20 steps)."""
    env = EpisodeRecorder(gym.make("LagCartPolePixel-v0"))
    env.action_space.seed(seed)
    out = []
    for i in range(n):
        env.reset(seed=seed + i)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
        out.append(env.episode({"policy": "random"}))
    env.close()
    return out


def test_the_multi_step_check_is_switched_on_by_a_declared_goal_state_only() -> None:
    from lagnet_envs import systems

    assert checks.task_thresholds(systems.get("pendulum").task()) == checks.DEFAULT_THRESHOLDS
    assert checks.task_thresholds(systems.get("acrobot").task()) == checks.DEFAULT_THRESHOLDS
    for task in ("balance", "swingup"):
        th = checks.task_thresholds(systems.get("cartpole").task(task))
        assert th.multi_step_time == checks.GOAL_MULTI_STEP_TIME > 0
    assert checks.DEFAULT_THRESHOLDS.multi_step_time == 0


def test_dynamics_without_acceleration_near_a_held_goal_fail_the_multi_step_check() -> None:
    """Balance episodes move under a pixel per step, so ``one_step`` sees nothing; a model whose dynamics
    drift at constant velocity (no gravity, no input) predicts the falling pole no better than its chart
    drifting does, and the shipped model's dynamics clearly better."""
    model = wm.load_pretrained("cartpole")
    episodes = _balance_episodes(3, 0)
    th = checks.task_thresholds(mbrl.default_config("cartpole", task="balance").task_class)
    good = checks.check_model(model, episodes, episodes, thresholds=th)
    assert "multi_step" in good.checked and "multi_step" not in good.failed, good.reason()
    f = good.figures
    assert np.isnan(f["one_step"]) and f["moving_steps"] == 0  # no held-out step moves visibly
    assert f["multi_step"] < 0.8 and f["multi_step_copy"] < 0.7  # 0.70 and 0.58 when measured
    assert f["multi_step_pairs"] > 0 and f["multi_step_steps"] == 10
    assert "check_multi_step" in good.row()
    n, dt = model.config.q_dim, model.config.dt
    model.step = lambda z, u: torch.cat([z[:, :n] + dt * z[:, n:], z[:, n:]], dim=-1)  # no acceleration
    bad = checks.check_model(model, episodes, episodes, thresholds=th)
    assert "multi_step" in bad.failed, bad.figures
    assert bad.figures["multi_step"] == pytest.approx(1.0, abs=1e-4)
    assert bad.figures["multi_step_copy"] < 1  # its chart's velocities beat copying: that alone does not catch it
    assert "drift at constant velocity" in bad.reason()
    off = checks.check_model(model, episodes, episodes)  # the default thresholds: the check is off
    assert "multi_step" not in off.checked and "check_multi_step" not in off.row()


def test_a_euclidean_model_is_held_to_copying_in_the_multi_step_check() -> None:
    """A stacked-frame latent has no configuration that could drift at constant velocity, so its
    ``multi_step`` compares the prediction with copying the start frame only (a comparison of the
    prediction with itself would always read 1 and fail)."""
    from world_model.model.lagnetvip import build
    from world_model.model.presets import system_model

    torch.manual_seed(0)
    model = build(system_model("cartpole", hidden=16, head_hidden=8)).eval()  # euclidean, untrained
    assert not model.angles
    episodes = _balance_episodes(2, 1)
    th = checks.task_thresholds(mbrl.default_config("cartpole", task="balance").task_class)
    lenient = dataclasses.replace(th, max_multi_step_copy=np.inf)
    result = checks.check_model(model, episodes, episodes, thresholds=lenient)
    assert "multi_step" in result.checked and "multi_step" not in result.failed, result.figures
    assert np.isnan(result.figures["multi_step"]) and np.isfinite(result.figures["multi_step_copy"])
    copy = result.figures["multi_step_copy"]
    strict = dataclasses.replace(th, max_multi_step_copy=copy * 0.5)
    assert "multi_step" in checks.check_model(model, episodes, episodes, thresholds=strict).failed


def test_a_chart_that_does_not_draw_the_frames_motion_fails_explained() -> None:
    model = wm.load_pretrained("cartpole")
    episodes = _balance_episodes(3, 1)
    th = checks.task_thresholds(mbrl.default_config("cartpole", task="balance").task_class)
    assert th.max_unexplained == checks.GOAL_MAX_UNEXPLAINED > 0
    good = checks.check_chart(model, episodes, thresholds=th)
    assert good.passed and "explained" in good.checked and good.figures["unexplained"] < 0.05, good.figures
    _scramble(model, lambda q: q.mean(dim=1, keepdim=True).expand_as(q))  # every frame drawn at the mean
    still = checks.check_chart(model, episodes, thresholds=th)
    assert still.failed == ("explained",) and still.chart_ok, still.figures
    assert still.figures["unexplained"] > 0.3 and "of the frames' motion" in still.reason()
    full = checks.check_model(model, episodes, episodes, thresholds=th)
    assert "explained" in full.failed and "check_unexplained" in full.row()
    assert "explained" not in checks.check_chart(model, episodes).checked  # off by default


def test_an_auto_encoder_that_has_not_drawn_the_motion_trains_on_and_the_dynamics_still_train() -> None:
    """A chart failing ``explained`` alone extends the auto-encoder phase while it improves; then the dynamics
    train on it (it does not jump, unlike a chart failing ``coverage`` or ``velocity``)."""
    config = mbrl.default_config("cartpole", "tiny", actor="planner", task="balance")
    model = fit.fresh_model(config)
    trainer = fit.new_trainer(model)
    data = TensorData(to_sequences(_balance_episodes(2, 2), config.sequence_length, config.stride),
                      tasks=model.tasks, observed="balance")
    figures = iter([0.9, 0.6, 0.55])  # improves once by 20 %, then no more

    def chart():
        return checks.CheckResult({"coverage": 1.0, "spikes": 0.0, "unexplained": next(figures)}, ("explained",),
                                  ("coverage", "velocity", "explained"))

    notes: list[str] = []
    losses = fit.train_model(trainer, data, config, 0, fresh=True, chart=chart, note=notes.append)
    planned = dict(phase_plan(model.run_config.train, config.initial_model_steps))["ae"]
    assert losses["ae_steps"] == 3 * planned
    assert np.isfinite(losses["total"]) and "training the auto-encoder on" in notes[0]
