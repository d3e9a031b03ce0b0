"""Shared fixtures: the built-in sensor, its noise table, and a small simulated log."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from models.defaults import default_noise_table, default_sensor
from models.rig import RigParams


_EXIT_STATUS = pytest.StashKey[int]()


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


def pytest_sessionfinish(session, exitstatus):
    session.config.stash[_EXIT_STATUS] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """End the test process without finalising the interpreter once FMUs ran in it.

    PythonFMU's embedded-interpreter library, loaded into this process by the FMU tests,
    can corrupt the heap while the interpreter finalises after many instances (PythonFMU
    issue #228, "free(): corrupted unsorted chunks" after a simulation; seen here once as
    "corrupted double-linked list" after all tests had passed). By now every result is
    reported, so the status pytest computed is the one the process returns.
    """
    if "pythonfmu" in sys.modules or "fmpy" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(config.stash.get(_EXIT_STATUS, 0))
