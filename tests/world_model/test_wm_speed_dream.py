"""The fast dream: cached frames, the numpy single dream against the torch batch, the divergence
bound stored at training time, the dream's task (D3), divergence_threshold validation (D4) and
the reward range in float32."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import lagnet_envs  # noqa: F401 - registers the ids
import world_model as wm
from lagnet_envs.tasks import pendulum_reward, task_for
from world_model.dream import divergence
from world_model.dream.env import DreamVecEnv, DreamVectorEnv, LagDreamEnv, _to_uint8, reward_range
from world_model.dream.wrappers import EncodeObservation
from world_model.model import checkpoint

SYSTEMS = ("pendulum", "acrobot")


@pytest.fixture(scope="module", params=SYSTEMS)
def shipped(request):
    return wm.load_pretrained(request.param)


def full_decode(model, z, history, *, fast: bool = True) -> np.ndarray:
    """All three frames decoded from the state, as the dream did before it cached frames."""
    with torch.inference_mode():
        return _to_uint8(model.decode_window(torch.as_tensor(z), torch.as_tensor(history), fast=fast))


# --------------------------------------------------------------------------- cached frames


def test_cached_frames_equal_decoding_all_three_single(shipped) -> None:
    """A pixel dream decodes only the newest frame: every observation equals decoding all three
    frames of its state with the same (fast) decoder, exactly, and the exact decoder's to one
    uint8 level."""
    env = LagDreamEnv(shipped)
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(40):
        obs, _, term, trunc, info = env.step(env.action_space.sample())
        if term or trunc:
            break
        np.testing.assert_array_equal(obs, full_decode(shipped, env.z, env.history)[0])
        exact = full_decode(shipped, env.z, env.history, fast=False)[0]
        assert np.abs(obs.astype(int) - exact.astype(int)).max() <= 1


def test_cached_frames_equal_decoding_all_three_batched(shipped) -> None:
    venv = DreamVectorEnv(6, shipped, max_episode_steps=15)  # restarts mid-run: rows restart, others go on
    venv.reset(seed=2)
    venv.action_space.seed(2)
    for _ in range(40):
        obs, *_ = venv.step(venv.action_space.sample())
        np.testing.assert_array_equal(obs, full_decode(shipped, venv.z, venv.history))


def test_a_latent_set_from_outside_is_decoded_whole(pendulum_shipped_vec) -> None:
    """SB3's set_attr("z") moves a row: its next observation shows the new motion in all three frames."""
    venv = pendulum_shipped_vec
    venv.reset()
    venv.set_attr("z", torch.tensor([[1.0, 2.0]]), indices=[1])
    obs, *_ = venv.step(np.zeros((3, 1), np.float32))
    inner = venv.venv
    np.testing.assert_array_equal(obs, full_decode(inner.model, inner.z, inner.history))


@pytest.fixture
def pendulum_shipped_vec():
    venv = DreamVecEnv(3, "pendulum")
    yield venv
    venv.close()


