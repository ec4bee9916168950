"""Configuration: frozen dataclasses, presets by name, stored in every checkpoint."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from lagnet_envs import systems

__all__ = [
    "ModelConfig", "DataConfig", "TrainConfig", "Config", "ConfigError", "preset",
    "TERMS", "TRANSITIONS", "COORDINATES", "VELOCITIES", "DECODERS", "OVERLAPS", "JOINTS", "FRAMES", "MAX_HIDDEN",
    "MAX_LATENT_DIM", "MAX_ACTION_DIM",
]

#: Loss terms of LagNetViP; an ablation drops one (``-dyn``, ``-lat``, ``-ae``).
TERMS = ("ae", "dyn", "lat")
#: ``lagrangian``: LagNetViP; ``mlp``: the unstructured latent-transition baseline.
TRANSITIONS = ("lagrangian", "mlp")
#: ``euclidean``: the paper's latent, q in R^n; ``angles``: per-frame joint coordinates, one per
#: degree of freedom: an angle for a revolute joint, a position for a prismatic one
#: (:mod:`world_model.model.joints`).
COORDINATES = ("euclidean", "angles")
#: How an angle model gets ``q_dot``: ``kinematic`` (backward difference of the encoded angles of
#: consecutive frames), ``fitted`` (that difference refined so that the learned dynamics, run
#: backwards, pass through the three frames' angles) or ``encoder`` (a free output of the encoder,
#: as the paper's latent).
VELOCITIES = ("kinematic", "fitted", "encoder")
#: The per-frame decoder of an angle model: ``coordinate`` (learned link images placed by the
#: angles) or ``generic`` (a network of (cos q, sin q)).
DECODERS = ("coordinate", "generic")
#: How the coordinate decoder combines its bodies where they overlap: ``sum`` (added up, the
#: first models), ``max`` (the brighter of the bodies at the drawing's resolution, before its
#: box filter; the static background added) or ``max-coverage`` (each body filtered to its own
#: anti-aliased coverage first, then the brightest of the bodies and the static background: the
#: renderer's rule, which the static rail under the cartpole's cart needs).
OVERLAPS = ("sum", "max", "max-coverage")
#: Which entries of the learned input matrix ``B(q)`` may be nonzero: ``any`` (the paper's: every
#: joint may be driven) or ``declared`` (those the system's own input matrix drives; the others are
#: held at zero, so that an under-actuated system such as the cartpole, whose force pushes only the
#: cart, moves its pole through the mass matrix's coupling and not a learned direct force).
ACTUATIONS = ("any", "declared")
#: Which coordinates the learned ``D(q)``, ``V(q)`` and ``B(q)`` ignore: ``none`` (they read every
#: one, the paper's) or ``declared`` (the system's cyclic coordinates, on which none of its own terms
#: depends, such as the cartpole's place on its level rail: the learned Lagrangian cannot then
#: invent a slope, or a mass that changes along the rail).
CYCLIC = ("none", "declared")
#: Number of joints of each system (a live view of the declarations, :mod:`lagnet_envs.systems`).
JOINTS = systems.view(lambda s: s.q_dim)
#: Most Gauss-Newton iterations of ``ModelConfig.refine``.
MAX_REFINE = 20
#: Frames per observation: the environments stack the 3 most recent (the only supported value).
FRAMES = 3
#: Widest MLP (``hidden``, ``head_hidden``): its 4096 x 4096 layers and their Adam state take
#: well under 1 GiB per network, so any valid config builds on an ordinary machine.
MAX_HIDDEN = 4096
#: Largest ``latent_dim`` and ``action_dim``: far above any system here, small enough that the
#: ``q_dim x q_dim`` inertia and ``q_dim x action_dim`` input networks stay small.
MAX_LATENT_DIM = 64
MAX_ACTION_DIM = 64


class ConfigError(ValueError):
    """A bad config value (of a wrong type too, so that one class is caught); ``field`` names it as
    ``section.name`` (``"model.hidden"``), and so does the message."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _check_int(name: str, value: Any, low: int, high: int | None = None) -> None:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or not (
        low <= value and (high is None or value <= high)
    ):
        bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ConfigError(name, f"{name} must be an integer {bounds}, got {value!r}")


