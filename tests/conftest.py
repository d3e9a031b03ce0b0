"""Shared fixtures (the built-in sensor, its noise table, the rig), and the rule that no
test loads a Python FMU into the test process itself (see ``fmu_helpers``)."""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time

import numpy as np
import pytest
from _pytest.runner import runtestprotocol

from ikf.cosim.bundle import PRIVATE_PREFIX
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.rig import RigParams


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


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """A test that loads a Python FMU in the test process itself fails: mark it ``forked``."""
    result = yield
    if item.get_closest_marker("forked") is None:
        loaded = sorted(name for name, module in list(sys.modules.items())
                        if name.startswith(PRIVATE_PREFIX) or "/resources/pythonfmu/" in str(getattr(module, "__file__", "")))
        if loaded:
            pytest.fail(f"{item.nodeid} loaded a Python FMU ({loaded[0]}) in the test process; mark it "
                        f"@pytest.mark.forked or load the FMU through run_in_fork", pytrace=False)
    return result


#: A forked test still running after this long is killed and reported as failed (a child
#: forked from a process with threads could in principle block on an inherited lock).
FORKED_TIMEOUT_S = 600.0


def _read_all(fd: int, timeout_s: float) -> tuple[bytes, bool]:
    """Everything written to the pipe ``fd`` until its writer closes it, or until the timeout."""
    chunks, deadline = [], time.monotonic() + timeout_s
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        while True:
            ready, _, _ = select.select([pipe], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                return b"".join(chunks), True
            chunk = pipe.read(1 << 16)
            if not chunk:
                return b"".join(chunks), False
            chunks.append(chunk)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    """Run a test marked ``forked`` in a forked child that ends without finalisation.

    The child runs the test's whole protocol (setup, call, teardown), sends its reports to
    this process as JSON through a pipe, and leaves with ``os._exit``: PythonFMU's
    embedded-interpreter library, loaded by the FMUs a test runs, can corrupt the heap
    while an interpreter finalises (PythonFMU issue #228), and this way it never does so
    in the test process. A child that dies without reporting is reported as a failure.
    """
    if item.get_closest_marker("forked") is None:
        return None
    # Made here, once, so that every child shares them: the session's base temporary folder
    # (where fmu_helpers keeps the built FMUs) and the cached built-in sensor (about 1 s).
    item.config._tmp_path_factory.getbasetemp()
    default_sensor()
    hook = item.ihook
    hook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    read_end, write_end = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child
        os.close(read_end)
        status = 1
        try:
            reports = runtestprotocol(item, nextitem=None, log=False)
            payload = json.dumps([item.config.hook.pytest_report_to_serializable(config=item.config, report=r)
                                  for r in reports]).encode()
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(payload)
            status = 0
        finally:
            os._exit(status)
    os.close(write_end)
    payload, timed_out = _read_all(read_end, FORKED_TIMEOUT_S)
    if timed_out:
        os.kill(pid, signal.SIGKILL)
    _, wait_status = os.waitpid(pid, 0)
    if payload:
        reports = [item.config.hook.pytest_report_from_serializable(config=item.config, data=d)
                   for d in json.loads(payload)]
    else:
        why = (f"took more than {FORKED_TIMEOUT_S:.0f} s and was killed" if timed_out
               else f"ended without reporting (wait status {wait_status})")
        reports = [pytest.TestReport(item.nodeid, item.location, {}, "failed",
                                     f"the forked test process {why}", "call")]
    for report in reports:
        hook.pytest_runtest_logreport(report=report)
    item.session._setupstate.teardown_exact(nextitem)
    hook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True
