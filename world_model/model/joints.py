"""The per-frame joints of a system, as an angle model's codec reads them.

A configuration ``q`` has one coordinate per joint, in the order of the system's state:
a revolute joint's is an angle on the circle (encoded as ``(cos, sin)``, wrapped, read by
the networks as ``(cos q, sin q)``), a prismatic joint's a position on the line (a scalar,
never wrapped, read as it is). The coordinate-aware decoder places one body per joint along
the chain: a prismatic joint translates its body (and everything after it) along the joint's
axis by ``q`` times the camera's scale, so that ``q`` is metric; a revolute joint turns its
body (and everything after it) about its pivot by ``q``.
"""

from __future__ import annotations

from dataclasses import dataclass

from lagnet_envs import systems
from lagnet_envs.physics import PRISMATIC, REVOLUTE

__all__ = ["REVOLUTE", "PRISMATIC", "JOINT_TYPES", "JointLayout", "joint_layout"]

#: The joints of each system, in the order of its configuration ``q`` (a live view of the declarations).
JOINT_TYPES = systems.view(lambda s: s.joint_kinds)


@dataclass(frozen=True)
class JointLayout:
    """What the codec needs of a system's joints and camera.

    Attributes:
        types: ``"revolute"`` or ``"prismatic"``, per joint.
        scales: per prismatic joint, the image's normalised units (the frame spans ``[-1, 1]``)
            per unit of ``q`` (per metre), from the renderer's camera; 0 for a revolute joint.
        span: the half-side of the bodies' templates in normalised image units (1: the whole
            frame), enough for the largest body about its pivot.
        sizes: per body, its rough extent ``(length, half-width)`` in normalised image units,
            the shape the decoder's template starts from (a link from its pivot, a sliding body
            about its centre); None: the decoder's default start.
    """

    types: tuple[str, ...]
    scales: tuple[float, ...]
    span: float
    sizes: tuple[tuple[float, float], ...] | None = None

    @property
    def revolute(self) -> tuple[bool, ...]:
        """Per joint, whether it is revolute (its coordinate an angle, wrapped)."""
        return tuple(t == REVOLUTE for t in self.types)

    @property
    def joints(self) -> int:
        return len(self.types)


def joint_layout(system: str) -> JointLayout:
    """The joints of ``system`` and, for a chain with a prismatic joint, its camera's scale and its
    bodies' sizes (the declaration's default parameters and drawing).

    Per joint, the body it moves (``Body.joint``): a revolute joint's from its pivot, its
    segment's length by a half-width of 0.7 of it (a wide blur whose turning every frame's body
    overlaps, so that the angle's gradient reaches any frame from the first step; a body-wide
    start left frames whose body was more than its width away without one: their angles stayed
    random for 750 steps); a prismatic joint's about its centre, its capsule's half-length by
    its half-width. The templates span every body's reach from its pivot plus the widest
    moving body's half-width, with a fifth to spare.

    Raises:
        ValueError: an unknown system.
    """
    declaration = systems.get(system)
    types = declaration.joint_kinds
    if PRISMATIC not in types:
        return JointLayout(types, (0.0,) * len(types), 1.0)
    from lagnet_envs.render import ARM_WIDTH

    params = declaration.default_params()
    per_metre = 1.0 / declaration.extent(params, ARM_WIDTH)  # the frame's half-side is the extent
    bodies = declaration.bodies(params, ARM_WIDTH)
    lengths = declaration.body_lengths(params, ARM_WIDTH)
    moving = [k for k, b in enumerate(bodies) if b.joint is not None]
    radius = max(0.5 * bodies[k].width for k in moving)
    sizes, reach = [], 0.0
    for j, kind in enumerate(types):
        k = next((k for k in moving if bodies[k].joint == j), None)
        if k is None:
            raise ValueError(f"the {system}'s joint {j} moves no drawn body; a coordinate decoder draws one per joint")
        length, half_width = lengths[k], 0.5 * bodies[k].width
        if kind == REVOLUTE:
            sizes.append((length * per_metre, 0.7 * length * per_metre))
            reach = max(reach, length + radius)
        else:
            sizes.append(((0.5 * length + half_width) * per_metre, half_width * per_metre))
            reach = max(reach, 0.5 * length + radius)
    scales = tuple(per_metre if kind == PRISMATIC else 0.0 for kind in types)
    return JointLayout(types, scales, min(1.0, 1.2 * reach * per_metre), tuple(sizes))
