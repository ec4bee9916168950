"""Checkpoints: safetensors weights, config and training metadata as JSON in the header.

Never pickle: a checkpoint is tensors plus strings, so loading one cannot run code. Writes
go to a temporary file in the same directory that is then renamed over the target, so a
crash mid-write leaves the previous checkpoint intact.

safetensors has no checksum of its own, so the header (format version 2) holds
``tensors_sha256``: the SHA-256 of every tensor, in the order of their names, each as its name,
dtype and shape (``NAME\0DTYPE\0D1,D2,...\0``) then its bytes (little-endian, row-major), as
:func:`tensors_digest` computes it. :func:`load` verifies it, so a file whose tensors were
damaged after they were written is refused instead of run. A version 1 header (written before
the digest existed, such as the shipped models') carries none and is loaded unverified.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from world_model.model.config import Config
from world_model.model.lagnetvip import LagNetViP
from world_model.model.presets import SHIPPED

__all__ = [
    "CheckpointError", "save", "load", "load_pretrained", "resolve_model", "read_metadata", "PRETRAINED",
    "FORMAT_VERSION", "tensors_digest",
]

FORMAT = "lagnet-checkpoint"
FORMAT_VERSION = 2
#: The first format version whose header holds ``tensors_sha256``.
DIGEST_VERSION = 2
PRETRAINED_DIR = Path(__file__).parents[1] / "pretrained"
#: Shipped checkpoints by name (the system's): :data:`world_model.model.presets.SHIPPED`.
PRETRAINED = SHIPPED


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupt, not lagnet's, of another system or shape."""


def flatten_optimizer_state(state: dict[str, Any], prefix: str = "optim.") -> tuple[dict[str, torch.Tensor],
                                                                                   dict[str, Any]]:
    """A torch optimizer's ``state_dict()`` as tensors named ``PREFIX<param index>.<key>`` and a
    JSON-serialisable rest (``param_groups`` and the non-tensor per-parameter entries), so that it
    can be stored in a safetensors file instead of a pickle."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, entry in state["state"].items():
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{prefix}{idx}.{key}"] = value.detach().contiguous().clone()
            else:
                scalars.setdefault(str(idx), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any],
                              prefix: str = "optim.") -> dict[str, Any]:
    """The inverse of :func:`flatten_optimizer_state` (tensors without ``prefix`` are ignored).

    Raises:
        KeyError, ValueError, TypeError: a malformed ``meta`` or tensor name.
    """
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith(prefix):
            idx, key = name[len(prefix) :].split(".", 1)
            state.setdefault(int(idx), {})[key] = value
    for idx, entry in meta["scalars"].items():
        state.setdefault(int(idx), {}).update(entry)
    return {"state": state, "param_groups": meta["param_groups"]}


def check_finite(path: str | os.PathLike, tensors: dict[str, torch.Tensor]) -> None:
    """Refuse a floating tensor with a NaN or an infinity, naming it.

    Raises:
        CheckpointError: the first such tensor.
    """
    for name, value in tensors.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path}: tensor {name!r} holds non-finite values (NaN or inf); the file is "
                                  "corrupt or was saved from a diverged run")


def _digest_bytes(name: str, tensor: torch.Tensor) -> bytes:
    t = tensor.detach().contiguous().cpu()
    dtype = _DTYPE_NAMES.get(t.dtype, str(t.dtype))
    head = f"{name}\0{dtype}\0{','.join(map(str, t.shape))}\0".encode()
    return head + t.reshape(-1).view(torch.uint8).numpy().tobytes()


def tensors_digest(tensors: dict[str, torch.Tensor]) -> str:
    """The hex SHA-256 of ``tensors`` as the checkpoint header stores it (see the module docstring)."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(_digest_bytes(name, tensors[name]))
    return h.hexdigest()


@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """Temporary files beside ``paths``, renamed over them only if the block succeeds.

    Each temporary file is ``.NAME.XXXXXXXX.tmpSUFFIX`` in the target's directory (so the
    rename is atomic and writers that go by the suffix still see it); on any error they are
    all removed and the targets are left as they were. Temporary files of an earlier,
    interrupted write of the same targets (killed before it could clean up) are removed
    first, which assumes one writer per target at a time (training writes on rank 0 only).

    Yields:
        The temporary paths, in the order of ``paths``.
    """
    targets = [Path(p) for p in paths]
    tmps: list[Path] = []
    try:
        for target in targets:
            target.parent.mkdir(parents=True, exist_ok=True)
            for stale in target.parent.glob(glob.escape(f".{target.name}.") + "*.tmp*"):
                stale.unlink(missing_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=f".tmp{target.suffix}")
            os.close(fd)
            tmps.append(Path(tmp))
        yield tmps
        for tmp, target in zip(tmps, targets, strict=True):
            os.chmod(tmp, 0o644)  # mkstemp makes it private; these are ordinary files
            os.replace(tmp, target)
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


