"""``--device`` and ``device=``: one reader (world_model.device) for every command and the dream; a bad
name is a ValueError from the Python API and a usage error (exit 2) before any work from the CLI."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from wm_testutil import usage_error

import lagnet_envs  # noqa: F401 - registers the ids
from world_model.control import plan as plan_mod
from world_model.device import resolve_device

CUDA = torch.cuda.is_available()
#: Names no machine accepts: malformed, of an unknown type, or an index where none is taken.
MALFORMED = ["tpu", "cuda:x", "cpu:1", "gpu", "", "cuda:-1", "cuda:0:1"]


def test_names_are_read_in_one_place() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    for name in MALFORMED:
        with pytest.raises(ValueError, match="device"):
            resolve_device(name)
    with pytest.raises(TypeError, match="device must be a string"):
        resolve_device(0)  # type: ignore[arg-type]


@pytest.mark.skipif(CUDA, reason="checks the refusal of CUDA on a machine without it")
def test_cuda_without_cuda_is_refused() -> None:
    for name in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device(name)


def test_plan_options_check_the_device() -> None:
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        plan_mod.PlanOptions(device="tpu")
    assert plan_mod.PlanOptions(device="cpu").device == "cpu"


def _commands(tmp_path: Path, pendulum_ckpt: Path) -> dict[str, list[str]]:
    """A command line of each command that would start work, but for its ``--device``."""
    out = str(tmp_path / "out")
    return {
        "train": ["train", "--preset", "tiny-pendulum", "--out", out],
        "evaluate": ["evaluate", str(pendulum_ckpt), "--out", out],
        "mbrl": ["mbrl", "pendulum", "--preset", "tiny", "--out", out],
        "plan": ["plan", "pendulum", "--checkpoint", str(pendulum_ckpt), "--controller", "mppi",
                 "--episodes", "1", "--out", out],
        "inspect": ["inspect", "pendulum", "--checkpoint", str(pendulum_ckpt), "--out", out],
    }


@pytest.mark.parametrize("command", ["train", "evaluate", "mbrl", "plan", "inspect"])
@pytest.mark.parametrize("name", ["cuda:x", "tpu"] + ([] if CUDA else ["cuda"]))
def test_a_bad_device_is_a_usage_error_before_any_work(command, name, tmp_path, capsys, no_work,
                                                       pendulum_ckpt) -> None:
    argv = [*_commands(tmp_path, pendulum_ckpt)[command], "--device", name]
    err = usage_error(argv, capsys)
    assert "--device: " in err and "unrecognized" not in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_the_dream_reads_the_device(pendulum_ckpt) -> None:
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        gym.make("LagDream-v0", checkpoint=str(pendulum_ckpt), device="tpu")
    with pytest.raises(ValueError, match="unknown device"):
        gym.make_vec("LagDream-v0", num_envs=2, vectorization_mode="vector_entry_point",
                     checkpoint=str(pendulum_ckpt), device="cuda:x")
    if not CUDA:
        with pytest.raises(ValueError, match="no CUDA device"):
            gym.make_vec("LagDream-v0", num_envs=2, vectorization_mode="vector_entry_point",
                         checkpoint=str(pendulum_ckpt), device="cuda")
    else:  # one dream steps on numpy: the batched one takes the GPU
        with pytest.raises(ValueError, match="single dream steps on numpy"):
            gym.make("LagDream-v0", checkpoint=str(pendulum_ckpt), device="cuda")
    one = gym.make("LagDream-v0", checkpoint=str(pendulum_ckpt), device="auto")  # auto: the CPU for one dream
    obs, _ = one.reset(seed=0)
    assert obs.shape == (3, 32, 32)


def _vector_dream(ckpt: Path, device: str, steps: int = 5):
    env = gym.make_vec("LagDream-v0", num_envs=8, vectorization_mode="vector_entry_point", checkpoint=str(ckpt),
                       device=device, obs_type="latent", latent_noise=0.01)
    obs, _ = env.reset(seed=3)
    rows = [obs]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-2, 2, (8, 1)).astype(np.float32))
        assert isinstance(reward, np.ndarray) and isinstance(terminated, np.ndarray)
        rows.append(obs)
    return env, np.stack(rows)


def test_the_batched_dream_on_the_cpu_device(pendulum_ckpt) -> None:
    env, cpu = _vector_dream(pendulum_ckpt, "cpu")
    assert env.unwrapped.z.device.type == "cpu"
    _, again = _vector_dream(pendulum_ckpt, "cpu")
    np.testing.assert_array_equal(cpu, again)


@pytest.mark.skipif(not CUDA, reason="no CUDA device")
def test_the_batched_dream_runs_on_cuda(pendulum_ckpt) -> None:
    env, gpu = _vector_dream(pendulum_ckpt, "cuda")
    assert env.unwrapped.z.device.type == "cuda"
    assert next(env.unwrapped.model.parameters()).device.type == "cuda"
    _, cpu = _vector_dream(pendulum_ckpt, "cpu")
    np.testing.assert_allclose(gpu, cpu, atol=1e-3)


@pytest.mark.skipif(not CUDA, reason="no CUDA device")
def test_plan_and_inspect_run_on_cuda(tmp_path) -> None:
    from world_model.cli import commands as cli

    assert cli.main(["plan", "pendulum", "--controller", "mppi", "--episodes", "1", "--no-gif", "--device", "cuda",
                     "--out", str(tmp_path / "plan")]) == 0
    assert cli.main(["inspect", "pendulum", "--configurations", "100", "--device", "cuda",
                     "--out", str(tmp_path / "inspect")]) == 0


@pytest.mark.skipif(not CUDA, reason="no CUDA device")
def test_train_and_evaluate_run_on_cuda(tmp_path) -> None:
    import world_model as wm
    from world_model.cli import commands as cli

    run = tmp_path / "run"
    assert cli.main(["train", "--preset", "tiny-pendulum-angles", "--out", str(run), "--device", "cuda"]) == 0
    model = wm.load(run / "checkpoint.safetensors")  # CPU tensors in the file
    assert next(model.parameters()).device.type == "cpu"
    assert cli.main(["evaluate", str(run / "checkpoint.safetensors"), "--num-trajectories", "20", "--device", "cuda",
                     "--out", str(tmp_path / "eval")]) == 0


@pytest.mark.skipif(not CUDA, reason="no CUDA device")
def test_mbrl_runs_on_cuda(tmp_path) -> None:
    from world_model.cli import commands as cli

    assert cli.main(["mbrl", "pendulum", "--preset", "tiny", "--actor", "planner", "--controller", "mppi",
                     "--iterations", "1", "--device", "cuda", "--out", str(tmp_path / "run")]) == 0


def test_training_on_the_cpu_device_is_the_default(tmp_path) -> None:
    """``device="cpu"`` trains exactly as no device (the same weights, bit for bit)."""
    import torch

    import world_model as wm
    from world_model.training import train

    config = wm.preset("tiny-pendulum").replace(train={"epochs": 1})
    a = train(config, tmp_path / "a", progress=False).checkpoint
    b = train(config, tmp_path / "b", progress=False, device="cpu").checkpoint
    for (name, x), (_, y) in zip(wm.load(a).state_dict().items(), wm.load(b).state_dict().items(), strict=True):
        assert torch.equal(x, y), name
