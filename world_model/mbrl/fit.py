"""The model stage of the loop: the world model fitted to the real episodes so far, by the one
trainer (:class:`~world_model.training.trainer.Trainer`) that ``lagnet train`` runs too.

A fresh model first trains from scratch for ``initial_model_steps`` steps over its config's phases
(auto-encoder warm-up, dynamics on frozen encodings, joint) in proportion to their epochs, each step
at the learning rate the schedule gives its place in its phase; every iteration then fine-tunes for
``model_steps`` steps, a joint phase of its own. Batches are drawn with replacement from seeds of
the iteration's ``model`` stage, so a fit is a function of the run's seed and what is on disk.

A fresh model's first dynamics steps see an encoder trained on a few hundred frames: its chart can
still jump, and a sequence whose encoded velocity is far beyond the real ones makes the untrained
dynamics overflow. The loop's trainer therefore skips a step whose loss is not finite, up to
``SKIP_NONFINITE`` of a phase's steps.

:func:`fit_checked` is what the loop runs: a fit, then :func:`~world_model.mbrl.checks.check_model`
on the run's own frames (the tail of each episode held out). A fresh model's auto-encoder phase runs
until its chart passes the chart's checks (up to ``1 + AE_EXTENSIONS`` times its planned share), so
the dynamics never train on a chart that jumps. A model that fails the check trains on
(``TRAIN_ON`` rounds of joint steps) while its chart is good, and restarts from a new
initialisation of the run's seed (``MAX_RESTARTS`` times) when its chart is bad, its fit diverged,
or training on did not help (not when only the checks a task switches on fail, which want data that
moves: :func:`_restart_mends`). A chart that fails only ``explained`` trains on in its auto-encoder
phase, and the dynamics then train on it. A model whose reward head fails its check (``reward``: the held-out real
rewards, of behaviour the head was not fitted on, are mispredicted) neither trains on nor restarts for
it: the model the loop goes on with has its reward head refitted (:func:`refit_reward_head`, up to
``REWARD_REFITS`` times; ``mbrl.csv``'s ``model_reward_refits``): the
head is a tanh network, so beyond the rewards it was fitted on it saturates, and an agent that learnt
to spin a pendulum faster than the first data did would be told by the dream that spinning pays as
little as the slowest swing. A model that still fails is used, and the outcome says why; a fit
that diverged in every attempt raises. After a planner's episodes explored where the data had no
frames, the model is fine-tuned and trained on like any other, and one that still fails its check
restarts from a new initialisation (its old chart there was an extrapolation, which training on does
not always mend).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from lagnet_envs import datasets
from world_model.mbrl import checks
from world_model.mbrl.config import MBRLConfig, MBRLConfigError, stage_seed
from world_model.model import checkpoint
from world_model.model.config import Config, preset
from world_model.model.lagnetvip import LagNetViP, build
from world_model.training.data import TensorData
from world_model.training.schedule import phase_plan
from world_model.training.trainer import (
    LOSS_NAMES,
    Trainer,
    TrainingDiverged,
    fit_reward_scale,
    flush_denormal,
    make_optimizer,
)

__all__ = ["train_model", "fit_checked", "FitOutcome", "fresh_model", "new_trainer", "run_model_config",
           "refit_reward_head", "SKIP_NONFINITE", "MAX_RESTARTS", "TRAIN_ON", "AE_EXTENSIONS", "REWARD_REFITS",
           "REWARD_STEPS"]

#: The fraction of a phase's steps whose loss may be non-finite before the fit fails.
SKIP_NONFINITE = 0.5
#: New initialisations a fit may restart from after its first (per iteration). Most restarts are cheap:
#: a chart that fails is found after the auto-encoder phase, before the dynamics train.
MAX_RESTARTS = 5
#: Rounds of further joint training a model with a good chart gets when it fails the check.
TRAIN_ON = 2
#: Further auto-encoder rounds (each the planned share of steps) until the chart passes.
AE_EXTENSIONS = 4
#: Refits of a reward head that fails its check, per attempt of a fit.
REWARD_REFITS = 2
#: Adam steps of one reward-head refit, their learning rate and minibatch (steps of the training data).
REWARD_STEPS = 600
REWARD_LR = 3e-3
REWARD_BATCH = 256


def _reward_normalisation(model: LagNetViP, i: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of task ``i``'s reward normalisation ``(std, mean)`` (scalars for a model of one task)."""
    if model.reward_std.ndim == 0:
        return model.reward_std, model.reward_mean
    return model.reward_std[i], model.reward_mean[i]


