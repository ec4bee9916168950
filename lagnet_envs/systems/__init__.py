"""Systems, each declared once: the registry and the declaration's types.

A system is one module that builds a :class:`System` and passes it to :func:`register`
(dm_control's pattern: a domain declares its physics and registers its own tasks; the
suite discovers domains). The built-in ones, :mod:`~lagnet_envs.systems.pendulum`,
:mod:`~lagnet_envs.systems.acrobot` and :mod:`~lagnet_envs.systems.cartpole`, are imported
at the end of this module; nothing else in the package lists systems. The physics, the
renderer, the environments, the vector environments, the datasets and the SB3 adapter
read the declaration's fields, so a new system is one module (see ``docs/adding_a_system.md``)::

    from lagnet_envs import systems

    system = systems.get("cartpole")
    system.joints                 # (Joint('x', 'prismatic'), Joint('theta', 'revolute'))
    system.task("swingup").env_ids  # ('LagCartPoleSwingupPixel-v0', 'LagCartPoleSwingup-v0')
    systems.names()               # ('pendulum', 'acrobot', 'cartpole', ...)
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from lagnet_envs.physics import Params
    from lagnet_envs.tasks import Task

__all__ = [
    "System",
    "Joint",
    "Anchor",
    "Body",
    "UniformStarts",
    "Policy",
    "EnvSpec",
    "register",
    "get",
    "names",
    "of",
    "env_ids",
    "env_spec",
    "body_segments",
]

REVOLUTE, PRISMATIC = "revolute", "prismatic"  # as lagnet_envs.physics (which imports this module)


@dataclass(frozen=True)
class Joint:
    """One generalized coordinate.

    Attributes:
        name: the coordinate's symbol in documentation and observations (``"theta"``, ``"x"``).
        kind: ``"revolute"`` (an angle in rad, on the circle: observed as cos/sin, wrapped where
            compared) or ``"prismatic"`` (a length in m, on the line: observed as it is).
    """

    name: str
    kind: str

    def __post_init__(self) -> None:
        if self.kind not in (REVOLUTE, PRISMATIC):
            raise ValueError(f"Joint.kind must be {REVOLUTE!r} or {PRISMATIC!r}, got {self.kind!r}")

    @property
    def unit(self) -> str:
        return "rad" if self.kind == REVOLUTE else "m"


@dataclass(frozen=True)
class Anchor:
    """An end of a drawn body: a point of the kinematics plus a fixed offset in the world frame.

    Attributes:
        point: index into the points the system's ``kinematics`` returns (0 is the base), or
            None for the world's origin (a body with both ends on the world is static).
        offset: ``(dx, dy)`` added to the point (m), in the world frame (for a body that only
            translates, such as a cart around its hinge).
    """

    point: int | None
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Body:
    """A rigid body the camera draws: a capsule (a rounded box) from ``start`` to ``end``.

    Attributes:
        name: what it is (``"rod"``, ``"cart"``, ``"rail"``).
        start, end: its segment's ends (:class:`Anchor`).
        width: the capsule's diameter (m).
        level: the brightness of full coverage, a fraction of 255 in ``(0, 1]`` (bodies are told
            apart by brightness as well as shape; overlaps take the maximum).
        parent: the index of the body it hangs from, None for the world.
        joint: the index of the coordinate that moves it relative to its parent (its kind is the
            joint's), None for a static body.

    A world model's coordinate-aware decoder places one learned image per moving body: where
    its segment is (:func:`body_segments`, from the kinematics) and which joint moves it.
    """

    name: str
    start: Anchor
    end: Anchor
    width: float
    level: float = 1.0
    parent: int | None = None
    joint: int | None = None

    def __post_init__(self) -> None:
        if (self.start.point is None) != (self.end.point is None):
            raise ValueError(f"body {self.name!r} has one end on the world and one on the kinematics; anchor "
                             "both ends to kinematic points (with offsets), or both to the world (a static body)")
        if not (isinstance(self.width, (int, float)) and math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"body {self.name!r}: width must be a finite number > 0 (m), got {self.width!r}")
        if not (isinstance(self.level, (int, float)) and 0 < self.level <= 1):
            raise ValueError(f"body {self.name!r}: level must be in (0, 1], got {self.level!r}")

    @property
    def static(self) -> bool:
        return self.start.point is None and self.end.point is None


@dataclass(frozen=True)
class UniformStarts:
    """The ``init="wide"`` start states of datasets: each state variable uniform in ``+-high``.

    Attributes:
        high: the half-range of each state variable ``(q..., q_dot...)`` (rad, m, rad/s, m/s);
            ``pi`` for an angle means anywhere on the circle.
        blocks: draw all coordinates, then all velocities (two draws of the generator), instead of
            whole states in one draw (a seed's data depend on it, so it is part of the declaration).
    """

    high: tuple[float, ...]
    blocks: bool = False

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``(n, len(high))`` float64 start states."""
        if not self.blocks:
            high = np.array(self.high)
            return rng.uniform(-high, high, size=(n, len(self.high)))
        k = len(self.high) // 2
        parts = []
        for high in (self.high[:k], self.high[k:]):
            h = high[0] if len(set(high)) == 1 else np.array(high)  # a scalar bound if they are all equal
            parts.append(rng.uniform(-h, h, size=(n, k)))
        return np.concatenate(parts, axis=1)


@dataclass(frozen=True)
class Policy:
    """A data-collection policy of a system (beyond the generic ``"zero"`` and ``"random"``).

    All the randomness is drawn up front, ``noise(task, (n, t - 1), rng)``; then, if ``inputs``
    is given, the input of step ``k`` is ``inputs(task, states (n, state_dim), noise[:, k])``
    (closed loop, e.g. a pull that keeps the system in view), else ``noise`` is the input.
    Inputs are stored (and integrated) as float32, so replaying them reproduces the states.

    Attributes:
        name: the ``policy=`` of :func:`lagnet_envs.datasets.generate`.
        noise: ``(task, shape, rng) -> (n, t - 1)`` float64.
        inputs: ``(task, states, noise) -> (n,)`` inputs ``u`` (a torque or a force), or None.
        description: one line for the documentation.
    """

    name: str
    noise: Callable[..., np.ndarray]
    inputs: Callable[..., np.ndarray] | None = None
    description: str = ""


class EnvSpec(NamedTuple):
    """One registered environment id and where it comes from."""

    id: str
    system: str
    task: str
    pixels: bool
    class_name: str  # the env class in lagnet_envs.envs (gym.make's entry point)
    vector_name: str  # the vector entry point in lagnet_envs.vector


@dataclass(frozen=True)
class System:
    """The declaration of a system: everything that differs between systems, in one object.

    Physics (pure functions; ``s`` a list of state components, Python floats or arrays, ``xp``
    ``numpy`` or :class:`lagnet_envs.physics.ScalarMath`, so that one formula serves a batch and
    a single env's step with the same bits):

    Attributes:
        name: the system's name (``gym.make`` ids, datasets and checkpoints use it).
        params: its frozen parameter dataclass, a :class:`lagnet_envs.physics.Params` subclass.
        joints: its coordinates, ``q = (q_1, ..., q_n)``; the state is ``(q, q_dot)``.
        rates: ``rates(s, u, params.coefficients, xp) -> d/dt s``, the equations of motion with the
            input ``u`` (a torque or a force) held.
        mass_matrix: ``(q (..., n), params) -> D (..., n, n)``, the Lagrangian's inertia.
        potential: ``(q, params) -> V (...)`` (J).
        input_matrix: ``(q, params) -> B (..., n, 1)``: ``tau = B u``. The rates must be the
            Euler-Lagrange equations of ``L = 1/2 q_dot^T D q_dot - V`` with forces ``B u``
            (the tests check it for every registered system).
        kinematics: ``(s, params, xp) -> [(x, y), ...]``: the base and then each joint's point (m),
            ``n + 1`` points, y up; what :func:`lagnet_envs.physics.positions` returns.

    Drawing (one fixed camera, centred on the origin):

    Attributes:
        bodies: ``(params, arm_width) -> tuple[Body, ...]``, what is drawn (``arm_width`` is the
            environments' width argument, a fraction of ``params.reach``). The moving bodies are
            drawn as one chain in their order: a body that does not start where the previous one
            ended is joined to it by an arm of its own width and level (so declare bodies such
            that any such joint lies within them); static bodies are drawn once per image size.
        extent: ``(params, arm_width) -> float``, half the side of the viewed square (m); the
            camera's scale is ``size / (2 extent)`` pixels per metre.

    Tasks and data:

    Attributes:
        tasks: the :class:`lagnet_envs.tasks.Task` subclasses, the default first; each names its
            env ids, episode length, action convention, reward range and whether it terminates.
        wide: the ``init="wide"`` start states of datasets (:class:`UniformStarts`).
        default_size: the datasets' default ``(num_trajectories, horizon)``.
        policies: data-collection policies beyond ``"zero"`` and ``"random"`` (:class:`Policy`).
        collection_policy: the policy to collect training data with (keeps the system in view).
        reference: what the system reproduces (gymnasium's id, or a description), for documents.
    """

    name: str
    params: type[Params]
    joints: tuple[Joint, ...]
    rates: Callable[..., list]
    mass_matrix: Callable[[np.ndarray, Params], np.ndarray]
    potential: Callable[[np.ndarray, Params], np.ndarray]
    input_matrix: Callable[[np.ndarray, Params], np.ndarray]
    kinematics: Callable[..., list]
    bodies: Callable[[Params, float], tuple[Body, ...]]
    extent: Callable[[Params, float], float]
    tasks: tuple[type[Task], ...]
    wide: UniformStarts
    default_size: tuple[int, int]
    policies: tuple[Policy, ...] = ()
    collection_policy: str = "random"
    reference: str = ""
    joint_kinds: tuple[str, ...] = field(init=False)
    q_dim: int = field(init=False)
    state_dim: int = field(init=False)

    def __post_init__(self) -> None:
        _check_declaration(self)
        object.__setattr__(self, "joint_kinds", tuple(j.kind for j in self.joints))
        object.__setattr__(self, "q_dim", len(self.joints))
        object.__setattr__(self, "state_dim", 2 * len(self.joints))

    # ----------------------------------------------------------------- lookups
    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    def task(self, name: str | None = None) -> type[Task]:
        """The task class called ``name``, or the default (the first) for None.

        Raises:
            ValueError: an unknown task (the message lists the known ones).
        """
        if name is None:
            return self.tasks[0]
        for t in self.tasks:
            if t.name == name:
                return t
        raise ValueError(f"unknown {self.name} task {name!r}; expected one of {sorted(self.task_names)}")

    def policy(self, name: str) -> Policy | None:
        """The declared policy called ``name``, or None."""
        return next((p for p in self.policies if p.name == name), None)

    def default_params(self) -> Params:
        return self.params()

    def body_lengths(self, params: Params, arm_width: float) -> tuple[float, ...]:
        """The length of each body's segment (m), capsule caps excluded (the bodies are rigid: the
        length is the same in every state; measured at the all-zero state)."""
        seg = body_segments(self, np.zeros(self.state_dim), params, arm_width=arm_width)
        return tuple(float(v) for v in np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1))

    def pixels_per_metre(self, params: Params, size: int, arm_width: float) -> float:
        """The camera's scale for ``size``-pixel frames."""
        return size / (2.0 * self.extent(params, arm_width))


def _check_declaration(s: System) -> None:
    """The types a declaration's fields must have (mistakes surface here, not at the first step)."""
    import lagnet_envs.physics as physics  # physics imports this module

    if not isinstance(s.name, str) or not s.name.isidentifier():
        raise ValueError(f"System.name must be an identifier string, got {s.name!r}")
    if not (isinstance(s.params, type) and issubclass(s.params, physics.Params) and dataclasses.is_dataclass(s.params)):
        raise TypeError(f"System.params must be a frozen dataclass subclassing lagnet_envs.physics.Params, "
                        f"got {s.params!r}")
    fields = {f.name for f in dataclasses.fields(s.params)}
    if not {"dt", "substeps"} <= fields:
        raise TypeError(f"{s.params.__name__} must have the fields dt and substeps, has {sorted(fields)}")
    if not s.joints or not all(isinstance(j, Joint) for j in s.joints):
        raise TypeError(f"System.joints must be a non-empty tuple of Joint, got {s.joints!r}")
    for name in ("rates", "mass_matrix", "potential", "input_matrix", "kinematics", "bodies", "extent"):
        if not callable(getattr(s, name)):
            raise TypeError(f"System.{name} must be callable, got {getattr(s, name)!r}")
    from lagnet_envs.tasks import Task  # tasks imports this module

    if not s.tasks or not all(isinstance(t, type) and issubclass(t, Task) for t in s.tasks):
        raise TypeError(f"System.tasks must be a non-empty tuple of Task subclasses, got {s.tasks!r}")
    if len({t.name for t in s.tasks}) != len(s.tasks):
        raise ValueError(f"the tasks of {s.name!r} must have distinct names, got {[t.name for t in s.tasks]}")
    if not isinstance(s.wide, UniformStarts) or len(s.wide.high) != 2 * len(s.joints):
        raise TypeError(f"System.wide must be UniformStarts with {2 * len(s.joints)} half-ranges, got {s.wide!r}")
    n, t = s.default_size
    if not (isinstance(n, int) and isinstance(t, int) and n >= 1 and t >= 2):
        raise ValueError(f"System.default_size must be (num_trajectories >= 1, horizon >= 2), got {s.default_size!r}")
    known = ("zero", "random", *(p.name for p in s.policies))
    if s.collection_policy not in known:
        raise ValueError(f"System.collection_policy must be one of {known}, got {s.collection_policy!r}")


def _check_bodies(system: System) -> None:
    """The bodies of the default parameters: anchored to existing points, moved by existing joints."""
    params = system.params()
    bodies = system.bodies(params, 0.25)
    points = len(system.kinematics([0.0] * system.state_dim, params, np))
    if not bodies or all(b.static for b in bodies):
        raise ValueError(f"the {system.name} declares no moving body to draw")
    for b in bodies:
        if not isinstance(b, Body):
            raise TypeError(f"the bodies of the {system.name} must be Body, got {b!r}")
        for anchor in (b.start, b.end):
            if anchor.point is not None and not 0 <= anchor.point < points:
                raise ValueError(f"body {b.name!r} of the {system.name} is anchored to point {anchor.point}; "
                                 f"the kinematics has {points}")  # fmt: skip
        if b.joint is not None and not 0 <= b.joint < system.q_dim:
            raise ValueError(f"body {b.name!r} of the {system.name} names joint {b.joint}; it has {system.q_dim}")
        if b.parent is not None and not 0 <= b.parent < len(bodies):
            raise ValueError(f"body {b.name!r} of the {system.name} names parent {b.parent}; it has {len(bodies)}")


# --------------------------------------------------------------------------- the registry

_SYSTEMS: dict[str, System] = {}
_BY_PARAMS: dict[type, System] = {}
_ENVS: dict[str, EnvSpec] = {}


def _env_specs(system: System) -> list[EnvSpec]:
    """The ids of a system's tasks, with the names of their entry points (derived from the id:
    ``LagCartPoleSwingupPixel-v0`` -> ``LagCartPoleSwingupPixelEnv`` and ``cartpole_swingup_pixel``)."""
    out = []
    for k, task in enumerate(system.tasks):
        for pixels, env_id in zip((True, False), task.env_ids, strict=True):
            stem = system.name if k == 0 else f"{system.name}_{task.name}"
            cls = env_id.split("-v")[0] + "Env"
            out.append(EnvSpec(env_id, system.name, task.name, pixels, cls, f"{stem}_{'pixel' if pixels else 'state'}"))
    return out


def register(system: System) -> System:
    """Add ``system`` to the registry and register its gym ids (pixels and state, per task).

    Each id's entry point is its env class in :mod:`lagnet_envs.envs` and its vector entry
    point a function in :mod:`lagnet_envs.vector`, both made from the declaration; its
    ``max_episode_steps`` is its task's ``episode_steps``. Registering the same declaration again
    does nothing.

    Returns:
        ``system``, so that a module can write ``SYSTEM = register(System(...))``.

    Raises:
        TypeError: not a :class:`System`.
        ValueError: another system of that name, parameter class or env id is registered.
    """
    from gymnasium.envs.registration import register as gym_register
    from gymnasium.envs.registration import registry as gym_registry

    if not isinstance(system, System):
        raise TypeError(f"register() takes a lagnet_envs.systems.System, got {type(system).__name__}")
    if _SYSTEMS.get(system.name) is system:
        return system
    if system.name in _SYSTEMS:
        raise ValueError(f"a system called {system.name!r} is registered already; choose another name")
    if system.params in _BY_PARAMS:
        raise ValueError(f"{system.params.__name__} is the parameter class of {_BY_PARAMS[system.params].name!r}")
    _check_bodies(system)
    specs = _env_specs(system)
    for spec in specs:
        if spec.id in _ENVS or spec.id in gym_registry:
            raise ValueError(f"the env id {spec.id!r} of {system.name!r} is registered already; choose another id")
    _SYSTEMS[system.name] = system
    _BY_PARAMS[system.params] = system
    for spec, task in zip(specs, [t for t in system.tasks for _ in (0, 1)], strict=True):
        _ENVS[spec.id] = spec
        gym_register(
            id=spec.id,
            entry_point=f"lagnet_envs.envs:{spec.class_name}",
            vector_entry_point=f"lagnet_envs.vector:{spec.vector_name}",
            max_episode_steps=task.episode_steps,
        )
    return system


def get(name: str) -> System:
    """The system registered as ``name``.

    Raises:
        ValueError: no such system (the message lists the registered ones).
    """
    try:
        return _SYSTEMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown system {name!r}; expected one of {sorted(_SYSTEMS)}") from None


def names() -> tuple[str, ...]:
    """The registered systems, in registration order."""
    return tuple(_SYSTEMS)


def of(params: object) -> System:
    """The system whose parameter class ``params`` is an instance of.

    Raises:
        TypeError: ``params`` is not the parameters of a registered system.
    """
    try:
        return _BY_PARAMS[type(params)]
    except KeyError:
        raise TypeError(
            f"{type(params).__name__} is not the parameter class of a registered system; "
            "register its declaration with lagnet_envs.systems.register"
        ) from None


def env_ids() -> tuple[str, ...]:
    """Every registered environment id, system by system (pixels, then state, per task)."""
    return tuple(_ENVS)


def env_spec(env_id: str) -> EnvSpec:
    """Where ``env_id`` comes from (its system, task and observation kind)."""
    try:
        return _ENVS[env_id]
    except KeyError:
        raise ValueError(f"unknown environment id {env_id!r}; expected one of {sorted(_ENVS)}") from None


def body_segments(system: System, states: np.ndarray, params: Params, *, arm_width: float) -> np.ndarray:
    """Where each body is: ``states (..., state_dim)`` -> ``(..., n_bodies, 2, 2)``, its segment's
    start and end ``(x, y)`` (m), from the kinematics and the anchors (static bodies included)."""
    from lagnet_envs.physics import positions

    pts = positions(states, params)  # (..., n + 1, 2)
    bodies = system.bodies(params, arm_width)
    out = np.zeros(pts.shape[:-2] + (len(bodies), 2, 2))
    for b, body in enumerate(bodies):
        for e, anchor in enumerate((body.start, body.end)):
            base = pts[..., anchor.point, :] if anchor.point is not None else 0.0
            out[..., b, e, :] = base + np.asarray(anchor.offset)
    return out


# --------------------------------------------------------------------------- live views


class RegistryView(Mapping):
    """A read-only mapping ``name -> fn(system)`` over the registry, always current (the old
    per-system tables, ``physics.SYSTEMS`` or ``datasets.DEFAULT_SIZES``, are such views)."""

    def __init__(self, fn: Callable[[System], Any]) -> None:
        self._fn = fn

    def __getitem__(self, name: str) -> Any:
        if name not in _SYSTEMS:
            raise KeyError(name)
        return self._fn(_SYSTEMS[name])

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(_SYSTEMS))

    def __len__(self) -> int:
        return len(_SYSTEMS)

    def __repr__(self) -> str:
        return repr(dict(self))


