"""``lagnet bench``: training, evaluation and dream throughput, each beside its reference.

Figures are medians of timed windows after a warm-up; ratios compare measurements taken
in the same run, so that the machine's load affects both sides alike.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from lagnet_envs import systems
from world_model.model.config import preset
from world_model.model.lagnetvip import Batch, LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["run", "AutogradCoriolis", "throughput", "bench_system"]


def bench_system() -> str:
    """The system measured: the first declared one (the paper's pendulum), with its ``paper-SYSTEM``
    preset, shipped model and pixel env, so that the figures compare with the earlier ones."""
    return systems.names()[0]


def throughput(fn: Callable[[], int], *, seconds: float, warmup: int = 2) -> float:
    """Items per second of ``fn`` (which returns how many items it processed): median of 5 windows.

    Each window calls ``fn`` at least once, so every rate is measured (and positive).
    """
    if not seconds > 0 or seconds == float("inf"):
        raise ValueError(f"seconds must be a finite number > 0, got {seconds}")
    for _ in range(warmup):
        fn()
    rates = []
    for _ in range(5):
        n, t0 = 0, time.perf_counter()
        while True:
            n += fn()
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds / 5:
                break
        rates.append(n / elapsed)
    return float(np.median(rates))


class AutogradCoriolis(nn.Module):
    """The straightforward implementation, for reference: ``dD/dq`` and ``dV/dq`` by nested autograd.

    Shares the networks of a :class:`LagrangianDynamics`, so both compute the same function.
    """

    def __init__(self, dyn: LagrangianDynamics) -> None:
        super().__init__()
        self.dyn = dyn

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        n = self.dyn.q_dim
        q, qd = z[:, :n], z[:, n:]
        if not q.requires_grad:
            q = q.detach().requires_grad_(True)
        j = self.dyn.inertia.net(q).view(-1, n, n)
        d = j.transpose(1, 2) @ j + self.dyn.inertia.eps * torch.eye(n)
        dd = torch.stack(
            [torch.stack([torch.autograd.grad(d[:, a, b].sum(), q, create_graph=True)[0] for b in range(n)], 1)
             for a in range(n)], 1)  # (B, n, n, n) [b, i, j, k] = dD_ij/dq_k
        v = self.dyn.potential.net(q)[:, 0]
        dv = torch.autograd.grad(v.sum(), q, create_graph=True)[0]
        d_dot = torch.einsum("bkji,bi->bkj", dd, qd)
        rhs = dv + (d_dot @ qd.unsqueeze(-1)).squeeze(-1) - 0.5 * torch.einsum("bijk,bi,bj->bk", dd, qd, qd)
        if u is not None and self.dyn.forces is not None:
            rhs = rhs - self.dyn.forces(q, u)
        return torch.cat([qd, -torch.linalg.solve(d, rhs)], -1)


def _paper_batch(batch: int = 64, horizon: int = 10, seed: int = 0) -> Batch:
    from lagnet_envs import datasets
    from world_model.training.data import TensorData

    data = TensorData(datasets.generate(bench_system(), batch, horizon, policy="random", seed=seed))
    return data.batch(torch.arange(batch))


def bench_train(seconds: float) -> dict[str, float]:
    """Training trajectories/s, paper's pendulum configuration (batch 64, T = 10, fwd + bwd + Adam)."""
    config = preset(f"paper-{bench_system()}")
    torch.manual_seed(0)
    batch = _paper_batch()
    out = {}
    for name in ("forward-mode (lagnet)", "nested autograd (reference)"):
        model = LagNetViP(config.model)
        if name.startswith("nested"):
            fast = model.dynamics
            model.dynamics = AutogradCoriolis(fast)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)

        def step(model=model, opt=opt) -> int:
            losses = model.losses(batch, terms=("ae", "dyn", "lat"), gamma=0.1, reward_weight=0.1)
            opt.zero_grad()
            losses.total.backward()
            opt.step()
            return batch.obs.shape[0]

        out[name] = throughput(step, seconds=seconds)
    return out


@torch.inference_mode()
def bench_eval(seconds: float) -> dict[str, float]:
    """Evaluation trajectories/s: 20-step decoded rollouts from one observation, batch 250."""
    model = LagNetViP(preset(bench_system()).model).eval()
    obs = torch.randint(0, 255, (250, 3, 32, 32), dtype=torch.uint8)
    actions = torch.rand(250, 20, 1) * 4 - 2
    return {"predict 20 steps": throughput(lambda: model.predict(obs, actions).shape[0], seconds=seconds)}


#: The dream rows of ``lagnet bench dream``: (dream, its real reference, the issue's target ratio).
DREAM_ROWS = (
    ("batched 1024 pixel dream", "real vector env of 1024", 0.1),
    ("batched 1024 latent dream", "real vector env of 1024", 0.5),
    ("one pixel dream", "one real env", 0.1),
    ("one latent dream", "one real env", 0.2),
)


