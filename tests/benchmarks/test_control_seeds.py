"""benchmarks/control_seeds.py summarize: a table only from files whose folder, system, method and
seed agree, one line per rejected file, and a README rewritten only between both of its markers."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("control_seeds", REPO / "benchmarks" / "control_seeds.py")
cs = importlib.util.module_from_spec(_spec)
sys.modules["control_seeds"] = cs
_spec.loader.exec_module(cs)

README = f"""# project

intro

{cs.README_START}
| old table |
{cs.README_END}

## after the table

more text
"""


@pytest.fixture(autouse=True)
def few_replications(monkeypatch) -> None:
    """Fewer bootstrap replications than the benchmark's: the tests check what is computed, not its precision."""
    monkeypatch.setattr(cs, "REPS", 300)
    monkeypatch.setattr(cs, "PROFILE_REPS", 100)
    monkeypatch.setattr(cs, "CURVE_REPS", 100)


def result(system: str, method: str, seed: int, returns: list[float], **extra) -> dict:
    """A result file's content as ``run`` writes it."""
    return {"returns": returns, "curve": [[0, sum(returns) / len(returns)]] if returns else [],
            "system": system, "method": method, "seed": seed, "episodes": len(returns),
            "episode_seeds": cs.episode_seeds(seed, len(returns)), "wall_seconds": 1.0, "threads": 1, **extra}


def write(root: Path, rel: str, content) -> Path:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """Two good energy seeds and one good mppi seed of the pendulum."""
    root = tmp_path / "results"
    for seed in (0, 1):
        write(root, f"pendulum/energy/seed-{seed}.json", result("pendulum", "energy", seed, [-100.0 - seed, -110.0]))
    write(root, "pendulum/mppi/seed-0.json", result("pendulum", "mppi", 0, [-150.0, -160.0]))
    return root


def summarize(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = cs.main(["summarize", *argv])
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def rows(root: Path) -> dict[str, dict]:
    import csv

    with (root / "summary.csv").open() as f:
        return {r["method"]: r for r in csv.DictReader(f)}


# --------------------------------------------------------------------------- the README's markers


@pytest.mark.parametrize("end", ["<!-- /control-summary  -->", "<!-- /control-sumary -->", ""],
                         ids=["extra-space", "misspelled", "missing"])
def test_a_readme_without_its_end_marker_is_left_unchanged(root: Path, tmp_path: Path, capsys, end: str) -> None:
    readme = write(tmp_path, "README.md", README.replace(cs.README_END, end))
    before = readme.read_bytes()
    code, _, err = summarize(["--root", str(root), "--readme", str(readme)], capsys)
    assert code == 2 and "--readme" in err and "unchanged" in err
    assert readme.read_bytes() == before
    assert not (root / "summary.md").exists()  # refused before any work


def test_a_readme_without_markers_or_with_two_is_refused(root: Path, tmp_path: Path, capsys) -> None:
    for text in ("# no markers\n", README + README):
        readme = write(tmp_path, "README.md", text)
        code, _, err = summarize(["--root", str(root), "--readme", str(readme)], capsys)
        assert code == 2 and "exactly once" in err
        assert readme.read_text() == text


def test_the_table_replaces_only_what_lies_between_the_markers(root: Path, tmp_path: Path, capsys) -> None:
    readme = write(tmp_path, "README.md", README)
    inode = readme.stat().st_ino
    code, _, err = summarize(["--root", str(root), "--readme", str(readme)], capsys)
    assert code == 0, err
    text = readme.read_text()
    head, _, rest = text.partition(cs.README_START)
    table, _, tail = rest.partition(cs.README_END)
    assert head == README.partition(cs.README_START)[0]
    assert tail == README.partition(cs.README_END)[2] and text.endswith("more text\n")
    assert "| old table |" not in table and "| pendulum | energy | 2 x 2 |" in table
    assert readme.stat().st_ino != inode  # written to a temporary file, then renamed over the README
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".README")]


# --------------------------------------------------------------------------- which files count


