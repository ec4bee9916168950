"""The run directory of ``lagnet mbrl`` as untrusted input: nothing outside ``--out`` is ever
written, truncated or deleted (links included), ``--overwrite`` replaces only an mbrl run, and a
tampered run file (state, agent, replay buffer, model, episodes) is refused before any work,
naming the file. Planner runs are labelled as such; an interrupt is one line and exit 130."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from wm_testutil import REPO, interruptible, subprocess_env, usage_error

from world_model import mbrl
from world_model.cli import commands as cli
from world_model.mbrl import loop, outputs
from world_model.model import checkpoint

#: The tiny loop with short budgets; every run directory of this file is made with these options.
OPTIONS = ["--preset", "tiny", "--eval-episodes", "0", "--dream-steps", "64"]
RESUME = ["--resume", "--iterations", "2"]


def argv(out: Path, *extra: str) -> list[str]:
    return ["mbrl", "pendulum", *OPTIONS, "--out", str(out), *extra]


def config(**overrides):
    return mbrl.default_config("pendulum", "tiny", eval_episodes=0, dream_steps=64, **overrides)


@pytest.fixture(scope="module")
def one_iteration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run directory with one committed iteration (of a SAC agent, with a replay buffer)."""
    out = tmp_path_factory.mktemp("rundir") / "run"
    assert cli.main(argv(out, "--iterations", "1")) == 0
    return out


@pytest.fixture
def run_dir(one_iteration: Path, tmp_path: Path) -> Path:
    """A private copy of ``one_iteration`` that a test may damage."""
    out = tmp_path / "run"
    shutil.copytree(one_iteration, out, symlinks=True)
    return out