def _check_real(name: str, value: Any, *, low: float, high: float = math.inf, low_open: bool = True,
                unit: str = "") -> None:
    """``value`` is a finite number above ``low`` (or at it, unless ``low_open``) and at most ``high``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (value > low if low_open else value >= low) or value > high:
        cond = f"{'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if high < math.inf else "")
        raise ConfigError(name, f"need a finite {name} {cond}{unit}, got {value!r}")


def _check_choice(name: str, value: Any, allowed, *, what: str | None = None) -> None:
    if not isinstance(value, str) or value not in allowed:
        where = f" for {name}" if what else ""
        raise ConfigError(name, f"unknown {what or name} {value!r}{where}; expected one of {allowed}")


@dataclass(frozen=True)
class ModelConfig:
    """The architecture.

    Attributes:
        system: a declared system (``lagnet_envs.systems.names()``): fixes the frames the model reads,
            its joints and its tasks (one reward and termination output per task).
        latent_dim: size of ``z = (q, q_dot)``; ``q_dim = latent_dim // 2``.
        action_dim: size of ``u`` (0: no forces network).
        dt: latent integration step, the environment's control period (s).
        integrator: ``euler`` (the paper's), ``semi_implicit`` or ``rk4``.
        transition: ``lagrangian`` (LagNetViP) or ``mlp`` (baseline).
        hidden: width of the J, V, B (and baseline transition) MLPs.
        head_hidden: width of the reward / termination heads.
        termination_head: learn ``P(terminated | z')`` (the acrobot's episodes end).
        image_size, frames: the observation ``(frames, image_size, image_size)``.
        coordinates: ``euclidean`` (the paper's) or ``angles`` (``latent_dim = 2 * joints``).
        velocity: angle models only: ``kinematic``, ``fitted`` or ``encoder`` (see ``VELOCITIES``).
        decoder: angle models only: ``coordinate`` or ``generic`` (see ``DECODERS``).
        overlap: the coordinate decoder's overlapping bodies (see ``OVERLAPS``).
        inertia_floor: ``lambda`` of the learned ``D = J^T J + lambda I`` (None: the paper's
            ``q_dim``). The learned Lagrangian is the true one times a free scale ``a``, and
            ``lambda`` bounds ``a`` times the true ``D``'s smallest eigenvalue from below: a
            system whose ``D`` is small in one direction (the cartpole's pole, 0.033 kg m^2)
            needs a small ``lambda`` to keep ``a``, and the networks' outputs, near 1.
        actuation: which entries of the learned ``B(q)`` may be nonzero (see ``ACTUATIONS``).
        cyclic: which coordinates the learned ``D``, ``V`` and ``B`` ignore (see ``CYCLIC``).
        refine: joint models: Gauss-Newton iterations that refine each frame's encoded
            configuration on the decoder wherever no gradient is recorded (inference, the dynamics
            phase's cached encodings, evaluation; :meth:`world_model.model.codec.JointCodec.refine_configurations`);
            0: the encoder's value.
    """

    system: str = "pendulum"
    latent_dim: int = 4
    action_dim: int = 1
    dt: float = 0.05
    integrator: str = "euler"
    transition: str = "lagrangian"
    hidden: int = 200
    head_hidden: int = 64
    termination_head: bool = False
    image_size: int = 32
    frames: int = 3
    coordinates: str = "euclidean"
    velocity: str = "kinematic"
    decoder: str = "coordinate"
    overlap: str = "sum"
    inertia_floor: float | None = None
    actuation: str = "any"
    cyclic: str = "none"
    refine: int = 0

    def __post_init__(self) -> None:
        """Types and ranges, before anything is built from the config (a checkpoint's header
        may carry any value: ``hidden = 10**12`` must not reach an allocation)."""
        from world_model.model.integrators import INTEGRATORS

        _check_choice("model.system", self.system, tuple(sorted(systems.names())), what="system")
        if isinstance(self.latent_dim, bool) or not isinstance(self.latent_dim, numbers.Integral) or not (
            2 <= self.latent_dim <= MAX_LATENT_DIM and self.latent_dim % 2 == 0
        ):
            raise ConfigError("model.latent_dim", f"model.latent_dim must be even and >= 2 (z = (q, q_dot)) and "
                                                  f"<= {MAX_LATENT_DIM}, got {self.latent_dim!r}")
        _check_int("model.action_dim", self.action_dim, 0, MAX_ACTION_DIM)
        _check_real("model.dt", self.dt, low=0.0, unit=" (s, the control period)")
        _check_choice("model.integrator", self.integrator, tuple(sorted(INTEGRATORS)), what="integrator")
        _check_choice("model.transition", self.transition, TRANSITIONS, what="transition")
        if self.inertia_floor is not None:
            _check_real("model.inertia_floor", self.inertia_floor, low=0.0)
        _check_int("model.refine", self.refine, 0, MAX_REFINE)
        if self.refine and self.coordinates != "angles":
            raise ConfigError("model.refine", "model.refine refines per-frame joint coordinates: it needs "
                                              f"coordinates='angles', got {self.coordinates!r}")
        _check_int("model.hidden", self.hidden, 1, MAX_HIDDEN)
        _check_int("model.head_hidden", self.head_hidden, 1, MAX_HIDDEN)
        if not isinstance(self.termination_head, bool):
            raise ConfigError("model.termination_head", f"model.termination_head must be true or false, got "
                                                        f"{self.termination_head!r}")
        if self.image_size != 32 or isinstance(self.image_size, bool):
            raise ConfigError("model.image_size", f"the paper's auto-encoder reads 32x32 frames, got "
                                                  f"model.image_size={self.image_size!r}")
        if self.frames != FRAMES or isinstance(self.frames, bool) or not isinstance(self.frames, numbers.Integral):
            raise ConfigError("model.frames", f"model.frames must be {FRAMES} (an observation stacks the "
                                              f"{FRAMES} most recent frames), got {self.frames!r}")
        for name, allowed in (("coordinates", COORDINATES), ("velocity", VELOCITIES), ("decoder", DECODERS),
                              ("overlap", OVERLAPS), ("actuation", ACTUATIONS), ("cyclic", CYCLIC)):
            _check_choice(f"model.{name}", getattr(self, name), allowed, what=name)
        if self.cyclic == "declared" and self.coordinates != "angles":
            raise ConfigError("model.cyclic", "model.cyclic='declared' leaves out the system's own coordinates: it "
                                              f"needs coordinates='angles', got {self.coordinates!r}")
        if self.coordinates == "angles" and self.latent_dim != 2 * JOINTS[self.system]:
            raise ConfigError("model.latent_dim",
                f"an angle model of the {self.system} has latent_dim 2 * {JOINTS[self.system]} joints = "
                f"{2 * JOINTS[self.system]}, got {self.latent_dim}"
            )

    @property
    def q_dim(self) -> int:
        return self.latent_dim // 2


@dataclass(frozen=True)
class DataConfig:
    """The training data, generated by :func:`lagnet_envs.datasets.generate`.

    Its sizes are bounded here only from below: how much fits in memory is the machine's
    business (``lagnet train`` and ``lagnet generate`` check that before generating).
    """

    num_trajectories: int = 10_000
    horizon: int = 10
    policy: str = "zero"
    init: str = "wide"
    seed: int = 0
    test_fraction: float = 0.2
    task: str | None = None  # the system's task whose actions and rewards the data has (None: its first)

    def __post_init__(self) -> None:
        from lagnet_envs.datasets import INITS, POLICIES

        _check_int("data.num_trajectories", self.num_trajectories, 1)
        _check_int("data.horizon", self.horizon, 2)
        _check_choice("data.policy", self.policy, POLICIES)
        _check_choice("data.init", self.init, INITS)
        _check_int("data.seed", self.seed, 0)
        _check_real("data.test_fraction", self.test_fraction, low=0.0, high=1.0)
        if self.test_fraction == 1:
            raise ConfigError("data.test_fraction", f"data.test_fraction must be in (0, 1), got {self.test_fraction}")
        if self.task is not None and not isinstance(self.task, str):
            raise ConfigError("data.task", f"data.task must be a task name or null, got {self.task!r}")

    def split_sizes(self) -> tuple[int, int]:
        """The numbers of training and test trajectories (as ``Dataset.split`` cuts them)."""
        n_train = int(round(self.num_trajectories * (1 - self.test_fraction)))
        return n_train, self.num_trajectories - n_train


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation.

    Attributes:
        terms: loss terms kept (all three for LagNetViP; an ablation drops one).
        warmup_epochs: epochs of ``L_ae`` alone (on single observations, ten times the
            steps of a trajectory epoch) before the full loss (the angle presets use it; the
            README's "Deviations" says why the euclidean ones do not).
        dynamics_warmup_epochs: epochs after that with the encoder's output detached, so
            that the dynamics catch up with a fixed latent (an angle model's dynamics phase
            fits ``L_lat`` to the frozen encoder's angles, encoded once).
        joint_lr: the learning rate of the joint phase.
        dynamics_lr: the learning rate of the dynamics phase (the encoder frozen; None: ``lr``).
        gamma: weight of the latent term ``L_lat``.
        reward_weight: weight of the reward (and termination) head losses.
        track: joint models: weight of the auto-encoder's tracking term (0: none). For
            ``track_epochs`` epochs from the warm-up's second (the first makes a chart to track;
            None: to the warm-up's end) the warm-up then reads whole sequences, and a frame
            whose extrapolation from its two (tracked) neighbours in time reconstructs it at
            least twice better than its own
            encoding pulls the encoder towards it (:meth:`world_model.model.codec.JointCodec.tracking_pull`):
            a chart that folds a region of frames onto a look-alike configuration (the
            cartpole's pole lying along the cart, pointing one way or the other) unfolds.
        lat_huber: joint models: ``L_lat`` counts a coordinate's error ``e`` as ``e^2`` up to this
            size and ``h (2 |e| - h)`` beyond (0: ``e^2`` everywhere), so that the few windows of
            frames the chart still gets wrong (their velocities hundreds of rad/s) do not steer
            the dynamics.
        lat_max_speed: joint models: ``L_lat`` leaves out the rollouts whose start velocity has a
            coordinate beyond this (rad/s, m/s; 0: none): a window with a frame the chart folded
            starts at hundreds of rad/s, and its rollout's accelerations overflow.
        lat_max_recon: joint models: ``L_lat`` trusts only the frames that the decoder draws from
            their cached (frozen, refined) configuration with a squared error at most this many
            times the median frame's (0: every frame): the frames the chart misplaces (a pole lying
            along its cart moved the encoded cart by 5-30 cm) are mostly ones the decoder cannot
            draw well either, and as rollout starts or targets they bias
            the learned mass matrix, not only add noise. A rollout from a window with an
            untrusted frame is left out, and so is a step onto one. Applies where encodings are
            cached: an angle model's dynamics phase and its test losses.
    """

    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    gamma: float = 0.1
    terms: tuple[str, ...] = TERMS
    reward_weight: float = 0.1
    rollout_starts: int = 1  # angle models: L_lat rolls out from this many start points per sequence
    lr_decay: float = 1.0  # learning rate multiplied by this at the end of training (cosine)
    grad_clip: float = 10.0
    warmup_epochs: int = 0  # first epochs train the auto-encoder (and heads) alone, if "ae" is kept
    dynamics_warmup_epochs: int = 0  # then epochs with the encoder frozen, so the dynamics catch up
    joint_lr: float | None = None  # learning rate once everything trains jointly (default: lr)
    dynamics_lr: float | None = None  # learning rate of the dynamics phase (default: lr)
    track: float = 0.0  # joint models: the auto-encoder's tracking term (whole sequences in the warm-up)
    track_epochs: int | None = None  # warm-up epochs that track, from the second (None: all after the first)
    lat_huber: float = 0.0  # joint models: L_lat's squares become linear beyond this error (0: plain squares)
    lat_max_speed: float = 0.0  # joint models: L_lat skips rollouts starting faster than this (0: none)
    lat_max_recon: float = 0.0  # joint models: L_lat skips frames drawn worse than this times the median (0: none)
    seed: int = 0
    threads: int = 0  # torch threads per process; 0 leaves torch's default

    def __post_init__(self) -> None:
        terms = self.terms
        if isinstance(terms, str) or not isinstance(terms, (tuple, list)) or not terms or not all(
            isinstance(t, str) and t in TERMS for t in terms
        ):
            raise ConfigError("train.terms", f"train.terms must be a non-empty subset of {TERMS}, got {terms!r}")
        for name, low in (("epochs", 1), ("batch_size", 1), ("warmup_epochs", 0), ("dynamics_warmup_epochs", 0),
                          ("seed", 0), ("threads", 0)):
            _check_int(f"train.{name}", getattr(self, name), low)
        _check_real("train.lr", self.lr, low=0.0)
        for name in ("weight_decay", "gamma", "reward_weight", "grad_clip", "track", "lat_huber", "lat_max_speed",
                     "lat_max_recon"):
            _check_real(f"train.{name}", getattr(self, name), low=0.0, low_open=False)
        try:
            _check_int("train.rollout_starts", self.rollout_starts, 1)
            _check_real("train.lr_decay", self.lr_decay, low=0.0, high=1.0)
        except ConfigError as e:
            raise ConfigError(e.field, f"need rollout_starts >= 1 and 0 < lr_decay <= 1 ({e.field}); got "
                                       f"{self.rollout_starts!r}, {self.lr_decay!r}") from None
        if self.joint_lr is not None:
            _check_real("train.joint_lr", self.joint_lr, low=0.0)
        if self.dynamics_lr is not None:
            _check_real("train.dynamics_lr", self.dynamics_lr, low=0.0)
        if self.track_epochs is not None:
            _check_int("train.track_epochs", self.track_epochs, 0)


@dataclass(frozen=True)
class Config:
    """Everything a run needs; ``Config.from_dict(c.to_dict()) == c``."""

    name: str = "custom"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        def build(kind, values):
            known = {f.name for f in dataclasses.fields(kind)}
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"unknown {kind.__name__} field(s) {sorted(unknown)}")
            if "terms" in values:
                values = {**values, "terms": tuple(values["terms"])}
            return kind(**values)

        return cls(
            name=d.get("name", "custom"),
            model=build(ModelConfig, d.get("model", {})),
            data=build(DataConfig, d.get("data", {})),
            train=build(TrainConfig, d.get("train", {})),
        )

    def check_trainable(self) -> None:
        """The generated data give at least one training batch and one test trajectory.

        Raises:
            ConfigError: they do not (``field`` is ``data.num_trajectories``).
        """
        d = self.data
        n_train, n_test = d.split_sizes()
        if n_train < self.train.batch_size or n_test < 1:
            raise ConfigError("data.num_trajectories",
                f"data.num_trajectories={d.num_trajectories} gives {n_train} training and {n_test} test "
                f"trajectories; need at least one batch (train.batch_size={self.train.batch_size}) and one test "
                "trajectory"
            )

    def replace(self, **sections: dict[str, Any]) -> Config:
        """A copy with fields of ``model`` / ``data`` / ``train`` (or ``name``) changed."""
        out = self
        for key, value in sections.items():
            if key == "name":
                out = dataclasses.replace(out, name=value)
            else:
                out = dataclasses.replace(out, **{key: dataclasses.replace(getattr(out, key), **value)})
        return out


def preset(name: str) -> Config:
    """The named preset of :data:`world_model.model.presets.PRESETS` (``KeyError``-free: unknown names
    raise ``ValueError`` listing them)."""
    from world_model.model.presets import PRESETS

    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None


def __getattr__(name: str) -> Any:
    """``PRESETS``: the presets, which live in :mod:`world_model.model.presets` (read on first use,
    as that module builds on the types here)."""
    if name == "PRESETS":
        from world_model.model.presets import PRESETS

        return PRESETS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