def save(
    path: str | os.PathLike,
    model: LagNetViP,
    config: Config,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    training: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` (and optionally the optimizer, for exact resumption) atomically.

    Args:
        path: target ``.safetensors`` file.
        config: the run's full configuration (its ``model`` section must be ``model.config``).
        training: JSON-serialisable metadata (epoch, history, timings, ...).
    """
    if config.model != model.config:
        raise ValueError("config.model does not match the model being saved")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    meta: dict[str, str] = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "system": config.model.system,
        "config": config.to_json(),
        "training": json.dumps(training or {}),
    }
    if optimizer is not None:
        opt_tensors, opt_meta = flatten_optimizer_state(optimizer.state_dict())
        tensors.update(opt_tensors)
        meta["optimizer"] = json.dumps(opt_meta)
    meta["tensors_sha256"] = tensors_digest(tensors)
    with atomic_paths(path) as (tmp,):
        save_file(tensors, str(tmp), metadata=meta)
    return path


#: safetensors' names of the torch dtypes a checkpoint may hold.
_DTYPE_NAMES = {
    torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16",
    torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8", torch.uint8: "U8",
    torch.bool: "BOOL",
}
_FLOAT_NAMES = ("F64", "F32", "F16", "BF16")
#: ``name -> (safetensors dtype name, shape)`` of the tensors of a file or of a model.
Layout = dict[str, tuple[str, tuple[int, ...]]]


def _read_header(path: Path) -> tuple[dict[str, str], Layout]:
    """The header metadata and the tensor layout of ``path``, without reading any tensor."""
    if not path.is_file():
        hint = f"; shipped models: {sorted(PRETRAINED)}" if path.suffix != ".safetensors" else ""
        raise FileNotFoundError(f"no checkpoint at {path}{hint}")
    with open(path, "rb") as f:
        head = f.read(9)
    # A safetensors file starts with its header's length (8 bytes, little-endian), then the JSON
    # header; a length can begin with 0x80 too, so only a file that is not that is a pickle.
    size = int.from_bytes(head[:8], "little") if len(head) == 9 else 0
    is_safetensors = head[8:9] == b"{" and 0 < size < path.stat().st_size
    if not is_safetensors and head[:2] == b"PK" and _is_npz(path):
        raise CheckpointError(
            f"{path} is a numpy .npz archive (a dataset or a replay buffer?), not a model checkpoint; "
            "give a .safetensors file written by lagnet train, or a shipped name "
            f"{sorted(PRETRAINED)}"
        )
    # pickle protocols 2-5 begin with 0x80 and the protocol's number (a truncated safetensors
    # length can begin with 0x80 alone)
    is_pickle = head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")
    if not is_safetensors and (is_pickle or head[:2] == b"PK"):
        raise CheckpointError(
            f"{path} looks like a pickle / torch.save file; lagnet only loads safetensors checkpoints"
        )
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            layout = {}
            for name in f.keys():
                piece = f.get_slice(name)
                layout[name] = (piece.get_dtype(), tuple(piece.get_shape()))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file (corrupt or truncated?): {e}") from e
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a safetensors file but not a lagnet checkpoint (no '{FORMAT}' header)")
    try:
        version = int(meta.get("format_version", "0"))
    except ValueError:
        raise CheckpointError(
            f"{path} has a non-numeric format_version {meta['format_version']!r}; it was not written by lagnet"
        ) from None
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version}; this lagnet reads up to {FORMAT_VERSION}: upgrade lagnet"
        )
    digest = meta.get("tensors_sha256")
    if version >= DIGEST_VERSION and not (isinstance(digest, str) and len(digest) == 64
                                          and all(c in "0123456789abcdef" for c in digest)):
        raise CheckpointError(f"{path} has format version {version} but no valid tensors_sha256 in its header "
                              f"(got {digest!r}); the header was damaged or edited")
    return meta, layout


def _is_npz(path: Path) -> bool:
    """A zip archive of ``.npy`` members (numpy's ``savez``), not torch.save's ``archive/data.pkl``."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return False
    return bool(names) and all(n.endswith(".npy") for n in names)


def _read_tensors(path: Path, names: list[str], *, digest: str | None = None) -> dict[str, torch.Tensor]:
    """The tensors ``names`` of ``path``; with ``digest``, every tensor of the file is read once, in
    order, to check it against :func:`tensors_digest` (only ``names`` are kept).

    Raises:
        CheckpointError: unreadable; a kept floating tensor is not finite (named: checked first);
            or the tensors' SHA-256 is not ``digest``.
    """
    keep = set(names)
    out: dict[str, torch.Tensor] = {}
    h = hashlib.sha256()
    try:
        with safe_open(str(path), framework="pt") as f:
            for name in sorted(f.keys()) if digest is not None else names:
                t = f.get_tensor(name)
                if digest is not None:
                    h.update(_digest_bytes(name, t))  # a tensor at a time: no more than one held unkept
                if name in keep:
                    out[name] = t
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file (corrupt or truncated?): {e}") from e
    check_finite(path, out)
    if digest is not None and h.hexdigest() != digest:
        raise CheckpointError(f"{path}: its tensors do not match the SHA-256 in its header; the file was damaged "
                              "after it was written (a bad copy or disk): use another copy, or retrain")
    return out


def _json_object(path: Path, meta: dict[str, str], key: str, *, what: str) -> dict[str, Any]:
    try:
        value = json.loads(meta.get(key, "{}"))
    except ValueError as e:
        raise CheckpointError(f"{path} has unreadable {what} (not JSON): {e}") from e
    if not isinstance(value, dict):
        raise CheckpointError(f"{path} has unreadable {what}: a JSON {type(value).__name__}, not an object")
    return value


def read_metadata(path: str | os.PathLike) -> tuple[Config, dict[str, Any]]:
    """The config and training metadata of a checkpoint, validated like :func:`load`."""
    path = Path(path)
    meta, _ = _read_header(path)
    return _config(path, meta), _json_object(path, meta, "training", what="training metadata")


def _config(path: Path, meta: dict[str, str]) -> Config:
    try:
        value = json.loads(meta["config"])
        if not isinstance(value, dict):
            raise TypeError(f"a JSON {type(value).__name__}, not an object")
        config = Config.from_dict(value)
    except (KeyError, ValueError, TypeError, AttributeError) as e:  # ConfigError (a ValueError) names the field
        raise CheckpointError(f"{path} has an unreadable config: {e}") from e
    if meta.get("system", config.model.system) != config.model.system:
        raise CheckpointError(f"{path} has an unreadable config: header system {meta['system']!r} "
                              f"but a config of the {config.model.system}")
    return config


#: A config whose MLPs are at most this wide is built on the CPU to check a checkpoint's layout
#: (a few MB at most); a wider one on the meta device first, so a corrupt header cannot allocate.
EAGER_HIDDEN = 512


def _model_layout(model_config) -> Layout | None:
    """The layout of a model of ``model_config``, built on the meta device (no memory allocated).

    ``None`` if the model cannot be built there; the caller then checks after building it.
    """
    try:
        with torch.device("meta"):
            state = LagNetViP(model_config).state_dict()
    except (NotImplementedError, RuntimeError, TypeError):  # an operation the meta device lacks
        return None
    return _layout(state)


def _layout(state: dict[str, torch.Tensor]) -> Layout:
    return {k: (_DTYPE_NAMES.get(v.dtype, str(v.dtype)), tuple(v.shape)) for k, v in state.items()}


def _check_layout(path: Path, found: Layout, expected: Layout) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    both = [k for k in expected if k in found]
    wrong = [f"{k}: file {found[k][1]} vs model {expected[k][1]}" for k in both if found[k][1] != expected[k][1]]
    dtypes = [f"{k}: file {found[k][0]} vs model {expected[k][0]}" for k in both if found[k][0] != expected[k][0]]
    if missing or unexpected or wrong or dtypes:
        raise CheckpointError(
            f"{path} does not fit its model config: missing {missing}, unexpected {unexpected}, "
            f"wrong shapes {wrong}" + (f", wrong dtypes {dtypes}" if dtypes else "")
        )


def _check_optimizer_layout(path: Path, found: Layout, optimizer: torch.optim.Optimizer) -> None:
    """Each ``optim.<i>.<key>`` state tensor is a float scalar or has the shape of parameter ``i``."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    bad = []
    for name, (dtype, shape) in found.items():
        parts = name.split(".", 2)
        idx = parts[1] if len(parts) == 3 else ""
        if not idx.isdigit() or int(idx) >= len(params):
            bad.append(f"{name}: no parameter {idx!r}")
        elif dtype not in _FLOAT_NAMES:
            bad.append(f"{name}: dtype {dtype}")
        elif shape and shape != tuple(params[int(idx)].shape):
            bad.append(f"{name}: file {shape} vs parameter {tuple(params[int(idx)].shape)}")
    if bad:
        raise CheckpointError(f"{path} has optimizer state that does not fit the model: {bad}")


def load(
    path: str | os.PathLike,
    *,
    system: str | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    model: LagNetViP | None = None,
) -> LagNetViP:
    """Load a checkpoint written by :func:`save`.

    Everything is checked against the header before any weight is read: the config, the
    training metadata, and each tensor's name, shape and dtype against a model of that config.
    A config of MLPs at most :data:`EAGER_HIDDEN` wide is built outright for that (a few MB); a
    wider one is first built on the meta device, so a corrupt header allocates nothing.

    Args:
        path: the ``.safetensors`` file.
        system: if given, the checkpoint must be of this system.
        optimizer: restore its state too (the checkpoint must carry one).
        model: load into this model instead of a new one (its config must match).

    Returns:
        The model in eval mode, with ``model.run_config`` and ``model.training_meta`` set.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a lagnet checkpoint, corrupt, another system, wrong shapes or dtypes.
    """
    path = Path(path)
    meta, layout = _read_header(path)
    config = _config(path, meta)
    training = _json_object(path, meta, "training", what="training metadata")
    if system is not None and config.model.system != system:
        raise CheckpointError(f"{path} is a checkpoint of the {config.model.system}, but the {system} was asked for")
    if model is not None and model.config != config.model:
        raise CheckpointError(f"{path} was saved with a different model config: {config.model} vs {model.config}")
    found = {k[len("model.") :]: v for k, v in layout.items() if k.startswith("model.")}
    if model is None and max(config.model.hidden, config.model.head_hidden) <= EAGER_HIDDEN:
        # Small enough to build outright (it is built below anyway): the meta-device build of a
        # large config costs seconds per process (it imports torch's compiler stack).
        model = LagNetViP(config.model, run_config=config, training_meta=training)
    expected = _layout(model.state_dict()) if model is not None else _model_layout(config.model)
    if expected is not None:
        _check_layout(path, found, expected)
    opt_meta = None
    opt_layout = {k: v for k, v in layout.items() if k.startswith("optim.")}
    if optimizer is not None:
        if "optimizer" not in meta:
            raise CheckpointError(f"{path} has no optimizer state (a weights-only checkpoint cannot resume training)")
        opt_meta = _json_object(path, meta, "optimizer", what="optimizer state")
    if model is None:
        model = LagNetViP(config.model, run_config=config, training_meta=training)
    if expected is None:
        _check_layout(path, found, _layout(model.state_dict()))
    if optimizer is not None:
        _check_optimizer_layout(path, opt_layout, optimizer)
    names = [f"model.{k}" for k in found] + (list(opt_layout) if optimizer else [])
    tensors = _read_tensors(path, names, digest=meta.get("tensors_sha256"))  # version 1: no digest to check
    model.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    if optimizer is not None:
        opt_tensors = {k: v for k, v in tensors.items() if k.startswith("optim.")}
        try:
            optimizer.load_state_dict(unflatten_optimizer_state(opt_tensors, opt_meta))
        except (KeyError, ValueError, TypeError, IndexError) as e:
            raise CheckpointError(f"{path} has optimizer state that does not fit the optimizer: {e!r}") from e
    model.run_config = config
    model.training_meta = training
    return model.eval()


def load_pretrained(name: str | None = None) -> LagNetViP:
    """A shipped model by its system's name (:data:`PRETRAINED`; None: the first declared system's).

    The cartpole's is one model of both its tasks (a reward and termination head per task)."""
    if name is None:
        from lagnet_envs import systems

        name = systems.names()[0]
    if name not in PRETRAINED:
        raise ValueError(f"no pretrained model {name!r}; shipped: {sorted(PRETRAINED)}")
    path = PRETRAINED_DIR / PRETRAINED[name]
    if not path.is_file():
        raise FileNotFoundError(f"the shipped {name} checkpoint is missing from the install ({path}); reinstall lagnet")
    return load(path, system=name)


def resolve_model(checkpoint: str | os.PathLike | LagNetViP) -> LagNetViP:
    """A model from a shipped name (:data:`PRETRAINED`: a system's), a path, or a model."""
    if isinstance(checkpoint, LagNetViP):
        return checkpoint.eval()  # a model declares its run config (a fresh one: the defaults)
    if isinstance(checkpoint, str) and checkpoint in PRETRAINED:
        return load_pretrained(checkpoint)
    if not isinstance(checkpoint, (str, os.PathLike)):
        raise TypeError(f"checkpoint must be a path, a shipped name {sorted(PRETRAINED)} or a LagNetViP, "
                        f"got {type(checkpoint).__name__}")
    if not str(checkpoint).strip():
        raise CheckpointError(f"checkpoint is empty ({checkpoint!r}); give a .safetensors path or a shipped name "
                              f"{sorted(PRETRAINED)}")
    path = Path(checkpoint)
    if path.is_dir():
        raise FileNotFoundError(f"checkpoint {str(checkpoint)!r} is a directory; give the .safetensors file in it "
                                f"(such as {path / 'checkpoint.safetensors'}) or a shipped name {sorted(PRETRAINED)}")
    if not path.exists():
        raise FileNotFoundError(
            f"checkpoint {str(checkpoint)!r} is neither a shipped model {sorted(PRETRAINED)} nor an existing file"
        )
    return load(path)