def _renormalise_reward(model: LagNetViP, mean: float, std: float, i: int = 0) -> None:
    """Set task ``i``'s reward normalisation to ``mean``, ``std`` without changing what the head predicts:
    its last layer's output for that task is rescaled to the new units."""
    last = model.reward_head[-1]
    scale, shift = _reward_normalisation(model, i)
    old_std, old_mean = float(scale), float(shift)
    with torch.no_grad():
        last.weight[i].mul_(old_std / std)
        last.bias[i].mul_(old_std).add_(old_mean - mean).div_(std)
        scale.fill_(std)
        shift.fill_(mean)


def refit_reward_head(model: LagNetViP, episodes: list[datasets.Dataset], *, seed: int,
                      steps: int = REWARD_STEPS) -> float:
    """Refit ``model``'s reward head to the real rewards of ``episodes``, on the frozen encoder's latents
    (as :func:`~world_model.mbrl.checks.encoded_rewards` reads them), for the task they hold
    (:func:`~world_model.mbrl.checks.observed_task`): its normalisation moves to these
    rewards' mean and standard deviation (the head's outputs kept), then ``steps`` Adam steps of the head
    alone on minibatches drawn with replacement from ``seed``. Every other weight, and the model's own
    optimizer, is left as it was; the outputs of a multi-task head's other tasks are held to what they
    were (their current predictions are their targets). The final mean squared error, in the
    normalised units."""
    with torch.no_grad():
        z, u, r = checks.encoded_rewards(model, episodes)
        x = torch.cat([model.latent_observation(z), u], dim=-1).detach()
    if len(r) < 2:
        return float("nan")
    i = model.task_index(checks.observed_task(model, episodes))  # the task whose rewards the episodes hold
    _renormalise_reward(model, float(r.mean()), max(float(r.std()), 1e-6), i)
    head = model.reward_head
    with torch.no_grad():
        target = head(x).detach().clone()  # (S, k): the other tasks keep their predictions
        scale, shift = _reward_normalisation(model, i)
        target[:, i] = (r - shift) / scale
    generator = torch.Generator().manual_seed(int(seed))
    params = list(head.parameters())
    # The one trainer's steps (its gradient clip, and a non-finite loss or weights raise TrainingDiverged).
    trainer = Trainer(model, torch.optim.Adam(params, lr=REWARD_LR),
                      kept=lambda: "the reward head holds its last finite step's weights; nothing was saved")
    trainer.begin(steps)
    with torch.enable_grad():
        for step in range(steps):  # (``i`` is the task's column)
            idx = torch.randint(len(x), (min(REWARD_BATCH, len(x)),), generator=generator).to(x.device)
            loss = (head(x[idx]) - target[idx]).square().mean()
            trainer.update((loss,), where=f"step {step + 1} of {steps} of the reward head's refit",
                           names=("reward",))
    trainer.check_weights("the reward head's refit")
    for p in params:
        p.grad = None
    with torch.no_grad():
        return float((head(x) - target).square().mean())


def new_trainer(model: LagNetViP, optimizer: torch.optim.Optimizer | None = None) -> Trainer:
    """The loop's trainer of ``model`` (a fresh optimizer unless one is restored)."""
    return Trainer(model, optimizer if optimizer is not None else make_optimizer(model),
                   skip_nonfinite=SKIP_NONFINITE, kept=lambda: "the last committed iteration is kept")


