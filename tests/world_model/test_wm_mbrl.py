"""``lagnet mbrl`` (world_model.mbrl): two iterations on the tiny options, an exact resume,
seeded runs, and usage errors before any work."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from wm_testutil import REPO, subprocess_env, usage_error

import world_model as wm
from lagnet_envs import datasets
from world_model import mbrl
from world_model.cli import commands as cli
from world_model.mbrl import fit

PNG = b"\x89PNG\r\n\x1a\n"


def run_cli(out: Path, *extra: str) -> None:
    assert cli.main(["mbrl", "pendulum", "--preset", "tiny", "--out", str(out), *extra]) == 0


def rows(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((out / "mbrl.csv").read_text())))


def tensors(path: Path) -> dict[str, np.ndarray]:
    with safe_open(str(path), "np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def header(path: Path) -> dict[str, str]:
    with safe_open(str(path), "np") as f:
        return f.metadata()


def assert_same_run(a: Path, b: Path) -> None:
    """Same mbrl.csv bytes, same model and optimizer tensors, same agent (policy, optimizers,
    log_ent_coef, counters) and replay buffer."""
    assert (a / "mbrl.csv").read_text() == (b / "mbrl.csv").read_text()
    for name in ("model.safetensors", "agent.safetensors"):
        ta, tb = tensors(a / name), tensors(b / name)
        assert ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta), name
        assert header(a / name) == header(b / name), name
    agent = json.loads(header(a / "agent.safetensors")["agent"])
    assert agent["counters"]["num_timesteps"] == 2 * 128 and agent["counters"]["_n_updates"] > 0
    sa, sb = json.loads((a / "state.json").read_text()), json.loads((b / "state.json").read_text())
    assert sa["history"] == sb["history"] and sa["files"] == sb["files"]
    with np.load(a / sa["files"]["replay_buffer"]) as buf_a, np.load(b / sb["files"]["replay_buffer"]) as buf_b:
        assert sorted(buf_a.files) == sorted(buf_b.files)
        for name in buf_a.files:
            assert np.array_equal(buf_a[name], buf_b[name]), name
        assert int(buf_a["pos"]) == 2 * 128  # every dream transition of both iterations


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two uninterrupted iterations of ``lagnet mbrl pendulum --preset tiny``."""
    out = tmp_path_factory.mktemp("mbrl") / "full"
    run_cli(out)
    return out


def test_two_iterations_write_every_output(full_run: Path) -> None:
    table = rows(full_run)
    assert [int(r["iteration"]) for r in table] == [1, 2]
    # One 200-step episode per iteration; iteration 0 acts at random, then the agent.
    assert [int(r["real_steps"]) for r in table] == [200, 400]
    assert [r["collect_policy"] for r in table] == ["random", "SAC"]
    for r in table:
        for key in ("collect_return", "eval_return", "model_total"):
            assert np.isfinite(float(r[key])), key
        assert -16.3 * 200 <= float(r["collect_return"]) <= 0  # a real pendulum episode's range
    assert (full_run / "mbrl.png").read_bytes()[:8] == PNG
    assert len((full_run / "timings.csv").read_text().splitlines()) == 3
    state = mbrl.read_state(full_run)
    assert state["iteration"] == 2 and state["real_steps"] == 400
    # Only the last iteration's checkpoints are kept; every real episode is.
    assert sorted(p.name for p in (full_run / "ckpt").iterdir()) == [
        "agent-001.safetensors", "model-001.safetensors", "replay-001.npz"]
    assert len(state["files"]["data"]) == 2
    episode = datasets.load(full_run / state["files"]["data"][0])
    assert episode.frames.shape == (1, 203, 32, 32) and episode.horizon == 201
    model = wm.load(full_run / "model.safetensors")
    assert model.config.system == "pendulum" and model.training_meta["mbrl_iteration"] == 2


