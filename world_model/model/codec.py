"""Codecs: what LagNetViP's latent ``z = (q, q_dot)`` is, and how it is seen in and drawn as frames.

A codec is the one part of the model that differs between the paper's latent and the joint
coordinates of the system (``ModelConfig.coordinates``); :class:`world_model.model.LagNetViP`
composes one with the Lagrangian dynamics and the reward and termination heads.

- :class:`StackedFrameCodec` (``"euclidean"``): the paper's auto-encoder of a whole stacked
  observation, ``z`` anywhere in ``R^L``.
- :class:`JointCodec` (``"angles"``): one configuration per frame, one coordinate per joint
  (:mod:`world_model.model.joints`): an angle for a revolute joint, a position for a prismatic one;
  ``q_dot`` from the coordinates of consecutive frames; a per-frame decoder.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.model.arrays import array_module
from world_model.model.autoencoder import (
    CoordinateDecoder,
    Decoder,
    Encoder,
    FrameEncoder,
    GenericFrameDecoder,
    as_float_images,
)
from world_model.model.config import ModelConfig
from world_model.model.coordinates import configuration_features, feature_dim, wrap_joints
from world_model.model.joints import joint_layout

__all__ = ["StackedFrameCodec", "JointCodec", "make_codec", "tanh_mlp", "joint_observation",
           "latent_from_joint_observation", "LossTerms"]

#: Frames encoded at a time without gradient: the first layer's activations of 256 frames (4 MB)
#: stay in cache (26 us per frame here, against 47 us in chunks of 1,024 and 115 us in 4,096);
#: results per frame do not depend on it.
ENCODE_CHUNK = 256
#: ``step(z, u, dt)``: the model's latent step by ``dt`` (negative: backwards), ``(B, L)`` -> ``(B, L)``.
Stepper = Callable[[Tensor, Tensor | None, float], Tensor]
#: ``(L_ae, L_dyn, L_lat, features)``: the codec's loss terms and what the heads read of every
#: observation of the batch, ``features (B, T, observation_dim)``.
LossTerms = tuple[Tensor, Tensor, Tensor, Tensor]


def tanh_mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of ``sizes`` with tanh between them (none after the last)."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.Tanh()]
    return nn.Sequential(*layers[:-1])


def joint_observation(z, revolute: tuple[bool, ...]):
    """``z = (q, q_dot) (..., 2n)`` -> per joint ``q_k`` (prismatic) or ``(cos q_k, sin q_k)``
    (revolute), then ``q_dot``: the layout of the state environments' observations
    (``LagPendulum-v0``: ``(cos, sin, theta_dot)``; ``LagCartPole-v0``: ``(x, cos, sin, x_dot,
    theta_dot)``). A numpy ``z`` gives a numpy array."""
    xp = array_module(z)
    n = z.shape[-1] // 2
    q, qd = z[..., :n], z[..., n:]
    if all(revolute):
        if n == 1:
            return xp.concatenate([xp.cos(q), xp.sin(q), qd], axis=-1)
        trig = xp.stack([xp.cos(q), xp.sin(q)], axis=-1).reshape(*q.shape[:-1], 2 * n)
        return xp.concatenate([trig, qd], axis=-1)
    parts = []
    for k, r in enumerate(revolute):
        qk = q[..., k : k + 1]
        parts += [xp.cos(qk), xp.sin(qk)] if r else [qk]
    return xp.concatenate([*parts, qd], axis=-1)


def latent_from_joint_observation(obs, revolute: tuple[bool, ...]):
    """The inverse of :func:`joint_observation`: per joint ``q_k`` or ``(cos q_k, sin q_k)``, then
    ``q_dot`` ``(..., w + n)`` -> ``z = (q, q_dot) (..., 2n)`` (an angle by ``atan2``). Tensors or
    numpy arrays alike."""
    xp = array_module(obs)
    q, at = [], 0
    for r in revolute:
        if r:
            q.append(xp.arctan2(obs[..., at + 1], obs[..., at]))
            at += 2
        else:
            q.append(obs[..., at])
            at += 1
    return xp.concatenate([xp.stack(q, axis=-1), obs[..., at:]], axis=-1)


class StackedFrameCodec(nn.Module):
    """The paper's latent: a stacked observation ``(B, 3, 32, 32)`` <-> ``z (B, L)`` anywhere in ``R^L``.

    Its ``q`` has no history of its own (the stacked frames are one encoding), nothing is wrapped,
    and agents see ``z`` itself.
    """

    angles = False

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config
        self.config = c
        self.revolute = (False,) * c.q_dim
        self.encoder = Encoder(c.latent_dim, frames=c.frames, size=c.image_size)
        self.decoder = Decoder(c.latent_dim, frames=c.frames, size=c.image_size)
        self.velocity_head = None

    @property
    def observation_dim(self) -> int:
        return self.config.latent_dim

    def encode_window(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Observations ``(B, 3, H, W)`` float -> ``z (B, L)`` and a zero history ``(B, 2, q_dim)``."""
        z = self.encoder(x)
        return z, z.new_zeros(len(z), self.config.frames - 1, self.config.q_dim)

    def decode_window(self, z: Tensor, history: Tensor, *, fast: bool = False) -> Tensor:
        return self.decoder(z)

    def decode(self, z: Tensor) -> Tensor:
        return self.decoder(z).clamp(0.0, 1.0)

    def decode_rollout(self, zs: Tensor, history: Tensor) -> Tensor:
        """A rollout ``zs (B, K + 1, L)`` -> observations ``(B, K + 1, 3, H, W)`` in ``[0, 1]``."""
        b, k1, latent = zs.shape
        c = self.config
        return self.decoder(zs.reshape(b * k1, latent)).clamp(0.0, 1.0).view(b, k1, c.frames, c.image_size,
                                                                               c.image_size)

    def latent_observation(self, z):
        return z

    def wrap(self, z):
        return z

    def loss_terms(self, batch, *, step: Stepper, dt: float, terms: tuple[str, ...], freeze_encoder: bool,
                   rollout_starts: int, track: float = 0.0, lat_huber: float = 0.0,
                   lat_max_speed: float = 0.0) -> LossTerms:
        """The paper's ``L_ae``, ``L_dyn``, ``L_lat`` on stacked observations (means of squared errors)."""
        obs, actions = batch.obs, batch.actions
        b, t = obs.shape[:2]
        x = as_float_images(obs.reshape(b * t, *obs.shape[2:]))  # (B*T, 3, 32, 32)
        z = self.encoder(x).view(b, t, -1)  # (B, T, L)
        if freeze_encoder:
            z = z.detach()
        zs = [z[:, 0]]
        for k in range(t - 1):
            zs.append(step(zs[-1], actions[:, k], dt))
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
        return ae, dyn, lat, z