def test_only_files_whose_folder_system_method_and_seed_agree_count(root: Path, capsys) -> None:
    mppi = json.loads((root / "pendulum/mppi/seed-0.json").read_text())
    write(root, "pendulum/energy/seed-2.json", {**mppi, "seed": 2})  # an mppi result copied into energy/
    write(root, "acrobot/energy/seed-3.json", result("pendulum", "energy", 3, [-1.0]))  # wrong system folder
    energy0 = (root / "pendulum/energy/seed-0.json").read_text()
    write(root, "pendulum/energy/seed-9.json", energy0)  # seed 0 renamed seed 9
    write(root, "pendulum/energy/seed-01.json", energy0)  # seed 0 again, under another name for it
    relabelled = {**json.loads(energy0), "seed": 5}  # relabelled, but its episodes are seed 0's
    write(root, "pendulum/energy/seed-5.json", relabelled)
    code, out, err = summarize(["--root", str(root)], capsys)
    assert code == 1
    assert rows(root)["energy"]["seeds"] == "2" and "| pendulum | energy | 2 x 2 |" in out
    lines = err.strip().splitlines()
    rejected = {line.split(":")[0].removeprefix("rejected ") for line in lines if line.startswith("rejected ")}
    assert rejected == {str(root / p) for p in ("pendulum/energy/seed-2.json", "acrobot/energy/seed-3.json",
                                                "pendulum/energy/seed-9.json", "pendulum/energy/seed-01.json",
                                                "pendulum/energy/seed-5.json")}
    assert "method is 'mppi', but it sits in the folder of method 'energy'" in err
    assert "seed is 0, but the file is named seed-9.json" in err
    assert "belongs to another seed" in err


#: Bad result files by what is wrong: (the seed in the file name, the content).
BAD_FILES = {
    "nan": (2, result("pendulum", "energy", 2, [-100.0, math.nan])),
    "minus-inf": (3, result("pendulum", "energy", 3, [-math.inf, -100.0])),
    "empty": (4, result("pendulum", "energy", 4, [])),
    "strings": (5, {**result("pendulum", "energy", 5, [-1.0]), "returns": ["-100", "-90"]}),
    "missing-key": (6, {k: v for k, v in result("pendulum", "energy", 6, [-1.0]).items() if k != "returns"}),
    "a-list": (7, [1, 2, 3]),
    "short-curve": (8, {**result("pendulum", "energy", 8, [-1.0]), "curve": [[0]]}),
    "truncated": (9, json.dumps(result("pendulum", "energy", 9, [-1.0]))[:40]),
    "bool-seed": (10, {**result("pendulum", "energy", 1, [-1.0]), "seed": True}),
    "nan-timing": (11, result("pendulum", "energy", 11, [-1.0], ms_per_action=math.nan)),
}


def test_every_bad_file_gets_one_line_and_no_traceback(root: Path, capsys) -> None:
    paths = {name: write(root, f"pendulum/energy/seed-{seed}.json", content)
             for name, (seed, content) in BAD_FILES.items()}
    code, out, err = summarize(["--root", str(root)], capsys)
    assert code == 1 and "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("rejected ")]
    assert len(lines) == len(BAD_FILES)
    for name, path in paths.items():
        assert sum(line.startswith(f"rejected {path}: ") for line in lines) == 1, name
    assert rows(root)["energy"]["seeds"] == "2"  # the good ones, and nothing else
    table = (root / "summary.md").read_text()
    assert "nan" not in table.lower() and "inf" not in table.lower()


def test_every_seed_failed(tmp_path: Path, capsys) -> None:
    root = tmp_path / "results"
    for seed in (0, 1):
        write(root, f"pendulum/mbrl-sac/seed-{seed}.json", result("pendulum", "mbrl-sac", seed, [], failed="diverged"))
    code, out, err = summarize(["--root", str(root)], capsys)
    assert code == 0 and "Traceback" not in err
    assert "| pendulum | mbrl-sac | 0 (2 failed) | every seed failed |" in out
    assert rows(root)["mbrl-sac"]["failed_seeds"] == "2"


def test_a_missing_root_is_a_usage_error(tmp_path: Path, capsys) -> None:
    code, _, err = summarize(["--root", str(tmp_path / "nope")], capsys)
    assert code == 2 and "--root" in err and "no such directory" in err


