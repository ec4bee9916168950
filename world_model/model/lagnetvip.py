"""LagNetViP: auto-encoder + Euler-Lagrange latent dynamics (+ reward and termination heads)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.model.autoencoder import (
    CoordinateDecoder,
    Decoder,
    Encoder,
    FrameEncoder,
    GenericFrameDecoder,
    as_float_images,
)
from world_model.model.config import Config, ModelConfig
from world_model.model.lagrangian import LagrangianDynamics, array_module, integrate, wrap_angle
from world_model.model.weights import derived

__all__ = ["LagNetViP", "LatentMLP", "Batch", "Losses", "to_tensor", "angle_features", "build"]

#: Batches up to this size step on numpy copies of the weights when no gradient is needed (a
#: single dream, one encoded observation): there numpy's per-call cost, a fraction of torch's,
#: is what a step pays for.
SMALL_BATCH = 8
#: Frames encoded at a time without gradient: the first layer's activations of 256 frames (4 MB)
#: stay in cache (26 us per frame here, against 47 us in chunks of 1,024 and 115 us in 4,096);
#: results per frame do not depend on it.
ENCODE_CHUNK = 256


class Batch(NamedTuple):
    """A training batch: ``obs (B, T, 3, 32, 32)`` uint8, ``actions (B, T-1, m)``,
    ``rewards (B, T-1)``, ``terminated (B, T-1)``."""

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    terminated: Tensor
    #: Angle models: the frames' encodings ``(angles (B, T + 2, n), features (B, T + 2, e))``, when
    #: a frozen encoder has computed them already (the dynamics phase); ``None``: encode ``obs``.
    encoded: tuple[Tensor, Tensor] | None = None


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


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.Tanh()]
    return nn.Sequential(*layers[:-1])


def angle_features(z: Tensor) -> Tensor:
    """``z = (q, q_dot) (..., 2n)`` of an angle model -> ``(cos q_1, sin q_1, ..., cos q_n, sin q_n, q_dot)``.

    The layout of the state environments' observations (``LagPendulum-v0``: ``(cos, sin, theta_dot)``).
    A numpy ``z`` gives a numpy array.
    """
    xp = array_module(z)
    n = z.shape[-1] // 2
    q, qd = z[..., :n], z[..., n:]
    if n == 1:
        return xp.concatenate([xp.cos(q), xp.sin(q), qd], axis=-1)
    trig = xp.stack([xp.cos(q), xp.sin(q)], axis=-1).reshape(*q.shape[:-1], 2 * n)
    return xp.concatenate([trig, qd], axis=-1)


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

    With ``periodic=True`` (angle coordinates) ``f`` reads :func:`angle_features` of ``z``.
    """

    def __init__(self, latent_dim: int, action_dim: int, *, hidden: int = 200, periodic: bool = False) -> None:
        super().__init__()
        self.periodic = periodic
        in_dim = latent_dim + latent_dim // 2 if periodic else latent_dim
        self.net = _mlp([in_dim + action_dim, hidden, hidden, latent_dim])

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        x = angle_features(z) if self.periodic else z
        x = x if u is None else array_module(z).concatenate([x, u], axis=-1)
        return self.net(x) if isinstance(x, Tensor) else _apply_numpy(self.numpy_layers(), x)

    def numpy_layers(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """numpy copies of the network's layers, rebuilt whenever the weights change."""
        return derived(self, "numpy", self.net, lambda: _numpy_layers(self.net))


class LagNetViP(nn.Module):
    """The world model.

    With ``config.coordinates == "angles"`` the latent is ``z = (q, q_dot)`` with one joint
    angle per degree of freedom: a shared :class:`FrameEncoder` maps each of the three frames
    of an observation to its angles, ``q_dot`` is their backward difference on the circle
    (``velocity="kinematic"``), a per-frame decoder draws one configuration, and the learned
    ``D``, ``V``, ``B`` are periodic. See ``DESIGN.md``, "configuration coordinates".

    Args:
        config: the architecture (stored in checkpoints; ``model.config`` gives it back).
        run_config: the full run configuration (data, training) the model comes from; default:
            ``config`` with the default data and training sections (a fresh model).
        training_meta: what training recorded (epoch, history); default: untrained.
    """

    #: Size of the extra per-frame features that feed the direct velocity head (``velocity="encoder"``).
    VELOCITY_FEATURES = 16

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
        self.angles = c.coordinates == "angles"
        n = c.q_dim
        if self.angles:
            extra = self.VELOCITY_FEATURES if c.velocity == "encoder" else 0
            self.encoder: nn.Module = FrameEncoder(n, size=c.image_size, extra=extra)
            self.decoder: nn.Module = (
                CoordinateDecoder(n, size=c.image_size, overlap=c.overlap) if c.decoder == "coordinate"
                else GenericFrameDecoder(n, size=c.image_size)
            )
            self.velocity_head = (
                _mlp([c.frames * (2 * n + extra), 64, 64, n]) if c.velocity == "encoder" else None
            )
        else:
            self.encoder = Encoder(c.latent_dim, frames=c.frames, size=c.image_size)
            self.decoder = Decoder(c.latent_dim, frames=c.frames, size=c.image_size)
            self.velocity_head = None
        if c.transition == "lagrangian":
            self.dynamics: nn.Module = LagrangianDynamics(n, c.action_dim, hidden=c.hidden, periodic=self.angles)
        else:
            self.dynamics = LatentMLP(c.latent_dim, c.action_dim, hidden=c.hidden, periodic=self.angles)
        feat = self.observation_dim
        self.reward_head = _mlp([feat + c.action_dim, c.head_hidden, c.head_hidden, 1])
        self.done_head = _mlp([feat, c.head_hidden, c.head_hidden, 1]) if c.termination_head else None
        # Reward normalisation, fitted on the training data (restored from checkpoints).
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    # ------------------------------------------------------------------ public API
    def encode(self, obs: Tensor | np.ndarray) -> Tensor:
        """``(B, 3, 32, 32)`` uint8 or float in ``[0, 1]`` -> ``z (B, 2 * q_dim)``."""
        return self.encode_window(obs)[0]

    def encode_window(self, obs: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """``(B, 3, 32, 32)`` -> ``z (B, 2 * q_dim)`` and the older frames' configurations
        ``history (B, 2, q_dim)`` (an angle model's; zeros for a euclidean one, which has none)."""
        c = self.config
        x = as_float_images(to_tensor(obs), frames=c.frames, size=c.image_size)
        if not self.angles:
            z = self.encoder(x)
            return z, z.new_zeros(len(z), c.frames - 1, c.q_dim)
        q, extra = self.encode_frames(x)
        return self.window_latents(q, extra)[:, 0], q[:, :-1]

    def decode_window(self, z: Tensor, history: Tensor, *, fast: bool = False) -> Tensor:
        """``z (B, L)`` and ``history (B, 2, q_dim)`` (see :meth:`encode_window`) -> the observation
        ``(B, 3, 32, 32)``, unclamped: an angle model draws the history's and ``z``'s configurations.
        ``fast``: see :meth:`decode_configurations`."""
        if not self.angles:
            return self.decoder(z)
        return self.decode_configurations(torch.cat([history, z[:, None, : self.config.q_dim]], dim=1), fast=fast)

    def encode_frames(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Angle models: frames ``(B, F, H, W)`` float in [0, 1] -> angles ``(B, F, n)``, features ``(B, F, e)``."""
        b, f, h, w = frames.shape
        flat = frames.reshape(b * f, 1, h, w)
        if torch.is_grad_enabled() or len(flat) <= ENCODE_CHUNK:
            q, extra = self.encoder(flat)
        else:  # a big evaluation batch: gigabytes of activations at once are slower than chunks in cache
            parts = [self.encoder(part) for part in flat.split(ENCODE_CHUNK)]
            q, extra = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        return q.view(b, f, -1), extra.view(b, f, -1)

    #: Gauss-Newton iterations of the ``fitted`` velocity.
    FIT_ITERATIONS = 2

    def window_latents(self, q: Tensor, extra: Tensor, torques: Tensor | None = None, *, fit: bool = True) -> Tensor:
        """Angles of consecutive frames ``(B, T + 2, n)`` -> latents of the ``T`` 3-frame windows ``(B, T, 2n)``.

        ``q_dot`` at the newest frame of each window is the second-order backward difference
        ``(3 q_t - 4 q_{t-1} + q_{t-2}) / (2 dt)`` of the angles, with each difference wrapped
        to ``[-pi, pi)`` (valid while a joint turns by less than half a turn per period).

        With ``velocity="fitted"`` that estimate (whose truncation error is ``dt^2 / 3`` times the
        third derivative of q) is refined by Gauss-Newton on
        the residuals of running the learned dynamics back over the window: from ``(q_t, q_dot)``
        one and two periods back should land on ``q_{t-1}`` and ``q_{t-2}``. ``torques (B, T + 1, m)``
        are the actions held between consecutive frames (default zero, as before a reset);
        ``fit=False`` skips the refinement.
        """
        d1 = wrap_angle(q[:, 2:] - q[:, 1:-1])
        d2 = wrap_angle(q[:, 1:-1] - q[:, :-2])
        if self.velocity_head is None:
            qd = (1.5 * d1 - 0.5 * d2) / self.config.dt
            if self.config.velocity == "fitted" and fit:
                qd = self._fit_velocity(q, qd, torques)
        else:
            per_frame = torch.cat([torch.cos(q), torch.sin(q), extra], dim=-1)  # (B, T + 2, 2n + e)
            window = torch.cat([per_frame[:, :-2], per_frame[:, 1:-1], per_frame[:, 2:]], dim=-1)
            qd = self.velocity_head(window)
        return torch.cat([q[:, 2:], qd], dim=-1)

    def _fit_velocity(self, q: Tensor, qd: Tensor, torques: Tensor | None) -> Tensor:
        b, t, n = qd.shape
        dt, m = self.config.dt, self.config.action_dim
        if torques is None:
            torques = q.new_zeros(b, t + 1, m)
        newer = torques[:, 1:].reshape(b * t, m)  # held from frame t-1 to t
        older = torques[:, :-1].reshape(b * t, m)  # from t-2 to t-1
        q_t, q_1, q_2 = (x.reshape(b * t, n) for x in (q[:, 2:], q[:, 1:-1], q[:, :-2]))
        v = qd.reshape(b * t, n)
        for _ in range(self.FIT_ITERATIONS):
            back1 = self._step_by(torch.cat([q_t, v], -1), newer, -dt)
            back2 = self._step_by(back1, older, -dt)
            r1, r2 = wrap_angle(back1[:, :n] - q_1), wrap_angle(back2[:, :n] - q_2)
            # d(back_k)/dv ~ -k dt: the least-squares step for both residuals
            v = v + (r1 + 2 * r2) / (5 * dt)
        return v.view(b, t, n)

    def decode_configurations(self, q: Tensor, *, fast: bool = False) -> Tensor:
        """Angle models: configurations ``(B, F, n)`` -> frames ``(B, F, H, W)``, unclamped.

        ``fast=True`` (inference): the coordinate-aware decoder draws its first link from
        pre-rendered images (:meth:`CoordinateDecoder.render_fast`, within one uint8 level of
        the exact path); a numpy ``q`` then gives numpy frames. The generic decoder has no fast
        path. Evaluation uses the exact path.
        """
        b, f, n = q.shape
        size = self.config.image_size
        if fast and isinstance(self.decoder, CoordinateDecoder):
            return self.decoder.render_fast(q.reshape(b * f, n)).reshape(b, f, size, size)
        if isinstance(q, np.ndarray):
            return self.decode_configurations(torch.from_numpy(q)).numpy()
        return self.decoder(q.reshape(b * f, n)).view(b, f, size, size)

    def decode(self, z: Tensor) -> Tensor:
        """``(B, 2 * q_dim)`` -> ``(B, 3, 32, 32)`` float in ``[0, 1]``.

        For an angle model the two history frames are drawn at ``q - k dt q_dot`` (k = 2, 1):
        a lone latent carries no older configurations.
        """
        self._check_latent(z)
        if not self.angles:
            return self.decoder(z).clamp(0.0, 1.0)
        n, dt = self.config.q_dim, self.config.dt
        q, qd = z[:, :n], z[:, n:]
        history = torch.stack([q - k * dt * qd for k in range(self.config.frames - 1, -1, -1)], dim=1)
        return self.decode_configurations(history).clamp(0.0, 1.0)

    def latent_observation(self, z: Tensor) -> Tensor:
        """What an agent sees of ``z (B, L)``: ``z`` itself, or for an angle model
        ``(cos q, sin q, q_dot)`` per joint (the layout of ``LagPendulum-v0`` / ``LagAcrobot-v0``).
        A numpy ``z`` gives a numpy array."""
        return angle_features(z) if self.angles else z

    @property
    def observation_dim(self) -> int:
        """Size of :meth:`latent_observation`: ``(cos q, sin q, q_dot)`` is 3 numbers per joint."""
        return self.config.latent_dim + (self.config.q_dim if self.angles else 0)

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
        xp = array_module(z)
        if self.config.transition == "mlp":
            nz = z + dt * self.dynamics(z, u)
        else:
            nz = integrate(self.dynamics, z, u, dt, method=self.config.integrator)
        if not self.angles:
            return nz
        n = self.config.q_dim
        return xp.concatenate([wrap_angle(nz[:, :n]), nz[:, n:]], axis=-1)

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

        For an angle model, predicted observation ``k`` holds the frames of configurations
        ``k - 2, k - 1, k``: the encoded history frames, then the rollout's.
        """
        if not self.angles:
            zs = self.rollout(self.encode(obs), actions)
            b, k1, latent = zs.shape
            return self.decoder(zs.reshape(b * k1, latent)).clamp(0.0, 1.0).view(b, k1, *self.decoder_shape)
        z, history = self.encode_window(obs)
        zs = self.rollout(z, actions)  # (B, K + 1, L)
        configs = torch.cat([history, zs[:, :, : self.config.q_dim]], dim=1)  # (B, K + 3, n)
        frames = self.decode_configurations(configs).clamp(0.0, 1.0)  # (B, K + 3, H, W)
        return frames.unfold(1, self.config.frames, 1).permute(0, 1, 4, 2, 3)

    def reward(self, z: Tensor, u: Tensor) -> Tensor:
        """Predicted reward of taking ``u (B, m)`` in ``z (B, L)``: ``(B,)`` (numpy in, numpy out)."""
        if isinstance(z, np.ndarray):
            head = self.reward_head
            layers = derived(self, "numpy_reward", head, lambda: _numpy_layers(head))
            buffers = (self.reward_mean, self.reward_std)
            mean, std = derived(self, "numpy_reward_scale", buffers, lambda: [b.numpy().copy() for b in buffers])
            return _apply_numpy(layers, np.concatenate([self.latent_observation(z), u], axis=-1))[..., 0] * std + mean
        r = self.reward_head(torch.cat([self.latent_observation(z), u], dim=-1))[..., 0]
        return r * self.reward_std + self.reward_mean

    def termination_logit(self, z: Tensor) -> Tensor:
        """Logit of ``P(terminated)`` on arriving in ``z (B, L)``: ``(B,)`` (zeros' logit -inf if no head;
        numpy in, numpy out)."""
        if isinstance(z, np.ndarray):
            if self.done_head is None:
                return np.full(z.shape[:1], -np.inf, dtype=z.dtype)
            head = self.done_head
            return _apply_numpy(derived(self, "numpy_done", head, lambda: _numpy_layers(head)),
                                self.latent_observation(z))[..., 0]
        if self.done_head is None:
            return torch.full(z.shape[:1], -torch.inf, device=z.device)
        return self.done_head(self.latent_observation(z))[..., 0]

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
    ) -> Losses:
        """The LagNetViP loss ``L_ae + L_dyn + gamma L_lat`` over the kept ``terms``, plus the heads.

        ``L_ae`` reconstructs every observation; ``L_dyn`` decodes the latent rollout from the
        first encoded observation against observations 1..T-1; ``L_lat`` compares that
        rollout with the encodings. All are means of squared errors. Angle models: see
        :meth:`_angle_losses` (``rollout_starts`` applies to them).
        """
        if self.angles:
            return self._angle_losses(batch, terms=terms, gamma=gamma, reward_weight=reward_weight,
                                      freeze_encoder=freeze_encoder, rollout_starts=rollout_starts)
        obs, actions = batch.obs, batch.actions
        b, t = obs.shape[:2]
        x = as_float_images(obs.reshape(b * t, *obs.shape[2:]))  # (B*T, 3, 32, 32)
        z = self.encoder(x).view(b, t, -1)  # (B, T, L)
        if freeze_encoder:
            z = z.detach()
        zs = [z[:, 0]]
        for k in range(t - 1):
            zs.append(self.step(zs[-1], actions[:, k]))
        roll = torch.stack(zs[1:], dim=1) if t > 1 else z[:, :0]  # (B, T-1, L)
        zero = x.new_zeros(())
        latents, targets = [], []
        if "ae" in terms:
            latents.append(z.reshape(b * t, -1))
            targets.append(x)
        if "dyn" in terms and t > 1:
            latents.append(roll.reshape(b * (t - 1), -1))
            targets.append(x.view(b, t, *x.shape[1:])[:, 1:].reshape(b * (t - 1), *x.shape[1:]))
        ae = dyn = zero
        if latents:
            # One decoder call, and per-image errors, so that backward never slices a big tensor.
            err = (self.decoder(torch.cat(latents)) - torch.cat(targets)).square().flatten(1).mean(1)
            if "ae" in terms:
                ae = err[: b * t].mean()
            if "dyn" in terms and t > 1:
                dyn = err[-b * (t - 1) :].mean()
        lat = F.mse_loss(roll, z[:, 1:]) if "lat" in terms and t > 1 else zero
        reward = done = zero
        if t > 1:  # (a batch of single observations, T = 1, trains the auto-encoder only)
            r_pred = self.reward_head(torch.cat([z[:, :-1], actions], dim=-1))[..., 0]
            reward = F.mse_loss(r_pred, (batch.rewards - self.reward_mean) / self.reward_std)
        if self.done_head is not None and t > 1:
            logits = self.done_head(z[:, 1:])[..., 0]
            done = F.binary_cross_entropy_with_logits(logits, batch.terminated.float())
        total = ae + dyn + gamma * lat + reward_weight * (reward + done)
        return Losses(total, ae, dyn, lat, reward, done)

    def _angle_losses(
        self, batch: Batch, *, terms: tuple[str, ...], gamma: float, reward_weight: float,
        freeze_encoder: bool, rollout_starts: int,
    ) -> Losses:
        """The three terms for angle coordinates, on frames rather than stacked observations.

        Each of the ``T + 2`` frames of a sequence is encoded once. ``L_ae``: every frame
        through its encoded configuration. ``L_dyn``: the newest frame of observations
        1..T-1 drawn from the rollout's configurations (from observation 0). ``L_lat``: the
        rollout's angles against the encoded ones by wrapped difference (rad^2), from the
        first ``rollout_starts`` observations, so that each sequence trains several horizons.
        With ``freeze_encoder`` the encodings are fixed targets (the dynamics catch up).
        """
        obs, actions = batch.obs, batch.actions
        b, t = obs.shape[:2]
        n = self.config.q_dim
        frames = torch.cat([obs[:, 0, :-1], obs[:, :, -1]], dim=1)  # (B, T + 2, H, W)
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        q, extra = self.encode_frames(x) if batch.encoded is None else batch.encoded  # (B, T + 2, n)
        if freeze_encoder:
            q, extra = q.detach(), extra.detach()
        # Torques held between consecutive frames: zero before observation 0 (the free history), then the actions.
        torques = torch.cat([actions.new_zeros(b, 2, actions.shape[2]), actions], dim=1)  # (B, T + 1, m)
        # The heads read every window; the backward difference is enough for them.
        z = self.window_latents(q, extra, torques, fit=False)  # (B, T, 2n)
        zero = x.new_zeros(())
        ae = dyn = lat = reward = done = zero
        if "ae" in terms:
            ae = (self.decode_configurations(q) - x).square().mean()
        if t > 1 and ("dyn" in terms or "lat" in terms):
            k = t - 1
            s = max(1, min(rollout_starts, k)) if "lat" in terms else 1
            # Roll out from starts 0..s-1 together; start j has k - j valid steps.
            padded = torch.cat([actions, actions.new_zeros(b, s - 1, actions.shape[2])], dim=1)
            zc = self.window_latents(q[:, : s + 2], extra[:, : s + 2], torques[:, : s + 1]).reshape(b * s, -1)
            acts = torch.stack([padded[:, j : j + k] for j in range(s)], dim=1).reshape(b * s, k, -1)
            rolled = []
            for i in range(k):
                zc = self.step(zc, acts[:, i])
                rolled.append(zc)
            roll = torch.stack(rolled, dim=1).view(b, s, k, -1)  # (B, s, K, 2n): z at obs j + i + 1
            if "dyn" in terms:
                dyn = (self.decode_configurations(roll[:, 0, :, :n]) - x[:, 3:]).square().mean()
            if "lat" in terms:
                target = torch.stack([torch.cat([q[:, j + 3 :], q.new_zeros(b, j, n)], dim=1) for j in range(s)], 1)
                valid = (torch.arange(s).view(s, 1) + torch.arange(k).view(1, k) < k).to(x.dtype)  # (s, K)
                err = wrap_angle(roll[..., :n] - target).square().mean(-1)  # (B, s, K)
                lat = (err * valid).sum() / (b * valid.sum())
        if t > 1:
            features = self.latent_observation(z)
            r_pred = self.reward_head(torch.cat([features[:, :-1], actions], dim=-1))[..., 0]
            reward = F.mse_loss(r_pred, (batch.rewards - self.reward_mean) / self.reward_std)
            if self.done_head is not None:
                logits = self.done_head(features[:, 1:])[..., 0]
                done = F.binary_cross_entropy_with_logits(logits, batch.terminated.float())
        total = ae + dyn + gamma * lat + reward_weight * (reward + done)
        return Losses(total, ae, dyn, lat, reward, done)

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


def build(config: Config | ModelConfig) -> LagNetViP:
    """A freshly initialised model for ``config`` (a full :class:`Config` becomes its ``run_config``)."""
    if isinstance(config, Config):
        return LagNetViP(config.model, run_config=config)
    return LagNetViP(config)
