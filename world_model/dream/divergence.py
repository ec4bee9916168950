"""The dream's divergence bound: how large a latent state may grow before a dream is cut off.

``FACTOR`` times the largest latent magnitude of a fixed, seeded sample of real observations
(``SAMPLE``, drawn as the model's training data was: same policy and start distribution).
A dream that leaves this range is extrapolating far beyond anything the model was fitted
on: its rewards mean nothing there, and an agent would learn to exploit them.

Training stores the bound in the checkpoint's training metadata (:func:`bound_record`,
under ``"divergence_bound"``), with a digest of the weights it was computed from, so that
``LagDream-v0`` reads it instead of generating data (:func:`divergence_bound`). A
checkpoint without it, or whose weights have changed since (a fine-tuned copy that kept the
metadata), computes it once per process.

The bound also fixes the dream's reward floor (:func:`speed_bound`): the fastest state a dream
still represents, in the system's own units, at which the real task's reward is lowest
(``Task.reward_floor``). A dream never pays less than that, and a diverged step pays exactly that,
so a reward clip never bites on a state the dream represents.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import torch

from world_model.model.lagnetvip import LagNetViP

__all__ = ["FACTOR", "SAMPLE", "latent_bound", "bound_record", "divergence_bound", "speed_bound", "weights_digest"]

#: The bound is this many times the largest latent magnitude of real observations.
FACTOR = 3.0
#: The real sample: trajectories of ``horizon`` observations from ``datasets.generate(seed=...)``.
SAMPLE = {"trajectories": 256, "horizon": 2, "seed": 12_345}
#: Key of the record in a checkpoint's training metadata.
META_KEY = "divergence_bound"

_samples: dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray]] = {}  # (obs, states), by (system, policy, init)
_computed: dict[tuple, float] = {}  # bounds computed in this process, by record key


def _sample_spec(model: LagNetViP) -> dict[str, Any]:
    d = model.run_config.data
    return {"system": model.config.system, "policy": d.policy, "init": d.init, **SAMPLE}


def weights_digest(model: LagNetViP) -> str:
    """SHA-256 of the model's tensors (names, dtypes, shapes and bytes), in name order."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().contiguous().cpu()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _real_sample(spec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The real sample's observations ``(N, 3, 32, 32)`` and true states ``(N, state_dim)``."""
    key = (spec["system"], spec["policy"], spec["init"])
    if key not in _samples:
        from lagnet_envs import datasets

        data = datasets.generate(spec["system"], spec["trajectories"], spec["horizon"], policy=spec["policy"],
                                 init=spec["init"], seed=spec["seed"])
        _samples[key] = (np.ascontiguousarray(data.obs.reshape(-1, *data.obs.shape[2:])),
                         data.states.reshape(-1, data.states.shape[-1]))
    return _samples[key]


def _real_observations(spec: dict[str, Any]) -> np.ndarray:
    return _real_sample(spec)[0]


@torch.inference_mode()
def latent_bound(model: LagNetViP, *, factor: float = FACTOR) -> float:
    """``factor`` times the largest ``|z|`` of :data:`SAMPLE`'s real observations, encoded by ``model``
    (generates the sample once per process and system)."""
    obs = _real_observations(_sample_spec(model))
    z = model.encode(torch.from_numpy(obs))
    return factor * float(z.abs().max())


def bound_record(model: LagNetViP) -> dict[str, Any]:
    """What training stores under ``training_meta["divergence_bound"]``: the bound, the factor, the
    sample it was computed on, the digest of the weights and the sample's largest true speed
    (``sample_speed``, read by :func:`speed_bound` for a euclidean model)."""
    spec = _sample_spec(model)
    return {"value": latent_bound(model), "factor": FACTOR, "sample": spec,
            "weights_sha256": weights_digest(model), "sample_speed": _sample_speed(spec)}


def _sample_speed(spec: dict[str, Any]) -> float:
    """The largest true joint speed of the real sample (its states are ``(q, q_dot)``)."""
    states = _real_sample(spec)[1]
    return float(np.abs(states[:, states.shape[-1] // 2 :]).max())


def _stored_record(model: LagNetViP, digest: str, spec: dict[str, Any]) -> dict[str, Any] | None:
    """The checkpoint's bound record if it is of these weights and this sample, else None."""
    record = model.training_meta.get(META_KEY) if isinstance(model.training_meta, dict) else None
    if (
        isinstance(record, dict) and record.get("weights_sha256") == digest and record.get("sample") == spec
        and record.get("factor") == FACTOR and isinstance(record.get("value"), float)
        and np.isfinite(record["value"]) and record["value"] > 0
    ):
        return record
    return None


def divergence_bound(model: LagNetViP) -> float:
    """The default divergence bound of ``model``'s dream: the stored one if its record is of these
    weights and this sample, else computed (once per process for the same weights)."""
    digest = weights_digest(model)
    spec = _sample_spec(model)
    record = _stored_record(model, digest, spec)
    if record is not None:
        return record["value"]
    key = (digest, *sorted(spec.items()))
    if key not in _computed:
        _computed[key] = latent_bound(model)
    return _computed[key]


def speed_bound(model: LagNetViP, threshold: float | None = None) -> float:
    """The largest joint speed (the system's units per second) of a state that ``model``'s dream with
    divergence bound ``threshold`` (None: :func:`divergence_bound`) still represents.

    An angle model's latent velocities are the rates of its learned joint coordinates, and a dream
    ends when one exceeds ``threshold``: the bound is ``threshold`` itself. A euclidean latent has
    no unit of speed: its bound is the real sample's largest true speed, scaled by ``threshold``
    over the sample's largest latent magnitude (``FACTOR`` times that speed for the default bound).
    """
    threshold = divergence_bound(model) if threshold is None else float(threshold)
    if model.angles:
        return threshold
    spec = _sample_spec(model)
    record = _stored_record(model, weights_digest(model), spec)
    speed = record.get("sample_speed") if record is not None else None
    if isinstance(speed, float) and np.isfinite(speed) and speed >= 0:  # stored by training: no data generated
        return threshold / (record["value"] / FACTOR) * speed
    return threshold / (divergence_bound(model) / FACTOR) * _sample_speed(spec)