@pytest.fixture
def no_iteration(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if an iteration's work starts."""
    monkeypatch.setattr(loop, "_iteration", lambda *a, **k: pytest.fail("an iteration started"))


def state_of(out: Path) -> dict:
    return json.loads((out / "state.json").read_text())


def write_state(out: Path, state: dict) -> None:
    (out / "state.json").write_text(json.dumps(state))


def tree(root: Path) -> dict[str, tuple]:
    """Every entry under ``root`` (links not followed): its kind, bytes, size and modification time."""
    found = {}
    for p in sorted(root.rglob("*")):
        st = os.lstat(p)
        content = p.read_bytes() if p.is_file() and not p.is_symlink() else os.readlink(p) if p.is_symlink() else b""
        found[str(p.relative_to(root))] = (p.is_symlink(), p.is_dir(), content, st.st_size, st.st_mtime_ns)
    return found


def outside(tmp_path: Path) -> Path:
    """A directory beside the run holding a user's files, one of each kind a run writes."""
    victim = tmp_path / "user"
    (victim / "folder").mkdir(parents=True)
    for name in ("file", "folder/real-009-00.npz", "folder/model-009.safetensors"):
        (victim / name).write_bytes(b"precious " + name.encode())
    return victim


def rewrite_agent(path: Path, **changes) -> None:
    """Change fields of an agent file's JSON header (nested: ``kwargs={...}`` merges into the kwargs)."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    header = json.loads(meta["agent"])
    for key, value in changes.items():
        header[key] = {**header[key], **value} if isinstance(value, dict) and isinstance(header.get(key), dict) \
            else value
    save_file(load_file(str(path)), str(path), metadata={**meta, "agent": json.dumps(header)})


# --------------------------------------------------------------------------- 1: the lock file


@pytest.mark.parametrize("dangling", [False, True])
def test_a_linked_lock_file_is_never_opened(run_dir: Path, tmp_path: Path, capsys, no_iteration,
                                            dangling: bool) -> None:
    """A ``.lock`` that is a symbolic link used to be opened with O_CREAT and truncated, following the
    link: the target outside the run then held the PID; a dangling link created its target."""
    victim = outside(tmp_path)
    target = victim / ("missing" if dangling else "file")
    (run_dir / ".lock").unlink(missing_ok=True)
    (run_dir / ".lock").symlink_to(target)
    before = tree(victim)
    for extra in (RESUME, ["--overwrite"]):
        err = usage_error(argv(run_dir, *extra), capsys)
        assert ".lock is a symbolic link" in err and "Traceback" not in err
    for call in (lambda: mbrl.sync_outputs(run_dir), lambda: mbrl.check_not_in_use(run_dir),
                 lambda: mbrl.run(config(iterations=2), run_dir, resume=True, progress=False)):
        with pytest.raises(mbrl.RunDirectoryError, match="symbolic link"):
            call()
    assert tree(victim) == before  # the file outside is untouched, and no file was created there
    assert not (victim / "missing").exists()


# --------------------------------------------------------------------------- 2: --overwrite


def user_project(tmp_path: Path) -> tuple[Path, dict]:
    """A project root as ``lagnet generate`` leaves it: data/ holding a user's dataset, and a ckpt/ folder."""
    root = tmp_path / "project"
    (root / "data").mkdir(parents=True)
    (root / "ckpt").mkdir()
    (root / "data/pendulum-zero-0.npz").write_bytes(b"a user's dataset")
    (root / "ckpt/mine.safetensors").write_bytes(b"a user's model")
    (root / "README.md").write_text("a user's project")
    return root, tree(root)


@pytest.mark.parametrize("extra", [["--overwrite"], []])
def test_a_directory_that_holds_no_run_is_refused(tmp_path: Path, capsys, no_iteration, extra) -> None:
    """``--overwrite`` used to delete data/ and ckpt/ of any directory (exit 0); a run without it wrote
    its files among the user's."""
    root, before = user_project(tmp_path)
    err = usage_error(argv(root, *extra), capsys)
    assert "not an mbrl run's" in err and "data/pendulum-zero-0.npz" in err
    with pytest.raises(mbrl.RunDirectoryError, match="not an mbrl run's"):
        mbrl.run(config(), root, overwrite=bool(extra), progress=False)
    assert tree(root) == before


def test_overwrite_refuses_a_state_of_another_kind(tmp_path: Path, capsys, no_iteration) -> None:
    root = tmp_path / "other"
    (root / "data").mkdir(parents=True)
    (root / "data/real-000-00.npz").write_bytes(b"not the run's")
    (root / "state.json").write_text('{"format": "something else"}')
    before = tree(root)
    assert "not the state of an mbrl run" in usage_error(argv(root, "--overwrite"), capsys)
    assert tree(root) == before


def test_overwrite_deletes_only_the_runs_files_and_the_state_last(run_dir: Path, monkeypatch, capsys) -> None:
    """An interrupted overwrite leaves a state that can be overwritten again (it used to delete
    state.json first: the run could then neither be resumed nor recognised)."""
    class Killed(BaseException):
        pass

    deleted = []
    real_unlink = Path.unlink

    def unlink(self, *args, **kwargs):
        if len(deleted) == 3:
            raise Killed
        deleted.append(self.name)
        real_unlink(self, *args, **kwargs)

    monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(Killed):
        mbrl.run(config(iterations=1), run_dir, overwrite=True, progress=False)
    monkeypatch.undo()
    assert "state.json" not in deleted and (run_dir / "state.json").is_file()
    assert cli.main(argv(run_dir, "--overwrite", "--iterations", "1")) == 0
    assert [r["iteration"] for r in state_of(run_dir)["history"]] == [1]


# --------------------------------------------------------------------------- 3, 4: a linked data/


def link_data(run_dir: Path, tmp_path: Path) -> Path:
    """Move the run's data/ outside and link it back; an unnamed episode-like file of the user's beside them."""
    ext = tmp_path / "elsewhere"
    shutil.move(run_dir / "data", ext)
    (run_dir / "data").symlink_to(ext, target_is_directory=True)
    (ext / "real-009-00.npz").write_bytes(b"a user's file named like an episode")
    return ext


def test_resume_never_deletes_through_a_linked_data_folder(run_dir: Path, tmp_path: Path, capsys,
                                                           no_iteration) -> None:
    """The cleanup of data/real-*.npz files the state does not name used to follow the link."""
    ext = link_data(run_dir, tmp_path)
    before = tree(ext)
    err = usage_error(argv(run_dir, *RESUME), capsys)
    assert f"{run_dir / 'data'} is a symbolic link" in err
    with pytest.raises(mbrl.RunDirectoryError, match="symbolic link"):
        mbrl.sync_outputs(run_dir)
    assert tree(ext) == before


def test_overwrite_with_a_linked_data_folder_keeps_the_run(run_dir: Path, tmp_path: Path, capsys,
                                                           no_iteration) -> None:
    """It used to raise a raw OSError (rmtree on a link) after state.json was already deleted."""
    ext = link_data(run_dir, tmp_path)
    before, state = tree(ext), (run_dir / "state.json").read_bytes()
    err = usage_error(argv(run_dir, "--overwrite"), capsys)
    assert "symbolic link" in err and "Traceback" not in err
    assert tree(ext) == before and (run_dir / "state.json").read_bytes() == state
    (run_dir / "data").unlink()
    shutil.move(ext, run_dir / "data")
    (run_dir / "data/real-009-00.npz").unlink()
    assert mbrl.read_state(run_dir)["iteration"] == 1  # still resumable


# --------------------------------------------------------------------------- the guarantee


#: Every path a run writes, and the kind of outside entry linked there.
LINKED = ["state.json", ".lock", "mbrl.csv", "timings.csv", "mbrl.png", "model.safetensors", "agent.safetensors",
          "data", "ckpt", "data/real-000-00.npz", "ckpt/model-000.safetensors", "ckpt/agent-000.safetensors",
          "ckpt/replay-000.npz"]


@pytest.mark.parametrize("extra", [RESUME, ["--overwrite"], ["--iterations", "1"]], ids=["resume", "overwrite",
                                                                                          "again"])
@pytest.mark.parametrize("name", LINKED)
def test_no_file_outside_out_is_touched(run_dir: Path, tmp_path: Path, capsys, name: str, extra) -> None:
    """Any of the run's names replaced by a link to a user's file or folder outside the run: whatever
    the command, nothing outside ``--out`` is written, truncated, created or deleted."""
    victim = outside(tmp_path)
    path = run_dir / name
    folder = name in ("data", "ckpt")
    if folder:
        shutil.copytree(path, victim / "folder", dirs_exist_ok=True)
        (victim / "folder" / "real-009-00.npz").write_bytes(b"precious, unnamed")
        shutil.rmtree(path)
    elif path.exists():
        shutil.copyfile(path, victim / "file")  # the same bytes: only a write could tell them apart
        path.unlink()
    path.symlink_to(victim / ("folder" if folder else "file"), target_is_directory=folder)
    before = tree(victim)
    try:
        cli.main(argv(run_dir, *extra))
    except SystemExit as e:
        assert e.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert tree(victim) == before
    if "--overwrite" in extra or "--resume" in extra:
        assert "symbolic link" in err


# --------------------------------------------------------------------------- 6, 8: the agent file


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"kwargs": {"gradient_steps": 1e9}}, "other arguments than this run's"),
        ({"kwargs": {"learning_rate": "os.system"}}, "other arguments than this run's"),
        ({"kwargs": {"gamma": "x"}}, "other arguments than this run's"),
        ({"kwargs": {"batch_size": "big"}}, "other arguments than this run's"),
        ({"kwargs": {"tau": -5}}, "other arguments than this run's"),
        ({"action_space": {"type": "Discrete", "n": 3, "start": 0}}, "Box action space"),
        ({"counters": {"num_timesteps": 1e300}}, "counts 1e+300 steps"),
        ({"counters": {"num_timesteps": 32}}, "counts 32 steps"),
    ],
    ids=["gradient_steps", "learning_rate", "gamma", "batch_size", "tau", "discrete", "huge-count", "other-count"],
)
def test_tampered_agent_header_is_refused_before_any_work(run_dir: Path, capsys, no_iteration, change,
                                                          match) -> None:
    """``gradient_steps 1e9`` used to hang the resume, wrong types gave raw tracebacks after an iteration's
    work, ``tau -5`` made the agent NaN, and ``num_timesteps 1e300`` silently skipped all training."""
    path = run_dir / state_of(run_dir)["files"]["agent"]
    rewrite_agent(path, **change)
    t0 = time.perf_counter()
    err = usage_error(argv(run_dir, *RESUME), capsys)
    assert str(path) in err and match in err and "Traceback" not in err
    assert time.perf_counter() - t0 < 60


