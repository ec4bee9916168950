"""Hostile inputs to lagnet plan / inspect, the dream's divergence reward, checkpoint integrity
and the errors around them: outputs of one run only, checks before any work, no raw tracebacks."""

from __future__ import annotations

import json
import pickle
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from wm_testutil import REPO, interruptible, state_dicts_equal, subprocess_env, usage_error

import lagnet_envs  # noqa: F401 - registers the ids
import world_model as wm
from lagnet_envs import datasets
from lagnet_envs.tasks import task_for
from world_model import threads
from world_model.cli import commands as cli
from world_model.control import controllers as control
from world_model.control import inspection, plan
from world_model.dream.env import DreamVectorEnv, reward_range
from world_model.model import checkpoint
from world_model.model.checkpoint import CheckpointError

OLD_JSON, OLD_GIF = b'{"returns": [-1.0], "from": "an earlier run"}\n', b"GIF89a an earlier run"


@pytest.fixture
def used_out(tmp_path: Path) -> Path:
    """An output directory holding an earlier plan run's plan.json and plan.gif."""
    out = tmp_path / "plan"
    out.mkdir()
    (out / "plan.json").write_bytes(OLD_JSON)
    (out / "plan.gif").write_bytes(OLD_GIF)
    return out


def no_episodes(*args, **kwargs):
    raise AssertionError("an episode ran before the arguments were checked")


def plan_argv(out: Path, *extra: str) -> list[str]:
    return ["plan", "pendulum", "--controller", "energy", "--episodes", "1", "--out", str(out), *extra]


# --------------------------------------------------------------------------- lagnet plan: its outputs


def test_plan_refuses_a_used_out_without_overwrite(used_out: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(plan, "play_episode", no_episodes)
    err = usage_error(plan_argv(used_out), capsys)
    assert "already holds a plan run (plan.json, plan.gif); pass --overwrite" in err
    assert (used_out / "plan.json").read_bytes() == OLD_JSON and (used_out / "plan.gif").read_bytes() == OLD_GIF
    with pytest.raises(plan.PlanOutputError, match="already holds a plan run"):
        plan.run(plan.PlanOptions(episodes=1), used_out)


def test_plan_overwrite_without_a_gif_leaves_no_earlier_gif(used_out: Path) -> None:
    cli.main(plan_argv(used_out, "--overwrite", "--no-gif"))
    result = json.loads((used_out / "plan.json").read_text())
    assert len(result["returns"]) == 1 and result["options"]["gif"] is False
    assert sorted(p.name for p in used_out.iterdir()) == ["plan.json"]  # the earlier GIF is gone, no temporaries


def test_an_interrupted_plan_exits_130_and_keeps_the_earlier_outputs(used_out: Path, capsys, monkeypatch) -> None:
    """Interrupted after the first (recorded) episode: the earlier run's files stay, as a pair."""
    real, calls = plan.play_episode, []

    def interrupted_at_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(plan, "play_episode", interrupted_at_the_second)
    with pytest.raises(SystemExit) as e:
        cli.main(plan_argv(used_out, "--overwrite", "--episodes", "3"))
    assert e.value.code == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and sum("interrupted" in line for line in err.splitlines()) == 1
    assert (used_out / "plan.json").read_bytes() == OLD_JSON and (used_out / "plan.gif").read_bytes() == OLD_GIF
    assert sorted(p.name for p in used_out.iterdir()) == ["plan.gif", "plan.json"]


def test_sigint_in_plan_is_one_line_and_exit_130(used_out: Path) -> None:
    """A real SIGINT (Ctrl-C) once the first episode is done."""
    argv = [sys.executable, "-m", "world_model.cli", *plan_argv(used_out, "--overwrite", "--episodes", "100")]
    proc = subprocess.Popen(argv, cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=interruptible)
    seen = b""
    try:
        while b"1/100" not in seen:
            chunk = proc.stderr.read1(4096)
            if not chunk:
                break
            seen += chunk
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=120)
    finally:
        proc.kill()
    err = (seen + rest).decode()
    assert b"1/100" in seen, err
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert sum("interrupted" in line for line in err.splitlines()) == 1
    assert (used_out / "plan.json").read_bytes() == OLD_JSON and (used_out / "plan.gif").read_bytes() == OLD_GIF


@pytest.mark.parametrize("taken", ["plan.json", "plan.gif"])
def test_plan_checks_its_outputs_before_any_episode(tmp_path: Path, capsys, monkeypatch, taken: str) -> None:
    out = tmp_path / "plan"
    (out / taken).mkdir(parents=True)
    monkeypatch.setattr(plan, "play_episode", no_episodes)
    err = usage_error(plan_argv(out, "--overwrite"), capsys)
    assert f"{out / taken} is a directory" in err


