"""The ``lagnet`` command line (world_model.cli.commands): usage errors before any work, runs that are
never silently replaced or mislabelled, and outputs written whole or not at all."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from wm_testutil import REPO, subprocess_env, usage_error

import world_model as wm
from lagnet_envs import datasets
from world_model.cli import commands as cli
from world_model.training import ablate as ablate_mod
from world_model.training import evaluate as evaluate_mod
from world_model.training import trainer as train_mod
from world_model.training.evaluate import EvalConfig, evaluate

PNG, GIF = b"\x89PNG\r\n\x1a\n", (b"GIF87a", b"GIF89a")


def train_tiny(out: Path, *extra: str, epochs: int = 1) -> Path:
    argv = ["train", "--preset", "tiny-pendulum", "--out", str(out), "--epochs", str(epochs), *extra]
    assert cli.main(argv) == 0
    return out / "checkpoint.safetensors"


# --------------------------------------------------------------------------- 6. usage errors


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["generate", "pendulum", "-n", "0"], "argument --num-trajectories/-n: must be >= 1, got 0"),
        (["generate", "pendulum", "-t", "1"], "argument --horizon/-t: must be >= 2, got 1"),
        (["generate", "pendulum", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["train", "--preset", "bogus"], "--preset: unknown preset 'bogus'"),
        (["train", "--preset", "tiny-pendulum", "--set", "model.latent_dim=3"], "--set model.latent_dim=3: "),
        (["train", "--preset", "tiny-pendulum", "--set", "train.epochs=1.5"],
         "--set train.epochs=1.5: TrainConfig.epochs: expected int, got 1.5"),
        (["train", "--preset", "tiny-pendulum", "--set", "model.hidden=true"], "ModelConfig.hidden: expected int"),
        (["train", "--preset", "tiny-pendulum", "--set", "train.joint_lr=fast"], "TrainConfig.joint_lr: expected"),
        (["train", "--preset", "tiny-pendulum", "--set", "data.policy=bogus"],
         "--set data.policy=bogus: unknown data.policy 'bogus'"),
        (["train", "--preset", "tiny-pendulum", "--set", "data.num_trajectories=5"], "need at least one batch"),
        (["train", "--preset", "tiny-pendulum", "--resume"], "--resume: no checkpoint at"),
        (["train", "--preset", "tiny-pendulum", "--epochs", "0"], "argument --epochs: must be >= 1, got 0"),
        (["train", "--preset", "tiny-pendulum", "--resume", "--overwrite"], "not allowed with argument"),
        (["evaluate", "bogus"], "checkpoint: checkpoint 'bogus' is neither a shipped model"),
        (["evaluate", "pendulum", "--num-trajectories", "0"], "argument --num-trajectories: must be >= 1"),
        (["dream", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["dream", "--steps", "-1"], "argument --steps: must be >= 1, got -1"),
        (["dream", "--checkpoint", "nope"], "--checkpoint: checkpoint 'nope' is neither"),
        (["bench", "train", "--seconds", "0"], "argument --seconds: must be a finite number > 0, got 0"),
        (["bench", "train", "--seconds", "nan"], "argument --seconds: must be a finite number > 0"),
        (["bench", "warp"], "what: unknown measurement(s) ['warp']"),
        (["ablate", "pendulum", "--epochs", "0"], "argument --epochs: must be >= 1"),
        (["demo", "--num-trajectories", "0"], "argument --num-trajectories: must be >= 1"),
    ],
)
def test_invalid_values_are_usage_errors(argv, names, tmp_path, capsys, no_work) -> None:
    if argv[0] not in ("bench",) and "--out" not in argv:
        argv = [*argv, "--out", str(tmp_path / ("out.gif" if argv[0] == "dream" else "out"))]
    err = usage_error(argv, capsys)
    assert names in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-Infinity", "0", "-0.05"])
def test_non_finite_or_non_positive_dt_is_refused(value: str, tmp_path, capsys, no_work) -> None:
    """``--set model.dt=nan`` used to be accepted (and trained into NaN)."""
    err = usage_error(["train", "--preset", "tiny-pendulum", "--set", f"model.dt={value}", "--out", str(tmp_path)],
                      capsys)
    assert "model.dt" in err


def test_set_values_get_the_field_type(tmp_path: Path, capsys) -> None:
    """Ints stay ints, floats accept ints, optional floats accept null, tuples accept lists."""
    parser = cli.build_parser()
    config = cli._apply_overrides(parser, wm.preset("tiny-pendulum"), [
        "train.lr=1", "train.joint_lr=null", "train.terms=[\"ae\", \"dyn\"]", "model.integrator=rk4",
        "model.termination_head=true", "data.seed=7",
    ])
    t = config.train
    assert (t.lr, type(t.lr), t.joint_lr, t.terms) == (1.0, float, None, ("ae", "dyn"))
    assert config.model.integrator == "rk4" and config.model.termination_head is True and config.data.seed == 7


def test_generate_out_directory_is_refused(tmp_path: Path, capsys, no_work) -> None:
    """``generate --out DIR`` used to write ``DIR.npz`` beside the directory."""
    (tmp_path / "d").mkdir()
    err = usage_error(["generate", "pendulum", "-n", "2", "--out", str(tmp_path / "d")], capsys)
    assert f"--out {tmp_path / 'd'}: is a directory" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_usage_error_exit_status_in_a_process(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "world_model.cli", "generate", "pendulum", "-n", "0", "--out", str(tmp_path / "x")]
    res = subprocess.run(cmd, cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "argument --num-trajectories/-n: must be >= 1, got 0" in res.stderr
    assert "Traceback" not in res.stderr


def test_bench_throughput_refuses_zero_seconds() -> None:
    from world_model.cli.bench import run, throughput

    with pytest.raises(ValueError, match="seconds must be a finite number > 0, got 0"):
        run(["train"], seconds=0)
    with pytest.raises(ValueError, match="seconds must be"):
        throughput(lambda: 1, seconds=0.0)
    assert throughput(lambda: 1, seconds=1e-6, warmup=0) > 0  # every window measures at least one call


# --------------------------------------------------------------------------- 7. unwritable output


@pytest.mark.parametrize("command", ["train", "evaluate", "ablate", "demo", "generate", "dream"])
def test_out_that_is_a_file_fails_first(command: str, tmp_path: Path, capsys, no_work, pendulum_ckpt) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    argv = {
        "train": ["train", "--preset", "tiny-pendulum", "--out", str(blocker)],
        "evaluate": ["evaluate", str(pendulum_ckpt), "--out", str(blocker)],
        "ablate": ["ablate", "pendulum", "--preset", "tiny-pendulum", "--out", str(blocker)],
        "demo": ["demo", "--out", str(blocker)],
        "generate": ["generate", "pendulum", "--out", str(blocker / "d.npz")],
        "dream": ["dream", "--checkpoint", str(pendulum_ckpt), "--out", str(blocker / "d.gif")],
    }[command]
    err = usage_error(argv, capsys)
    assert "--out" in err and ("not a directory" in err or "is not a directory" in err)
    assert blocker.read_text() == "not a directory"


def test_out_that_cannot_be_written_fails_first(tmp_path: Path, capsys, no_work, monkeypatch) -> None:
    """A read-only ``--out`` is found by a probe file before any work (simulated: root may write anywhere)."""
    import tempfile

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    err = usage_error(["train", "--preset", "tiny-pendulum", "--out", str(tmp_path / "run")], capsys)
    assert f"--out {tmp_path / 'run'}: cannot write in {tmp_path} (Permission denied)" in err


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes to read-only directories")
def test_read_only_out_directory(tmp_path: Path, capsys, no_work) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        err = usage_error(["train", "--preset", "tiny-pendulum", "--out", str(ro / "run")], capsys)
    finally:
        ro.chmod(0o700)
    assert "cannot write in" in err


def test_nan_message_does_not_claim_a_checkpoint(tmp_path: Path, capsys) -> None:
    """Diverging in the first epoch: the message must not claim a last good checkpoint; there is none."""
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--preset", "tiny-pendulum", "--out", str(run), "--epochs", "1",
                  "--set", "train.lr=1e30"])
    msg = str(e.value)
    assert e.value.code == msg and msg.startswith("lagnet train: loss is nan")  # exit status 1, with the message
    assert "last good checkpoint is kept" not in msg
    assert f"no checkpoint was written ({run / 'checkpoint.safetensors'} does not exist)" in msg
    assert not (run / "checkpoint.safetensors").exists()


def test_nan_message_after_overwrite_names_the_previous_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    ckpt = train_tiny(run)
    before = ckpt.read_bytes()
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--preset", "tiny-pendulum", "--out", str(run), "--epochs", "1", "--overwrite",
                  "--set", "train.lr=1e30"])
    assert f"this run wrote no checkpoint; {ckpt} still holds an earlier run" in str(e.value)
    assert ckpt.read_bytes() == before


# --------------------------------------------------------------------------- 1. reruns


def test_train_rerun_refuses_to_replace_a_run(tmp_path: Path, capsys, monkeypatch) -> None:
    run = tmp_path / "run"
    ckpt = train_tiny(run, epochs=2)
    before = ckpt.read_bytes()
    capsys.readouterr()
    with monkeypatch.context() as m:
        m.setattr(datasets, "generate", lambda *a, **k: pytest.fail("data generated before the refusal"))
        err = usage_error(["train", "--preset", "tiny-pendulum", "--out", str(run), "--epochs", "2"], capsys)
        assert f"--out {run} already holds a run" in err and "--resume" in err and "--overwrite" in err
        assert ckpt.read_bytes() == before
        # resuming with another config is refused before any work too, naming the difference
        err = usage_error(["train", "--preset", "tiny-pendulum", "--out", str(run), "--resume",
                           "--set", "model.hidden=8"], capsys)
        assert "--resume: " in err and "model.hidden 16 vs 8" in err
        err = usage_error(["train", "--preset", "tiny-pendulum", "--out", str(run), "--resume", "--epochs", "1"],
                          capsys)
        assert "--epochs 1: the run in" in err and "already has 2 epochs" in err
    assert cli.main(["train", "--preset", "tiny-pendulum", "--out", str(run), "--epochs", "1", "--overwrite"]) == 0
    assert wm.model.checkpoint.read_metadata(ckpt)[1]["epoch"] == 1  # replaced, as asked


# --------------------------------------------------------------------------- 2, 4. ablate


ABLATE = ["ablate", "pendulum", "--preset", "tiny-pendulum", "--num-trajectories", "40", "--epochs", "1",
          "--eval-trajectories", "3"]


def test_ablate_reuses_only_checkpoints_of_the_requested_config(tmp_path: Path, capsys, monkeypatch) -> None:
    out = tmp_path / "abl"
    assert cli.main([*ABLATE, "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"ablation.json", "ablation.md", "ablation.png", "no_dyn"}
    capsys.readouterr()
    changed = ["--set", "model.hidden=8", "--set", "data.seed=7"]
    with monkeypatch.context() as m:
        m.setattr(ablate_mod, "make_data", lambda *a, **k: pytest.fail("data generated before the refusal"))
        err = usage_error([*ABLATE, *changed, "--out", str(out)], capsys)
    assert "trained with another config" in err and "--overwrite" in err
    recorded = json.loads((out / "ablation.json").read_text())["base"]
    assert recorded["model"]["hidden"] == 16 and recorded["data"]["seed"] == 0  # nothing mislabelled

    # an unchanged rerun reuses every checkpoint: nothing trains
    with monkeypatch.context() as m:
        m.setattr(ablate_mod, "train", lambda *a, **k: pytest.fail("retrained an up-to-date variant"))
        assert cli.main([*ABLATE, "--out", str(out)]) == 0

    assert cli.main([*ABLATE, *changed, "--overwrite", "--out", str(out)]) == 0
    for v in ablate_mod.VARIANTS:
        saved, _ = wm.model.checkpoint.read_metadata(ablate_mod._run_dir(out, v) / "checkpoint.safetensors")
        assert (saved.model.hidden, saved.data.seed) == (8, 7)
    recorded = json.loads((out / "ablation.json").read_text())["base"]
    assert recorded["model"]["hidden"] == 8 and recorded["data"]["seed"] == 7


def test_ablation_plan(tmp_path: Path) -> None:
    base = wm.preset("tiny-pendulum").replace(train={"epochs": 1})
    variants = ("lagnetvip",)
    assert ablate_mod.ablation_plan(base, tmp_path, variants=variants) == {"lagnetvip": "train"}
    train_mod.train(ablate_mod.variant_config(base, "lagnetvip"), tmp_path / "lagnetvip", progress=False)
    assert ablate_mod.ablation_plan(base, tmp_path, variants=variants) == {"lagnetvip": "reuse"}
    more = base.replace(train={"epochs": 3})
    assert ablate_mod.ablation_plan(more, tmp_path, variants=variants) == {"lagnetvip": "resume"}
    other = base.replace(model={"hidden": 8})
    with pytest.raises(ValueError, match="trained with another config or budget"):
        ablate_mod.ablation_plan(other, tmp_path, variants=variants)
    assert ablate_mod.ablation_plan(other, tmp_path, variants=variants, overwrite=True) == {"lagnetvip": "train"}
    (tmp_path / "lagnetvip" / "checkpoint.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match="is unreadable"):
        ablate_mod.ablation_plan(base, tmp_path, variants=variants)


def test_ablate_system_mismatch_is_refused(tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["ablate", "pendulum", "--preset", "tiny-acrobot", "--out", str(tmp_path)], capsys)
    assert "--preset tiny-acrobot is a preset of the acrobot, but the ablation is of the pendulum" in err
    err = usage_error(["ablate", "acrobot", "--preset", "tiny-acrobot", "--set", "model.system=pendulum",
                       "--out", str(tmp_path)], capsys)
    assert "model.system" in err


# --------------------------------------------------------------------------- 3. evaluate baselines


def test_evaluate_baseline_of_another_system_is_refused(tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["evaluate", "pendulum", "--baseline", "acrobot", "--out", str(tmp_path / "ev")], capsys)
    assert "--baseline acrobot is a model of the acrobot, but checkpoint pendulum is of the pendulum" in err
    assert not (tmp_path / "ev").exists()


def test_evaluate_baseline_must_be_a_latent_mlp(pendulum_ckpt: Path, tmp_path: Path, capsys, no_work) -> None:
    err = usage_error(["evaluate", str(pendulum_ckpt), "--baseline", str(pendulum_ckpt), "--out", str(tmp_path)],
                      capsys)
    assert "has a 'lagrangian' transition, not a latent MLP" in err


def test_evaluate_api_checks_baseline_systems(checkpoints: dict[str, Path], no_work) -> None:
    with pytest.raises(ValueError, match="baseline 'latent_mlp' is a model of the acrobot, not the pendulum"):
        evaluate(wm.load(checkpoints["pendulum"]), None, baselines={"latent_mlp": wm.load(checkpoints["acrobot"])})


# --------------------------------------------------------------------------- 5. few trajectories, atomic outputs


@pytest.mark.parametrize("n", [1, 2, 3])
def test_evaluate_any_number_of_trajectories(n: int, pendulum_ckpt: Path, tmp_path: Path, capsys) -> None:
    """The GIF used to index ``gif_trajectories`` (4) trajectories: IndexError after metrics.json was written."""
    out = tmp_path / "ev"
    assert cli.main(["evaluate", str(pendulum_ckpt), "--num-trajectories", str(n), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["error_vs_step.png", "metrics.json", "rollout.gif"]
    metrics = json.loads((out / "metrics.json").read_text())  # strict JSON: no NaN
    assert metrics["num_trajectories"] == n
    drift = metrics["energy_drift"]
    assert all(v is None for v in drift.values()) if n == 1 else all(v >= 0 for v in drift.values())
    assert (out / "rollout.gif").read_bytes()[:6] in GIF


def test_evaluate_writes_all_outputs_or_none(pendulum_ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    model, config = wm.load(pendulum_ckpt), EvalConfig(num_trajectories=2, energy_steps=2)
    evaluate(model, tmp_path, config=config)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def disk_full(path, rows, **kwargs):
        Path(path).write_bytes(b"half a gif")
        raise OSError("disk full")

    monkeypatch.setattr(evaluate_mod, "write_gif", disk_full)
    with pytest.raises(OSError, match="disk full"):
        evaluate(model, tmp_path, config=EvalConfig(num_trajectories=3, energy_steps=2))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no temporary file, nothing replaced
    fresh = tmp_path / "fresh"
    with pytest.raises(OSError, match="disk full"):
        evaluate(model, fresh, config=config)
    assert list(fresh.iterdir()) == []


def test_dream_gif_is_atomic(pendulum_ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    from world_model.cli import dream_gif as dg

    gif = tmp_path / "d.gif"
    assert cli.main(["dream", "--checkpoint", str(pendulum_ckpt), "--steps", "2", "--out", str(gif)]) == 0
    before = gif.read_bytes()
    monkeypatch.setattr(dg, "write_gif", lambda path, *a, **k: (Path(path).write_bytes(b"x"), 1 / 0))
    with pytest.raises(ZeroDivisionError):
        dg.dream_gif(str(pendulum_ckpt), gif, steps=2)
    assert gif.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["d.gif"]
    with pytest.raises(ValueError, match="steps must be >= 1, got 0"):
        dg.dream_gif(str(pendulum_ckpt), gif, steps=0)


def test_demo_with_one_trajectory(tmp_path: Path, capsys) -> None:
    if not (wm.model.checkpoint.PRETRAINED_DIR / "pendulum.safetensors").is_file():
        pytest.skip("the shipped pendulum model is not installed")
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--num-trajectories", "1"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "dream.gif", "error_vs_step.png", "metrics.json", "rollout.gif", "summary.json"]
    assert "energy drift of free rollouts (100 steps): euler n/a" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["generate", "train", "evaluate", "ablate", "plan", "inspect", "mbrl"])
def test_no_work_stops_every_command(command: str, tmp_path: Path, pendulum_ckpt: Path, no_work) -> None:
    """The shared ``no_work`` fixture catches each command's first work, so a usage-error test that
    passes with it shows that the error came before any work."""
    out, ckpt = str(tmp_path / "out"), str(pendulum_ckpt)
    argv = {
        "generate": ["generate", "pendulum", "-n", "2", "-t", "3", "--out", str(tmp_path / "d.npz")],
        "train": ["train", "--preset", "tiny-pendulum", "--out", out],
        "evaluate": ["evaluate", ckpt, "--out", out],
        "ablate": ["ablate", "pendulum", "--preset", "tiny-pendulum", "--out", out],
        "plan": ["plan", "pendulum", "--checkpoint", ckpt, "--controller", "mppi", "--episodes", "1", "--out", out],
        "inspect": ["inspect", "pendulum", "--out", out],  # the shipped model: an angle model
        "mbrl": ["mbrl", "pendulum", "--preset", "tiny", "--out", out],
    }[command]
    with pytest.raises(AssertionError, match="work started before the arguments were checked"):
        cli.main(argv)
