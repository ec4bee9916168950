"""LagNetViP: a codec + Euler-Lagrange latent dynamics (+ reward and termination heads, one per task)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lagnet_envs import systems
from world_model.model.arrays import array_module
from world_model.model.autoencoder import as_float_images
from world_model.model.codec import ENCODE_CHUNK, JointCodec, joint_observation, make_codec, tanh_mlp
from world_model.model.config import Config, ModelConfig
from world_model.model.coordinates import feature_dim
from world_model.model.integrators import integrate
from world_model.model.lagrangian import LagrangianDynamics
from world_model.model.weights import derived

__all__ = ["LagNetViP", "LatentMLP", "Batch", "Losses", "to_tensor", "angle_features", "build", "system_tasks",
           "ENCODE_CHUNK"]

#: Batches up to this size step on numpy copies of the weights when no gradient is needed (a
#: single dream, one encoded observation): there numpy's per-call cost, a fraction of torch's,
#: is what a step pays for.
SMALL_BATCH = 8


class Batch(NamedTuple):
    """A training batch: ``obs (B, T, 3, 32, 32)`` uint8, ``actions (B, T-1, m)``,
    ``rewards (B, T-1)``, ``terminated (B, T-1)`` (a model of several tasks: ``(B, T-1, tasks)``,
    one column per task, in the order of :attr:`LagNetViP.tasks`)."""

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    terminated: Tensor
    #: Angle models: the frames' encodings ``(angles (B, T + 2, n), features (B, T + 2, e))``, when
    #: a frozen encoder has computed them already (the dynamics phase); ``None``: encode ``obs``.
    encoded: tuple[Tensor, Tensor] | None = None
    #: Angle models: ``(B, T + 2)`` bool, the frames whose encodings ``L_lat`` may start from or fit
    #: (``TrainConfig.lat_max_recon``); ``None``: all of them.
    trusted: Tensor | None = None


class Losses(NamedTuple):
    total: Tensor
    ae: Tensor
    dyn: Tensor
    lat: Tensor
    reward: Tensor
    done: Tensor


def to_tensor(x: np.ndarray | Tensor, dtype: torch.dtype | None = None) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    return t if dtype is None else t.to(dtype)


_mlp = tanh_mlp


def angle_features(z: Tensor) -> Tensor:
    """``z = (q, q_dot) (..., 2n)`` of revolute joints -> ``(cos q_1, sin q_1, ..., cos q_n, sin q_n, q_dot)``.

    The layout of the state environments' observations (``LagPendulum-v0``: ``(cos, sin, theta_dot)``;
    :func:`world_model.model.codec.joint_observation` for chains with prismatic joints). A numpy ``z``
    gives a numpy array.
    """
    return joint_observation(z, (True,) * (z.shape[-1] // 2))


def system_tasks(system: str) -> tuple[str, ...]:
    """The tasks of ``system`` (the default first): the model's reward and termination heads have
    one output each."""
    from lagnet_envs import systems

    return tuple(systems.get(system).task_names)


def _numpy_layers(mlp: nn.Sequential) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The linear layers of a tanh MLP from :func:`_mlp` as numpy ``(in, out)`` weights and biases."""
    return tuple((m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
                 for m in mlp if isinstance(m, nn.Linear))


def _apply_numpy(layers: tuple[tuple[np.ndarray, np.ndarray], ...], x: np.ndarray) -> np.ndarray:
    """:func:`_mlp`'s network on numpy: tanh between the linear layers."""
    for w, b in layers[:-1]:
        x = np.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


class LatentMLP(nn.Module):
    """The baseline "opaque" transition: ``z' = z + dt * f(z, u)`` with ``f`` an MLP.

    With ``periodic`` (joint coordinates: True for all revolute joints, or one bool per joint)
    ``f`` reads :func:`world_model.model.codec.joint_observation` of ``z``.
    """

    def __init__(self, latent_dim: int, action_dim: int, *, hidden: int = 200,
                 periodic: bool | tuple[bool, ...] = False) -> None:
        super().__init__()
        n = latent_dim // 2
        self.periodic = periodic
        self.revolute = (periodic,) * n if isinstance(periodic, bool) else tuple(periodic)
        self.net = _mlp([feature_dim(n, self.revolute) + n + action_dim, hidden, hidden, latent_dim])

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        x = joint_observation(z, self.revolute) if any(self.revolute) else z
        x = x if u is None else array_module(z).concatenate([x, u], axis=-1)
        return self.net(x) if isinstance(x, Tensor) else _apply_numpy(self.numpy_layers(), x)

    def numpy_layers(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """numpy copies of the network's layers, rebuilt whenever the weights change."""
        return derived(self, "numpy", self.net, lambda: _numpy_layers(self.net))


def _force_mask(c: ModelConfig) -> np.ndarray | None:
    """The entries of ``B`` the learned forces may use: with ``actuation="declared"`` the nonzero
    pattern of the system's own input matrix (at seeded random configurations), else None (all)."""
    if c.actuation == "any" or not c.action_dim:
        return None
    decl = systems.get(c.system)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(64, decl.q_dim))
    b = np.asarray(decl.input_matrix(q, decl.params()))  # (64, n, m)
    if b.shape[1:] != (c.q_dim, c.action_dim):
        raise ValueError(f"actuation='declared' needs the {c.system}'s input matrix to be (q_dim, action_dim) = "
                         f"{(c.q_dim, c.action_dim)}, got {b.shape[1:]}: a model of the declared joints only")
    return np.any(b != 0, axis=0)


def cyclic_joints(system: str) -> tuple[int, ...]:
    """The joints of ``system`` on which none of its declared ``D``, ``V`` and ``B`` depends (its cyclic
    coordinates, such as the cartpole's place on a level rail): the terms at seeded random
    configurations do not change when that joint alone moves."""
    decl = systems.get(system)
    p, rng = decl.params(), np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, size=(64, decl.q_dim))

    def terms(q: np.ndarray) -> list[np.ndarray]:
        return [np.asarray(f(q, p), dtype=np.float64) for f in (decl.mass_matrix, decl.potential, decl.input_matrix)]

    at = terms(q)
    cyclic = []
    for k in range(decl.q_dim):
        moved = q.copy()
        moved[:, k] += rng.uniform(0.5, 2.0, size=len(q))
        if all(np.allclose(a, b, rtol=1e-12, atol=1e-12) for a, b in zip(at, terms(moved), strict=True)):
            cyclic.append(k)
    return tuple(cyclic)