def fresh_model(config: MBRLConfig, *, iteration: int = 0, attempt: int = 0) -> LagNetViP:
    """The model iteration 0 starts from: the starting checkpoint, or a new model of the preset
    (initialised from the run's seed; a restart's ``attempt`` of ``iteration`` from its own stream)."""
    if config.checkpoint:
        model = checkpoint.resolve_model(config.checkpoint)
        if model.config.system != config.system:
            raise MBRLConfigError("checkpoint", f"{config.checkpoint} is a model of the {model.config.system}, "
                                  f"not of the {config.system}")
        model.training_meta = {"epoch": 0, "history": [], "mbrl_start": config.checkpoint}
        return model
    torch.manual_seed(stage_seed(config.seed, iteration, "init", attempt) if attempt else stage_seed(config.seed, 0,
                                                                                                     "init"))
    return build(run_model_config(config))


def run_model_config(config: MBRLConfig) -> Config:
    """The config of every model of a run of ``config``: its preset's (named ``mbrl-PRESET``), or its
    starting checkpoint's (whose header is read, not its weights)."""
    if config.checkpoint:
        if config.checkpoint in checkpoint.PRETRAINED:
            return checkpoint.load_pretrained(config.checkpoint).run_config
        return checkpoint.read_metadata(config.checkpoint)[0]
    run_config = preset(config.model_preset)
    return run_config.replace(name=f"mbrl-{run_config.name}")


def train_model(trainer: Trainer, data: TensorData, config: MBRLConfig, iteration: int, *,
                fresh: bool, chart: Callable[[], checks.CheckResult] | None = None,
                note: Callable[[str], None] = lambda message: None, attempt: int = 0) -> dict[str, float]:
    """The model stage of ``iteration``: the phases from scratch (a fresh model), then ``model_steps``
    of fine-tuning; the last phase's mean losses, the steps skipped in all and the auto-encoder steps
    (``ae_steps``).

    The auto-encoder phase runs at ``config.ae_lr`` (the schedule's rates scaled to it).
    ``chart()``: the chart's check (:func:`~world_model.mbrl.checks.check_chart`); given, a fresh model's
    auto-encoder phase runs again (its planned steps each time, up to ``AE_EXTENSIONS`` times) until
    the chart passes, telling ``note`` each time it does not. ``attempt`` > 0: a restart's fit, whose
    batches are drawn from streams of their own.

    Raises:
        TrainingDiverged: more than ``SKIP_NONFINITE`` of a phase's losses, or a weight, became NaN/inf.
    """
    model = trainer.model
    plan = phase_plan(model.run_config.train, config.initial_model_steps) if fresh else []
    if fresh:  # the reward head predicts normalised rewards, fitted on the first data (as training does)
        fit_reward_scale(model, data)
    plan.append(("joint", config.model_steps))
    batch = config.batch_size or model.run_config.train.batch_size
    seed = stage_seed(config.seed, iteration, "model", attempt)
    if plan[0][0] != "ae":
        return {**trainer.fit_plan(data, plan, batch_size=batch, seed=seed), "ae_steps": 0}
    # phase i of the plan is seeded seed + i, as fit_plan seeds it; the extensions have streams of their own
    (_, ae), rest = plan[0], plan[1:]
    scale = config.ae_lr / model.run_config.train.lr if config.ae_lr else 1.0

    def autoencoder(phase_seed: int) -> int:
        with flush_denormal():
            return int(trainer.fit_steps(data, "ae", steps=ae, batch_size=batch, seed=phase_seed,
                                         lr_scale=scale)["skipped"])

    skipped = autoencoder(seed)
    steps = ae
    result = chart() if chart is not None else checks.CheckResult({}, (), ())
    for extension in range(1, AE_EXTENSIONS + 1):
        if result.passed:
            break
        note(f"after {steps} auto-encoder steps {result.reason()}; training the auto-encoder on")
        skipped += autoencoder(stage_seed(config.seed, iteration, "model", 1000 * (attempt + 1) + extension))
        steps += ae
        result, before = chart(), result
        if not result.passed and not _improved(result, before):
            break
    if not result.chart_ok:  # the dynamics never train on a chart that jumps
        note(f"after {steps} auto-encoder steps {result.reason()}, and training on no longer helps")
        return {**dict.fromkeys(LOSS_NAMES, float("nan")), "skipped": skipped, "ae_steps": steps}
    losses = trainer.fit_plan(data, rest, batch_size=batch, seed=seed + 1)
    return {**losses, "skipped": skipped + int(losses["skipped"]), "ae_steps": steps}


