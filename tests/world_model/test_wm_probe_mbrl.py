"""Issue 13, the probe's defects of ``lagnet mbrl``: nothing in a run directory runs code when
loaded (D1), a damaged run file is a usage error naming it (D5), the top-level outputs are the
last committed iteration's after any interruption (D6), one process per run directory (D7),
and a state.json of an unknown version is refused."""

from __future__ import annotations

import base64
import csv
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from wm_testutil import REPO, subprocess_env, usage_error

from world_model import mbrl
from world_model.cli import commands as cli
from world_model.mbrl import loop, outputs

#: The tiny loop with short budgets; every run directory of this file is made with these options.
OPTIONS = ["--preset", "tiny", "--eval-episodes", "0", "--dream-steps", "64"]


def argv(out: Path, *extra: str) -> list[str]:
    return ["mbrl", "pendulum", *OPTIONS, "--out", str(out), *extra]


def rows(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((out / "mbrl.csv").read_text())))


def snapshot(out: Path) -> dict[str, bytes]:
    """Every file of a run (but the lock file, which names its holder)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
            and p.name != ".lock"}


@pytest.fixture(scope="module")
def one_iteration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run directory with one committed iteration of two."""
    out = tmp_path_factory.mktemp("probe") / "run"
    assert cli.main(argv(out, "--iterations", "1")) == 0
    return out


@pytest.fixture
def run_dir(one_iteration: Path, tmp_path: Path) -> Path:
    """A private copy of ``one_iteration`` that a test may damage."""
    out = tmp_path / "run"
    shutil.copytree(one_iteration, out)
    return out


def committed_files(out: Path) -> dict:
    return json.loads((out / "state.json").read_text())["files"]


# --------------------------------------------------------------------------- D1: no code runs


class Plant:
    """Unpickling this creates the directory ``marker``: proof that a load ran planted code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return os.mkdir, (self.marker,)


def malicious_pickle(marker: Path) -> bytes:
    return pickle.dumps(Plant(marker))


def malicious_sb3_zip(marker: Path) -> bytes:
    """An SB3 agent zip whose ``policy_class`` is a planted pickle (SB3's ``load`` cloudpickle-loads it)."""
    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>",
                             ":serialized:": base64.b64encode(malicious_pickle(marker)).decode()}}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("_stable_baselines3_version", "2.9.2")
    return buf.getvalue()


def object_npz() -> bytes:
    """An .npz whose array holds pickled objects (np.load(allow_pickle=True) would unpickle them)."""
    buf = io.BytesIO()
    np.savez(buf, observations=np.array([{"a": 1}], dtype=object))
    return buf.getvalue()


def test_old_run_directory_with_planted_pickles_runs_nothing(run_dir: Path, tmp_path: Path, capsys) -> None:
    """A run directory laid out as an older lagnet wrote it (SB3 zip, pickled replay buffer), both planted."""
    marker = tmp_path / "code-ran"
    state = json.loads((run_dir / "state.json").read_text())
    state["version"] = 1
    state["files"].update(agent="ckpt/agent-000.zip", replay_buffer="ckpt/replay-000.pkl")
    (run_dir / "ckpt/agent-000.zip").write_bytes(malicious_sb3_zip(marker))
    (run_dir / "ckpt/replay-000.pkl").write_bytes(malicious_pickle(marker))
    (run_dir / "state.json").write_text(json.dumps(state))
    capsys.readouterr()
    err = usage_error(argv(run_dir, "--resume", "--iterations", "2"), capsys)
    assert not marker.exists(), "loading the run directory ran planted code"
    assert "older lagnet" in err and "pickle" in err and "--overwrite" in err and "docs/security.md" in err
    # the API refuses it the same way
    with pytest.raises(mbrl.RunDirectoryError, match="older lagnet"):
        mbrl.run(mbrl.default_config("pendulum", "tiny", eval_episodes=0, dream_steps=64), run_dir, resume=True,
                 progress=False)
    assert not marker.exists()


