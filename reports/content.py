"""Everything a report shows, computed once: calibration, study, noise levels, robot, replay, gains, co-simulation,
several sensors in one filter.

:func:`build_content` runs the analyses and returns one immutable
:class:`ReportContent`; the document only lays it out. Every section is computed or
the report fails with the reason: a co-simulation that cannot run is an error of the
report (its :class:`~ikf.core.errors.CosimError` message), never a section left out.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import numpy as np

from ikf.core.noise import bin_distance_edges, bin_r, branch_readings
from ikf.core.scenarios import PaperScenario, RobotScenario
from ikf.estimation.study import FilterSummary, ReplayResult, StudyConfig, StudyResult, replay, run_study
from ikf.estimation.tuning import scaled_table
from ikf.core.errors import CalibrationError, CosimError, ModelError, ReportError
from ikf.models.calibration import CalibrationResult, calibrate
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.core.readings import ir_reading
from ikf.models.rig import RigParams
from ikf.core.sensor import SensorCurve
from ikf.reports.provenance import Provenance

#: Second word of the calibration stream's seed entropy: ``SeedSequence([seed, this])``.
CALIBRATION_STREAM = 0x63616C  # "cal"
#: Synthetic calibration samples per bin: the paper's 30,000, or fewer with ``--quick``.
CALIBRATION_SAMPLES = 30_000
QUICK_CALIBRATION_SAMPLES = 3_000
#: Monte Carlo runs with ``--quick`` unless ``--seeds`` is given.
QUICK_RUNS = 20
#: Filters whose covariance truthfulness section 8 shows.
TRUTH_FILTERS = ("conventional", "proposed", "oracle")
#: The fold-back stretch sampled below the branch, as a fraction of its near end.
FOLDBACK_FRACTION = 0.5
#: Monte Carlo runs of the robot scenario (section 6): the study's runs, at most this many
#: (a run is 6,800 steps; 100 runs put the paired RMSE differences' 95 % intervals near
#: +-0.05 cm, and cost about 4 s).
ROBOT_RUNS = 100
#: Noise scales of section 5 (the noise table's std times each), with the study's runs each.
NOISE_SCALES = (1.0, 2.0, 3.0, 4.0)
#: Monte Carlo runs of the multi-sensor course (section 10): the study's runs, at most this many
#: (a run is 2,451 steps with four sensors; 20 runs, with the best constant R per sensor
#: searched on them, cost about 4 s).
FUSED_RUNS = 20
#: Filters whose run 0 section 6's figure draws, the last on top (the proposed filter's screening marks the readings).
ROBOT_TRACE_FILTERS = ("conventional", "proposed_no_gate", "proposed")


class LogInput(NamedTuple):
    """A recorded log given with ``--log``: the log, its path and the column names."""

    log: Log
    path: str
    columns: dict[str, str]


class ReportInputs(NamedTuple):
    """What a report is made from.

    Attributes
    ----------
    sensor, table : SensorCurve, NoiseTable
        The sensor model (built-in or from ``--table``).
    table_path : str or None
    log : LogInput or None
    runs, seed : int
        Monte Carlo runs and root seed of the study.
    quick : bool
        Fewer calibration samples (and runs, unless given).
    workdir : str or None
        Where the co-simulation's FMUs are built and unpacked, in a temporary folder removed
        afterwards (the report's own folder); None: :func:`ikf.io.cache_folder`. Not content.
    """

    sensor: SensorCurve
    table: NoiseTable
    table_path: str | None
    log: LogInput | None
    runs: int
    seed: int
    quick: bool
    workdir: str | None = None


class CalibrationDemo(NamedTuple):
    """Synthetic calibration samples and what :func:`ikf.models.calibration.calibrate` made of them.

    Attributes
    ----------
    distance_m, voltage_v : ndarray, shape (n,)
        The samples, in the order the cart recorded them (distance increasing).
    result : CalibrationResult
    samples_per_bin : int
    seed_entropy : tuple of int
        ``numpy.random.SeedSequence`` entropy of the generator that drew them.
    """

    distance_m: np.ndarray
    voltage_v: np.ndarray
    result: CalibrationResult
    samples_per_bin: int
    seed_entropy: tuple[int, int]


class RunTrace(NamedTuple):
    """Run 0 of a study as a figure draws it: arrays of shape (T,), SI.

    Attributes
    ----------
    time_s, truth_m, dead_reckoning_m : ndarray
    reading_m : ndarray
        Each reading inverted as acceptance by prediction sees it (valid branch, its far
        end extrapolated), m; NaN where there is none (dropped, or above the branch).
    status : ndarray of int8
        How the proposed filter (with its gate) screened each reading
        (:data:`ikf.core.kalman.USED`, :data:`~ikf.core.kalman.GATED`, ...).
    estimates_m, sigma_m : dict of str to ndarray
        Position estimate and the filter's own standard deviation of its error, per filter.
    """

    time_s: np.ndarray
    truth_m: np.ndarray
    dead_reckoning_m: np.ndarray
    reading_m: np.ndarray
    status: np.ndarray
    estimates_m: dict[str, np.ndarray]
    sigma_m: dict[str, np.ndarray]


class RobotStudy(NamedTuple):
    """Section 6: the robot scenario's Monte Carlo study and its run 0.

    ``result`` is the study as ``ikf simulate --scenario robot`` computes it, without the
    time series of its runs (its ``estimates`` are left out: run 0's are in ``trace``);
    ``tuned`` as ``ikf simulate --scenario robot --tune --model scale`` does (the process
    model fitted on the first runs' readings, the scale-error state), likewise without them.
    """

    result: StudyResult
    trace: RunTrace
    tuned: StudyResult | None = None


class NoiseLevel(NamedTuple):
    """Section 5: the paper's study with the noise table's std scaled by ``scale``.

    Attributes
    ----------
    scale : float
    std_v : tuple of float
        The scaled table's lowest and highest std, V.
    filters : dict of str to FilterSummary
        The study's filters (as ``ikf simulate --noise-scale`` gives them).
    runs : int
    """

    scale: float
    std_v: tuple[float, float]
    filters: dict[str, FilterSummary]
    runs: int


class GainAnalysis(NamedTuple):
    """Section 8: steady-state gains per bin, switching transients, covariance truthfulness.

    ``truthfulness`` is None for a single run (it needs a Monte Carlo batch).
    """

    table: Any
    transients: np.ndarray
    truthfulness: Any


class Cosimulation(NamedTuple):
    """Section 9: the co-simulated run and the identity of its FMUs.

    Attributes
    ----------
    result : ikf.cosim.master.CosimResult
    identities : tuple of (instance, file name, model name, FMI version, GUID)
    reference : StudyResult
        Run 0 of the section 4 study in process, with the estimator FMU's default update
        (``ikf run``'s), for the comparison.
    """

    result: Any
    identities: tuple[tuple[str, str, str, str, str], ...]
    reference: Any = None


class FusedTrace(NamedTuple):
    """Run 0 of the multi-sensor course as a figure draws it: arrays (T,) or (T, S), SI.

    Attributes
    ----------
    time_s, truth_m, dead_reckoning_m, estimate_m, sigma_m : ndarray, shape (T,)
        The fused proposed filter's estimate and its own standard deviation, m.
    reading_m : ndarray, shape (T, S)
        Each sensor's readings inverted as acceptance by prediction sees them, m (NaN: none).
    status : ndarray of int8, shape (T, S)
        How the fused proposed filter screened each reading.
    """

    time_s: np.ndarray
    truth_m: np.ndarray
    dead_reckoning_m: np.ndarray
    estimate_m: np.ndarray
    sigma_m: np.ndarray
    reading_m: np.ndarray
    status: np.ndarray


class LagFit(NamedTuple):
    """Section 10's lags: ``tune_fused`` on run 0 of the course, no truth used.

    Attributes
    ----------
    fit : ikf.estimation.tuning.TunedFused
        The lags fitted (``fit="lag"``: the drive's and each sensor's, Q and R at their defaults).
    true_drive_lag_s : float
        The simulated drive's lag, s.
    true_lag_s : dict of str to float
        Each simulated sensor's lag, s.
    default, tuned : ikf.estimation.fusion.FusedResult
        Run 0 replayed as ``ikf run --sensor ...`` does: every lag 0 (no ``--lag``), and
        with the fit (``--tuned``); both from the default start, no best-constant search.
    """

    fit: Any
    true_drive_lag_s: float
    true_lag_s: dict
    default: Any
    tuned: Any


class FusedCourse(NamedTuple):
    """Section 10: the multi-sensor course (``ikf simulate --sensor default``), run 0, gains, lags.

    Attributes
    ----------
    result : ikf.estimation.fusion.FusedResult
        The Monte Carlo study exactly as :func:`ikf.api.simulate_fused` computes it.
    runs, seed : int
        Its Monte Carlo runs and root seed.
    sensor_set : tuple of (name, kind, lag_s)
        The simulated sensors (:data:`ikf.estimation.fusion.DEFAULT_SENSOR_SET`).
    trace : FusedTrace
    gains : list of ikf.estimation.fusion.SpanGain
        Steady state per distance span at the study's median Q.
    lags : LagFit
    tuned : ikf.estimation.fusion.FusedResult
        The same study as ``ikf simulate --sensor default --tune``: the process model fitted
        on the runs by ``ikf tune`` (no truth), every filter with it.
    """

    result: Any
    runs: int
    seed: int
    sensor_set: tuple
    trace: FusedTrace
    gains: list
    lags: LagFit
    tuned: Any = None


class ReportContent(NamedTuple):
    """All the figures and tables of one report, computed."""

    inputs: ReportInputs
    calibration: CalibrationDemo
    study: StudyResult
    noise_levels: tuple[NoiseLevel, ...]
    robot: RobotStudy
    replay: ReplayResult | None
    gains: GainAnalysis
    cosim: Cosimulation
    fusion: FusedCourse
    provenance: Provenance


def check_model(sensor: SensorCurve, table: NoiseTable, where: str) -> np.ndarray:
    """Each bin's R (m^2); :class:`ReportError` naming ``where`` if the table misfits the sensor."""
    try:
        return bin_r(sensor, table)
    except ModelError as exc:
        raise ReportError(f"{where}: {exc}") from None


def calibration_distances(sensor: SensorCurve, table: NoiseTable, per_bin: int,
                          rng: np.random.Generator) -> np.ndarray:
    """Reference distances (m) of a slow sweep along the rail, ``per_bin`` samples per bin.

    The cart's speed is set per bin so that each voltage bin gets ``per_bin`` samples, as
    in the paper; the stretches beyond the table's span (to the branch's far end) and
    below it (into the fold-back region, if the sensor has one) are swept at the speed of
    the neighbouring bin.
    """
    l_min, l_max = sensor.distance_span_m
    edges_d = np.sort(bin_distance_edges(sensor, table))  # increasing
    near = l_min * FOLDBACK_FRACTION if sensor.foldback_distance_m.size else edges_d[0]
    bounds = np.concatenate([[near], edges_d, [l_max]])
    density = per_bin / np.diff(edges_d)  # samples per metre, nearest bin first
    density = np.concatenate([[density[0]], density, [density[-1]]])
    counts = np.round(np.diff(bounds) * density).astype(int)
    parts = [rng.uniform(lo, hi, n) for lo, hi, n in zip(bounds[:-1], bounds[1:], counts) if n > 0]
    return np.sort(np.concatenate(parts))


def calibration_demo(sensor: SensorCurve, table: NoiseTable, seed: int, per_bin: int) -> CalibrationDemo:
    """Synthesise calibration samples from the sensor model and calibrate on them.

    The readings are the rig's IR model (:func:`ikf.core.readings.ir_reading`): the curve plus
    the table's noise. Calibrating on them shows what the paper's procedure recovers.
    """
    entropy = (int(seed), CALIBRATION_STREAM)
    rng = np.random.default_rng(np.random.SeedSequence(list(entropy)))
    distance = calibration_distances(sensor, table, per_bin, rng)
    voltage = ir_reading(distance, rng.standard_normal(distance.size), sensor, table)
    try:
        result = calibrate(distance, voltage, edges_v=table.edges_v, name="calibrated on synthetic samples",
                           source="synthetic calibration samples of this report")
    except CalibrationError as exc:
        raise ReportError(f"the synthetic calibration failed: {exc}") from None
    distance.setflags(write=False)
    voltage.setflags(write=False)
    return CalibrationDemo(distance, voltage, result, per_bin, entropy)


def study(inputs: ReportInputs, scenario: PaperScenario | RobotScenario = PaperScenario(),
          runs: int | None = None, noise_scale: float = 1.0, tune: bool = False,
          error_model: str = "random-walk") -> StudyResult:
    """A Monte Carlo study exactly as ``ikf simulate`` runs it (same defaults).

    ``scenario``, ``runs`` (default: the report's), ``noise_scale``, ``tune`` and
    ``error_model`` as ``ikf simulate --scenario``, ``--seeds``, ``--noise-scale``, ``--tune``
    and ``--model`` take them.
    """
    table = scaled_table(inputs.table, noise_scale ** 2)
    return run_study(StudyConfig(RigParams(inputs.sensor, table), scenario=scenario,
                                 runs=inputs.runs if runs is None else runs, seed=inputs.seed, tune=tune,
                                 error_model=error_model))


def noise_levels(inputs: ReportInputs, paper: StudyResult) -> tuple[NoiseLevel, ...]:
    """Section 5: the paper's study at each of :data:`NOISE_SCALES` (x1 is ``paper`` itself)."""
    levels = []
    for scale in NOISE_SCALES:
        result = paper if scale == 1.0 else study(inputs, noise_scale=scale)
        std = result.config.rig.table.std_v
        levels.append(NoiseLevel(scale, (float(std.min()), float(std.max())), result.filters, result.config.runs))
    return tuple(levels)


def run_trace(result: StudyResult, names: tuple[str, ...] = ROBOT_TRACE_FILTERS) -> RunTrace:
    """Run 0 of ``result`` for a figure (see :class:`RunTrace`)."""
    log, rig = result.log, result.config.rig
    run0 = (lambda a: a[:, 0]) if log.n_runs is not None else (lambda a: a)
    table = result.config.table if result.config.table is not None else rig.table
    readings = branch_readings(run0(log.voltage_v), rig.sensor, table).observations.distance_m
    proposed = result.estimates["proposed"]
    status = proposed.result.status
    return RunTrace(log.time_s, run0(log.x_ref_m), run0(proposed.x_dr_m), readings,
                    run0(status) if status is not None else np.zeros(log.n_steps, dtype=np.int8),
                    {name: run0(result.estimates[name].x_hat_m) for name in names},
                    {name: run0(result.estimates[name].sigma_m) for name in names})


def robot_study(inputs: ReportInputs) -> RobotStudy:
    """Section 6: ``ikf simulate --scenario robot`` with the report's seed and at most :data:`ROBOT_RUNS` runs."""
    runs = min(inputs.runs, ROBOT_RUNS)
    result = study(inputs, RobotScenario(), runs=runs)
    tuned = study(inputs, RobotScenario(), runs=runs, tune=True, error_model="scale")
    return RobotStudy(result._replace(estimates={}), run_trace(result), tuned._replace(estimates={}))


def replay_log(inputs: ReportInputs) -> ReplayResult | None:
    """The recorded log through both filters, as ``ikf run`` does; None without ``--log``."""
    if inputs.log is None:
        return None
    return replay(inputs.log.log, inputs.sensor, inputs.table)


def gain_analysis(inputs: ReportInputs, result: StudyResult) -> GainAnalysis:
    """Section 6: steady-state gains per bin, switching transients, covariance truthfulness."""
    from ikf.estimation.steady_state import gain_table, switching_transients
    from ikf.estimation.truthfulness import covariance_truthfulness

    gains = gain_table(inputs.sensor, inputs.table, result.q_m2, dt_s=result.config.scenario.dt_s,
                       r_conventional_m2=result.r_conventional_m2)
    truth = None
    if result.config.runs >= 2:
        truth = covariance_truthfulness(result, TRUTH_FILTERS)
    return GainAnalysis(gains, np.asarray(switching_transients(gains)), truth)


def cosimulation(inputs: ReportInputs) -> Cosimulation:
    """Section 7: the paper's scenario as a co-simulation of the FMUs.

    The FMUs are built into a temporary folder in ``inputs.workdir`` (else the cache
    folder) and read back for their identity before it is removed.

    Raises
    ------
    ReportError
        If the co-simulation fails, with its message.
    """
    from ikf.cosim.build import fmu_identity
    from ikf.cosim.setups import paper_cosim

    from ikf.io import scratch_folder

    with scratch_folder(inputs.workdir, "ikf-report-cosim-") as workdir:
        try:
            result = paper_cosim(inputs.seed, workdir, run=0, sensor=inputs.sensor, table=inputs.table)
        except CosimError as exc:
            raise ReportError(f"the co-simulation section failed: {exc}") from exc
        identities = []
        for spec in result.system.fmus:
            found = fmu_identity(spec.path)
            model = f"{found['model_name']} ({'native C' if found['native'] else 'Python'})"
            identities.append((spec.name, spec.path.name, model, found["fmi_version"], found["guid"]))
    # The estimator FMUs run with their start values: the update run and simulate default to, as the twin.
    reference = run_study(StudyConfig(RigParams(inputs.sensor, inputs.table), runs=1, seed=inputs.seed))
    return Cosimulation(result, tuple(identities), reference)


def fused_trace(result) -> FusedTrace:
    """Run 0 of a fused study for a figure (see :class:`FusedTrace`)."""
    from ikf.estimation.fusion import prepare

    log, fused = result.log, result.estimates["proposed"]
    run0 = (lambda a: a[..., 0]) if log.v_odo_mps.ndim == 2 else (lambda a: a)
    readings = np.stack([branch.observations.distance_m for _, branch in prepare(log, result.channels)], axis=1)
    return FusedTrace(log.time_s, run0(log.x_ref_m), run0(fused.x_dr_m), run0(fused.x_hat_m), run0(fused.sigma_m),
                      run0(readings), run0(fused.result.status))


def run_of(log, run: int):
    """Run ``run`` of a batch :class:`~ikf.estimation.fusion.FusedLog` as a one-run log (a recorded log's shape)."""
    from ikf.estimation.fusion import FusedLog

    pick = (lambda d: None if d is None else {k: v[:, run] for k, v in d.items()})
    return FusedLog(log.time_s, log.v_odo_mps[:, run], pick(log.readings), log.x_ref_m[:, run], pick(log.r_true_m2))


def lag_fit(log, channels, sensor_set) -> LagFit:
    """Section 10's lags: run 0 of ``log`` as a user's log, its lags fitted by ``tune_fused`` (see :class:`LagFit`)."""
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation import fusion
    from ikf.estimation.study import speed_q
    from ikf.estimation.tuning import apply_fused_fit, tune_fused

    one = run_of(log, 0)
    plain = tuple(c._replace(lag_s=0.0) for c in channels)  # `ikf run --sensor ...` without --lag
    x0, p0, _ = fusion.fused_start(one, plain, fusion.prepare(one, plain))  # as `ikf tune` starts
    fit = tune_fused(one, plain, x0, p0, gate=DEFAULT_GATE, fit="lag")
    default = fusion.fuse(one, plain, q_m2=speed_q(one.v_odo_mps, one.time_s), search=False)
    fitted = apply_fused_fit(one, plain, fit)
    tuned = fusion.fuse(fitted.log, fitted.channels, q_m2=fitted.q_m2, search=False)
    return LagFit(fit, float(fusion.course_scenario().lag_s), {name: float(lag) for name, _, lag in sensor_set},
                  default, tuned)


def fused_course(inputs: ReportInputs) -> FusedCourse:
    """Section 10: ``ikf simulate --sensor default`` with the report's seed and at most :data:`FUSED_RUNS` runs.

    The same studies as :func:`ikf.api.simulate_fused` (which the report may not import),
    :func:`ikf.estimation.fusion.course_study`: each sensor of the default set calibrated
    from its own simulated sweep, the course's runs, the start known (the truth's, prior
    variance 1e-4 m^2), the oracle and the best constant R per sensor; once with the
    default process model, once tuned on the runs (``--tune``).
    """
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation import fusion

    runs = min(inputs.runs, FUSED_RUNS)
    sensor_set = fusion.DEFAULT_SENSOR_SET
    channels = fusion.calibrated_channels(sensor_set, inputs.seed)
    result = fusion.course_study(sensor_set, inputs.seed, runs, gate=DEFAULT_GATE)
    tuned = fusion.course_study(sensor_set, inputs.seed, runs, gate=DEFAULT_GATE, tuned=True)
    return FusedCourse(result, runs, inputs.seed, tuple(sensor_set), fused_trace(result),
                       fusion.span_gains(channels, result.q_m2),
                       lag_fit(result.log, channels, sensor_set), tuned)


#: The computing steps, in order, with the label the progress bar shows.
STEPS: tuple[tuple[str, str], ...] = (
    ("cosim", "co-simulation"),  # first: the step that can fail on a machine (FMUs, a C compiler) fails fast
    ("calibration", "synthetic calibration"),
    ("study", "Monte Carlo study"),
    ("noise", "Table 1 analog by noise level"),
    ("robot", "robot scenario"),
    ("replay", "replay of the log"),
    ("gains", "gain analysis"),
    ("fusion", "several sensors in one filter"),
)


def build_content(inputs: ReportInputs, provenance: Provenance,
                  tick: Callable[[str], None] = lambda label: None) -> ReportContent:
    """Run every analysis of the report.

    Parameters
    ----------
    inputs : ReportInputs
    provenance : Provenance
    tick : callable
        Called with a label before each step (the progress bar).
    """
    check_model(inputs.sensor, inputs.table, inputs.table_path or "the built-in sensor model")
    per_bin = QUICK_CALIBRATION_SAMPLES if inputs.quick else CALIBRATION_SAMPLES
    tick(STEPS[0][1])
    cosim = cosimulation(inputs)
    tick(STEPS[1][1])
    calibration = calibration_demo(inputs.sensor, inputs.table, inputs.seed, per_bin)
    tick(f"{STEPS[2][1]} ({inputs.runs} runs)")
    result = study(inputs)
    tick(f"{STEPS[3][1]} (x{', x'.join(f'{k:g}' for k in NOISE_SCALES[1:])}, {inputs.runs} runs each)")
    levels = noise_levels(inputs, result)
    tick(f"{STEPS[4][1]} ({min(inputs.runs, ROBOT_RUNS)} runs, default and tuned)")
    robot = robot_study(inputs)
    tick(STEPS[5][1])
    replayed = replay_log(inputs)
    tick(STEPS[6][1])
    gains = gain_analysis(inputs, result)
    tick(f"{STEPS[7][1]} ({min(inputs.runs, FUSED_RUNS)} runs, lags tuned on run 0)")
    fused = fused_course(inputs)
    return ReportContent(inputs, calibration, result, levels, robot, replayed, gains, cosim, fused, provenance)
