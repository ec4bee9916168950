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

from lagnet_envs.physics import PRISMATIC, REVOLUTE, SYSTEMS

__all__ = ["REVOLUTE", "PRISMATIC", "JOINT_TYPES", "JointLayout", "joint_layout"]

#: The joints of each system, in the order of its configuration ``q`` (the physics' declaration).
JOINT_TYPES = {name: tuple(params.joints) for name, params in SYSTEMS.items()}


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
    """The joints of ``system`` and, for a prismatic one, its camera's scale (the default parameters').

    Raises:
        ValueError: an unknown system.
    """
    if system not in JOINT_TYPES:
        raise ValueError(f"unknown system {system!r}; expected one of {sorted(JOINT_TYPES)}")
    types = JOINT_TYPES[system]
    if PRISMATIC not in types:
        return JointLayout(types, (0.0,) * len(types), 1.0)
    from lagnet_envs.physics import CartPoleParams
    from lagnet_envs.render import CARTPOLE_SCENE, cartpole_extent

    params, scene = CartPoleParams(), CARTPOLE_SCENE
    per_metre = 1.0 / cartpole_extent(params, scene)  # the frame's half-side is the extent
    reach = params.reach  # the pole's length 2 l; the scene's lengths are in units of it
    cart = 0.5 * scene.cart_length * reach * per_metre  # the cart's half-length
    pole = (1.0 + 0.5 * scene.cart_height) * reach * per_metre  # the pole, its width and the cap
    # The cart: its half-length and half-height. The pole: its length, and a half-width of 0.7 of
    # it, a wide blur whose turning every frame's pole overlaps, so that the angle's gradient
    # reaches any pole from the first step (a pole-wide start leaves frames whose pole is more
    # than its width away without one: their angles stayed random for 750 steps).
    sizes = ((cart, 0.5 * scene.cart_height * reach * per_metre), (reach * per_metre, 0.7 * reach * per_metre))
    return JointLayout(types, (per_metre, 0.0), min(1.0, 1.2 * max(cart, pole)), sizes)