def test_resume_after_one_iteration_is_exact(full_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    run_cli(out, "--iterations", "1")
    first = rows(out)
    assert first == rows(full_run)[:1]  # same seed, same run
    # A new process resumes, as after a session that died: nothing but the files carries over.
    cmd = [sys.executable, "-m", "world_model.cli", "mbrl", "pendulum", "--preset", "tiny", "--out", str(out),
           "--resume"]  # the tiny preset's 2 iterations
    res = subprocess.run(cmd, cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert_same_run(full_run, out)


def test_another_seed_gives_another_run(full_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed1"
    run_cli(out, "--iterations", "1", "--seed", "1", "--eval-episodes", "0")
    assert rows(out)[0]["collect_return"] != rows(full_run)[0]["collect_return"]


# --------------------------------------------------------------------------- usage errors


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        (["--dream-steps", "0"], ["--dream-steps", ">= 1"]),
        (["--iterations", "x"], ["--iterations", "integer"]),
        (["--algo", "DQN"], ["--algo", "discrete", "SAC"]),
        (["--algo", "XYZ"], ["--algo", "unknown", "SAC"]),
        (["--model-preset", "tiny-acrobot"], ["--model-preset", "acrobot"]),
        (["--model-preset", "nope"], ["--model-preset", "unknown preset"]),
        (["--sequence-length", "1"], ["--sequence-length", ">= 2"]),
        (["--real-steps", "2"], ["--real-steps", "at least 3"]),
        (["--real-steps", "-1"], ["--real-steps", ">= 0"]),
        (["--sequence-length", "500"], ["--sequence-length", "201"]),
        (["--latent-noise", "nan"], ["--latent-noise", "finite"]),
        (["--latent-noise", "-1"], ["--latent-noise", ">= 0"]),
        (["--buffer-size", "100000000000"], ["--buffer-size", "in [1, 10000000]"]),
        (["--agent-lr", "2"], ["--agent-lr", "learning rate in [0, 1]"]),
        (["--agent-lr", "nan"], ["--agent-lr", "learning rate in [0, 1]"]),
        (["--random-correlation", "-0.1"], ["--random-correlation", "time in [0, 1000] s"]),
        (["--random-correlation", "inf"], ["--random-correlation", "time in [0, 1000] s"]),
        (["--dream-gain", "0"], ["--dream-gain", "gain in (0, 1]"]),
        (["--preset", "huge"], ["--preset", "invalid choice"]),
        (["--checkpoint", "/nonexistent/model.safetensors"], ["--checkpoint", "neither a shipped model"]),
        (["--resume", "--overwrite"], ["--overwrite", "not allowed with"]),
    ],
)
def test_bad_options_are_usage_errors(extra, names, tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["mbrl", "pendulum", "--preset", "tiny", "--out", str(tmp_path / "run"), *extra], capsys)
    for name in names:
        assert name in err


def test_checkpoint_of_another_system_is_refused(acrobot_ckpt: Path, tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["mbrl", "pendulum", "--checkpoint", str(acrobot_ckpt), "--out", str(tmp_path)], capsys)
    assert "--checkpoint" in err and "acrobot" in err


def test_resume_and_overwrite_rules(full_run: Path, tmp_path: Path, capsys, no_work) -> None:
    argv = ["mbrl", "pendulum", "--preset", "tiny", "--out"]
    assert "--resume" in usage_error([*argv, str(tmp_path / "empty"), "--resume"], capsys)
    err = usage_error([*argv, str(full_run)], capsys)  # a run is there
    assert "--resume" in err and "--overwrite" in err
    err = usage_error([*argv, str(full_run), "--resume"], capsys)  # its 2 iterations are done
    assert "already has 2 iterations" in err
    err = usage_error([*argv, str(full_run), "--resume", "--iterations", "3", "--dream-steps", "64"], capsys)
    assert "dream_steps 128 vs 64" in err


def test_config_errors_name_the_field() -> None:
    with pytest.raises(mbrl.MBRLConfigError, match="episodes") as e:
        mbrl.default_config("pendulum", "tiny", episodes=0)
    assert e.value.field == "episodes"
    with pytest.raises(mbrl.MBRLConfigError, match="algo"):
        mbrl.MBRLConfig(system="acrobot", model_preset="tiny-acrobot")  # SAC cannot act on Discrete(3)
    assert mbrl.default_config("acrobot").algo == "DQN"
    for margin in (0.5, -1.0, float("inf"), True):
        with pytest.raises(mbrl.MBRLConfigError, match="dream_margin"):
            mbrl.default_config("pendulum", "tiny", dream_margin=margin)


def test_the_agents_learning_rate_and_width_are_the_options() -> None:
    """SAC learns at rl-zoo's Pendulum rate with 64 units per hidden layer unless told otherwise; 0 leaves
    SB3's default of the algorithm."""
    from world_model.mbrl import agents

    model = wm.LagNetViP(wm.preset("tiny-pendulum").model)
    for config, rate, width in [(mbrl.default_config("pendulum", "tiny"), 1e-3, 64),
                                (mbrl.default_config("pendulum", "tiny", agent_lr=5e-4, agent_width=32), 5e-4, 32),
                                (mbrl.default_config("pendulum", "tiny", agent_lr=0, agent_width=0), 3e-4, 256),
                                (mbrl.default_config("pendulum", "tiny", algo="PPO"), 3e-4, 64)]:  # SB3's PPO
        agent = agents._new_agent(config, agents._dream_vec_env(model, config))
        assert agent.learning_rate == rate, config
        optimizer = agent.actor.optimizer if config.algo == "SAC" else agent.policy.optimizer
        assert agent.lr_schedule(1.0) == optimizer.param_groups[0]["lr"] == pytest.approx(rate)
        layers = [m for m in agent.policy.modules() if isinstance(m, torch.nn.Linear)]
        assert {m.out_features for m in layers} >= {width} and max(m.out_features for m in layers) == width, config
    assert (mbrl.default_config("acrobot").agent_lr, mbrl.default_config("acrobot").agent_width) == (0, 0)  # DQN
    with pytest.raises(mbrl.MBRLConfigError, match="agent_width"):
        mbrl.default_config("pendulum", "tiny", agent_width=10**5)


def test_an_agent_file_carries_only_hidden_widths_as_policy_arguments() -> None:
    from stable_baselines3 import SAC

    from world_model.mbrl.agent_checkpoint import _check_constructor

    _check_constructor(SAC, "MlpPolicy", {"policy_kwargs": {"net_arch": [64, 64]}})
    for bad in ({"net_arch": [64, "x"]}, {"net_arch": [0]}, {"net_arch": []}, {"net_arch": [64] * 9},
                {"net_arch": [64], "activation_fn": "torch.nn.ReLU"}, {"net_arch": {"pi": [64]}}, [64]):
        with pytest.raises(ValueError, match="policy_kwargs must be"):
            _check_constructor(SAC, "MlpPolicy", {"policy_kwargs": bad})


# --------------------------------------------------------------------------- pieces


def test_to_sequences_cuts_windows_of_the_episode() -> None:
    ep = datasets.generate("pendulum", 2, 12, policy="random", seed=3)
    seq = mbrl.to_sequences([ep], length=4, stride=3)
    assert len(seq) == 2 * 3 and seq.horizon == 4  # starts 0, 3, 6 (a window must fit in 12 observations)
    for i, (n, s) in enumerate((n, s) for n in range(2) for s in (0, 3, 6)):
        np.testing.assert_array_equal(seq.obs[i], ep.obs[n, s : s + 4])
        np.testing.assert_array_equal(seq.actions[i], ep.actions[n, s : s + 3])
        np.testing.assert_array_equal(seq.states[i], ep.states[n, s : s + 4])
    with pytest.raises(ValueError, match="no trajectory has 20 observations"):
        mbrl.to_sequences([ep], length=20)


def test_phase_plan_follows_the_preset_epochs() -> None:
    from world_model.training.schedule import phase_plan

    # 6 auto-encoder, 20 dynamics, then 4 joint epochs out of 30.
    phased = wm.preset("pendulum-angles").replace(
        train={"warmup_epochs": 6, "dynamics_warmup_epochs": 20, "epochs": 30})
    assert phase_plan(phased.train, 300) == [("ae", 60), ("dynamics", 200), ("joint", 40)]
    assert phase_plan(wm.preset("pendulum-angles").train, 230) == [("ae", 30), ("dynamics", 200)]
    assert phase_plan(wm.preset("tiny-pendulum").train, 10) == [("joint", 10)]
    assert phase_plan(wm.preset("pendulum-angles").train, 0) == []


def test_stage_seeds_are_distinct_and_stable() -> None:
    seeds = {mbrl.stage_seed(0, k, s) for k in range(3) for s in mbrl.STAGES}
    assert len(seeds) == 3 * len(mbrl.STAGES)
    assert mbrl.stage_seed(0, 1, "dream") == mbrl.stage_seed(0, 1, "dream") < 2**31


def test_every_option_is_a_documented_flag() -> None:
    import dataclasses

    fields = {f.name for f in dataclasses.fields(mbrl.MBRLConfig)} - {"system"}
    assert set(mbrl.OPTION_HELP) == fields
    text = cli.build_parser()._subparsers._group_actions[0].choices["mbrl"].format_help()
    for name in fields:
        assert "--" + name.replace("_", "-") in text


def test_recorder_keeps_what_the_real_env_did() -> None:
    """An acrobot episode of discrete actions: torques -1/0/+1, states that replay exactly, its frames."""
    import gymnasium as gym

    from lagnet_envs import physics

    env = mbrl.EpisodeRecorder(gym.make("LagAcrobotPixel-v0", max_episode_steps=12))
    obs, info = env.reset(seed=5)
    env.action_space.seed(5)
    seen = [obs]
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        seen.append(obs)
        done = terminated or truncated
    ep = env.episode({"policy": "random"})
    assert ep.system == "acrobot" and ep.horizon == 13 and ep.meta["policy"] == "random"
    assert set(np.unique(ep.actions)) <= {-1.0, 0.0, 1.0}
    params = env.unwrapped.params
    for t in range(12):  # the integration is deterministic: replaying the torques gives the states bit for bit
        np.testing.assert_array_equal(physics.rk4_step(ep.states[0, t], float(ep.actions[0, t, 0]), params),
                                      ep.states[0, t + 1])
    np.testing.assert_array_equal(ep.obs[0], np.stack(seen))


def test_start_from_a_checkpoint_fine_tunes_it(pendulum_ckpt: Path, tmp_path: Path) -> None:
    out = tmp_path / "from-ckpt"
    run_cli(out, "--checkpoint", str(pendulum_ckpt), "--iterations", "1", "--eval-episodes", "0",
            "--dream-steps", "64")
    start, tuned = wm.load(pendulum_ckpt), wm.load(out / "model.safetensors")
    assert tuned.run_config == start.run_config  # the checkpoint's config, not the --model-preset's
    if int(rows(out)[0]["model_reward_refits"]) == 0:  # kept: the reward head was fitted with it
        assert float(tuned.reward_mean) == float(start.reward_mean)
    else:  # the head failed its check on the run's rewards: refitted, on their scale
        from world_model.mbrl import checks

        heads = [checks.split_held_out(datasets.load(out / name))[0] for name in mbrl.read_state(out)["files"]["data"]]
        rewards = np.concatenate([h.rewards.reshape(-1) for h in heads])
        assert float(tuned.reward_mean) == pytest.approx(float(rewards.mean()), rel=1e-4)
    before, after = start.state_dict(), tuned.state_dict()
    assert any(not np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)  # fine-tuned
    assert rows(out)[0]["collect_policy"] == "random"


def test_out_that_is_a_file_fails_first(tmp_path: Path, capsys, no_work) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    err = usage_error(["mbrl", "pendulum", "--preset", "tiny", "--out", str(blocker)], capsys)
    assert "--out" in err and "not a directory" in err
    assert blocker.read_text() == "not a directory"


def test_a_number_of_real_steps_cuts_the_last_episode(tmp_path: Path) -> None:
    out = tmp_path / "steps"
    run_cli(out, "--iterations", "1", "--real-steps", "250", "--eval-episodes", "0", "--dream-steps", "64")
    (row,) = rows(out)
    assert int(row["real_steps"]) == 250 and int(row["episodes"]) == 2  # 200 steps, then 50 of a second episode
    files = mbrl.read_state(out)["files"]["data"]
    full, cut = (datasets.load(out / name) for name in files)
    assert (full.horizon, cut.horizon) == (201, 51) and (full.meta["ended"], cut.meta["ended"]) == (True, False)
    assert -16.3 * 200 <= float(row["collect_return"]) <= 0  # the return of the episode that ended


# --------------------------------------------------------------------------- the planner as the actor


@pytest.fixture(scope="module")
def planner_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two iterations of ``lagnet mbrl pendulum --preset tiny --actor planner --controller energy``."""
    out = tmp_path_factory.mktemp("mbrl-planner") / "run"
    run_cli(out, "--actor", "planner", "--controller", "energy")
    return out


def test_planner_loop_collects_with_the_planner_and_keeps_no_agent(planner_run: Path) -> None:
    got = rows(planner_run)
    assert [r["collect_policy"] for r in got] == ["random", "planner"]
    assert int(got[-1]["real_steps"]) == 400 and np.isfinite(float(got[-1]["eval_return"]))
    assert (planner_run / "model.safetensors").is_file()
    assert not (planner_run / "agent.safetensors").exists() and not list(planner_run.glob("ckpt/agent-*"))
    state = json.loads((planner_run / "state.json").read_text())
    assert "agent" not in state["files"] and state["config"]["actor"] == "planner"


def test_planner_loop_resumes_exactly(planner_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    config = mbrl.default_config("pendulum", "tiny", actor="planner", controller="energy")
    mbrl.run(config, out, progress=False, stop_after=1)
    mbrl.run(config, out, resume=True, progress=False)
    assert (out / "mbrl.csv").read_text() == (planner_run / "mbrl.csv").read_text()
    ta, tb = tensors(out / "model.safetensors"), tensors(planner_run / "model.safetensors")
    assert all(np.array_equal(ta[k], tb[k]) for k in ta)


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        (["--actor", "robot"], ["--actor", "unknown 'robot'", "planner"]),
        (["--actor", "planner", "--controller", "nope"], ["--controller", "unknown 'nope'", "mppi"]),
        (["--actor", "planner", "--controller", "energy", "--model-preset", "tiny-pendulum"],
         ["--model-preset", "learned energy of an angle model", "euclidean"]),
    ],
)
def test_planner_options_are_usage_errors(extra, names, tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["mbrl", "pendulum", "--preset", "tiny", "--out", str(tmp_path / "run"), *extra], capsys)
    for name in names:
        assert name in err
    assert not (tmp_path / "run").exists()


def test_a_non_finite_batch_is_skipped_and_most_of_them_fail_the_phase(monkeypatch, pendulum_ckpt: Path) -> None:
    """The loop's trainer skips a step whose loss is not finite (weights unchanged by it) and raises only
    when more than half of the phase's steps are."""
    from world_model.training.trainer import TensorData, TrainingDiverged

    config = mbrl.default_config("pendulum", "tiny")
    model = fit.fresh_model(config)
    trainer = fit.new_trainer(model)
    episodes = mbrl.collect(model, None, config, 0).episodes
    data = TensorData(mbrl.to_sequences(episodes, 4, 4))
    real_losses = model.losses
    calls = {"n": 0}

    def sometimes_nan(*args, **kwargs):
        calls["n"] += 1
        out = real_losses(*args, **kwargs)
        bad = calls["n"] % every == 0
        return out._replace(total=out.total * float("nan")) if bad else out

    every = 3  # a third of the steps: skipped
    monkeypatch.setattr(model, "losses", sometimes_nan)
    got = trainer.fit_steps(data, "joint", steps=6, batch_size=4, seed=0)
    assert got["skipped"] == 2 and np.isfinite(got["total"])
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())
    every = 1  # every step
    calls["n"] = 0
    with pytest.raises(TrainingDiverged, match="not finite in 4 of 6 steps; the last committed iteration is kept"):
        trainer.fit_steps(data, "joint", steps=6, batch_size=4, seed=0)


