"""world_model.model.checkpoint: exact round trips, atomic writes, and a clear CheckpointError (a
ValueError) for every kind of unusable file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from wm_testutil import state_dicts_equal

import world_model as wm
from world_model.model import checkpoint
from world_model.model.checkpoint import CheckpointError


def read_raw(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    return load_file(str(path)), meta


def test_checkpoint_error_is_a_value_error() -> None:
    assert issubclass(CheckpointError, ValueError)
    assert wm.CheckpointError is CheckpointError


def test_round_trip_is_exact(pendulum_ckpt: Path, tmp_path: Path) -> None:
    model = wm.load(pendulum_ckpt)
    assert not model.training  # loaded in eval mode
    training = {"epoch": 7, "note": "hand-written", "history": [{"epoch": 7, "x": 0.5}]}
    path = checkpoint.save(tmp_path / "sub" / "copy.safetensors", model, model.run_config, training=training)
    again = wm.load(path)
    assert state_dicts_equal(again.state_dict(), model.state_dict())
    assert again.config == model.config and again.run_config == model.run_config
    assert again.training_meta == training
    assert checkpoint.read_metadata(path) == (model.run_config, training)
    obs = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(again.predict(obs, torch.ones(2, 3, 1)), model.predict(obs, torch.ones(2, 3, 1)))


def test_round_trip_restores_the_optimizer(pendulum_ckpt: Path, tmp_path: Path) -> None:
    config = wm.load(pendulum_ckpt).run_config
    model = wm.load(pendulum_ckpt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    checkpoint.load(pendulum_ckpt, optimizer=opt, model=model)
    path = checkpoint.save(tmp_path / "c.safetensors", model, config, optimizer=opt)
    model2 = wm.LagNetViP(config.model)
    opt2 = torch.optim.Adam(model2.parameters(), lr=1e-3)
    checkpoint.load(path, optimizer=opt2, model=model2)
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]
    for k in s1["state"]:
        for name, value in s1["state"][k].items():
            assert torch.equal(value, s2["state"][k][name])


def test_weights_only_checkpoint_cannot_resume(pendulum_ckpt: Path, tmp_path: Path) -> None:
    model = wm.load(pendulum_ckpt)
    path = checkpoint.save(tmp_path / "w.safetensors", model, model.run_config)
    opt = torch.optim.Adam(model.parameters())
    with pytest.raises(CheckpointError, match="no optimizer state"):
        checkpoint.load(path, optimizer=opt)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at .*nope\.safetensors"):
        wm.load(tmp_path / "nope.safetensors")
    with pytest.raises(FileNotFoundError, match=r"shipped models: \['acrobot', 'cartpole', 'pendulum'\]"):
        wm.load(tmp_path / "pendulm")  # a name, not a path: the hint lists the shipped ones
    with pytest.raises(FileNotFoundError):
        checkpoint.read_metadata(tmp_path / "nope.safetensors")


def test_truncated_file(pendulum_ckpt: Path, tmp_path: Path) -> None:
    data = pendulum_ckpt.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, 5):
        path = tmp_path / f"cut{cut}.safetensors"
        path.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match="not a readable safetensors file .corrupt or truncated"):
            wm.load(path)


def test_corrupt_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for i in range(5):
        raw = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
        raw = b"\x00" + raw[1:]  # not by chance the first byte of a pickle
        path = tmp_path / f"random{i}.safetensors"
        path.write_bytes(raw)
        with pytest.raises(CheckpointError, match="corrupt or truncated"):
            wm.load(path)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        wm.load(empty)


@pytest.mark.parametrize("zipped", [True, False], ids=["zip", "legacy-pickle"])
def test_pickle_is_refused(pendulum_ckpt: Path, tmp_path: Path, zipped: bool) -> None:
    path = tmp_path / "model.pt"
    torch.save(wm.load(pendulum_ckpt).state_dict(), path, _use_new_zipfile_serialization=zipped)
    with pytest.raises(CheckpointError, match="looks like a pickle / torch.save file; lagnet only loads safetensors"):
        wm.load(path)


@pytest.mark.parametrize("low_byte", [0x80, ord("P")])
def test_a_header_length_that_starts_like_a_pickle_still_loads(pendulum_ckpt: Path, tmp_path: Path,
                                                                low_byte: int) -> None:
    """A safetensors file begins with its header's length: one whose first byte is 0x80 (a pickle's
    first byte) or 'P' (a zip's) is still a checkpoint."""
    with safe_open(str(pendulum_ckpt), "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    path = tmp_path / "aligned.safetensors"
    for pad in range(0, 4096, 1):
        save_file(tensors, str(path), metadata={**meta, "padding": " " * pad})
        if path.read_bytes()[0] == low_byte:
            break
    else:
        pytest.fail("no padding gave the wanted first byte")
    assert state_dicts_equal(wm.load(path).state_dict(), wm.load(pendulum_ckpt).state_dict())


def test_other_system(pendulum_ckpt: Path, acrobot_ckpt: Path) -> None:
    with pytest.raises(CheckpointError, match="is a checkpoint of the pendulum, but the acrobot was asked for"):
        wm.load(pendulum_ckpt, system="acrobot")
    with pytest.raises(CheckpointError, match="is a checkpoint of the acrobot, but the pendulum was asked for"):
        wm.load(acrobot_ckpt, system="pendulum")
    assert wm.load(acrobot_ckpt, system="acrobot").config.system == "acrobot"


def test_into_a_model_of_another_config(pendulum_ckpt: Path) -> None:
    other = wm.LagNetViP(wm.preset("tiny-acrobot").model)
    with pytest.raises(CheckpointError, match="different model config"):
        wm.load(pendulum_ckpt, model=other)


def test_wrong_shapes(pendulum_ckpt: Path, tmp_path: Path) -> None:
    """A hand-written file with the lagnet header whose tensors do not fit its config."""
    tensors, meta = read_raw(pendulum_ckpt)
    resized = dict(tensors)
    resized["model.encoder.linear.weight"] = torch.zeros(4, 100)
    path = tmp_path / "resized.safetensors"
    save_file(resized, str(path), metadata=meta)
    wrong = r"wrong shapes \['encoder.linear.weight: file \(4, 100\) vs model \(4, 192\)'\]"
    with pytest.raises(CheckpointError, match=wrong):
        wm.load(path)
    missing = {k: v for k, v in tensors.items() if k != "model.decoder.linear.bias"}
    save_file(missing, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match=r"missing \['decoder.linear.bias'\]"):
        wm.load(path)
    extra = {**tensors, "model.extra.weight": torch.zeros(2)}
    save_file(extra, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match=r"unexpected \['extra.weight'\]"):
        wm.load(path)


def test_not_a_lagnet_checkpoint(pendulum_ckpt: Path, tmp_path: Path) -> None:
    tensors, meta = read_raw(pendulum_ckpt)
    path = tmp_path / "plain.safetensors"
    save_file(tensors, str(path))  # no header
    with pytest.raises(CheckpointError, match="safetensors file but not a lagnet checkpoint"):
        wm.load(path)
    save_file(tensors, str(path), metadata={**meta, "format_version": "99"})
    newest = checkpoint.FORMAT_VERSION
    with pytest.raises(CheckpointError, match=f"format version 99; this lagnet reads up to {newest}: upgrade lagnet"):
        wm.load(path)
    for bad_config in ("{not json", json.dumps({"model": {"system": "cartpole"}})):
        save_file(tensors, str(path), metadata={**meta, "config": bad_config})
        with pytest.raises(CheckpointError, match="unreadable config"):
            wm.load(path)
        with pytest.raises(CheckpointError, match="unreadable config"):
            checkpoint.read_metadata(path)


def test_save_rejects_a_mismatched_config(pendulum_ckpt: Path, tmp_path: Path) -> None:
    model = wm.load(pendulum_ckpt)
    with pytest.raises(ValueError, match="config.model does not match"):
        checkpoint.save(tmp_path / "x.safetensors", model, wm.preset("tiny-acrobot"))


def test_save_is_atomic(pendulum_ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    """A crash in the middle of writing leaves the previous file untouched and no temporary file."""
    model = wm.load(pendulum_ckpt)
    target = checkpoint.save(tmp_path / "ckpt.safetensors", model, model.run_config, training={"epoch": 1})
    before = target.read_bytes()

    def crash(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"half a file")  # partly written ...
        raise OSError("disk full")  # ... then the write fails

    monkeypatch.setattr(checkpoint, "save_file", crash)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save(target, model, model.run_config, training={"epoch": 2})
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.safetensors"]
    monkeypatch.undo()
    assert wm.load(target).training_meta == {"epoch": 1}


def test_load_pretrained() -> None:
    shipped = r"no pretrained model 'spring'; shipped: \['acrobot', 'cartpole', 'pendulum'\]"
    with pytest.raises(ValueError, match=shipped):
        wm.load_pretrained("spring")
    for name, file in checkpoint.PRETRAINED.items():
        if (checkpoint.PRETRAINED_DIR / file).is_file():
            model = wm.load_pretrained(name)
            assert model.config.system == name
        else:  # not shipped (yet): the error says how to get it
            with pytest.raises(FileNotFoundError, match="missing from the install"):
                wm.load_pretrained(name)


# --------------------------------------------------------------------------- hand-edited headers


def rewrite(src: Path, dst: Path, *, tensors: dict | None = None, **meta_changes: str) -> Path:
    """``src`` saved again with some header fields (or the tensors) replaced."""
    raw, meta = read_raw(src)
    save_file(raw if tensors is None else tensors, str(dst), metadata={**meta, **meta_changes})
    return dst


@pytest.mark.parametrize("version", ["one", "", "1.5"])
def test_non_numeric_format_version(pendulum_ckpt: Path, tmp_path: Path, version: str) -> None:
    path = rewrite(pendulum_ckpt, tmp_path / "v.safetensors", format_version=version)
    with pytest.raises(CheckpointError, match=f"non-numeric format_version '{version}'"):
        wm.load(path)
    with pytest.raises(CheckpointError, match="non-numeric format_version"):
        checkpoint.read_metadata(path)


@pytest.mark.parametrize("config", ["[1, 2]", '"pendulum"', "null", "3", '{"model": [1]}', '{"model": null}'])
def test_config_that_is_not_an_object(pendulum_ckpt: Path, tmp_path: Path, config: str) -> None:
    path = rewrite(pendulum_ckpt, tmp_path / "c.safetensors", config=config)
    for read in (wm.load, checkpoint.read_metadata):
        with pytest.raises(CheckpointError, match="unreadable config"):
            read(path)


@pytest.mark.parametrize("training", ["{oops", "[]", '"text"', "7"])
def test_bad_training_metadata(pendulum_ckpt: Path, tmp_path: Path, training: str) -> None:
    path = rewrite(pendulum_ckpt, tmp_path / "t.safetensors", training=training)
    for read in (wm.load, checkpoint.read_metadata):
        with pytest.raises(CheckpointError, match="unreadable training metadata"):
            read(path)


def test_bad_optimizer_metadata(pendulum_ckpt: Path, tmp_path: Path) -> None:
    path = rewrite(pendulum_ckpt, tmp_path / "o.safetensors", optimizer="{oops")
    model = wm.load(pendulum_ckpt)
    with pytest.raises(CheckpointError, match="unreadable optimizer state"):
        checkpoint.load(path, optimizer=torch.optim.Adam(model.parameters()), model=model)
    wm.load(path)  # the weights alone are still fine


def test_header_system_must_match_the_config(pendulum_ckpt: Path, tmp_path: Path) -> None:
    path = rewrite(pendulum_ckpt, tmp_path / "s.safetensors", system="acrobot")
    with pytest.raises(CheckpointError, match="header system 'acrobot' but a config of the pendulum"):
        wm.load(path)


def test_wrong_dtypes(pendulum_ckpt: Path, tmp_path: Path) -> None:
    tensors, _ = read_raw(pendulum_ckpt)
    for dtype, name in ((torch.float64, "F64"), (torch.int32, "I32"), (torch.float16, "F16")):
        changed = {**tensors, "model.encoder.linear.bias": tensors["model.encoder.linear.bias"].to(dtype)}
        path = rewrite(pendulum_ckpt, tmp_path / f"{name}.safetensors", tensors=changed)
        with pytest.raises(CheckpointError, match=rf"wrong dtypes \['encoder.linear.bias: file {name} vs model F32'\]"):
            wm.load(path)


def test_optimizer_state_of_the_wrong_shape(pendulum_ckpt: Path, tmp_path: Path) -> None:
    tensors, _ = read_raw(pendulum_ckpt)
    name = next(k for k in tensors if k.startswith("optim.") and k.endswith(".exp_avg"))
    bad = {**tensors, name: torch.zeros(3, 3)}
    path = rewrite(pendulum_ckpt, tmp_path / "opt.safetensors", tensors=bad)
    model = wm.load(pendulum_ckpt)
    match = rf"optimizer state that does not fit the model: \['{name}: file \(3, 3\)"
    with pytest.raises(CheckpointError, match=match):
        checkpoint.load(path, optimizer=torch.optim.Adam(model.parameters()), model=model)


def test_shapes_are_checked_before_allocating(pendulum_ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    """A header claiming the widest ``hidden`` the config allows is refused from the header alone
    (a wider one is refused by the config itself: test_wm_probe_config.py)."""
    config = json.loads(read_raw(pendulum_ckpt)[1]["config"])
    config["model"]["hidden"] = wm.model.config.MAX_HIDDEN
    path = rewrite(pendulum_ckpt, tmp_path / "huge.safetensors", config=json.dumps(config))
    real_init = checkpoint.LagNetViP.__init__

    def only_on_meta(self, *args, **kwargs):
        assert torch.empty(0).device.type == "meta", "a real model was built before the shapes were checked"
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(checkpoint.LagNetViP, "__init__", only_on_meta)
    with pytest.raises(CheckpointError, match=r"wrong shapes .*file \(16, 16\) vs model \(4096, 4096\)"):
        wm.load(path)


def test_model_builds_on_the_meta_device() -> None:
    """The header check builds the model on torch's meta device; it must stay buildable there."""
    configs = [c.model for c in wm.PRESETS.values()]
    configs += [dataclasses.replace(c, decoder="generic") for c in configs if c.coordinates == "angles"]
    for config in configs:
        assert checkpoint._model_layout(config) == checkpoint._layout(wm.LagNetViP(config).state_dict()), config


def test_stale_temporary_files_are_removed_at_the_next_save(pendulum_ckpt: Path, tmp_path: Path) -> None:
    """A save killed mid-write (no chance to clean up) leaves a temporary file; the next save removes it."""
    model = wm.load(pendulum_ckpt)
    target = tmp_path / "checkpoint.safetensors"
    stale = [tmp_path / ".checkpoint.safetensors.k1ll3d.tmp", tmp_path / ".checkpoint.safetensors.x9.tmp.safetensors"]
    for p in stale:
        p.write_bytes(b"half a file")
    other = tmp_path / ".other.safetensors.abc.tmp"  # another target's: left alone
    other.write_bytes(b"x")
    checkpoint.save(target, model, model.run_config)
    assert sorted(p.name for p in tmp_path.iterdir()) == [other.name, target.name]


def test_atomic_paths_all_or_nothing(tmp_path: Path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "sub" / "b.png"
    a.write_text("old")
    with pytest.raises(RuntimeError, match="late failure"), checkpoint.atomic_paths(a, b) as (ta, tb):
        assert ta.parent == a.parent and ta.suffix == ".json" and tb.suffix == ".png"
        ta.write_text("new")
        tb.write_bytes(b"new")
        raise RuntimeError("late failure")
    assert a.read_text() == "old" and not b.exists()
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["a.json"]
    with checkpoint.atomic_paths(a, b) as (ta, tb):
        ta.write_text("new")
        tb.write_bytes(b"new")
    assert a.read_text() == "new" and b.read_bytes() == b"new" and oct(a.stat().st_mode & 0o777) == "0o644"