class JointCodec(nn.Module):
    """Per-frame joint coordinates: ``z = (q, q_dot)`` with one coordinate per joint.

    A shared :class:`FrameEncoder` maps each of the three frames of an observation to its
    configuration (an angle per revolute joint, a position per prismatic one); ``q_dot`` is
    their backward difference (revolute ones on the circle) (``velocity="kinematic"``), refined
    through the learned dynamics (``"fitted"``), or a head of the frames' features
    (``"encoder"``); a per-frame decoder draws one configuration. Revolute coordinates are
    wrapped to ``[-pi, pi)``, prismatic ones never. See ``DESIGN.md``, "configuration coordinates".
    """

    angles = True
    #: Size of the extra per-frame features that feed the direct velocity head (``velocity="encoder"``).
    VELOCITY_FEATURES = 16
    #: Gauss-Newton iterations of the ``fitted`` velocity.
    FIT_ITERATIONS = 2

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config
        self.config = c
        layout = joint_layout(c.system)
        self.layout, self.revolute = layout, layout.revolute
        n = c.q_dim
        extra = self.VELOCITY_FEATURES if c.velocity == "encoder" else 0
        self.encoder = FrameEncoder(self.revolute, size=c.image_size, extra=extra)
        if c.decoder == "coordinate":
            self.decoder: nn.Module = CoordinateDecoder(self.revolute, size=c.image_size, scales=layout.scales,
                                                        span=layout.span, overlap=c.overlap,
                                                        sizes=layout.sizes)
        else:
            self.decoder = GenericFrameDecoder(self.revolute, size=c.image_size)
        width = feature_dim(n, self.revolute)
        self.velocity_head = tanh_mlp([c.frames * (width + extra), 64, 64, n]) if c.velocity == "encoder" else None

    @property
    def observation_dim(self) -> int:
        """Size of :meth:`latent_observation`: 3 numbers per revolute joint, 2 per prismatic one."""
        return feature_dim(self.config.q_dim, self.revolute) + self.config.q_dim

    def wrap(self, z):
        """``z (B, 2n)`` with its revolute coordinates wrapped to ``[-pi, pi)``."""
        n = self.config.q_dim
        return array_module(z).concatenate([wrap_joints(z[:, :n], self.revolute), z[:, n:]], axis=-1)

    def latent_observation(self, z):
        return joint_observation(z, self.revolute)

    # ------------------------------------------------------------------ frames
    def encode_frames(self, frames: Tensor, *, refine: bool = True) -> tuple[Tensor, Tensor]:
        """Frames ``(B, F, H, W)`` float in [0, 1] -> configurations ``(B, F, n)``, features ``(B, F, e)``.

        Without gradient, and unless ``refine`` is false, the configurations are refined on the
        decoder (``ModelConfig.refine`` iterations of :meth:`refine_configurations`)."""
        b, f, h, w = frames.shape
        flat = frames.reshape(b * f, 1, h, w)
        if torch.is_grad_enabled() or len(flat) <= ENCODE_CHUNK:
            q, extra = self.encoder(flat)
        else:  # a big evaluation batch: gigabytes of activations at once are slower than chunks in cache
            parts = [self.encoder(part) for part in flat.split(ENCODE_CHUNK)]
            q, extra = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        q = q.view(b, f, -1)
        if refine and self.config.refine and not torch.is_grad_enabled():
            q = self.refine_configurations(q, frames)
        return q, extra.view(b, f, -1)

    #: Forward-difference step (rad, m) of :meth:`refine_configurations`' Jacobian.
    REFINE_DELTA = 1e-3
    #: The largest change of a coordinate per Gauss-Newton iteration (rad, m).
    REFINE_STEP = 0.05

    @torch.no_grad()
    def refine_configurations(self, q: Tensor, frames: Tensor, iterations: int | None = None) -> Tensor:
        """Configurations ``q (B, F, n)`` of ``frames (B, F, H, W)`` refined by ``iterations`` (default
        ``ModelConfig.refine``) Gauss-Newton steps on each frame's squared reconstruction error through
        the decoder (analysis by synthesis), keeping per frame the best of the iterates.

        The decoder draws a frame from its true configuration far better than the encoder reads it
        (the encoder's per-frame errors are independent from frame to frame, and a velocity from
        three frames 20 ms apart multiplies them by 70 to 130): a few steps from the encoder's
        estimate land within the decoder's own error of the drawn configuration. The Jacobian is
        by forward differences of :data:`REFINE_DELTA`, each step Levenberg-Marquardt damped
        and clipped to :data:`REFINE_STEP`; a frame the decoder cannot explain better (a body
        out of view, a configuration folded onto a look-alike) keeps the encoder's value or
        the iterate that draws it best. Frames in chunks of :data:`ENCODE_CHUNK`.
        """
        iterations = self.config.refine if iterations is None else iterations
        b, f, n = q.shape
        h = self.REFINE_DELTA
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        offsets = torch.cat([q.new_zeros(1, n), h * eye])  # (n + 1, n)
        out = []
        for qc, xc in zip(q.reshape(b * f, n).split(ENCODE_CHUNK), frames.reshape(b * f, -1).split(ENCODE_CHUNK),
                          strict=True):
            best_q, best_err = qc, None
            for i in range(iterations + 1):
                points = qc[:, None] + offsets if i < iterations else qc[:, None]
                drawn = self.decode_configurations(points).clamp(0.0, 1.0).flatten(2)  # (c, n + 1 or 1, P)
                r = drawn[:, 0] - xc
                err = r.square().sum(-1)
                if best_err is None:
                    best_err = err
                else:
                    better = err < best_err
                    best_q = torch.where(better[:, None], qc, best_q)
                    best_err = torch.where(better, err, best_err)
                if i == iterations:
                    break
                jac = (drawn[:, 1:] - drawn[:, :1]) / h  # (c, n, P)
                a = jac @ jac.transpose(1, 2)
                a = a + 1e-3 * torch.diag_embed(a.diagonal(dim1=1, dim2=2)) + 1e-9 * eye
                step = torch.linalg.solve(a, (jac @ r[..., None]))[..., 0]
                qc = wrap_joints(qc - step.clamp(-self.REFINE_STEP, self.REFINE_STEP), self.revolute)
            out.append(best_q)
        return torch.cat(out).view(b, f, n)

    def decode_configurations(self, q: Tensor, *, fast: bool = False) -> Tensor:
        """Configurations ``(B, F, n)`` -> frames ``(B, F, H, W)``, unclamped.

        ``fast=True`` (inference): the coordinate-aware decoder's :meth:`CoordinateDecoder.render_fast`
        (within one uint8 level of the exact path); a numpy ``q`` then gives numpy frames. The
        generic decoder has no fast path. Evaluation uses the exact path.
        """
        b, f, n = q.shape
        size = self.config.image_size
        if fast and isinstance(self.decoder, CoordinateDecoder):
            return self.decoder.render_fast(q.reshape(b * f, n)).reshape(b, f, size, size)
        if isinstance(q, np.ndarray):
            return self.decode_configurations(torch.from_numpy(q)).numpy()
        return self.decoder(q.reshape(b * f, n)).view(b, f, size, size)

    def window_latents(self, q: Tensor, extra: Tensor, torques: Tensor | None = None, *, fit: bool = True,
                       step: Stepper | None = None, max_speed: float = 0.0) -> Tensor:
        """Coordinates of consecutive frames ``(B, T + 2, n)`` -> latents of the ``T`` 3-frame windows ``(B, T, 2n)``.

        ``q_dot`` at the newest frame of each window is the second-order backward difference
        ``(3 q_t - 4 q_{t-1} + q_{t-2}) / (2 dt)``, each difference of a revolute coordinate
        wrapped to ``[-pi, pi)`` (valid while a joint turns by less than half a turn per period).

        With ``velocity="fitted"`` (and ``step``, the model's latent step) that estimate (whose
        truncation error is ``dt^2 / 3`` times the third derivative of q) is refined by
        Gauss-Newton on the residuals of running the learned dynamics back over the window:
        from ``(q_t, q_dot)`` one and two periods back should land on ``q_{t-1}`` and ``q_{t-2}``.
        ``torques (B, T + 1, m)`` are the actions held between consecutive frames (default zero,
        as before a reset); ``fit=False`` skips the refinement. ``max_speed > 0``: a window whose
        estimate has a coordinate faster than that keeps its estimate unrefined (a frame encoded in
        the wrong place gives such a speed, and the learned dynamics run back from it can overflow,
        which no later mask could keep out of the gradient).
        """
        d1 = wrap_joints(q[:, 2:] - q[:, 1:-1], self.revolute)
        d2 = wrap_joints(q[:, 1:-1] - q[:, :-2], self.revolute)
        if self.velocity_head is None:
            qd = (1.5 * d1 - 0.5 * d2) / self.config.dt
            if self.config.velocity == "fitted" and fit and step is not None:
                qd = self._fit_velocity(q, qd, torques, step, max_speed)
        else:
            per_frame = torch.cat([configuration_features(q, self.revolute), extra], dim=-1)  # (B, T + 2, w + e)
            window = torch.cat([per_frame[:, :-2], per_frame[:, 1:-1], per_frame[:, 2:]], dim=-1)
            qd = self.velocity_head(window)
        return torch.cat([q[:, 2:], qd], dim=-1)

    def _fit_velocity(self, q: Tensor, qd: Tensor, torques: Tensor | None, step: Stepper,
                      max_speed: float = 0.0) -> Tensor:
        b, t, n = qd.shape
        dt, m = self.config.dt, self.config.action_dim
        if torques is None:
            torques = q.new_zeros(b, t + 1, m)
        newer = torques[:, 1:].reshape(b * t, m)  # held from frame t-1 to t
        older = torques[:, :-1].reshape(b * t, m)  # from t-2 to t-1
        q_t, q_1, q_2 = (x.reshape(b * t, n) for x in (q[:, 2:], q[:, 1:-1], q[:, :-2]))
        v = estimate = qd.reshape(b * t, n)
        ok = None
        if max_speed > 0:  # an implausible window is fitted from rest on its newest frame alone (finite all the
            # way, as its gradient must be), and keeps its estimate
            ok = v.abs().amax(-1, keepdim=True) <= max_speed
            v = torch.where(ok, v, torch.zeros_like(v))
            q_1, q_2 = torch.where(ok, q_1, q_t), torch.where(ok, q_2, q_t)
        for _ in range(self.FIT_ITERATIONS):
            back1 = step(torch.cat([q_t, v], -1), newer, -dt)
            back2 = step(back1, older, -dt)
            r1 = wrap_joints(back1[:, :n] - q_1, self.revolute)
            r2 = wrap_joints(back2[:, :n] - q_2, self.revolute)
            # d(back_k)/dv ~ -k dt: the least-squares step for both residuals
            v = v + (r1 + 2 * r2) / (5 * dt)
        if ok is not None:
            v = torch.where(ok, v, estimate)
        return v.view(b, t, n)

    # ------------------------------------------------------------------ observations
    def encode_window(self, x: Tensor, *, step: Stepper | None = None) -> tuple[Tensor, Tensor]:
        """Observations ``(B, 3, H, W)`` float -> ``z (B, 2n)`` and the older frames' configurations ``(B, 2, n)``."""
        q, extra = self.encode_frames(x)
        return self.window_latents(q, extra, step=step)[:, 0], q[:, :-1]

    def decode_window(self, z: Tensor, history: Tensor, *, fast: bool = False) -> Tensor:
        return self.decode_configurations(torch.cat([history, z[:, None, : self.config.q_dim]], dim=1), fast=fast)

    def decode(self, z: Tensor) -> Tensor:
        """A lone latent ``(B, 2n)`` -> ``(B, 3, H, W)`` in ``[0, 1]``, the history frames drawn at
        ``q - k dt q_dot`` (k = 2, 1)."""
        n, dt = self.config.q_dim, self.config.dt
        q, qd = z[:, :n], z[:, n:]
        history = torch.stack([q - k * dt * qd for k in range(self.config.frames - 1, -1, -1)], dim=1)
        return self.decode_configurations(history).clamp(0.0, 1.0)

    def decode_rollout(self, zs: Tensor, history: Tensor) -> Tensor:
        """A rollout ``zs (B, K + 1, 2n)`` after the encoded ``history (B, 2, n)`` -> observations
        ``(B, K + 1, 3, H, W)`` in ``[0, 1]``: observation ``k`` holds configurations ``k - 2, k - 1, k``."""
        configs = torch.cat([history, zs[:, :, : self.config.q_dim]], dim=1)  # (B, K + 3, n)
        frames = self.decode_configurations(configs).clamp(0.0, 1.0)  # (B, K + 3, H, W)
        return frames.unfold(1, self.config.frames, 1).permute(0, 1, 4, 2, 3)

    # ------------------------------------------------------------------ training
    #: A tracked proposal replaces a frame's encoding when it reconstructs the frame with at most
    #: this fraction of the encoding's squared error.
    TRACK_RATIO = 0.5

    def tracking_pull(self, q: Tensor, frames: Tensor) -> Tensor:
        """The tracking term of coordinates ``q (B, F, n)`` encoded from consecutive ``frames (B, F, H, W)``.

        Forward in time, frame ``t``'s proposal is the extrapolation ``2 q_{t-1} - q_{t-2}`` of its
        two tracked predecessors (revolute differences wrapped); where the proposal's drawing is at
        most :data:`TRACK_RATIO` times as far (squared error) from the frame as its own encoding's,
        it replaces that encoding in the track. Then backward in time from that track. The term is
        the mean over frames of the squared (wrapped) distance from ``q`` to the tracked
        coordinates, zero where no proposal won: it moves the encoder only where a neighbour's
        motion explains a frame far better, which is where the chart folded.
        """
        with torch.no_grad():
            tracked, changed = q.detach().clone(), torch.zeros(q.shape[:2], dtype=torch.bool, device=q.device)
            f = q.shape[1]
            for order in (range(2, f), range(f - 3, -1, -1)):
                for t in order:
                    a, b = (t - 1, t - 2) if order.step > 0 else (t + 1, t + 2)
                    proposal = wrap_joints(tracked[:, a] + wrap_joints(tracked[:, a] - tracked[:, b], self.revolute),
                                           self.revolute)
                    own, theirs = (self._frame_error(c, frames[:, t]) for c in (tracked[:, t], proposal))
                    better = theirs < self.TRACK_RATIO * own
                    tracked[better, t] = proposal[better]
                    changed[better, t] = True
        pull = wrap_joints(q - tracked, self.revolute).square().sum(-1)  # (B, F)
        return (pull * changed.to(pull.dtype)).mean()

    def _frame_error(self, q: Tensor, frames: Tensor) -> Tensor:
        """Squared error per frame of the drawing of ``q (B, n)`` against ``frames (B, H, W)``: ``(B,)``."""
        return (self.decode_configurations(q[:, None])[:, 0] - frames).square().mean((-1, -2))

    def loss_terms(self, batch, *, step: Stepper, dt: float, terms: tuple[str, ...], freeze_encoder: bool,
                   rollout_starts: int, track: float = 0.0, lat_huber: float = 0.0,
                   lat_max_speed: float = 0.0) -> LossTerms:
        """The three terms on frames rather than stacked observations.

        Each of the ``T + 2`` frames of a sequence is encoded once. ``L_ae``: every frame
        through its encoded configuration. ``L_dyn``: the newest frame of observations
        1..T-1 drawn from the rollout's configurations (from observation 0). ``L_lat``: the
        rollout's coordinates against the encoded ones, revolute ones by wrapped difference
        (rad^2), prismatic ones by plain difference, from the first ``rollout_starts``
        observations, so that each sequence trains several horizons. With ``freeze_encoder``
        the encodings are fixed targets (the dynamics catch up). ``track > 0`` adds that weight
        times :meth:`tracking_pull` of the sequence's frames to ``L_ae``; ``lat_huber > 0`` makes
        ``L_lat``'s squares linear beyond that error; ``lat_max_speed > 0`` leaves out of ``L_lat``
        the rollouts whose start velocity has a coordinate faster than that; ``batch.trusted`` (when
        set) leaves out the rollouts from a window with an untrusted frame and the steps onto one.
        """
        obs, actions = batch.obs, batch.actions
        b, t = obs.shape[:2]
        n = self.config.q_dim
        frames = torch.cat([obs[:, 0, :-1], obs[:, :, -1]], dim=1)  # (B, T + 2, H, W)
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        # The losses read the encoder's own values (or the batch's cached, refined ones).
        if batch.encoded is not None:
            q, extra = batch.encoded  # (B, T + 2, n)
        else:
            q, extra = self.encode_frames(x, refine=False) if self.config.refine else self.encode_frames(x)
        if freeze_encoder:
            q, extra = q.detach(), extra.detach()
        # Torques held between consecutive frames: zero before observation 0 (the free history), then the actions.
        torques = torch.cat([actions.new_zeros(b, 2, actions.shape[2]), actions], dim=1)  # (B, T + 1, m)
        # The heads read every window; the backward difference is enough for them.
        z = self.window_latents(q, extra, torques, fit=False)  # (B, T, 2n)
        zero = x.new_zeros(())
        ae = dyn = lat = zero
        if "ae" in terms:
            ae = (self.decode_configurations(q) - x).square().mean()
            if track > 0 and q.shape[1] > 3 and not freeze_encoder:
                ae = ae + track * self.tracking_pull(q, x)
        if t > 1 and ("dyn" in terms or "lat" in terms):
            k = t - 1
            s = max(1, min(rollout_starts, k)) if "lat" in terms else 1
            # Roll out from starts 0..s-1 together; start j has k - j valid steps.
            padded = torch.cat([actions, actions.new_zeros(b, s - 1, actions.shape[2])], dim=1)
            zc = self.window_latents(q[:, : s + 2], extra[:, : s + 2], torques[:, : s + 1], step=step,
                                     max_speed=lat_max_speed)
            zc = zc.reshape(b * s, -1)
            plausible = (zc[:, n:].abs().amax(-1) <= lat_max_speed).view(b, s, 1) if lat_max_speed > 0 else None
            if plausible is not None:  # implausible starts roll out from rest (finite), then count for nothing
                zc = torch.where(plausible.view(b * s, 1), zc, torch.cat([zc[:, :n], torch.zeros_like(zc[:, n:])], -1))
            acts = torch.stack([padded[:, j : j + k] for j in range(s)], dim=1).reshape(b * s, k, -1)
            rolled = []
            for i in range(k):
                zc = step(zc, acts[:, i], dt)
                rolled.append(zc)
            roll = torch.stack(rolled, dim=1).view(b, s, k, -1)  # (B, s, K, 2n): z at obs j + i + 1
            if "dyn" in terms:
                dyn = (self.decode_configurations(roll[:, 0, :, :n]) - x[:, 3:]).square().mean()
            if "lat" in terms:
                target = torch.stack([torch.cat([q[:, j + 3 :], q.new_zeros(b, j, n)], dim=1) for j in range(s)], 1)
                valid = (torch.arange(s).view(s, 1) + torch.arange(k).view(1, k) < k).to(x.dtype)  # (s, K)
                e = wrap_joints(roll[..., :n] - target, self.revolute)
                sq = e.square() if lat_huber <= 0 else torch.where(e.abs() < lat_huber, e.square(),
                                                                   lat_huber * (2 * e.abs() - lat_huber))
                err = sq.mean(-1)  # (B, s, K)
                if plausible is None and batch.trusted is None:
                    lat = (err * valid).sum() / (b * valid.sum())
                else:
                    kept = valid.expand(b, s, k)
                    if plausible is not None:
                        kept = kept * plausible.to(x.dtype)  # (B, s, K)
                    if batch.trusted is not None:
                        kept = kept * self._trusted_steps(batch.trusted, s, k).to(x.dtype)
                    lat = (err * kept).sum() / kept.sum().clamp_min(1.0)
        return ae, dyn, lat, self.latent_observation(z)

    @staticmethod
    def _trusted_steps(trusted: Tensor, s: int, k: int) -> Tensor:
        """``(B, s, K)`` bool from ``trusted (B, T + 2)`` frames: step ``i`` of the rollout from
        observation ``j`` counts if the three frames of its start window (``j .. j + 2``) and its target
        frame (``j + i + 3``) are trusted; steps past the sequence's end are False (``valid`` drops them)."""
        b, f = trusted.shape
        start = torch.stack([trusted[:, j : j + 3].all(-1) for j in range(s)], 1)  # (B, s)
        padded = torch.cat([trusted, trusted.new_zeros(b, s + k)], 1)
        target = torch.stack([padded[:, j + 3 : j + 3 + k] for j in range(s)], 1)  # (B, s, K)
        return start[..., None] & target


def make_codec(config: ModelConfig) -> StackedFrameCodec | JointCodec:
    """The codec ``config.coordinates`` names."""
    return JointCodec(config) if config.coordinates == "angles" else StackedFrameCodec(config)