def test_the_agents_dream_ends_beyond_the_latents_of_the_real_data() -> None:
    """The dream an agent trains in represents the encoded real data with a margin: its divergence bound is
    dream_margin times the data's largest latent (never beyond the dream's own), its reward floor the real
    reward's there, and a dream that leaves it ends."""
    from lagnet_envs.tasks import task_for
    from world_model.dream.divergence import divergence_bound
    from world_model.mbrl import agents

    model = wm.load_pretrained("pendulum")
    slow = datasets.generate("pendulum", 2, 30, policy="random", seed=5)  # starts within +-1 rad/s
    with torch.no_grad():
        largest = float(model.encode_window(torch.from_numpy(slow.obs.reshape(-1, *slow.obs.shape[2:])))[0]
                        .abs().max())
    config = mbrl.default_config("pendulum", "tiny")
    bound = agents.dream_bound(model, [slow], config)
    assert bound == pytest.approx(config.dream_margin * largest, rel=1e-5)
    assert bound < divergence_bound(model)
    assert agents.dream_bound(model, [slow], mbrl.default_config("pendulum", "tiny", dream_margin=0)) == \
        divergence_bound(model)
    assert agents.dream_bound(model, [slow], mbrl.default_config("pendulum", "tiny", dream_margin=1e6)) == \
        divergence_bound(model)
    env = agents._dream_env(model, config, bound)
    assert env.unwrapped.reward_range[0] == pytest.approx(task_for("pendulum").reward_floor(bound), rel=1e-6)
    env.reset(seed=0)
    steps, done = 0, False
    while not done:  # the full torque one way pumps the pendulum past the data's speeds
        _, reward, terminated, truncated, info = env.step(env.action_space.high)
        steps, done = steps + 1, terminated or truncated
    assert info["diverged"] and steps < 200
    assert terminated and not truncated  # leaving the data ends the dream for good, at the floor for ever
    assert reward == pytest.approx(env.unwrapped.reward_range[0] / (1 - agents.GAMMA), rel=1e-6)
    assert not isinstance(agents._dream_env(model, mbrl.default_config("pendulum", "tiny", dream_margin=0)),
                          agents.LeavingTheData)
    env.close()


