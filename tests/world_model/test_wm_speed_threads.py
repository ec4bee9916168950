"""world_model.threads: one option (LAGNET_THREADS), the CLI's setting, small-batch paths that run
on it and restore the caller's count, and a library import that changes nothing."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from wm_testutil import subprocess_env

import lagnet_envs  # noqa: F401 - registers the ids
from world_model import threads
from world_model.cli import commands as cli
from world_model.dream.wrappers import EncodeObservation


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_count_reads_the_one_option(monkeypatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    monkeypatch.delenv(threads.ENV_VAR, raising=False)
    assert threads.count() == 1
    monkeypatch.setenv(threads.ENV_VAR, " 3 ")
    assert threads.count() == 3


@pytest.mark.parametrize("bad", ["0", "-2", "two", "1.5"])
def test_a_bad_value_names_the_option(monkeypatch, bad: str) -> None:
    monkeypatch.setenv(threads.ENV_VAR, bad)
    with pytest.raises(ValueError, match=f"LAGNET_THREADS must be an integer >= 1 .*, got '{bad}'"):
        threads.count()


def test_limited_sets_and_restores(two_threads, monkeypatch) -> None:
    monkeypatch.delenv(threads.ENV_VAR, raising=False)
    with threads.limited() as n:
        assert n == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), threads.limited(1):
        raise RuntimeError("restored even so")
    assert torch.get_num_threads() == 2


def test_small_batch_paths_run_on_the_option_and_restore(two_threads, monkeypatch) -> None:
    """A single dream's reset/step and EncodeObservation run on LAGNET_THREADS (default 1) threads."""
    monkeypatch.delenv(threads.ENV_VAR, raising=False)
    seen = []
    dream = gym.make("LagDream-v0", obs_type="latent")
    model = dream.unwrapped.model
    real_step = model.step
    monkeypatch.setattr(model, "step", lambda z, u: seen.append(torch.get_num_threads()) or real_step(z, u))
    dream.reset(seed=0)
    dream.step(np.zeros(1, np.float32))
    enc = EncodeObservation(gym.make("LagPendulumPixel-v0"), model)
    enc.reset(seed=0)
    enc.step(np.zeros(1, np.float32))
    assert seen and set(seen) == {1}
    assert torch.get_num_threads() == 2


def test_importing_lagnet_changes_no_thread_setting() -> None:
    code = ("import torch; torch.set_num_threads(2); import world_model, world_model.dream, "
            "lagnet_envs; print(torch.get_num_threads())")
    env = {k: v for k, v in subprocess_env().items() if k != "OMP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "2"


def test_the_cli_refuses_a_bad_option_before_any_work(monkeypatch, capsys) -> None:
    monkeypatch.setenv(threads.ENV_VAR, "many")
    with pytest.raises(cli.UsageError) as e:
        cli.main(["bench", "dream", "--seconds", "0.01"])
    assert e.value.code == 2 and "LAGNET_THREADS must be an integer >= 1" in str(e.value)


def test_the_cli_sets_the_count(monkeypatch, two_threads) -> None:
    monkeypatch.setenv(threads.ENV_VAR, "1")
    seen = []
    monkeypatch.setattr(cli, "cmd_bench", lambda args: seen.append(torch.get_num_threads()))
    cli.main(["bench", "dream"])
    assert seen == [1]