def paired_throughput(fns: dict[str, Callable[[], int]], *, seconds: float, rounds: int = 5) -> dict[str, float]:
    """Items per second of each of ``fns``: the median over ``rounds`` rounds, each round one window
    of ``seconds / rounds`` per function in turn, so that a change of the machine's load during
    the measurement affects every function alike (and their ratios as little as possible)."""
    if not seconds > 0 or seconds == float("inf"):
        raise ValueError(f"seconds must be a finite number > 0, got {seconds}")
    for fn in fns.values():
        fn()
        fn()
    rates: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            n, t0 = 0, time.perf_counter()
            while True:
                n += fn()
                elapsed = time.perf_counter() - t0
                if elapsed >= seconds / rounds:
                    break
            rates[name].append(n / elapsed)
    return {name: float(np.median(r)) for name, r in rates.items()}


def _stepper(env, actions: np.ndarray, items: int) -> Callable[[], int]:
    """One ``env.step`` per call, cycling through ``actions``; a single env resets when its episode ends."""
    state = {"i": 0}

    def step() -> int:
        i = state["i"] = (state["i"] + 1) % len(actions)
        _, _, term, trunc, _ = env.step(actions[i])
        if items == 1 and (term or trunc):
            env.reset()
        return items

    return step


def bench_dream(seconds: float) -> dict[str, float]:
    """Steps/s of ``LagDream-v0`` (the shipped pendulum; pixels and latent, one env and a vector env of
    1,024) and of the real ``LagPendulumPixel-v0`` of the same batch, under the same random actions,
    measured in interleaved windows (:func:`paired_throughput`)."""
    import gymnasium as gym

    import lagnet_envs  # noqa: F401 - registers the ids
    from world_model.model.checkpoint import load_pretrained

    system = bench_system()
    real_id = systems.get(system).tasks[0].env_ids[0]
    try:
        model = load_pretrained(system)
    except FileNotFoundError:  # before the shipped model exists: same architecture, random weights
        model = LagNetViP(preset(system).model).eval()
        model.run_config = preset(system)
    rng = np.random.default_rng(0)
    n = 1024
    one, batch = rng.uniform(-2, 2, (64, 1)).astype(np.float32), rng.uniform(-2, 2, (64, n, 1)).astype(np.float32)
    vec = {"num_envs": n, "vectorization_mode": "vector_entry_point"}
    envs = {
        "real vector env of 1024": gym.make_vec(real_id, **vec),
        "batched 1024 pixel dream": gym.make_vec("LagDream-v0", checkpoint=model, **vec),
        "batched 1024 latent dream": gym.make_vec("LagDream-v0", checkpoint=model, obs_type="latent", **vec),
        "one real env": gym.make(real_id),
        "one pixel dream": gym.make("LagDream-v0", checkpoint=model),
        "one latent dream": gym.make("LagDream-v0", checkpoint=model, obs_type="latent"),
    }
    fns = {}
    for name, env in envs.items():
        env.reset(seed=0)
        batched = "1024" in name
        fns[name] = _stepper(env, batch if batched else one, n if batched else 1)
    return paired_throughput(fns, seconds=seconds * len(fns) / 2)


def run(what: list[str], *, seconds: float = 5.0) -> dict[str, dict[str, float]]:
    from world_model.training.trainer import flush_denormal

    if not seconds > 0 or seconds == float("inf"):
        raise ValueError(f"seconds must be a finite number > 0, got {seconds}")

    with flush_denormal():  # as training runs
        return _run(what, seconds=seconds)


def _run(what: list[str], *, seconds: float) -> dict[str, dict[str, float]]:
    results = {}
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads")
    if "train" in what:
        r = results["train"] = bench_train(seconds)
        fast, ref = r["forward-mode (lagnet)"], r["nested autograd (reference)"]
        print(f"train  {bench_system()} batch 64 T=10 fwd+bwd: lagnet {fast:.0f} traj/s, nested-autograd reference "
              f"{ref:.0f} traj/s, ratio {fast / ref:.2f}x (goal >= 500 traj/s)")
    if "eval" in what:
        r = results["eval"] = bench_eval(seconds)
        print(f"eval   20-step decoded rollouts: {r['predict 20 steps']:.0f} traj/s")
    if "dream" in what:
        r = results["dream"] = bench_dream(seconds)
        for dream, real, target in DREAM_ROWS:
            ratio = r[dream] / r[real]
            print(f"dream  {dream} / {real}: {r[dream]:,.0f} / {r[real]:,.0f} steps/s = {ratio:.3f} "
                  f"(target >= {target}{'' if ratio >= target else ': not met'})")
            r[f"{dream} / {real}"] = ratio
    return results