def test_replay_position_must_follow_from_the_steps(run_dir: Path, capsys, no_iteration) -> None:
    path = run_dir / state_of(run_dir)["files"]["replay_buffer"]
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["pos"] = np.int64(3)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    err = usage_error(argv(run_dir, *RESUME), capsys)
    assert str(path) in err and "position 3" in err


# --------------------------------------------------------------------------- 7: the replay buffer


def npz_with(path: Path, extra: str, nbytes: int) -> None:
    """Add a member ``extra``, an .npy of ``nbytes`` zero bytes (deflated: a few kB on disk), to the .npz."""
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as z, z.open(extra, "w", force_zip64=True) as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|u1", "fortran_order": False, "shape": (nbytes,)})
        chunk = bytes(2**20)
        for _ in range(nbytes // len(chunk)):
            f.write(chunk)


def test_replay_buffer_members_are_size_checked_before_decompressing(run_dir: Path, capsys, no_iteration) -> None:
    """A deflated member of 128 MiB used to be decompressed whole (3 GiB took resume to 3.5 GB of RSS)."""
    import tracemalloc

    path = run_dir / state_of(run_dir)["files"]["replay_buffer"]
    npz_with(path, "junk.npy", 128 * 2**20)
    assert path.stat().st_size < 2 * 2**20
    tracemalloc.start()
    err = usage_error(argv(run_dir, *RESUME), capsys)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(path) in err and "junk.npy" in err
    assert peak < 64 * 2**20  # nothing of the member was decompressed


def test_replay_buffer_member_larger_than_its_array_is_refused(run_dir: Path, tmp_path: Path) -> None:
    from world_model.mbrl.agent_checkpoint import load_replay_buffer
    from world_model.model.checkpoint import CheckpointError

    model, agent, _ = mbrl.load_run(run_dir)
    path = run_dir / state_of(run_dir)["files"]["replay_buffer"]
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["rewards"] = np.zeros((arrays["rewards"].shape[0] * 4, *arrays["rewards"].shape[1:]), np.float32)
    bad = tmp_path / "replay.npz"
    with open(bad, "wb") as f:
        np.savez_compressed(f, **arrays)
    with pytest.raises(CheckpointError, match="member rewards.npy holds .* bytes"):
        load_replay_buffer(bad, agent.replay_buffer)


# --------------------------------------------------------------------------- 9: the model file


def test_a_model_of_another_preset_is_refused_before_collection(run_dir: Path, capsys, no_iteration) -> None:
    """It used to crash with a raw SB3 shape error during the collection."""
    import world_model as wm
    from world_model.model import build
    from world_model.training.trainer import make_optimizer

    other = wm.preset("tiny-pendulum-angles")
    model = build(other)
    path = run_dir / state_of(run_dir)["files"]["model"]
    checkpoint.save(path, model, other, optimizer=make_optimizer(model), training={"epoch": 0, "history": []})
    err = usage_error(argv(run_dir, *RESUME), capsys)
    assert str(path) in err and "tiny-pendulum-angles" in err and "mbrl-tiny-pendulum" in err
    assert "Traceback" not in err


# --------------------------------------------------------------------------- 10, 11, version: state.json


def test_deeply_nested_state_is_a_clear_error(run_dir: Path, capsys, no_iteration) -> None:
    """It used to raise a raw RecursionError."""
    depth = 200_000
    (run_dir / "state.json").write_text('{"format": "lagnet-mbrl", "version": 2, "config": ' + "[" * depth
                                        + "]" * depth + "}")
    err = usage_error(argv(run_dir, *RESUME), capsys)
    assert "nested too deeply" in err and str(run_dir / "state.json") in err
    with pytest.raises(mbrl.RunDirectoryError, match="nested too deeply"):
        mbrl.read_state(run_dir)


@pytest.fixture(scope="module")
def two_iterations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A planner run of two committed iterations (episodes of two iterations; no agent)."""
    out = tmp_path_factory.mktemp("rundir") / "planner"
    assert cli.main(argv(out, "--actor", "planner", "--controller", "energy", "--iterations", "2")) == 0
    return out


@pytest.mark.parametrize("tamper", ["empty", "duplicated", "one dropped", "reordered", "a user's file"])
def test_tampered_episode_list_is_refused(two_iterations: Path, tmp_path: Path, capsys, no_iteration,
                                          tamper: str) -> None:
    """An empty or duplicated files.data used to be accepted: real_steps fell from 600 to 200, and the
    episodes it no longer listed were deleted."""
    out = tmp_path / "run"
    shutil.copytree(two_iterations, out)
    state = state_of(out)
    data = state["files"]["data"]
    state["files"]["data"] = {"empty": [], "duplicated": [data[0]] * len(data), "one dropped": data[:-1],
                              "reordered": data[::-1], "a user's file": [*data[:-1], "data/mine.npz"]}[tamper]
    if tamper == "a user's file":
        shutil.copyfile(out / data[-1], out / "data/mine.npz")
    write_state(out, state)
    before = tree(out / "data")
    err = usage_error(["mbrl", "pendulum", *OPTIONS, "--actor", "planner", "--controller", "energy", "--out",
                       str(out), "--resume", "--iterations", "3"], capsys)
    assert str(out / "state.json") in err and "Traceback" not in err
    assert tree(out / "data") == before  # no episode deleted


def test_episodes_that_do_not_hold_the_counted_steps_are_refused(two_iterations: Path, tmp_path: Path,
                                                                 capsys) -> None:
    out = tmp_path / "run"
    shutil.copytree(two_iterations, out)
    data = state_of(out)["files"]["data"]
    from lagnet_envs import datasets

    cut = datasets.load(out / data[1])
    datasets.Dataset(cut.frames[:, :52], cut.actions[:, :49], cut.rewards[:, :49], cut.terminated[:, :49],
                     cut.states[:, :50], meta=cut.meta).save(out / data[1])
    with pytest.raises(mbrl.RunDirectoryError, match="hold 249 real steps; the state counts 400"):
        mbrl.load_run(out)


@pytest.mark.parametrize(("version", "expected"), [(True, "unknown state version True"),
                                                   (False, "unknown state version False"),
                                                   (2.0, "unknown state version 2.0")])
def test_state_version_must_be_an_integer(run_dir: Path, capsys, version, expected) -> None:
    """``"version": true`` used to be read as state version 1 (True == 1)."""
    state = state_of(run_dir)
    state["version"] = version
    write_state(run_dir, state)
    assert expected in usage_error(argv(run_dir, *RESUME), capsys)


# --------------------------------------------------------------------------- 15, 16: planner runs


@pytest.fixture
def no_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mbrl, "run", lambda *a, **k: pytest.fail("work started before the arguments were checked"))


@pytest.mark.parametrize(("system", "controller"), [("pendulum", "cem-energy"), ("pendulum", "shooting"),
                                                    ("acrobot", "mppi")])
def test_a_planner_that_does_not_fit_the_action_space_is_a_usage_error(tmp_path: Path, capsys, no_run, system,
                                                                        controller) -> None:
    """It used to fail with a raw ValueError after collecting and training, leaving ckpt/ and data/."""
    out = tmp_path / "run"
    err = usage_error(["mbrl", system, "--preset", "tiny", "--actor", "planner", "--controller", controller,
                       "--out", str(out)], capsys)
    assert "--controller" in err and controller in err and "does not fit" in err and "None" not in err
    assert not out.exists()
    with pytest.raises(mbrl.MBRLConfigError, match="does not fit"):
        loop.run(mbrl.default_config(system, "tiny", actor="planner", controller=controller), out, progress=False)
    assert not out.exists()


def test_planner_runs_are_labelled_as_planner_runs(two_iterations: Path, tmp_path: Path, capsys,
                                                   monkeypatch) -> None:
    """The curve's title used to say "(SAC, seed 0)" and the printed result named an agent.safetensors
    that does not exist."""
    titles = []
    real_plot = outputs.plot_curve
    monkeypatch.setattr(outputs, "plot_curve", lambda *a, title, **k: (titles.append(title), real_plot(*a, title=title,
                                                                                                      **k)))
    out = tmp_path / "planner"
    capsys.readouterr()
    assert cli.main(argv(out, "--actor", "planner", "--controller", "energy", "--iterations", "1")) == 0
    printed = capsys.readouterr().out
    result = json.loads(printed[: printed.rindex("}") + 1])
    assert result["agent"] is None and "agent.safetensors" not in printed
    assert titles and all("planner energy" in t and "SAC" not in t for t in titles)
    rows = state_of(two_iterations)["history"]
    assert [r["collect_policy"] for r in rows] == ["random", "planner"] and {r["dream_steps"] for r in rows} == {0}


# --------------------------------------------------------------------------- SIGINT


def test_an_interrupt_is_one_line_and_exit_130(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "world_model.cli", *argv(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=interruptible)
    try:
        deadline = time.monotonic() + 120
        while not (out / "data/real-000-00.npz").exists() and proc.poll() is None:  # in the loop's work
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("lagnet mbrl: interrupted") and "--resume" in last
    assert len([line for line in err.splitlines() if "lagnet mbrl" in line and "interrupted" in line]) == 1