def test_no_usable_file_writes_nothing(tmp_path: Path, capsys) -> None:
    root = tmp_path / "results"
    write(root, "pendulum/energy/seed-0.json", "{")
    code, _, err = summarize(["--root", str(root)], capsys)
    assert code == 1 and "no usable result files" in err and "rejected" in err
    assert not (root / "summary.csv").exists()


def test_the_shipped_results_are_all_accepted() -> None:
    results, rejected = cs.load_results(REPO / "results" / "control")
    assert not rejected and results


def test_the_cartpole_runs_on_the_true_physics_and_on_a_given_model(tmp_path: Path, capsys) -> None:
    """A cartpole benchmark writes a result ``summarize`` counts; ``--checkpoint`` runs the controllers
    on that model, and is refused for the methods that run no given model."""
    import torch

    import world_model as wm
    from world_model.model import checkpoint

    cs.main(["run", "cartpole-balance", "--methods", "lqr-analytic", "--seeds", "0", "--episodes", "2",
             "--root", str(tmp_path)])
    r = cs.read_result(cs.result_path(tmp_path, "cartpole-balance", "lqr-analytic", 0))
    assert r["returns"] == [500.0, 500.0] and r["model"] == "analytic" and r["task"] == "balance"
    torch.manual_seed(0)
    model = wm.LagNetViP(wm.ModelConfig(system="cartpole", latent_dim=4, dt=0.02, coordinates="angles",
                                        integrator="rk4", hidden=8, head_hidden=8, termination_head=True))
    path = checkpoint.save(tmp_path / "tiny.safetensors", model, model.run_config, training=model.training_meta)
    cs.main(["run", "cartpole-balance", "--methods", "lqr", "--seeds", "1", "--episodes", "1", "--root",
             str(tmp_path), "--checkpoint", str(path)])
    r = cs.read_result(cs.result_path(tmp_path, "cartpole-balance", "lqr", 1))
    assert r["checkpoint"] == str(path) and len(r["returns"]) == 1
    with pytest.raises(SystemExit):
        cs.main(["run", "cartpole-balance", "--methods", "cem-analytic", "--root", str(tmp_path), "--checkpoint",
                 str(path)])
    assert "do not run a given model" in capsys.readouterr().err


# --------------------------------------------------------------------------- statistics through rliable


def test_the_aggregates_are_rliables_and_resample_seeds_then_episodes() -> None:
    """The mean of seed means and the IQM of all episodes, with intervals from rliable's stratified bootstrap
    over seeds (tasks) and episodes (runs): a seed far from the others widens the interval of the mean far
    more than the same spread of episodes within seeds does."""
    from scipy import stats

    rng = np.random.default_rng(0)
    per_seed = [rng.normal(-140.0, 20.0, 20) for _ in range(5)]
    agg = cs.aggregates(per_seed, reps=2000)
    assert agg["mean"] == pytest.approx(np.mean([x.mean() for x in per_seed]))
    assert agg["iqm"] == pytest.approx(stats.trim_mean(np.concatenate(per_seed), 0.25))
    assert agg["ci95_low"] < agg["mean"] < agg["ci95_high"] and agg["iqm_ci95_low"] < agg["iqm"] < agg["iqm_ci95_high"]
    assert cs.aggregates(per_seed, reps=2000) == agg  # seeded
    apart = [x + 60.0 * (i - 2) for i, x in enumerate(per_seed)]  # seeds 120 apart at the ends
    wide = cs.aggregates(apart, reps=2000)
    assert wide["mean"] == pytest.approx(agg["mean"])
    assert wide["ci95_high"] - wide["ci95_low"] > 4 * (agg["ci95_high"] - agg["ci95_low"])


def test_the_vectorised_statistics_equal_rliables() -> None:
    from rliable import library, metrics

    rng = np.random.default_rng(1)
    x = rng.integers(-5, 5, (20, 4)).astype(float)  # ties on purpose
    y = rng.integers(-6, 4, (17, 4)).astype(float)
    assert cs.improvement_probability(x, y) == pytest.approx(metrics.probability_of_improvement(x, y), abs=1e-12)
    assert cs.improvement_probability(x, x) == pytest.approx(0.5)
    taus = np.linspace(-6, 5, 23)
    np.testing.assert_allclose(cs.score_distribution(x, taus), library.score_distributions(x, taus))