@pytest.mark.parametrize("seed, episodes", [(2**63 - 1, 2), (2**63, 1), (2**64, 1), (0, 10**20)])
def test_plan_seeds_beyond_int64_are_usage_errors(tmp_path: Path, capsys, monkeypatch, seed: int,
                                                  episodes: int) -> None:
    monkeypatch.setattr(plan, "play_episode", no_episodes)
    argv = ["plan", "pendulum", "--seed", str(seed), "--episodes", str(episodes), "--out", str(tmp_path / "p")]
    assert "beyond the largest, 2**63 - 1" in usage_error(argv, capsys)
    assert not (tmp_path / "p").exists()


def test_plan_options_are_checked() -> None:
    assert plan.PlanOptions(seed=2**63 - 2, episodes=2).seed == 2**63 - 2
    for kwargs, error in (({"seed": 2**63 - 1, "episodes": 2}, ValueError), ({"episodes": 0}, ValueError),
                          ({"seed": -1}, ValueError), ({"episodes": 2.0}, TypeError), ({"seed": True}, TypeError)):
        with pytest.raises(error):
            plan.PlanOptions(**kwargs)


def test_threads_are_bounded_by_the_cores(tmp_path: Path, capsys, monkeypatch) -> None:
    cores = threads.available_cores()
    monkeypatch.setattr(plan, "play_episode", no_episodes)
    err = usage_error(["plan", "pendulum", "--threads", str(cores + 1), "--out", str(tmp_path / "p")], capsys)
    assert f"give at most {cores}" in err
    monkeypatch.setenv(threads.ENV_VAR, str(cores + 1))
    with pytest.raises(ValueError, match=f"more threads than the {cores} cores .* at most {cores}"):
        threads.count()
    monkeypatch.setenv(threads.ENV_VAR, str(cores))
    assert threads.count() == cores


def test_a_controller_that_does_not_fit_names_the_action_space() -> None:
    with pytest.raises(ValueError, match=r"MPPI does not fit the Discrete action space Discrete\(3\) of the acrobot"):
        control.make_controller("mppi", wm.load_pretrained("acrobot"))


# --------------------------------------------------------------------------- lagnet inspect


@pytest.mark.parametrize("n", ["1", str(inspection.MIN_CONFIGURATIONS - 1)])
def test_inspect_needs_a_minimum_of_configurations(tmp_path: Path, capsys, n: str) -> None:
    err = usage_error(["inspect", "pendulum", "--configurations", n, "--out", str(tmp_path / "i")], capsys)
    assert f"must be >= {inspection.MIN_CONFIGURATIONS}" in err
    with pytest.raises(ValueError, match=f">= {inspection.MIN_CONFIGURATIONS}"):
        inspection.physics_report(wm.load_pretrained("pendulum"), configurations=int(n))


def test_inspect_checks_memory_before_allocating(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(datasets, "generate", no_episodes)
    err = usage_error(["inspect", "acrobot", "--configurations", "100000000", "--out", str(tmp_path / "i")], capsys)
    assert "in memory, more than the" in err and "lower it" in err
    assert not (tmp_path / "i").exists()


def test_inspect_writes_valid_json_for_a_degenerate_model(tmp_path: Path, monkeypatch) -> None:
    """A learned mass matrix of zeros has no scale: the errors are None with a warning, never NaN."""
    real = inspection.learned_quantities

    def zero_inertia(model, q):
        out = real(model, q)
        return {**out, "D": np.zeros_like(out["D"])}

    monkeypatch.setattr(inspection, "learned_quantities", zero_inertia)
    report = inspection.inspect(wm.load_pretrained("pendulum"), tmp_path, configurations=inspection.MIN_CONFIGURATIONS)
    text = (tmp_path / "inspect.json").read_text()

    def no_constants(name: str):
        raise AssertionError(f"{name} in inspect.json")

    saved = json.loads(text, parse_constant=no_constants)
    assert saved["median_relative_error"]["D"] is None and saved["warnings"]
    assert any("median_relative_error.D" in w for w in report["warnings"])


# --------------------------------------------------------------------------- the dream's divergence reward


@pytest.mark.parametrize("clip_reward", [True, False])
def test_a_diverged_step_pays_the_worst_reward(broken_ckpt: Path, nan_ckpt: Path, clip_reward: bool) -> None:
    for ckpt in (broken_ckpt, nan_ckpt):
        env = gym.make("LagDream-v0", checkpoint=str(ckpt), obs_type="latent", clip_reward=clip_reward)
        core = env.unwrapped.core
        worst = reward_range(task_for("pendulum"), core.speed_bound)[0]  # the real reward at the bound
        assert worst == core.diverged_reward < -16.28  # beyond Pendulum-v1's speed: the tiny model's bound is larger
        env.reset(seed=0)
        _, reward, _, truncated, info = env.step(np.ones(1, np.float32))
        assert info["diverged"] and truncated and reward == pytest.approx(worst, abs=1e-6)
        venv = DreamVectorEnv(4, str(ckpt), obs_type="latent", clip_reward=clip_reward)
        venv.reset(seed=0)
        _, rewards, _, _, info = venv.step(np.ones((4, 1), np.float32))
        assert info["diverged"].all()
        np.testing.assert_allclose(rewards, worst, atol=1e-6)


# --------------------------------------------------------------------------- checkpoints


def data_start(path: Path) -> int:
    return 8 + int.from_bytes(path.read_bytes()[:8], "little")


def test_a_checkpoint_header_holds_the_tensors_sha256(pendulum_ckpt: Path) -> None:
    with safe_open(str(pendulum_ckpt), framework="pt") as f:
        meta = f.metadata()
    assert meta["format_version"] == str(checkpoint.FORMAT_VERSION)
    assert meta["tensors_sha256"] == checkpoint.tensors_digest(load_file(str(pendulum_ckpt)))


@pytest.mark.parametrize("where", [0.1, 0.5, 0.97])
def test_flipped_tensor_bytes_are_refused(pendulum_ckpt: Path, tmp_path: Path, where: float) -> None:
    raw = bytearray(pendulum_ckpt.read_bytes())
    start = data_start(pendulum_ckpt)
    at = start + int(where * (len(raw) - start)) // 4 * 4  # a float's lowest mantissa byte: still finite
    raw[at] ^= 0x01
    path = tmp_path / "flipped.safetensors"
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="do not match the SHA-256 in its header"):
        wm.load(path)  # the weights alone, even if the flipped byte is the optimizer's