def view(fn: Callable[[System], Any]) -> RegistryView:
    return RegistryView(fn)


class LiveTuple(Sequence):
    """A tuple-like sequence that is ``fn()`` whenever it is read, so it follows the registry
    (``lagnet_envs.ENV_IDS``, ``lagnet_envs.datasets.POLICIES``); equal to the tuple it holds."""

    def __init__(self, fn: Callable[[], tuple]) -> None:
        self._fn = fn

    def __getitem__(self, i):  # type: ignore[override]
        return self._fn()[i]

    def __len__(self) -> int:
        return len(self._fn())

    def __contains__(self, value: object) -> bool:
        return value in self._fn()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and self._fn() == tuple(other)

    __hash__ = None  # type: ignore[assignment] - it changes as systems register

    def __repr__(self) -> str:
        return repr(self._fn())


def moved(name: str, module: str) -> Any:
    """A name that moved from ``module`` into a system's declaration module (e.g.
    ``physics.PendulumParams``): the public name (in its ``__all__``) of a registered system's module.

    Raises:
        AttributeError: no registered system's module exports ``name``.
    """
    if not name.startswith("_"):
        for system in _SYSTEMS.values():
            home = sys.modules.get(system.params.__module__)
            if home is not None and name in getattr(home, "__all__", ()):
                return getattr(home, name)
    raise AttributeError(f"module {module!r} has no attribute {name!r}")


# The built-in systems declare and register themselves.
from lagnet_envs.systems import pendulum, acrobot, cartpole  # noqa: E402, F401, I001
