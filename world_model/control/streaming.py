"""Pixel observations to latents, each frame encoded once: the observation stream of a controller.

An observation holds the frames ``t-2, t-1, t``; the next one holds ``t-1, t, t+1``. The model's
frame encoder (and its refinement on the decoder, :meth:`world_model.model.codec.JointCodec.encode_frames`)
reads each frame on its own, so the two older frames' configurations are the ones the previous
call computed: :class:`FrameStream` keeps them and encodes only the newest frame, which gives the
same configurations as encoding all three, for one frame's encoding instead of three.

Behind an :class:`~world_model.control.observer.Observer`, which corrects its prediction with the
encoded configurations only, the velocity of a continuing stream is not read: there the stream
gives the plain backward difference of the configurations (``fit_continuations=False``) instead of
the model's fitted velocity (Gauss-Newton through the learned dynamics run back over the window),
the bulk of the encoding's cost. The first observation of a stream (a reset, or frames that do not
continue the previous ones) gets the model's full estimate, the observer's starting point.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from world_model.control.base import model_device
from world_model.model.lagnetvip import LagNetViP

__all__ = ["FrameStream"]


class FrameStream:
    """An :data:`~world_model.control.base.EncoderFn` of a per-frame joint model that encodes each frame once.

    ``stream(obs (N, 3, H, W) uint8 or float, torques (N, 2, m)) -> z (N, 2n)``. A row whose two older
    frames are the previous call's two newer ones (compared exactly) continues its stream: only its
    newest frame is encoded, and its velocity is the model's backward difference of the three
    configurations, fitted through the dynamics only if ``fit_continuations``. Every other row (the
    first call, a reset, another batch size) is encoded whole, with the model's own velocity.

    Args:
        model: a LagNetViP with per-frame joint coordinates (``coordinates="angles"``).
        fit_continuations: fit the velocity of continuing rows too (the model's full estimate every
            step; the cost the stream otherwise saves).
        refine: Gauss-Newton iterations that refine each frame's encoded configuration on the decoder
            (:meth:`world_model.model.codec.JointCodec.refine_configurations`); None: the model's own
            ``ModelConfig.refine``.

    Raises:
        TypeError: a model without per-frame coordinates (the stacked-frame euclidean codec
            encodes an observation as a whole).
    """

    def __init__(self, model: LagNetViP, *, fit_continuations: bool = False, refine: int | None = None) -> None:
        if not model.angles:
            raise TypeError("a frame stream needs a model of per-frame joint coordinates (coordinates='angles'); "
                            "a stacked-frame euclidean model encodes observations whole")
        if refine is not None and (isinstance(refine, bool) or not isinstance(refine, int) or refine < 0):
            raise ValueError(f"refine must be None (the model's) or an integer >= 0, got {refine!r}")
        self.refine = refine
        self.model = model
        self.fit_continuations = bool(fit_continuations)
        self.device = model_device(model)
        self._frames: np.ndarray | None = None  # (N, 3, H, W): the previous call's observations
        self._q: Tensor | None = None  # (N, 3, n): their configurations
        self._extra: Tensor | None = None  # (N, 3, e): their per-frame features
        self._valid: np.ndarray | None = None  # (N,): rows whose stream was not reset since

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Forget the streams of ``rows`` (all if None): their next observation is encoded whole."""
        if rows is None or self._valid is None:
            self._frames = self._q = self._extra = self._valid = None
        else:
            self._valid[np.asarray(rows)] = False

    def continuing(self, obs: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the rows of ``obs`` whose older frames are the previous call's newer ones."""
        prev = self._frames
        if prev is None or prev.shape != obs.shape:
            return np.zeros(len(obs), dtype=bool)
        return self._valid & (obs[:, :-1] == prev[:, 1:]).reshape(len(obs), -1).all(-1)

    def _encode(self, obs: np.ndarray) -> tuple[Tensor, Tensor]:
        """Observations ``(B, F, H, W)`` -> configurations ``(B, F, n)`` and features ``(B, F, e)``."""
        x = torch.from_numpy(np.ascontiguousarray(obs)).to(self.device)
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
        m = self.model
        if self.refine is None:
            return m.encode_frames(x)
        q, extra = m.encode_frames(x, refine=False)
        return (m.codec.refine_configurations(q, x, self.refine) if self.refine else q), extra

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, torques: Tensor) -> Tensor:
        obs = np.asarray(obs)
        if obs.ndim != 4:
            raise ValueError(f"a frame stream takes a batch of observations (N, frames, H, W), got {obs.shape}")
        m = self.model
        cont = self.continuing(obs)
        n_rows, frames = obs.shape[:2]
        z = torch.empty(n_rows, 2 * m.config.q_dim, device=self.device)
        q_all = torch.empty(n_rows, frames, m.config.q_dim, device=self.device)
        extra_all: Tensor | None = None
        for rows, whole in ((np.flatnonzero(~cont), True), (np.flatnonzero(cont), False)):
            if len(rows) == 0:
                continue
            index = torch.from_numpy(rows).to(self.device)
            if whole:
                q, extra = self._encode(obs[rows])
            else:
                q_new, e_new = self._encode(obs[rows, -1:])
                q = torch.cat([self._q[index, 1:], q_new], dim=1)
                extra = torch.cat([self._extra[index, 1:], e_new], dim=1)
            fit = whole or self.fit_continuations
            z[index] = m.window_latents(q, extra, torques[index], fit=fit)[:, 0]
            q_all[index] = q
            if extra_all is None:
                extra_all = extra.new_empty(n_rows, frames, extra.shape[-1])
            extra_all[index] = extra
        self._frames, self._q, self._extra = obs.copy(), q_all, extra_all
        self._valid = np.ones(n_rows, dtype=bool)
        return z
