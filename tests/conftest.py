"""Shared fixtures: the built-in sensor, its noise table, and a small simulated log."""

from __future__ import annotations

import numpy as np
import pytest

from models.defaults import default_noise_table, default_sensor
from models.rig import RigParams


@pytest.fixture(scope="session")
def sensor():
    return default_sensor()


@pytest.fixture(scope="session")
def table():
    return default_noise_table()


@pytest.fixture(scope="session")
def rig(sensor, table):
    return RigParams(sensor, table)


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)
