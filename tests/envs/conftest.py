"""Fixtures shared by the environment tests (helpers live in ``envs_testutil.py``)."""

from __future__ import annotations

import pytest
from envs_testutil import ENV_IDS, SYSTEMS


@pytest.fixture(params=ENV_IDS)
def env_id(request) -> str:
    """Every registered real environment id."""
    return request.param


@pytest.fixture(params=SYSTEMS)
def system(request) -> str:
    """Every registered system."""
    return request.param