class _FullInput:
    """An agent that pumps at the full input, in the direction of the encoded motion times the learned
    input's sign ``b`` (as a policy that learnt to swing up and extrapolates beyond its dream)."""

    def __init__(self, space, b: float = 1.0) -> None:
        self.high, self.b = np.asarray(space.high, np.float32), b

    def predict(self, obs, deterministic=True):
        return (self.high * (1.0 if obs[-1] * self.b >= 0 else -1.0)).astype(np.float32), None


def test_beyond_the_dreams_bound_the_agent_brakes_on_the_learned_input() -> None:
    import gymnasium as gym

    from world_model.dream.wrappers import EncodeObservation
    from world_model.mbrl import collection
    from world_model.mbrl.collection import EpisodeRecorder

    model = wm.load_pretrained("pendulum")
    z = torch.tensor([[0.3, 15.0], [-2.5, -4.0]])
    obs = model.latent_observation(z).numpy()
    np.testing.assert_allclose(collection.latent_from_observation(model, obs), z.numpy(), rtol=1e-5, atol=1e-5)
    from world_model.control.energy import input_matrix

    with torch.no_grad():
        b = float(input_matrix(model, z[:1, :1])[0, 0, 0])  # the learned input's sign is the chart's
    space = gym.make("LagPendulumPixel-v0").action_space
    pump = _FullInput(space, b)
    agent = collection.BoundedAgent(pump, model, space, 10.0, deterministic=True)
    np.testing.assert_array_equal(agent(obs[0]), -np.sign(15.0 * b) * space.high)  # beyond 10 rad/s: brake
    np.testing.assert_array_equal(agent(obs[1]), pump.predict(obs[1])[0])  # inside: the agent's own action
    assert agent.braked == 1
    unbounded = collection.BoundedAgent(pump, model, space, None, deterministic=True)
    np.testing.assert_array_equal(unbounded(obs[0]), pump.predict(obs[0])[0])

    def top_speed(policy) -> float:
        recorder = EpisodeRecorder(gym.make("LagPendulumPixel-v0"))
        env = EncodeObservation(recorder, model)
        o, _ = env.reset(seed=3)
        for _ in range(150):
            o, *_ = env.step(policy(o))
        speed = float(np.abs(recorder.episode({}).states[0, :, 1]).max())  # the true state: the test's only
        env.close()
        return speed

    assert top_speed(unbounded) > 20.0  # the full input spins the real pendulum up without end
    assert top_speed(collection.BoundedAgent(pump, model, space, 10.0, deterministic=True)) < 13.0