def test_the_digest_is_checked_and_older_headers_load(pendulum_ckpt: Path, tmp_path: Path) -> None:
    tensors = load_file(str(pendulum_ckpt))
    with safe_open(str(pendulum_ckpt), framework="pt") as f:
        meta = f.metadata()
    without = {k: v for k, v in meta.items() if k != "tensors_sha256"}
    path = tmp_path / "v.safetensors"
    save_file(tensors, str(path), metadata=without)  # version 2 must carry it
    with pytest.raises(CheckpointError, match="no valid tensors_sha256"):
        wm.load(path)
    save_file(tensors, str(path), metadata={**without, "format_version": "1"})  # written before the digest
    assert state_dicts_equal(wm.load(path).state_dict(), wm.load(pendulum_ckpt).state_dict())
    for name in checkpoint.PRETRAINED:  # the shipped models are such files
        wm.load_pretrained(name)


def test_an_npz_checkpoint_is_described_as_one(tmp_path: Path, capsys) -> None:
    path = datasets.generate("pendulum", 2, 2, seed=0).save(tmp_path / "data.npz")
    with pytest.raises(CheckpointError, match=r"is a numpy \.npz archive .*not a model checkpoint") as e:
        wm.load(path)
    assert "pickle" not in str(e.value)
    err = usage_error(["plan", "pendulum", "--checkpoint", str(path), "--out", str(tmp_path / "p")], capsys)
    assert "numpy .npz archive" in err


def test_an_empty_or_directory_checkpoint_says_so(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="checkpoint is empty"):
        gym.make("LagDream-v0", checkpoint="")
    with pytest.raises(FileNotFoundError, match="is a directory; give the .safetensors file in it"):
        gym.make("LagDream-v0", checkpoint=str(tmp_path))


def test_no_error_suggests_loading_a_pickle(tmp_path: Path) -> None:
    from world_model.mbrl.agent_checkpoint import load_replay_buffer

    pickled = tmp_path / "episode.npz"
    pickled.write_bytes(pickle.dumps({"obs": [1, 2]}))
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([None, 1], dtype=object), allow_pickle=True)
    buffer = tmp_path / "buffer.npz"
    np.savez(buffer, format=np.array([{"a": 1}], dtype=object))
    messages = []
    for path in (pickled, objects):
        with pytest.raises(ValueError) as e:
            datasets.load(path)
        messages.append(str(e.value))
    for message in messages:
        assert "allow_pickle" not in message and "never loads" in message, message
    # a replay buffer reads only its known members, with their dtypes checked first: no object is loaded
    with pytest.raises(CheckpointError) as e:
        load_replay_buffer(buffer, None)
    assert "allow_pickle" not in str(e.value) and "pickled" in str(e.value), str(e.value)


def test_checkpoint_round_trip_keeps_tensors_bit_for_bit(pendulum_ckpt: Path, tmp_path: Path) -> None:
    model = wm.load(pendulum_ckpt)
    path = checkpoint.save(tmp_path / "again.safetensors", model, model.run_config)
    assert state_dicts_equal(wm.load(path).state_dict(), model.state_dict())
    assert torch.equal(load_file(str(path))["model.encoder.linear.weight"],
                       load_file(str(pendulum_ckpt))["model.encoder.linear.weight"])