def _improved(after: checks.CheckResult, before: checks.CheckResult) -> bool:
    """Whether more auto-encoder steps moved the chart toward passing (a wider covered circle, fewer jumps)."""
    a, b = after.figures, before.figures
    drawn = "unexplained" in a and a["unexplained"] < 0.8 * b["unexplained"]
    return a["coverage"] > b["coverage"] + 0.02 or a["spikes"] < 0.8 * b["spikes"] or drawn


@dataclass
class FitOutcome:
    """What :func:`fit_checked` leaves: the model to use (a restart's is a new object, with its own trainer),
    the last training's losses, its check, and how it got there."""

    model: LagNetViP
    trainer: Trainer
    losses: dict[str, float]
    check: checks.CheckResult
    restarts: int
    train_on: int
    ae_steps: int
    sequences: int  # the training sequences (the held-out tails excluded)
    reward_refits: int = 0  # the reward head's refits (its check failed)

    def row(self) -> dict[str, float | int | str]:
        """The columns of ``mbrl.csv`` this fit adds."""
        return {**self.check.row(), "model_restarts": self.restarts, "model_train_on": self.train_on,
                "model_ae_steps": self.ae_steps, "model_reward_refits": self.reward_refits}


def _usable(result: checks.CheckResult) -> bool:
    """Whether nothing but the reward head failed: its refits are its remedy (neither training on nor a new
    initialisation fits a head better than refitting it), and a head still off is reported and used."""
    return not set(result.failed) - {"reward"}


def _restart_mends(result: checks.CheckResult) -> bool:
    """Whether a new initialisation may mend what failed: a chart, a fit that diverged, the potential's scale.
    The checks a task switches on (:data:`~world_model.mbrl.checks.OPTIONAL_CHECKS`: a chart that has not yet
    drawn the frames' motion, dynamics that predict no better than none near a held goal) fail for want of
    data that moves, which the same data from another initialisation does not bring: such a model is trained
    on, then used (a planner acts with it in every second episode:
    :data:`~world_model.mbrl.collection.PLANNER_CHECKS`)."""
    return bool(set(result.failed) - {"reward", *checks.OPTIONAL_CHECKS})


def _diverged(error: TrainingDiverged) -> checks.CheckResult:
    return checks.CheckResult({}, ("diverged",), ("diverged",), detail=str(error))