# --------------------------------------------------------------------------- the random actions that explore


def _circle_coverage(angles: np.ndarray) -> float:
    """1 - the widest arc of the circle holding none of ``angles``, over the circle."""
    a = np.sort(np.mod(angles, 2 * np.pi))
    return 1.0 - float(np.diff(np.concatenate([a, a[:1] + 2 * np.pi])).max()) / (2 * np.pi)


def test_correlated_random_actions_pump_the_pendulum_round_the_circle() -> None:
    """The first two random episodes of the loop's seeds 0-9 (their starts as the loop draws them; the true
    state read by the test only): i.i.d. torques, at most 0.4 of gravity's, leave most pendulums swinging
    below the horizontal; the task's declared correlation time pumps nearly every one round the circle."""
    import gymnasium as gym

    from world_model.mbrl.collection import RandomActions

    correlation = mbrl.default_config("pendulum").random_correlation
    assert correlation == 0.33 and mbrl.MBRLConfig().random_correlation == 0  # the declaration's, opt-in below it
    env = gym.make("LagPendulum-v0")
    dt = env.unwrapped.task.params.dt
    coverage = {}
    for tau in (0.0, correlation):
        coverage[tau] = []
        for seed in range(10):
            stream = mbrl.stage_seed(seed, 0, "collect")
            rng = np.random.default_rng(stream)
            actions, angles = RandomActions(env.action_space, dt=dt, correlation=tau, seed=stream), []
            for _ in range(2):
                s = int(rng.integers(2**31))
                actions.start(s)
                _, info = env.reset(seed=s)
                angles.append(info["state"][0])
                for _ in range(200):
                    _, _, _, _, info = env.step(actions(None))
                    angles.append(info["state"][0])
            coverage[tau].append(_circle_coverage(np.asarray(angles)))
    env.close()
    iid, pumped = np.asarray(coverage[0.0]), np.asarray(coverage[correlation])
    assert (pumped >= 0.9).sum() >= 9 and (iid >= 0.9).sum() <= 5, (iid.round(2), pumped.round(2))