@pytest.mark.parametrize("planted", ["agent", "replay_buffer", "replay_buffer_objects"])
def test_planted_files_in_a_run_directory_run_nothing(run_dir: Path, tmp_path: Path, capsys, planted: str) -> None:
    """The committed agent replaced by an SB3 zip with a planted pickle, the replay buffer by a planted pickle
    or by an .npz of pickled objects: resuming refuses the file, naming it, and runs nothing."""
    marker = tmp_path / "code-ran"
    files = committed_files(run_dir)
    target = run_dir / files["agent" if planted == "agent" else "replay_buffer"]
    target.write_bytes({"agent": malicious_sb3_zip(marker), "replay_buffer": malicious_pickle(marker),
                        "replay_buffer_objects": object_npz()}[planted])
    capsys.readouterr()
    err = usage_error(argv(run_dir, "--resume", "--iterations", "2"), capsys)
    assert not marker.exists(), "loading the run directory ran planted code"
    assert str(target) in err and "Traceback" not in err


def test_planted_top_level_agent_is_refused(run_dir: Path, tmp_path: Path) -> None:
    from world_model.mbrl.agent_checkpoint import load_agent
    from world_model.model.checkpoint import CheckpointError

    marker = tmp_path / "code-ran"
    for content in (malicious_sb3_zip(marker), malicious_pickle(marker)):
        (run_dir / "agent.safetensors").write_bytes(content)
        with pytest.raises(CheckpointError, match="never loads"):
            load_agent(run_dir / "agent.safetensors")
    assert not marker.exists()
    assert not (run_dir / "agent.zip").exists()  # no SB3 zip is written at all


# --------------------------------------------------------------------------- D5: damaged files


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize(
    "damage",
    ["delete model", "truncate model", "delete agent", "truncate agent", "delete replay_buffer",
     "truncate replay_buffer", "delete data", "truncate data", "truncate state", "state without files.model",
     "state not an object", "state naming a file outside the run"],
)
def test_damaged_run_file_is_a_usage_error_naming_it(run_dir: Path, capsys, damage: str) -> None:
    """Used to be tracebacks: UnpicklingError, FileNotFoundError on replay-000.pkl.pkl, KeyError: 'model'."""
    action, _, what = damage.partition(" ")
    files = committed_files(run_dir)
    state_path = run_dir / "state.json"
    if what in ("model", "agent", "replay_buffer", "data"):
        path = run_dir / (files[what][0] if what == "data" else files[what])
        path.unlink() if action == "delete" else truncate(path)
    else:
        path = state_path
        state = json.loads(state_path.read_text())
        if damage == "truncate state":
            truncate(state_path)
        elif damage == "state without files.model":
            del state["files"]["model"]
            state_path.write_text(json.dumps(state))
        elif damage == "state not an object":
            state_path.write_text("[]")
        else:
            state["files"]["data"][0] = "../../elsewhere.npz"
            state_path.write_text(json.dumps(state))
    capsys.readouterr()
    err = usage_error(argv(run_dir, "--resume", "--iterations", "2"), capsys)
    assert str(path) in err and "Traceback" not in err


