"""How much an environment or a dataset may allocate: checked before allocating, so that a typo
(``num_envs=10**7``, ``size=100000``) is a clear error and not a machine swapping or killed."""

from __future__ import annotations

import os

__all__ = ["memory_limit", "check_memory", "gib"]


def memory_limit() -> int:
    """The most one environment batch or dataset may take (bytes): half of this machine's RAM
    (8 GiB where it cannot be read)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):  # no sysconf names on this platform
        return 8 * 2**30


def gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:,.1f} GiB" if nbytes < 2**40 else f"{nbytes / 2**40:,.1f} TiB"


def check_memory(nbytes: int, what: str, fix: str) -> None:
    """Raise ``ValueError`` if ``what`` would need more than :func:`memory_limit`.

    Args:
        nbytes: the estimated allocation.
        what: what needs it, for the message (``"4,000,000 pixel sub-environments of 32 x 32"``).
        fix: what to lower (``"lower num_envs or size"``).
    """
    limit = memory_limit()
    if nbytes > limit:
        raise ValueError(f"{what} need about {gib(nbytes)} in memory, more than the {gib(limit)} (half of this "
                         f"machine's RAM) they may take; {fix}")  # fmt: skip