def test_random_actions_are_seeded_bounded_and_correlated_as_declared() -> None:
    import gymnasium as gym

    from world_model.mbrl.collection import RandomActions

    box = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    iid = RandomActions(box, dt=0.05, seed=3)
    reference = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    reference.seed(3)
    assert all(np.array_equal(iid(None), reference.sample()) for _ in range(5))  # as before: space.sample()

    def episode(actions: RandomActions, seed: int, n: int = 4000) -> np.ndarray:
        actions.start(seed)
        return np.stack([np.asarray(actions(None), np.float64) for _ in range(n)])

    ou = RandomActions(box, dt=0.05, correlation=0.5, seed=0)
    a, b = episode(ou, 7), episode(ou, 7)
    assert np.array_equal(a, b) and not np.array_equal(a, episode(ou, 8))  # the episode's seed draws it
    assert a.dtype == np.float64 and -2 <= a.min() and a.max() <= 2 and box.contains(ou(None))
    x = a[:, 0] - a[:, 0].mean()
    lag = lambda k: float((x[:-k] * x[k:]).mean() / (x * x).mean())  # noqa: E731
    # the clipped process keeps about exp(-k dt / tau) of its correlation at lag k (10 steps: 0.37)
    assert 0.25 < lag(10) < 0.5 and lag(2) > 0.75 and abs(lag(200)) < 0.15
    y = episode(RandomActions(box, dt=0.05, seed=0), 0)[:, 0]
    y = y - y.mean()
    assert abs(float((y[:-2] * y[2:]).mean() / (y * y).mean())) < 0.1  # i.i.d.
    discrete = RandomActions(gym.spaces.Discrete(3), dt=0.05, correlation=0.5, seed=0)
    d = episode(discrete, 1)
    assert set(np.unique(d)) == {0, 1, 2} and float(np.mean(d[1:] == d[:-1])) > 0.6  # held (i.i.d.: 1/3)
    with pytest.raises(ValueError, match="bounded Box"):
        RandomActions(gym.spaces.Box(-np.inf, np.inf, (1,)), dt=0.05, correlation=0.5)
    with pytest.raises(RuntimeError, match="start"):
        RandomActions(box, dt=0.05, correlation=0.5)(None)