def test_probability_of_improvement_pairs_the_seeds_both_ran() -> None:
    better = [{"seed": s, "failed": "", "returns": list(np.arange(20.0) + 100)} for s in range(3)]
    worse = [{"seed": s, "failed": "", "returns": list(np.arange(20.0))} for s in range(1, 5)]
    p, lo, hi = cs.probability_of_improvement(better, worse, reps=500)
    assert p == lo == hi == 1.0
    assert cs.probability_of_improvement(better, [{**worse[-1]}], reps=500) is None  # seed 4 only: none shared


def test_summarize_writes_profiles_and_improvement_over_the_reference(root: Path, capsys) -> None:
    for seed in (0, 1):
        write(root, f"pendulum/dp-true/seed-{seed}.json", result("pendulum", "dp-true", seed, [-90.0, -95.0]))
    code, out, err = summarize(["--root", str(root)], capsys)
    assert code == 0, err
    r = rows(root)
    assert r["energy"]["poi_vs"] == "dp-true" and float(r["energy"]["poi"]) == 0.0
    assert r["dp-true"]["poi"] == ""  # the reference itself
    assert "0.00 [0.00, 0.00] over dp-true" in out
    assert (root / "profiles-pendulum.png").stat().st_size > 0


def test_summarize_without_rliable_names_the_extra(root: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable raises ImportError
    code, _, err = summarize(["--root", str(root)], capsys)
    assert code == 2 and "pip install -e '.[bench]'" in err and "rliable" in err
    assert not (root / "summary.csv").exists()


# --------------------------------------------------------------------------- cells in parallel


def _cells(root: Path) -> dict[str, dict]:
    """Every result file under ``root`` by its relative path, without its timings."""
    out = {}
    for path in sorted(root.glob("*/*/seed-*.json")):
        r = json.loads(path.read_text())
        out[str(path.relative_to(root))] = {k: v for k, v in r.items() if k not in cs.TIMING_KEYS}
    return out


def test_jobs_give_the_same_files_as_a_serial_run_and_resume_per_cell(tmp_path: Path, capsys, monkeypatch) -> None:
    """``--jobs 2`` runs each (method, seed) cell in its own process; its files hold the same numbers as a
    serial run's (everything but the timings), and a second run finds every cell done. Running needs no rliable."""
    monkeypatch.setitem(sys.modules, "rliable", None)
    argv = ["run", "cartpole-swingup", "--methods", "energy-analytic", "--seeds", "0-2", "--episodes", "1"]
    assert cs.main([*argv, "--root", str(tmp_path / "serial")]) == 0
    assert cs.main([*argv, "--root", str(tmp_path / "jobs"), "--jobs", "2"]) == 0
    serial, jobs = _cells(tmp_path / "serial"), _cells(tmp_path / "jobs")
    assert sorted(jobs) == [f"cartpole-swingup/energy-analytic/seed-{s}.json" for s in range(3)]
    assert jobs == serial
    returns = [serial[p]["returns"][0] for p in sorted(serial)]
    assert len(set(returns)) == 3  # three seeds, three different episodes
    for path in sorted((tmp_path / "jobs").glob("*/*/seed-*.json")):  # the same text, timings aside
        text = path.read_text()
        other = (tmp_path / "serial" / path.relative_to(tmp_path / "jobs")).read_text()
        strip = lambda t: "\n".join(line for line in t.splitlines()  # noqa: E731
                                    if not any(f'"{k}"' in line for k in cs.TIMING_KEYS))
        assert strip(text) == strip(other)
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "jobs").rglob("seed-*.json")}
    assert cs.main([*argv, "--root", str(tmp_path / "jobs"), "--jobs", "2"]) == 0
    assert capsys.readouterr().out.count("done already") == 3
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert not [p for p in (tmp_path / "jobs").rglob("*") if p.is_file() and not p.name.startswith("seed-")]