# --------------------------------------------------------------------------- D6: killed after the commit


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs, not even except clauses for Exception."""


def test_outputs_are_the_committed_iterations_after_a_kill(run_dir: Path, capsys, monkeypatch) -> None:
    """Killed between writing state.json and copying the latest model and agent to the top level:
    the top-level files used to stay stale forever (--resume: 'already has 2 iterations')."""
    real_copy = outputs._copy

    def killed_after_commit(src: Path, dst: Path) -> None:
        if json.loads((run_dir / "state.json").read_text())["iteration"] == 2:
            raise Killed
        real_copy(src, dst)

    monkeypatch.setattr(outputs, "_copy", killed_after_commit)
    with pytest.raises(Killed):
        cli.main(argv(run_dir, "--resume", "--iterations", "2"))
    monkeypatch.undo()
    files = committed_files(run_dir)
    assert mbrl.read_state(run_dir)["iteration"] == 2
    assert (run_dir / "model.safetensors").read_bytes() != (run_dir / files["model"]).read_bytes()  # stale
    capsys.readouterr()
    err = usage_error(argv(run_dir, "--resume", "--iterations", "2"), capsys)
    assert "already has 2 iterations" in err
    assert (run_dir / "model.safetensors").read_bytes() == (run_dir / files["model"]).read_bytes()
    assert (run_dir / "agent.safetensors").read_bytes() == (run_dir / files["agent"]).read_bytes()
    assert [r["iteration"] for r in rows(run_dir)] == ["1", "2"]
    assert sorted(p.name for p in (run_dir / "ckpt").iterdir()) == sorted(
        Path(files[k]).name for k in ("model", "agent", "replay_buffer"))


def test_sync_outputs_repairs_without_running(run_dir: Path) -> None:
    files = committed_files(run_dir)
    (run_dir / "model.safetensors").unlink()
    (run_dir / "mbrl.csv").write_text("stale\n")
    (run_dir / "ckpt/model-007.safetensors").write_bytes(b"an interrupted iteration's")
    mbrl.sync_outputs(run_dir)
    assert (run_dir / "model.safetensors").read_bytes() == (run_dir / files["model"]).read_bytes()
    assert [r["iteration"] for r in rows(run_dir)] == ["1"]
    assert not (run_dir / "ckpt/model-007.safetensors").exists()


# --------------------------------------------------------------------------- D7: one process per run


def hold_lock(out: Path):
    """Hold ``out/.lock`` as a running lagnet mbrl does (another open file description: another process)."""
    import fcntl

    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.ftruncate(fd, 0)
    os.write(fd, b"4242\n")
    return fd


@pytest.mark.parametrize("extra", [["--resume", "--iterations", "2"], ["--overwrite"]])
def test_second_process_on_a_run_directory_is_refused(run_dir: Path, capsys, monkeypatch, extra) -> None:
    monkeypatch.setattr(loop, "_iteration", lambda *a, **k: pytest.fail("a second process worked in the run"))
    before = snapshot(run_dir)
    fd = hold_lock(run_dir)
    try:
        capsys.readouterr()
        err = usage_error(argv(run_dir, *extra), capsys)
        assert "in use" in err and "process 4242" in err and "another --out" in err
        # the API refuses too, even when the CLI's check was passed earlier
        config = mbrl.default_config("pendulum", "tiny", eval_episodes=0, dream_steps=64, iterations=2)
        with pytest.raises(mbrl.RunInUseError):
            mbrl.run(config, run_dir, resume="--resume" in extra, overwrite="--overwrite" in extra, progress=False)
    finally:
        os.close(fd)
    assert snapshot(run_dir) == before  # the first process's run is untouched


def test_two_processes_on_one_run_directory(run_dir: Path, capsys) -> None:
    """A real second process while the first is mid-iteration: refused; the first finishes unharmed."""
    cmd = [sys.executable, "-m", "world_model.cli", *argv(run_dir, "--resume", "--iterations", "2")]
    first = subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        deadline = time.monotonic() + 120
        # the second iteration's episode is written inside the run, while the first holds the lock
        while not (run_dir / "data/real-001-00.npz").exists() and first.poll() is None:
            assert time.monotonic() < deadline, "the first process did not start its iteration"
            time.sleep(0.02)
        capsys.readouterr()
        err = usage_error(argv(run_dir, "--resume", "--iterations", "3"), capsys)
        assert "in use" in err, "the second process was not refused while the first ran"
    finally:
        out, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stderr[-2000:]
    state = mbrl.read_state(run_dir)
    assert state["iteration"] == 2 and [r["iteration"] for r in rows(run_dir)] == ["1", "2"]
    assert (run_dir / "model.safetensors").read_bytes() == (run_dir / state["files"]["model"]).read_bytes()


# --------------------------------------------------------------------------- state versions


@pytest.mark.parametrize(("version", "expected"), [(99, "upgrade lagnet"), ("2", "unknown state version"),
                                                   (None, "unknown state version")])
def test_state_of_an_unknown_version_is_refused(run_dir: Path, capsys, monkeypatch, version, expected) -> None:
    """``version: 99`` used to be accepted."""
    monkeypatch.setattr(mbrl, "run", lambda *a, **k: pytest.fail("resumed a state of an unknown version"))
    state = json.loads((run_dir / "state.json").read_text())
    state["version"] = version
    (run_dir / "state.json").write_text(json.dumps(state))
    capsys.readouterr()
    err = usage_error(argv(run_dir, "--resume", "--iterations", "2"), capsys)
    assert expected in err and str(run_dir / "state.json") in err