def fit_checked(trainer: Trainer, episodes: list[datasets.Dataset], config: MBRLConfig, iteration: int, *,
                fresh: bool, note: Callable[[str], None] = lambda message: None,
                thresholds: checks.Thresholds | None = None, explored: bool = False) -> FitOutcome:
    """Fit the model of ``trainer`` to ``episodes`` (all the run's real episodes) and check it; train on or
    restart a bounded number of times while it fails (see the module docstring). ``note(message)`` hears
    each decision.
    ``thresholds`` default to :func:`~world_model.mbrl.checks.task_thresholds` of the run's task.
    ``explored``: the newest episodes explored where the data had no frames (a planner's
    :func:`~world_model.mbrl.collection.explorer`). The model's chart there was an extrapolation: it is
    fine-tuned and trained on first (a model that then passes is kept); if it still fails, a fresh model
    of the run's seed is fitted to all the data (counted in ``model_restarts``; a run from a checkpoint
    only fine-tunes).

    Raises:
        TrainingDiverged: every attempt's fit diverged (no usable model; the last committed iteration is kept).
    """
    from world_model.mbrl.collection import to_sequences

    thresholds = checks.task_thresholds(config.task_class) if thresholds is None else thresholds
    heads, tails = checks.split_episodes(episodes)
    # real episodes show their own task's rewards alone: a model of several tasks leaves the others' unknown
    data = TensorData(to_sequences(heads, config.sequence_length, config.stride), tasks=trainer.model.tasks,
                      observed=config.task)
    batch = config.batch_size or trainer.model.run_config.train.batch_size
    steps = max(config.model_steps, config.initial_model_steps // 4)
    can_restart = not config.checkpoint
    train_on = ae_steps = 0
    losses: dict[str, float] = {}
    if explored and can_restart and not fresh:
        note("the newest episodes explored where the data had no frames; fine-tuning the model on them, "
             "and fitting a new initialisation to all the data if it then fails its check")
    for attempt in range(MAX_RESTARTS + 1):
        if attempt:  # on the device the loop placed the first model on
            device = next(trainer.model.parameters()).device
            model = fresh_model(config, iteration=iteration, attempt=attempt).to(device)
            trainer, fresh = new_trainer(model), True
        model = trainer.model
        charts: list[checks.CheckResult] = []

        def chart(m: LagNetViP = model, seen: list[checks.CheckResult] = charts) -> checks.CheckResult:
            seen.append(checks.check_chart(m, heads, thresholds=thresholds))
            return seen[-1]

        try:
            losses = train_model(trainer, data, config, iteration, fresh=fresh, chart=chart, note=note,
                                 attempt=attempt)
            ae_steps = int(losses.pop("ae_steps"))
            if charts and not charts[-1].chart_ok:  # stopped before the dynamics: restart
                result = charts[-1]
            else:
                result = checks.check_model(model, heads, tails, thresholds=thresholds)
            for r in range(1, TRAIN_ON + 1):
                if _usable(result) or not result.chart_ok:  # a bad chart is not trained on: it restarts
                    break
                note(f"the model failed its check ({result.reason()}); training on {steps} steps ({r} of {TRAIN_ON})")
                more = trainer.fit_steps(data, "joint", steps=steps, batch_size=batch,
                                         seed=stage_seed(config.seed, iteration, "model", 100 * (attempt + 1) + r))
                losses = {**more, "skipped": losses["skipped"] + more["skipped"]}
                train_on += 1
                result = checks.check_model(model, heads, tails, thresholds=thresholds)
        except TrainingDiverged as e:
            result = _diverged(e)
        if _usable(result) or not (can_restart and attempt < MAX_RESTARTS) or not _restart_mends(result):
            break
        note(f"the model failed its check ({result.reason()}); restarting from a new initialisation "
             f"({attempt + 1} of {MAX_RESTARTS})")
    reward_refits = 0
    for r in range(REWARD_REFITS):  # the model to use: its reward head refitted while that alone fails
        if "reward" not in result.failed:
            break
        note(f"the model failed its check ({result.reason()}); refitting its reward head to the real rewards "
             f"({r + 1} of {REWARD_REFITS})")
        refit_reward_head(model, heads, seed=stage_seed(config.seed, iteration, "model", 10_000 + r))
        reward_refits += 1
        result = checks.check_model(model, heads, tails, thresholds=thresholds)
    if result.failed == ("diverged",):
        raise TrainingDiverged(f"the model's fit diverged in each of its {attempt + 1} attempts; the last: "
                               f"{result.detail}")
    if not result.passed:
        note(f"the model still fails its check after {attempt} restarts and {train_on} rounds of training on "
             f"({result.reason()}); the loop goes on with it, and more data may fix it")
    return FitOutcome(model, trainer, losses, result, attempt, train_on, ae_steps, len(data), reward_refits)