def test_the_first_episodes_random_torques_are_the_configs_correlated_ones(full_run: Path) -> None:
    """The loop's iteration 0 acts with the declared correlated torques (i.i.d. ones have no memory)."""
    episode = datasets.load(full_run / mbrl.read_state(full_run)["files"]["data"][0])
    assert episode.meta["policy"] == "random"
    u = episode.actions[0, :, 0].astype(np.float64)
    u = u - u.mean()
    assert float((u[:-1] * u[1:]).mean() / (u * u).mean()) > 0.7  # exp(-0.05 / 0.33) = 0.86 before clipping


# --------------------------------------------------------------------------- the dream's input gain


def test_the_dreams_input_gain_scales_each_episodes_actions_reproducibly() -> None:
    """Each episode's actions reach the env scaled by one gain in [low, 1]; a seeded reset draws the same gains."""
    import gymnasium as gym

    from world_model.mbrl.agents import InputGain

    env, plain = InputGain(gym.make("LagPendulum-v0"), 0.5), gym.make("LagPendulum-v0")
    gains = []
    for episode in range(6):
        seed = 7 if episode == 0 else None
        _, info = env.reset(seed=seed)
        plain.reset(options={"state": info["state"]})
        assert 0.5 <= env.gain <= 1
        gains.append(env.gain)
        _, _, _, _, got = env.step(np.array([2.0], np.float32))
        _, _, _, _, want = plain.step(np.array([2.0 * env.gain], np.float32))
        assert np.allclose(got["state"], want["state"]), episode
    assert len(set(gains)) == 6 and min(gains) < 0.75  # drawn per episode, over the range
    env.reset(seed=7)
    assert env.gain == gains[0]
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        InputGain(gym.make("LagPendulum-v0"), 0.0)
    with pytest.raises(ValueError, match="Box"):
        InputGain(gym.make("LagAcrobot-v0"), 0.8)


def test_the_agents_dream_of_a_continuous_task_has_the_input_gain() -> None:
    from world_model.mbrl import agents

    model = wm.LagNetViP(wm.preset("tiny-pendulum").model)
    config = mbrl.default_config("pendulum", "tiny")
    assert config.dream_gain == 0.8 and mbrl.MBRLConfig().dream_gain == 1  # opt-in below the defaults
    assert isinstance(agents._dream_env(model, config, 10.0), agents.InputGain)
    plain = mbrl.default_config("pendulum", "tiny", dream_gain=1)
    assert not isinstance(agents._dream_env(model, plain, 10.0), agents.InputGain)
    assert mbrl.default_config("acrobot", "tiny").dream_gain == 1  # Discrete actions are never scaled
    for gain in (0, 1.5, float("nan"), True):
        with pytest.raises(mbrl.MBRLConfigError, match="dream_gain"):
            mbrl.default_config("pendulum", "tiny", dream_gain=gain)
