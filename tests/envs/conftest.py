"""Fixtures shared by the environment tests (helpers live in ``envs_testutil.py``)."""

from __future__ import annotations

import pytest
from envs_testutil import SYSTEMS

import lagnet_envs


@pytest.fixture(params=lagnet_envs.ENV_IDS)
def env_id(request) -> str:
    """Every registered real environment id."""
    return request.param


@pytest.fixture(params=SYSTEMS)
def system(request) -> str:
    return request.param