@pytest.mark.parametrize(("extra", "match"), [
    (["--jobs", "0"], "--jobs"),
    (["--seeds", "3-1"], "--seeds"),
    (["--methods", "nope"], "unknown methods"),
    (["--jobs", "2", "--ray-address", "auto"], "choose one"),
])
def test_run_usage_errors_exit_2_before_any_work(tmp_path: Path, capsys, extra: list[str], match: str) -> None:
    argv = ["run", "cartpole-swingup", "--methods", "energy-analytic", "--root", str(tmp_path), *extra]
    if "--methods" in extra:
        argv = ["run", "cartpole-swingup", "--root", str(tmp_path), *extra]
    with pytest.raises(SystemExit) as e:
        cs.main(argv)
    assert e.value.code == 2 and match in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_ray_address_without_ray_names_the_extra(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(SystemExit) as e:
        cs.main(["run", "cartpole-swingup", "--methods", "energy-analytic", "--root", str(tmp_path),
                 "--ray-address", "auto"])
    assert e.value.code == 2 and "pip install -e '.[ray]'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_the_latent_mlp_baseline_is_the_recipe_with_an_mlp_transition() -> None:
    """The baseline loops' model: the shipped angle recipe with ``transition="mlp"`` and nothing else changed,
    which the model-based loop accepts."""
    from world_model import mbrl
    from world_model.model.config import preset

    for system in ("pendulum", "acrobot"):
        name = cs.baseline_preset(system)
        base, mlp = preset(cs.BASELINE_PRESETS[system]), preset(name)
        assert mlp.model.transition == "mlp" and base.model.transition == "lagrangian"
        assert mlp.replace(model={"transition": "lagrangian"}).replace(name=base.name) == base
        assert cs.baseline_preset(system) == name  # registered once
        assert mbrl.default_config(system, model_preset=name).model_preset == name


@pytest.mark.slow
def test_a_ray_cluster_gives_the_same_files_as_a_serial_run(tmp_path: Path, capsys) -> None:
    """``--ray-address local``: a Ray cluster on this machine runs the cells from the shipped working directory;
    the driver writes the same numbers as a serial run (about a minute: Ray starts its processes)."""
    pytest.importorskip("ray")
    argv = ["run", "cartpole-swingup", "--methods", "energy-analytic", "--seeds", "0-1", "--episodes", "1"]
    assert cs.main([*argv, "--root", str(tmp_path / "serial")]) == 0
    assert cs.main([*argv, "--root", str(tmp_path / "ray"), "--ray-address", "local"]) == 0
    assert _cells(tmp_path / "ray") == _cells(tmp_path / "serial") and len(_cells(tmp_path / "ray")) == 2


def test_ppo_from_pixels_runs_on_the_cartpole(tmp_path: Path) -> None:
    """The ``ppo-pixel`` rows' method, on a budget of one PPO rollout: a curve of held-out returns and the
    benchmark's episodes of the balance's pixel env."""
    r = cs.pixel_ppo_method("cartpole", task="balance", steps=256)("cartpole-balance", 0, 2)
    assert r["algo"] == "PPO" and r["env"] == "LagCartPolePixel-v0" and r["task"] == "balance"
    assert len(r["returns"]) == 2 and all(1 <= x <= 500 for x in r["returns"])
    assert [p[0] for p in r["curve"]] == [51, 102, 153, 204, 255]


def test_ppo_in_batched_dreams_runs_on_the_cartpole(monkeypatch) -> None:
    """``dream_agent_method`` with ``num_envs``: the agent learns in one batched ``DreamVecEnv`` of that many
    dreams (one PPO rollout of 4 x 16 steps here) and plays the balance's pixel env through the encoder."""
    from world_model.dream.sb3 import DreamVecEnv

    made = []
    agent = cs._agent
    monkeypatch.setattr(cs, "_agent", lambda algo, env, seed, **kw: made.append(env) or agent(algo, env, seed, **kw))
    method = cs.dream_agent_method("PPO", 64, system="cartpole", task="balance", num_envs=4,
                                   **{**cs.PPO_CARTPOLE, "n_steps": 16, "batch_size": 32, "n_epochs": 1})
    r = method("cartpole-balance", 0, 2)
    assert isinstance(made[0], DreamVecEnv) and made[0].num_envs == 4
    assert made[0].get_attr("core")[0].obs_type == "latent" and made[0].get_attr("task")[0].name == "balance"
    assert r["algo"] == "PPO" and r["dream_envs"] == 4 and r["dream_steps"] == 64 and r["task"] == "balance"
    assert len(r["returns"]) == 2 and all(1 <= x <= 500 for x in r["returns"]) and r["train_cpu_seconds"] > 0
