"""Example data to try every command on before a rig exists (``ikf example``).

The files are what the README's commands read, written from the project's simulators as a
rig's logger would write them (rows in time order, empty cells where a reading is missing):

- ``samples.csv`` (``t``, ``enc_m``, ``ir_v``): a calibration sweep of a GP2Y0A02YK0F
  (:func:`ikf.models.sweeps.sweep`: fold-back start, far-end floor, spikes, ADC steps, a rig
  that speeds up and stops);
- ``experiment.csv`` (``t``, ``v_odo``, ``ir_v``, ``enc_m``): the robot scenario with the same
  sensor (:func:`ikf.estimation.study.simulate_robot`: a commanded velocity with a lag and a
  scale error, fold-back visits, spikes, dropouts);
- ``course-sweep.csv`` (``t``, ``laser_m``, ``ir21``, ``ir710``, ``us1``): a course rig's
  calibration track over 0.04-3.4 m, a GP2Y0A21YK, a GP2Y0A710K0F and an ultrasonic ranger
  read from the same distances;
- ``course.csv`` (``t``, ``v_cmd``, ``laser_m``, ``ir21``, ``ir710``, ``us1``): one run of the
  multi-sensor course (:func:`ikf.estimation.fusion.simulate_course`), the ranger lagging by
  :data:`SONAR_LAG_S`.

Every draw comes from ``numpy.random.Generator`` streams of the seed given.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

#: The ranger's lag in the course log, s (what ``--lag sonar=...`` tells the filter, or ``ikf tune`` finds).
SONAR_LAG_S = 0.3
#: The course's sensors: column, sweep kind, lag (s).
COURSE_SENSORS = (("ir21", "GP2Y0A21YK", 0.0), ("ir710", "GP2Y0A710K0F", 0.0), ("us1", "ultrasonic", SONAR_LAG_S))
#: The course rig's calibration track, m: into the near sensor's fold-back, beyond the far one's floor.
COURSE_TRACK_M = (0.04, 3.4)
COURSE_SWEEP_ROWS = 6000


#: The files :func:`write_examples` writes, in order.
FILE_NAMES = ("samples.csv", "experiment.csv", "course-sweep.csv", "course.csv")


class ExampleFiles(NamedTuple):
    """The files :func:`write_examples` wrote."""

    samples: Path
    experiment: Path
    course_sweep: Path
    course: Path


def _cell(value: float, digits: int) -> str:
    return "" if not np.isfinite(value) else f"{value:.{digits}f}"


def _write(path: Path, columns: dict[str, tuple[np.ndarray, int]]) -> Path:
    """A CSV of equally long columns, each with its number of decimals; NaN as an empty cell."""
    names = list(columns)
    rows = [",".join(names)]
    arrays = [(np.asarray(a, dtype=float), d) for a, d in columns.values()]
    rows += [",".join(_cell(a[k], d) for a, d in arrays) for k in range(arrays[0][0].size)]
    from ikf.io import atomic_open

    with atomic_open(path) as handle:
        handle.write(("\n".join(rows) + "\n").encode())
    return path


def write_examples(folder, seed: int = 0) -> ExampleFiles:
    """Write the example files into ``folder`` (created if missing); see the module's text.

    Parameters
    ----------
    folder : path-like
    seed : int
        Root of every random stream (the same seed writes the same bytes).

    Returns
    -------
    ExampleFiles
    """
    from ikf.core.scenarios import RobotScenario
    from ikf.estimation.fusion import simulate_course
    from ikf.estimation.study import simulate_robot
    from ikf.models.defaults import default_noise_table, default_sensor
    from ikf.models.sweeps import DROPOUT_FRACTION, SAMPLE_RATE_HZ, rig_track, sweep, sweep_models

    from ikf.core.errors import InputValueError

    folder = Path(folder)
    there = [name for name in FILE_NAMES if (folder / name).exists()]
    if there:  # a user's own log of the same name is never overwritten
        raise InputValueError(f"{folder / there[0]} exists; ikf example does not overwrite files: give -o a new folder")
    folder.mkdir(parents=True, exist_ok=True)
    sw = sweep("GP2Y0A02YK0F", np.random.default_rng([seed, 0]))
    t = np.arange(sw.distance_m.size) / SAMPLE_RATE_HZ
    samples = _write(folder / "samples.csv", {"t": (t, 3), "enc_m": (sw.distance_m, 4), "ir_v": (sw.reading, 4)})

    robot = simulate_robot(RobotScenario(), default_sensor(), default_noise_table(), seed, runs=1)
    experiment = _write(folder / "experiment.csv", {
        "t": (robot.time_s, 3), "v_odo": (robot.v_odo_mps[:, 0], 5), "ir_v": (robot.voltage_v[:, 0], 4),
        "enc_m": (robot.x_ref_m[:, 0], 5)})

    rng = np.random.default_rng([seed, 1])
    distance = rig_track(COURSE_SWEEP_ROWS, COURSE_TRACK_M, rng)
    models = sweep_models()
    track = {"t": (np.arange(distance.size) / SAMPLE_RATE_HZ, 3), "laser_m": (distance, 4)}
    for name, kind, _ in COURSE_SENSORS:
        model = models[kind]
        track[name] = (model.read(model.clean(distance), rng, DROPOUT_FRACTION)[0], 4)
    course_sweep = _write(folder / "course-sweep.csv", track)

    course = simulate_course(COURSE_SENSORS, seed=seed, runs=1)
    columns = {"t": (course.time_s, 3), "v_cmd": (course.v_odo_mps[:, 0], 5), "laser_m": (course.x_ref_m[:, 0], 4)}
    columns.update({name: (course.readings[name][:, 0], 4) for name, _, _ in COURSE_SENSORS})
    return ExampleFiles(samples, experiment, course_sweep, _write(folder / "course.csv", columns))