@torch.inference_mode()
def test_single_numpy_dream_follows_the_torch_batch() -> None:
    """The single dream steps on numpy, the batch on torch: same start, same actions, latent
    observations within 1e-4 and rewards within 1e-4 over 30 steps."""
    single = LagDreamEnv("pendulum", obs_type="latent")
    batch = DreamVectorEnv(16, "pendulum", obs_type="latent")
    a, _ = single.reset(seed=5)
    b, _ = batch.reset(seed=5)
    np.testing.assert_allclose(a, b[0], atol=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(30):
        actions = rng.uniform(-2, 2, (16, 1)).astype(np.float32)
        a, ra, *_ = single.step(actions[0])
        b, rb, *_ = batch.step(actions)
        np.testing.assert_allclose(a, b[0], rtol=0, atol=1e-4)
        assert ra == pytest.approx(rb[0], abs=1e-4)


# --------------------------------------------------------------------------- the divergence bound


def test_training_stores_the_bound(pendulum_ckpt: Path) -> None:
    """train() writes the bound into the checkpoint's training metadata; it equals the computed one."""
    _, meta = checkpoint.read_metadata(pendulum_ckpt)
    record = meta[divergence.META_KEY]
    model = wm.load(pendulum_ckpt)
    assert record["value"] == divergence.latent_bound(model)
    assert record["weights_sha256"] == divergence.weights_digest(model)
    assert divergence.divergence_bound(model) == record["value"]


@pytest.mark.parametrize("name", SYSTEMS)
def test_shipped_checkpoints_carry_the_bound(name: str) -> None:
    model = wm.load_pretrained(name)
    record = model.training_meta[divergence.META_KEY]
    assert record["weights_sha256"] == divergence.weights_digest(model)
    # computed here and now: within float32 rounding of another CPU's convolution kernels
    assert record["value"] == pytest.approx(divergence.latent_bound(model), rel=1e-6)


def test_making_the_dream_generates_no_data(pendulum_ckpt: Path, monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("LagDream-v0 generated data")

    monkeypatch.setattr(lagnet_envs.datasets, "generate", refuse)
    monkeypatch.setattr(divergence, "latent_bound", refuse)
    for ckpt in ("pendulum", "acrobot", str(pendulum_ckpt)):
        env = gym.make("LagDream-v0", checkpoint=ckpt)
        assert env.unwrapped.core.threshold > 0
        gym.make_vec("LagDream-v0", num_envs=2, vectorization_mode="vector_entry_point", checkpoint=ckpt)


def test_a_stale_or_missing_record_is_computed_once(pendulum_ckpt: Path, monkeypatch) -> None:
    """Weights changed since the record (a fine-tuned copy that kept the metadata), or no record
    (an older checkpoint): the bound is computed, once per process for the same weights."""
    model = wm.load(pendulum_ckpt)
    with torch.no_grad():
        model.encoder.linear.bias.add_(0.5)
    calls = []
    real = divergence.latent_bound
    monkeypatch.setattr(divergence, "latent_bound", lambda m: calls.append(1) or real(m))
    bound = divergence.divergence_bound(model)
    assert bound == real(model) and bound != model.training_meta[divergence.META_KEY]["value"]
    model.training_meta = {"epoch": 1, "history": []}
    assert divergence.divergence_bound(model) == bound
    assert len(calls) == 1


# --------------------------------------------------------------------------- D3: the dream's system


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version:UserWarning")
def test_encode_observation_checks_the_dreams_system() -> None:
    dream = gym.make("LagDream-v0")  # the shipped pendulum
    assert dream.unwrapped.task.system == "pendulum"
    with pytest.raises(ValueError, match="a model of the acrobot for an environment of the pendulum"):
        EncodeObservation(dream, "acrobot")
    assert EncodeObservation(gym.make("LagDream-v0"), "pendulum").reset(seed=0)[0].shape == (3,)
    acro = gym.make("LagDream-v0", checkpoint="acrobot")
    with pytest.raises(ValueError, match="a model of the pendulum for an environment of the acrobot"):
        EncodeObservation(acro, "pendulum")
    venv = gym.make_vec("LagDream-v0", num_envs=2, vectorization_mode="vector_entry_point", checkpoint="acrobot")
    assert venv.task.system == "acrobot"


# --------------------------------------------------------------------------- D4: divergence_threshold


@pytest.mark.parametrize(
    ("value", "error", "match"),
    [
        (-1, ValueError, r"or a finite number > 0 .*, got -1"),
        (0, ValueError, r"or a finite number > 0 .*, got 0"),
        (0.0, ValueError, r"or a finite number > 0 .*, got 0.0"),
        (float("nan"), ValueError, r"or a finite number > 0 .*, got nan"),
        (float("inf"), ValueError, r"or a finite number > 0 .*, got inf"),
        (-np.inf, ValueError, r"or a finite number > 0 .*, got -inf"),
        ("abc", TypeError, r"or a number, got 'abc'"),
        ("5", TypeError, r"or a number, got '5'"),
        (True, TypeError, r"or a number, got True"),
        ([1.0], TypeError, r"or a number, got \[1.0\]"),
    ],
)
def test_bad_divergence_threshold_says_which(value, error, match) -> None:
    """Before the fix: -1 truncated every step, 0 became the default, nan turned the bound off and
    "abc" gave a bare float() error."""
    for make in (lambda: LagDreamEnv("pendulum", divergence_threshold=value),
                 lambda: DreamVectorEnv(2, "pendulum", divergence_threshold=value)):
        with pytest.raises(error, match=rf"^divergence_threshold must be None \(the model's default bound\) {match}"):
            make()


@pytest.mark.parametrize("value", [None, 5, 5.0, np.float32(5), np.int64(7)])
def test_good_divergence_thresholds(value) -> None:
    env = LagDreamEnv("pendulum", divergence_threshold=value)
    expected = divergence.divergence_bound(env.model) if value is None else float(value)
    assert env.core.threshold == expected


# --------------------------------------------------------------------------- reward range


def test_pendulum_reward_range_is_the_real_reward_at_the_speed_bound_in_float32() -> None:
    """The pendulum's real reward is unbounded below; a dream representing speeds up to ``w`` pays down to
    the reward at theta = -pi (pi wraps to -pi), speed ``w``, torque 2: at 8 rad/s Pendulum-v1's range.
    Stated as the float32 nearest it on the side of 0, which clipping in float32 keeps."""
    task = task_for("pendulum")
    assert task.reward_range == (-np.inf, 0.0)
    for speed in (8.0, 25.835131645202637):
        lo, hi = reward_range(task, speed)
        worst = pendulum_reward(-np.pi, speed, 2.0)
        assert hi == 0.0 and float(np.float32(lo)) == lo
        assert worst <= lo < worst + 1e-5
    assert reward_range(task, 8.0)[0] == pytest.approx(-16.2736044, abs=1e-6)
    assert reward_range(task_for("acrobot"), 1e3) == (-1.0, 0.0)


def test_no_dream_reward_leaves_the_range(pendulum_ckpt: Path) -> None:
    """A reward head scaled far beyond the task's range (once, clipping in float32 to -16.2736044 gave
    -16.2736053): every reward lies inside the dream's stated range, in float64
    (LagDreamEnv) and float32 (SB3's DreamVecEnv), and reaches its ends."""
    model = wm.load(pendulum_ckpt)
    with torch.no_grad():
        model.reward_std.fill_(1e12)  # beyond the floor at the bound's speed (about -2e8)
    env = LagDreamEnv(model, obs_type="latent", divergence_threshold=1e3)
    lo, hi = env.reward_range
    assert lo == reward_range(task_for("pendulum"), env.core.speed_bound)[0]
    env.reset(seed=0)
    env.action_space.seed(0)
    rewards = np.array([env.step(env.action_space.sample())[1] for _ in range(30)])
    assert rewards.min() >= lo and rewards.max() <= hi
    assert set(rewards) <= {lo, hi}  # every reward clipped, to one end or the other
    venv = DreamVecEnv(8, model, obs_type="latent", divergence_threshold=1e3)
    venv.reset()
    for _ in range(10):
        _, r, _, _ = venv.step(np.random.default_rng(0).uniform(-2, 2, (8, 1)).astype(np.float32))
        assert r.dtype == np.float32 and float(r.min()) >= lo and float(r.max()) <= hi


def test_speed_bound_of_angle_and_euclidean_models(pendulum_ckpt: Path) -> None:
    """An angle model's dream represents speeds up to its latent bound; a euclidean one's, the real sample's
    largest speed scaled by the bound over the sample's latent magnitude (stored by training: no data made)."""
    shipped = wm.load_pretrained("pendulum")
    assert shipped.angles and divergence.speed_bound(shipped) == divergence.divergence_bound(shipped)
    assert divergence.speed_bound(shipped, 10.0) == 10.0
    model = wm.load(pendulum_ckpt)
    record = model.training_meta[divergence.META_KEY]
    spec = divergence._sample_spec(model)
    states = divergence._real_sample(spec)[1]
    assert record["sample_speed"] == float(np.abs(states[:, 1:]).max()) > 0
    if not model.angles:
        assert divergence.speed_bound(model) == pytest.approx(divergence.FACTOR * record["sample_speed"])
        assert divergence.speed_bound(model, 2 * record["value"]) == pytest.approx(
            2 * divergence.FACTOR * record["sample_speed"])
