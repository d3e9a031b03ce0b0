"""The rig of the paper's section 2.1 as python-control blocks, and its simulation.

Blocks, connected by named signals with :func:`control.interconnect`::

    drive ──> cart ──x──> encoder ──> x_ref          (toothed rail: the reference)
                  │ ──v──> odometry <── odo_noise ──> v_odo
                  └─x──> IR sensor <── ir_noise ──> ir_voltage

- **cart**: a discrete-time double integrator (position, velocity) driven by an
  acceleration, the exact zero-order-hold discretisation of :math:`\\ddot x = a`;
- **encoder**: the ideal position quantised to its resolution;
- **odometry**: :func:`ikf.core.odometry.odometry_velocity`;
- **IR sensor**: the noise-free curve plus voltage noise whose standard deviation is the
  noise table's for the bin the noise-free voltage falls in. The reflector's distance from
  the sensor is the cart's position.

:func:`simulate` runs one seed through the interconnected python-control system.
:func:`simulate_batch` runs many: the cart's trajectory is the same for every seed, so it
is computed once with :func:`control.forced_response` and the same block output
functions are applied to all seeds at once (a test checks both paths agree).
"""

from __future__ import annotations

from typing import NamedTuple

import control
import numpy as np

from ikf.core.checks import check_scalar
from ikf.core.errors import InputValueError
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.core.odometry import OdometryParams, odometry_velocity
from ikf.core.readings import encoder_reading, ir_distance_variance, ir_reading, noise_generators
from ikf.core.scenarios import PaperScenario
from ikf.core.sensor import SensorCurve


class RigParams(NamedTuple):
    """Everything that defines the simulated rig apart from its motion.

    Attributes
    ----------
    sensor : SensorCurve
    table : NoiseTable
        The true noise of the simulated sensor, per bin.
    odometry : OdometryParams
    encoder_resolution_m : float
        Quantisation step of the reference encoder (default 0.1 mm).
    """

    sensor: SensorCurve
    table: NoiseTable
    odometry: OdometryParams = OdometryParams()
    encoder_resolution_m: float = 1e-4


def cart_system(dt_s: float) -> control.StateSpace:
    """The rail cart: discrete double integrator, input ``drive`` (m/s^2), outputs ``x``, ``v``."""
    dt_s = check_scalar("dt_s", dt_s, positive=True)
    continuous = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], np.eye(2), np.zeros((2, 1)))
    discrete = control.c2d(continuous, dt_s, method="zoh")
    return control.ss(discrete.A, discrete.B, discrete.C, discrete.D, dt_s, name="cart",
                      inputs=["drive"], outputs=["x", "v"], states=["x", "v"])


def rig_system(params: RigParams, dt_s: float) -> control.InterconnectedSystem:
    """The whole rig as one discrete-time python-control system.

    Inputs ``drive``, ``odo_noise``, ``ir_noise`` (unit white noise); outputs ``x``, ``v``,
    ``x_ref``, ``v_odo``, ``ir_voltage``; states the cart's ``x``, ``v``.
    """
    resolution = check_scalar("encoder_resolution_m", params.encoder_resolution_m, positive=True)
    odometry = params.odometry.checked()
    encoder = control.nlsys(
        None, lambda t, x, u, p: encoder_reading(u, resolution),
        inputs=["x"], outputs=["x_ref"], dt=dt_s, name="encoder")
    odometer = control.nlsys(
        None, lambda t, x, u, p: np.atleast_1d(odometry_velocity(u[0], u[1], odometry)),
        inputs=["v", "odo_noise"], outputs=["v_odo"], dt=dt_s, name="odometry")
    ir_sensor = control.nlsys(
        None, lambda t, x, u, p: np.atleast_1d(ir_reading(u[0], u[1], params.sensor, params.table)),
        inputs=["distance", "ir_noise"], outputs=["ir_voltage"], dt=dt_s, name="ir")
    return control.interconnect(
        [cart_system(dt_s), encoder, odometer, ir_sensor],
        connections=[["encoder.x", "cart.x"], ["odometry.v", "cart.v"], ["ir.distance", "cart.x"]],
        inplist=["cart.drive", "odometry.odo_noise", "ir.ir_noise"],
        inputs=["drive", "odo_noise", "ir_noise"],
        outlist=["cart.x", "cart.v", "encoder.x_ref", "odometry.v_odo", "ir.ir_voltage"],
        outputs=["x", "v", "x_ref", "v_odo", "ir_voltage"],
        dt=dt_s, name="rig")


def _unit_noise(seed: int, runs, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    odo, ir = [], []
    for run in runs:
        odo_rng, ir_rng = noise_generators(seed, run)
        odo.append(odo_rng.standard_normal(n_steps))
        ir.append(ir_rng.standard_normal(n_steps))
    return np.array(odo).T, np.array(ir).T


def simulate(scenario: PaperScenario, params: RigParams, seed: int, run: int = 0) -> Log:
    """Run the interconnected rig once through :func:`control.input_output_response`.

    Returns
    -------
    Log
        Single-run log with the reference position and the true noise variance.
    """
    time, accel = scenario.drive()
    odo_noise, ir_noise = _unit_noise(seed, [run], time.size)
    response = control.input_output_response(
        rig_system(params, scenario.dt_s), time, np.vstack([accel, odo_noise[:, 0], ir_noise[:, 0]]),
        X0=[scenario.start_m, 0.0])
    y = dict(zip(response.output_labels, response.outputs))
    return Log(time, y["v_odo"], y["ir_voltage"], y["x_ref"],
               ir_distance_variance(y["x"], params.sensor, params.table))


class Trajectory(NamedTuple):
    """The cart's noise-free motion: time (s), position (m), velocity (m/s), shape (T,)."""

    time_s: np.ndarray
    x_m: np.ndarray
    v_mps: np.ndarray


def trajectory(scenario: PaperScenario) -> Trajectory:
    """The cart's motion under the scenario's drive, from the python-control cart model."""
    time, accel = scenario.drive()
    response = control.forced_response(cart_system(scenario.dt_s), time, accel,
                                       X0=[scenario.start_m, 0.0])
    return Trajectory(time, response.outputs[0], response.outputs[1])


def simulate_batch(scenario: PaperScenario, params: RigParams, seed: int, runs: int, first: int = 0) -> Log:
    """Runs ``first .. first+runs-1`` of a study seeded ``seed``, as one batch log of shape (T, runs)."""
    runs = int(runs)
    if runs < 1:
        raise InputValueError(f"runs must be at least 1, got {runs}")
    path = trajectory(scenario)
    odo_noise, ir_noise = _unit_noise(seed, range(first, first + runs), path.time_s.size)
    x = np.repeat(path.x_m[:, None], runs, axis=1)
    v = path.v_mps[:, None]
    return Log(
        path.time_s,
        odometry_velocity(v, odo_noise, params.odometry.checked()),
        ir_reading(x, ir_noise, params.sensor, params.table),
        encoder_reading(x, check_scalar("encoder_resolution_m", params.encoder_resolution_m, positive=True)),
        ir_distance_variance(x, params.sensor, params.table),
    )
