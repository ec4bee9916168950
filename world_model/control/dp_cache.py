"""The value tables' cache of :class:`world_model.control.dp.DPController`: one safetensors file per
model, keyed by the model's digest (its config and weights), beside the checkpoint or in the
user's cache directory; written atomically, and a file that is not such a cache is never
overwritten."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

if TYPE_CHECKING:
    from world_model.control.dp import ValueTables

__all__ = ["DPCacheError", "model_digest", "cache_dir", "save_tables", "load_tables", "CACHE_FORMAT",
           "CACHE_VERSION"]

#: The cache file's format tag and version (in its safetensors header).
CACHE_FORMAT, CACHE_VERSION = "lagnet-dp-values", 1


class DPCacheError(ValueError):
    """A value-table cache that cannot be used and must not be overwritten (not a cache file)."""


def model_digest(model: LagNetViP) -> str:
    """The hex SHA-256 of a model's config and weights (every tensor of its ``state_dict``: name,
    dtype, shape, bytes): the key of its value tables. A model whose dynamics are given functions
    (``inertia=`` etc.) has no complete digest and raises ``ValueError``."""
    dyn = model.dynamics
    if isinstance(dyn, LagrangianDynamics) and not dyn.supports_numpy:
        raise ValueError("this model's dynamics are given functions, which its weights do not describe: "
                         "it has no digest to key a cache by (use cache=None)")
    h = hashlib.sha256(json.dumps(asdict(model.config), sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().contiguous().cpu()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def cache_dir() -> Path:
    """Where value tables of models without a known checkpoint file go: ``$LAGNET_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/lagnet`` (``~/.cache/lagnet``), subdirectory ``dp``."""
    root = os.environ.get("LAGNET_CACHE_DIR")
    if not root:
        root = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lagnet")
    return Path(root) / "dp"


def save_tables(path: str | os.PathLike, tables: ValueTables, key: str) -> Path:
    """Write ``tables`` to a safetensors file ``path`` (atomically) with ``key`` in its header."""
    from safetensors.numpy import save_file

    from world_model.model.checkpoint import atomic_paths

    path = Path(path)
    meta = {"format": CACHE_FORMAT, "version": str(CACHE_VERSION), "key": key,
            "grid": json.dumps(asdict(tables.grid))}
    arrays = {"values": np.ascontiguousarray(tables.values, dtype=np.float32),
              "torques": np.ascontiguousarray(tables.torques, dtype=np.float64)}
    with atomic_paths(path) as (tmp,):
        save_file(arrays, str(tmp), metadata=meta)
    return path


def load_tables(path: str | os.PathLike, key: str, *, horizon: int, torques: np.ndarray, angles: int,
                velocities: int) -> tuple[ValueTables | None, str]:
    """The tables cached in ``path`` if they are ``key``'s with these settings: ``(tables, "")``, or
    ``(None, why not)`` for a missing file, another model's or other settings' tables, or damaged
    values (to be recomputed and overwritten).

    Raises:
        DPCacheError: ``path`` exists but is not a readable value-table cache (never overwritten).
    """
    from safetensors import SafetensorError, safe_open

    from world_model.control.dp import Grid, ValueTables  # noqa: F811 - dp imports this module

    path = Path(path)
    if not path.exists():
        return None, "no cache yet"
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            if meta.get("format") != CACHE_FORMAT:
                raise DPCacheError(f"{path} is not a dp value-table cache (its header has no format "
                                   f"{CACHE_FORMAT!r}); not overwriting it: move it away or choose another cache path")
            if meta.get("version") != str(CACHE_VERSION) or meta.get("key") != key:
                return None, "the cache holds the tables of another model or other settings"
            values, cached_torques = f.get_tensor("values"), f.get_tensor("torques")
            grid = Grid(**json.loads(meta["grid"]))
    except (SafetensorError, OSError, ValueError, KeyError, TypeError) as e:
        if isinstance(e, DPCacheError):
            raise
        raise DPCacheError(f"{path} is not a readable dp value-table cache (corrupt or truncated: {e}); "
                           "delete it to recompute the tables") from e
    shape = (horizon + 1, angles, velocities)
    if values.shape != shape or values.dtype != np.float32 or grid.shape != shape[1:]:
        return None, f"the cached values have shape {values.shape}, expected {shape}"
    if cached_torques.shape != torques.shape or not np.array_equal(cached_torques, torques):
        return None, "the cached torques differ"
    if not np.isfinite(values).all() or np.any(values[0] != 0):
        return None, "the cached values are damaged (non-finite, or V_0 is not 0)"
    return ValueTables(grid, cached_torques, values), ""