class LagNetViP(nn.Module):
    """The world model: a codec (:mod:`world_model.model.codec`) beside the Lagrangian dynamics and the
    reward and termination heads.

    ``config.coordinates`` picks the codec: ``"euclidean"``, the paper's stacked-frame
    auto-encoder; ``"angles"``, per-frame joint coordinates (an angle per revolute joint, a
    position per prismatic one), with ``D``, ``V``, ``B`` reading ``(cos q, sin q)`` of the
    angles and the positions as they are. See ``DESIGN.md``, "configuration coordinates".
    The heads have one output per task of the system (:attr:`tasks`); ``reward`` and
    ``termination_logit`` take the task by name (default: the first).

    The codec's modules keep their names in the state dict (``encoder.*``, ``decoder.*``,
    ``velocity_head.*``, as before the codec was an object of its own), so every checkpoint
    keeps its layout.

    Args:
        config: the architecture (stored in checkpoints; ``model.config`` gives it back).
        run_config: the full run configuration (data, training) the model comes from; default:
            ``config`` with the default data and training sections (a fresh model).
        training_meta: what training recorded (epoch, history); default: untrained.
    """

    #: Size of the extra per-frame features that feed the direct velocity head (``velocity="encoder"``).
    VELOCITY_FEATURES = JointCodec.VELOCITY_FEATURES
    #: Gauss-Newton iterations of the ``fitted`` velocity.
    FIT_ITERATIONS = JointCodec.FIT_ITERATIONS

    def __init__(
        self, config: ModelConfig, *, run_config: Config | None = None, training_meta: dict | None = None
    ) -> None:
        super().__init__()
        self.config = config
        if run_config is not None and run_config.model != config:
            raise ValueError("run_config.model differs from config")
        self.run_config = run_config if run_config is not None else Config(name="untrained", model=config)
        self.training_meta: dict = training_meta if training_meta is not None else {"epoch": 0, "history": []}
        c = config
        self.codec = make_codec(c)
        n = c.q_dim
        periodic = self.codec.revolute if self.codec.angles else False
        if all(periodic) if periodic else False:
            periodic = True  # every joint revolute: the networks' one-flag form
        if c.transition == "lagrangian":
            cyclic = cyclic_joints(c.system) if c.cyclic == "declared" else ()
            self.dynamics: nn.Module = LagrangianDynamics(n, c.action_dim, hidden=c.hidden, periodic=periodic,
                                                          inertia_floor=c.inertia_floor, force_mask=_force_mask(c),
                                                          cyclic=cyclic)
        else:
            self.dynamics = LatentMLP(c.latent_dim, c.action_dim, hidden=c.hidden, periodic=periodic)
        self.tasks = system_tasks(c.system)
        k = len(self.tasks)
        feat = self.observation_dim
        self.reward_head = _mlp([feat + c.action_dim, c.head_hidden, c.head_hidden, k])
        self.done_head = _mlp([feat, c.head_hidden, c.head_hidden, k]) if c.termination_head else None
        # Reward normalisation per task, fitted on the training data (restored from checkpoints).
        self.register_buffer("reward_mean", torch.zeros(()) if k == 1 else torch.zeros(k))
        self.register_buffer("reward_std", torch.ones(()) if k == 1 else torch.ones(k))
        self._register_state_dict_hook(_flatten_codec_keys)
        self._register_load_state_dict_pre_hook(_nest_codec_keys)

    # ------------------------------------------------------------------ the codec's parts
    @property
    def config(self) -> ModelConfig:
        """The architecture; setting it (tests do) sets the codec's too."""
        return self._config

    @config.setter
    def config(self, value: ModelConfig) -> None:
        self._config = value
        if "codec" in self._modules:
            self.codec.config = value

    @property
    def angles(self) -> bool:
        """Whether the latent is per-frame joint coordinates (``coordinates="angles"``)."""
        return self.codec.angles

    @property
    def encoder(self) -> nn.Module:
        return self.codec.encoder

    @property
    def decoder(self) -> nn.Module:
        return self.codec.decoder

    @property
    def velocity_head(self) -> nn.Module | None:
        return self.codec.velocity_head

    @property
    def revolute(self) -> tuple[bool, ...]:
        """Per coordinate of ``q``, whether it is an angle (wrapped); all False for the euclidean latent."""
        return self.codec.revolute

    def wrap(self, q):
        """Configurations (or differences of them) ``(..., q_dim)`` with their angles wrapped to ``[-pi, pi)``."""
        from world_model.model.coordinates import wrap_joints

        return wrap_joints(q, self.codec.revolute)

    # ------------------------------------------------------------------ public API
    def encode(self, obs: Tensor | np.ndarray) -> Tensor:
        """``(B, 3, 32, 32)`` uint8 or float in ``[0, 1]`` -> ``z (B, 2 * q_dim)``."""
        return self.encode_window(obs)[0]

    def encode_window(self, obs: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """``(B, 3, 32, 32)`` -> ``z (B, 2 * q_dim)`` and the older frames' configurations
        ``history (B, 2, q_dim)`` (a joint model's; zeros for a euclidean one, which has none)."""
        c = self.config
        x = as_float_images(to_tensor(obs), frames=c.frames, size=c.image_size)
        if self.codec.angles:
            return self.codec.encode_window(x, step=self._step_by)
        return self.codec.encode_window(x)

    def decode_window(self, z: Tensor, history: Tensor, *, fast: bool = False) -> Tensor:
        """``z (B, L)`` and ``history (B, 2, q_dim)`` (see :meth:`encode_window`) -> the observation
        ``(B, 3, 32, 32)``, unclamped: a joint model draws the history's and ``z``'s configurations.
        ``fast``: see :meth:`decode_configurations`."""
        return self.codec.decode_window(z, history, fast=fast)

    def _joint_codec(self) -> JointCodec:
        if not self.codec.angles:
            raise TypeError("a euclidean model has no per-frame configurations (coordinates='angles' has)")
        return self.codec

    def encode_frames(self, frames: Tensor, *, refine: bool = True) -> tuple[Tensor, Tensor]:
        """Joint models: frames ``(B, F, H, W)`` float in [0, 1] -> coordinates ``(B, F, n)``, features
        ``(B, F, e)`` (refined on the decoder, see :meth:`world_model.model.codec.JointCodec.encode_frames`)."""
        codec = self._joint_codec()
        return codec.encode_frames(frames) if refine else codec.encode_frames(frames, refine=False)

    def window_latents(self, q: Tensor, extra: Tensor, torques: Tensor | None = None, *, fit: bool = True) -> Tensor:
        """Joint models: coordinates of consecutive frames ``(B, T + 2, n)`` -> latents of the ``T``
        3-frame windows ``(B, T, 2n)`` (:meth:`world_model.model.codec.JointCodec.window_latents`; the
        ``fitted`` velocity runs the model's dynamics back over each window)."""
        return self._joint_codec().window_latents(q, extra, torques, fit=fit, step=self._step_by)

    def decode_configurations(self, q: Tensor, *, fast: bool = False) -> Tensor:
        """Joint models: configurations ``(B, F, n)`` -> frames ``(B, F, H, W)``, unclamped.

        ``fast=True`` (inference): the coordinate-aware decoder's fast path
        (:meth:`CoordinateDecoder.render_fast`, within one uint8 level of the exact path); a numpy
        ``q`` then gives numpy frames. The generic decoder has no fast path. Evaluation uses the
        exact path.
        """
        return self._joint_codec().decode_configurations(q, fast=fast)

    def decode(self, z: Tensor) -> Tensor:
        """``(B, 2 * q_dim)`` -> ``(B, 3, 32, 32)`` float in ``[0, 1]``.

        For a joint model the two history frames are drawn at ``q - k dt q_dot`` (k = 2, 1):
        a lone latent carries no older configurations.
        """
        self._check_latent(z)
        return self.codec.decode(z)

    def latent_observation(self, z: Tensor) -> Tensor:
        """What an agent sees of ``z (B, L)``: ``z`` itself, or for a joint model per joint ``q``
        (prismatic) or ``(cos q, sin q)`` (revolute), then ``q_dot`` (the layout of ``LagPendulum-v0``,
        ``LagAcrobot-v0``, ``LagCartPole-v0``). A numpy ``z`` gives a numpy array."""
        return self.codec.latent_observation(z)

    @property
    def observation_dim(self) -> int:
        """Size of :meth:`latent_observation`."""
        return self.codec.observation_dim

    def step(self, z: Tensor, u: Tensor | None) -> Tensor:
        """One control period: ``z (B, L)``, ``u (B, m)`` -> ``(B, L)`` (angles wrapped to ``[-pi, pi)``).

        float32 numpy arrays in give a numpy array out (the same expressions on numpy copies of
        the weights). Tensors of up to :data:`SMALL_BATCH` rows that need no gradient take that
        path too; results agree with the torch path to float32 rounding (``test_wm_speed_step``).
        """
        return self._step_by(z, u, self.config.dt)

    def _step_by(self, z: Tensor, u: Tensor | None, dt: float) -> Tensor:
        if self._small_no_grad(z, u):
            return torch.from_numpy(self._step_by(z.numpy(), None if u is None else u.float().numpy(), dt))
        if self.config.transition == "mlp":
            nz = z + dt * self.dynamics(z, u)
        else:
            nz = integrate(self.dynamics, z, u, dt, method=self.config.integrator)
        return self.codec.wrap(nz)

    def _small_no_grad(self, z: Tensor, u: Tensor | None) -> bool:
        """A small CPU float32 batch whose step records no gradient (see :data:`SMALL_BATCH`)."""
        if not isinstance(z, Tensor) or z.shape[0] > SMALL_BATCH or z.dtype != torch.float32 or z.device.type != "cpu":
            return False
        if isinstance(self.dynamics, LagrangianDynamics) and not self.dynamics.supports_numpy:
            return False  # given D, V or B functions run on torch only
        if not torch.is_grad_enabled():
            return True
        return not (z.requires_grad or (u is not None and u.requires_grad)
                    or any(p.requires_grad for p in self.dynamics.parameters()))

    def rollout(self, z: Tensor, actions: Tensor | np.ndarray) -> Tensor:
        """``z (B, L)``, ``actions (B, K, m)`` -> ``(B, K + 1, L)``, ``z`` first."""
        self._check_latent(z)
        actions = self._check_actions(to_tensor(actions), z.shape[0])
        zs = [z]
        for k in range(actions.shape[1]):
            zs.append(self.step(zs[-1], actions[:, k]))
        return torch.stack(zs, dim=1)

    def predict(self, obs: Tensor | np.ndarray, actions: Tensor | np.ndarray) -> Tensor:
        """Decoded rollout from observations: ``(B, 3, 32, 32)``, ``(B, K, m)`` -> ``(B, K + 1, 3, 32, 32)``.

        For a joint model, predicted observation ``k`` holds the frames of configurations
        ``k - 2, k - 1, k``: the encoded history frames, then the rollout's.
        """
        z, history = self.encode_window(obs)
        return self.codec.decode_rollout(self.rollout(z, actions), history)

    def task_index(self, task: str | None) -> int:
        """The heads' output for ``task`` (None: the first, the system's default task).

        Raises:
            ValueError: a task the system does not have.
        """
        if task is None:
            return 0
        if task not in self.tasks:
            raise ValueError(f"unknown {self.config.system} task {task!r}; expected one of {list(self.tasks)}")
        return self.tasks.index(task)

    def reward(self, z: Tensor, u: Tensor, *, task: str | None = None) -> Tensor:
        """Predicted reward of ``task`` for taking ``u (B, m)`` in ``z (B, L)``: ``(B,)`` (numpy in,
        numpy out)."""
        i = self.task_index(task)
        if isinstance(z, np.ndarray):
            head = self.reward_head
            layers = derived(self, "numpy_reward", head, lambda: _numpy_layers(head))
            buffers = (self.reward_mean, self.reward_std)
            mean, std = derived(self, "numpy_reward_scale", buffers, lambda: [b.numpy().copy() for b in buffers])
            out = _apply_numpy(layers, np.concatenate([self.latent_observation(z), u], axis=-1))[..., i]
            return out * (std if std.ndim == 0 else std[i]) + (mean if mean.ndim == 0 else mean[i])
        r = self.reward_head(torch.cat([self.latent_observation(z), u], dim=-1))[..., i]
        if self.reward_std.ndim == 0:
            return r * self.reward_std + self.reward_mean
        return r * self.reward_std[i] + self.reward_mean[i]

    def termination_logit(self, z: Tensor, *, task: str | None = None) -> Tensor:
        """Logit of ``P(terminated)`` in ``task`` on arriving in ``z (B, L)``: ``(B,)`` (-inf if no head;
        numpy in, numpy out)."""
        i = self.task_index(task)
        if isinstance(z, np.ndarray):
            if self.done_head is None:
                return np.full(z.shape[:1], -np.inf, dtype=z.dtype)
            head = self.done_head
            return _apply_numpy(derived(self, "numpy_done", head, lambda: _numpy_layers(head)),
                                self.latent_observation(z))[..., i]
        if self.done_head is None:
            return torch.full(z.shape[:1], -torch.inf, device=z.device)
        return self.done_head(self.latent_observation(z))[..., i]

    def energy(self, z: Tensor) -> Tensor:
        """Energy of the learned Lagrangian at ``z (B, L)``: ``(B,)`` (numpy in, numpy out)."""
        if not isinstance(self.dynamics, LagrangianDynamics):
            raise TypeError("the latent-MLP baseline has no Lagrangian, hence no energy")
        return self.dynamics.energy(z)

    @property
    def decoder_shape(self) -> tuple[int, int, int]:
        c = self.config
        return (c.frames, c.image_size, c.image_size)

    # ------------------------------------------------------------------ training
    def losses(
        self,
        batch: Batch,
        *,
        terms: tuple[str, ...],
        gamma: float,
        reward_weight: float,
        freeze_encoder: bool = False,
        rollout_starts: int = 1,
        track: float = 0.0,
        lat_huber: float = 0.0,
        lat_max_speed: float = 0.0,
    ) -> Losses:
        """The LagNetViP loss ``L_ae + L_dyn + gamma L_lat`` over the kept ``terms``, plus the heads.

        ``L_ae`` reconstructs every observation; ``L_dyn`` decodes the latent rollout from the
        first encoded observation against observations 1..T-1; ``L_lat`` compares that
        rollout with the encodings. All are means of squared errors; the codec computes them
        (:meth:`world_model.model.codec.JointCodec.loss_terms`, where ``rollout_starts``, ``track``,
        ``lat_huber`` and ``lat_max_speed`` apply; the tracking term, weighted by ``track``, is
        added to ``L_ae``). The heads read every observation's :meth:`latent_observation`.
        """
        ae, dyn, lat, features = self.codec.loss_terms(
            batch, step=self._rollout_step, dt=self.config.dt, terms=terms, freeze_encoder=freeze_encoder,
            rollout_starts=rollout_starts, track=track, lat_huber=lat_huber, lat_max_speed=lat_max_speed)
        if not {"dyn", "lat"} & set(terms):  # the auto-encoder's warm-up: the heads do not move the chart
            features = features.detach()
        reward, done = self._head_losses(batch, features)
        total = ae + dyn + gamma * lat + reward_weight * (reward + done)
        return Losses(total, ae, dyn, lat, reward, done)

    def _rollout_step(self, z: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """The codec's stepper in training: :meth:`step` forward (which a caller may replace), or by any ``dt``."""
        return self.step(z, u) if dt == self.config.dt else self._step_by(z, u, dt)

    def _head_losses(self, batch: Batch, features: Tensor) -> tuple[Tensor, Tensor]:
        """The reward head's MSE (normalised rewards) and the termination head's cross-entropy."""
        zero = features.new_zeros(())
        if batch.obs.shape[1] < 2:  # a batch of single observations (T = 1) trains the auto-encoder only
            return zero, zero
        k = len(self.tasks)
        rewards, terminated = batch.rewards, batch.terminated
        if k > 1 and rewards.ndim != 3:
            raise ValueError(f"a model of the {self.config.system}'s {k} tasks {list(self.tasks)} needs rewards and "
                             f"terminations per task, shape (B, T - 1, {k}); got rewards {tuple(rewards.shape)}")
        r_pred = self.reward_head(torch.cat([features[:, :-1], batch.actions], dim=-1))
        r_pred = r_pred[..., 0] if k == 1 else r_pred
        target = (rewards - self.reward_mean) / self.reward_std
        reward = _masked_mean(F.mse_loss(r_pred, target.nan_to_num(0.0), reduction="none"), torch.isfinite(target))
        done = zero
        if self.done_head is not None:
            logits = self.done_head(features[:, 1:])
            logits = logits[..., 0] if k == 1 else logits
            target = terminated.float()
            done = _masked_mean(F.binary_cross_entropy_with_logits(logits, target.nan_to_num(0.0), reduction="none"),
                                torch.isfinite(target))
        return reward, done

    # ------------------------------------------------------------------ checks
    def _check_latent(self, z: Tensor) -> None:
        if not isinstance(z, Tensor) or z.ndim != 2 or z.shape[1] != self.config.latent_dim:
            shape = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
            raise ValueError(f"latent must be a tensor of shape (B, {self.config.latent_dim}), got {shape}")

    def _check_actions(self, actions: Tensor, batch: int) -> Tensor:
        m = self.config.action_dim
        if actions.ndim != 3 or actions.shape[0] != batch or actions.shape[2] != m:
            raise ValueError(f"actions must have shape ({batch}, K, {m}), got {tuple(actions.shape)}")
        actions = actions.float()
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        return actions


def _masked_mean(loss: Tensor, keep: Tensor) -> Tensor:
    """The mean of ``loss`` over ``keep``; 0 where nothing is kept. ``keep`` False marks a NaN target: a
    task whose reward or termination the data did not observe (a loop's real episodes show only their
    own task's), which trains nothing (the caller replaces such targets before the loss, so that no NaN
    reaches a gradient)."""
    if bool(keep.all()):
        return loss.mean()
    return torch.where(keep, loss, loss.new_zeros(())).sum() / keep.sum().clamp_min(1)


def build(config: Config | ModelConfig) -> LagNetViP:
    """A freshly initialised model for ``config`` (a full :class:`Config` becomes its ``run_config``)."""
    if isinstance(config, Config):
        return LagNetViP(config.model, run_config=config)
    return LagNetViP(config)


#: The codec's submodules, which the state dict names without the ``codec.`` prefix.
_CODEC_PARTS = ("encoder.", "decoder.", "velocity_head.")


def _flatten_codec_keys(module, state_dict, prefix, local_metadata):
    """State-dict hook: ``codec.encoder.*`` -> ``encoder.*`` (the checkpoint layout), order kept."""
    nested = prefix + "codec."
    items = list(state_dict.items())
    if not any(k.startswith(nested) for k, _ in items):
        return state_dict
    state_dict.clear()
    for key, value in items:
        state_dict[prefix + key[len(nested):] if key.startswith(nested) else key] = value
    return state_dict


def _nest_codec_keys(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
    """Load pre-hook: the checkpoint layout's ``encoder.*`` (etc.) -> the codec's ``codec.encoder.*``."""
    for key in [k for k in state_dict if k.startswith(prefix) and k[len(prefix):].startswith(_CODEC_PARTS)]:
        state_dict[prefix + "codec." + key[len(prefix):]] = state_dict.pop(key)
