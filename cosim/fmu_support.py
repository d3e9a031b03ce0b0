"""What the Python FMU slaves share: variable registration with units, the complete
modelDescription, guarded calls, state snapshots and the seeded noise stream.

This module travels inside every Python FMU (as a resource, beside the slave script), so
it imports only NumPy and pythonfmu. pythonfmu finds a slave class by the literal line
``class Name(Fmi2Slave):``, so the slaves cannot share a base class; they share these
functions instead, and the FMI calling-sequence state machine as a class decorator
(:func:`follows_calling_sequence`).

Why the guards: pythonfmu 0.7.0 turns *any* Python exception into ``fmi2Fatal`` and
releases the Python instance while the C wrapper still points at it, which can crash the
host later. A slave therefore never lets an exception out: it logs the problem with
status error (naming the parameter or input) and refuses the step (``do_step`` returns
False, which pythonfmu reports as ``fmi2Discard``).
"""

from __future__ import annotations

import functools
import json
import math
import traceback
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from ikf.core.kalman import DRIFT_PRIORS, ERROR_MODELS
from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status
from pythonfmu.fmi2slave import Fmi2Slave

#: Name of the build-time configuration file in the FMU's resources folder.
CONFIG_FILE = "ikf_fmu.json"

#: SI base-unit exponents of every unit an ikf FMU uses (FMI 2.0 UnitDefinitions).
UNITS = {
    "m": {"m": 1},
    "s": {"s": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "m2": {"m": 2},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
}

PARAMETER = Fmi2Causality.parameter
INPUT = Fmi2Causality.input
OUTPUT = Fmi2Causality.output
FIXED = Fmi2Variability.fixed
TUNABLE = Fmi2Variability.tunable
DISCRETE = Fmi2Variability.discrete
CONTINUOUS = Fmi2Variability.continuous


def read_config(slave: Fmi2Slave) -> dict:
    """The JSON the build wrote into the FMU's resources folder; sets the slave's GUID from it."""
    config = json.loads((Path(slave.resources) / CONFIG_FILE).read_text(encoding="utf-8"))
    if "guid" in config:  # deterministic (a digest of the FMU's content), not pythonfmu's uuid1
        slave.guid = config["guid"]
    return config


def register(slave: Fmi2Slave, kind: str, name: str, *, causality, variability, getter, setter=None,
             unit: str | None = None, description: str | None = None) -> None:
    """Register one scalar variable with explicit getter/setter and remember its unit.

    Outputs get ``initial="calculated"``; parameters ``initial="exact"`` (their start is
    read from the getter when the model description is written).
    """
    cls = {"Real": Real, "Integer": Integer, "Boolean": Boolean}[kind]
    initial = Fmi2Initial.calculated if causality == OUTPUT else (
        Fmi2Initial.exact if causality == PARAMETER else None)
    var = cls(name, causality=causality, variability=variability, initial=initial,
              description=description, getter=getter, setter=setter)
    slave.register_variable(var, nested=False)
    if unit is not None:
        slave.__dict__.setdefault("_units", {})[name] = unit


_CAST = {"Real": float, "Integer": int, "Boolean": bool}


def register_attribute(slave: Fmi2Slave, kind: str, name: str, **options) -> None:
    """Register a variable held in the slave attribute of the same name (cast on set)."""
    cast = _CAST[kind]
    register(slave, kind, name, getter=lambda: getattr(slave, name),
             setter=lambda value: setattr(slave, name, cast(value)), **options)


def model_description(slave: Fmi2Slave, root: Element, dependencies: dict[str, list[str]]) -> Element:
    """Complete pythonfmu's modelDescription: units, UnitDefinitions and ModelStructure.

    pythonfmu writes neither units nor InitialUnknowns, and lists outputs without their
    dependencies; a master needs those to order the units at a communication point.

    Parameters
    ----------
    slave : Fmi2Slave
    root : Element
        What :meth:`Fmi2Slave.to_xml` produced.
    dependencies : dict
        ``{output name: [input names its value depends on directly]}``; an output
        missing here depends on no input (no direct feedthrough).
    """
    units = slave.__dict__.get("_units", {})
    by_name = {v.name: v for v in slave.vars.values()}
    index = {}
    for i, element in enumerate(root.find("ModelVariables"), start=1):
        name = element.get("name")
        index[name] = i
        if name in units:
            element[0].set("unit", units[name])
        if element[0].tag == "Real" and element[0].get("start") is not None:
            # pythonfmu writes 16 digits; the shortest repr round-trips exactly.
            element[0].set("start", repr(float(by_name[name].getter())))
    used = sorted(set(units.values()))
    if used:
        definitions = Element("UnitDefinitions")
        for unit in used:
            SubElement(SubElement(definitions, "Unit", name=unit), "BaseUnit",
                       {k: str(v) for k, v in UNITS[unit].items()})
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, definitions)
    old = root.find("ModelStructure")
    root.remove(old)
    structure = SubElement(root, "ModelStructure")
    outputs = [v for v in slave.vars.values() if v.causality == OUTPUT]
    if outputs:
        node = SubElement(structure, "Outputs")
        for v in outputs:
            deps = " ".join(str(index[d]) for d in dependencies.get(v.name, []))
            SubElement(node, "Unknown", index=str(index[v.name]), dependencies=deps)
        node = SubElement(structure, "InitialUnknowns")
        for v in outputs:
            SubElement(node, "Unknown", index=str(index[v.name]))
    return root


def log_error(slave: Fmi2Slave, message: str) -> None:
    """Log ``message`` with status error (category logStatusError)."""
    slave.log(message, Fmi2Status.error)


#: The FMI 2.0 co-simulation states (FMI 2.0.4, section 4.2.4) of a slave class decorated
#: with :func:`follows_calling_sequence`; ``fmi2DoStep`` is allowed in STEPPING only.
INSTANTIATED, INITIALISATION, STEPPING, TERMINATED = ("instantiated", "initialisation mode", "stepping",
                                                      "terminated")
_NOT_YET = {INSTANTIATED: "before fmi2EnterInitializationMode", INITIALISATION: "in initialisation mode "
            "(call fmi2ExitInitializationMode first)", TERMINATED: "after fmi2Terminate"}


def follows_calling_sequence(cls):
    """Class decorator: the FMI 2.0 calling sequence, checked, on a slave class.

    The slave's state starts as INSTANTIATED at t = 0 s; ``setup_experiment`` sets its
    start time, ``enter_initialization_mode`` and the class's own
    ``exit_initialization_mode`` (wrapped) move it to initialisation mode and stepping,
    ``terminate`` ends it. A call out of that order is logged with status error and
    changes nothing; :func:`guarded_step` refuses a ``fmi2DoStep`` outside stepping or
    whose ``currentCommunicationPoint`` is not the slave's own time. (A decorator, not a
    base class: pythonfmu needs each slave to be a literal ``class Name(Fmi2Slave):``.)
    """
    own_exit = cls.exit_initialization_mode

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if _expect(self, INSTANTIATED, "fmi2SetupExperiment"):
            _set_state(self, INSTANTIATED, start_time)

    def enter_initialization_mode(self):
        if _expect(self, INSTANTIATED, "fmi2EnterInitializationMode"):
            _set_state(self, INITIALISATION)

    @functools.wraps(own_exit)
    def exit_initialization_mode(self):
        if _expect(self, INITIALISATION, "fmi2ExitInitializationMode"):
            _set_state(self, STEPPING)
            own_exit(self)

    def terminate(self):
        _set_state(self, TERMINATED)

    cls.setup_experiment = setup_experiment
    cls.enter_initialization_mode = enter_initialization_mode
    cls.exit_initialization_mode = exit_initialization_mode
    cls.terminate = terminate
    cls._fmi_sequence = True
    return cls


def _state(slave: Fmi2Slave) -> tuple[str, float]:
    return slave.__dict__.get("_fmi_state", INSTANTIATED), slave.__dict__.get("_fmi_time", 0.0)


def _set_state(slave: Fmi2Slave, state: str, time: float | None = None) -> None:
    slave.__dict__["_fmi_state"] = state
    if time is not None:
        slave.__dict__["_fmi_time"] = float(time)


def _expect(slave: Fmi2Slave, state: str, call: str) -> bool:
    """Whether the slave is in ``state``; if not, log why ``call`` is out of the sequence."""
    current = _state(slave)[0]
    if current == state:
        return True
    log_error(slave, f"{slave.instance_name}: {call} {_NOT_YET.get(current, 'after fmi2ExitInitializationMode')} "
                     "is not allowed by the FMI 2.0 calling sequence; ignored")
    return False


def sequence_problem(slave: Fmi2Slave, current_time: float) -> str | None:
    """Why ``fmi2DoStep(current_time)`` is out of the FMI calling sequence, or None.

    A slave whose class is not decorated with :func:`follows_calling_sequence` is not checked.
    """
    if not getattr(slave, "_fmi_sequence", False):
        return None
    state, own = _state(slave)
    if state != STEPPING:
        return f"fmi2DoStep {_NOT_YET[state]} is not allowed by the FMI 2.0 calling sequence"
    if not math.isclose(current_time, own, rel_tol=1e-9, abs_tol=1e-12):
        return (f"fmi2DoStep at currentCommunicationPoint {current_time!r} s, but the FMU is at t = {own!r} s "
                "(each step must start where the last one ended)")
    return None


def guarded_step(slave: Fmi2Slave, advance, current_time: float, step_size: float) -> bool:
    """Run ``advance(current_time, step_size)`` without ever letting an exception out.

    Returns False (``fmi2Discard``: pythonfmu lets a slave return no stronger status
    without dropping the instance) and logs why, with status error, if the call is out of
    the calling sequence (:func:`sequence_problem`), if the step size is not finite and
    positive, if the slave holds unresolved parameter problems, or if ``advance`` fails.
    """
    problem = sequence_problem(slave, current_time)
    if problem is not None:
        log_error(slave, f"{slave.instance_name}: {problem}")
        return False
    if not (math.isfinite(step_size) and step_size > 0):
        log_error(slave, f"{slave.instance_name}: refuses the step size {step_size!r} s at t = "
                         f"{current_time!r} s: the communication step must be finite and > 0")
        return False
    problems = slave.problems()
    if problems:
        for problem in problems:
            log_error(slave, f"{slave.instance_name}: {problem}")
        return False
    try:
        done = bool(advance(current_time, step_size))
        if done:
            slave.__dict__["_fmi_time"] = current_time + step_size
        return done
    except Exception as exc:  # noqa: BLE001 - an exception here would be fmi2Fatal (see module doc)
        # One line with status error (what a master reports), then the traceback with status
        # ok: in the FMU's log for whoever debugs the slave, but not in the error message.
        log_error(slave, f"{slave.instance_name}: step at t = {current_time!r} s failed: {one_line(exc)}")
        slave.log(f"{slave.instance_name}: {traceback.format_exc(limit=3).rstrip()}", Fmi2Status.ok, "logAll")
        return False


def one_line(exc: BaseException) -> str:
    """``Type: message`` of an exception on one line (a multi-line message joined by spaces)."""
    last = traceback.format_exception_only(type(exc), exc)[-1]
    return " ".join(line.strip() for line in last.splitlines() if line.strip()) or type(exc).__name__


def faults(slave: Fmi2Slave) -> list[str]:
    """The slave's recorded fault (a failed output computation or initialisation), as a list."""
    return [slave.__dict__["_fault"]] if "_fault" in slave.__dict__ else []


def guarded_value(slave: Fmi2Slave, what: str, compute) -> float:
    """``compute()``, or NaN if it fails; the failure becomes the slave's fault.

    For output getters: an exception in ``fmi2GetReal`` would be ``fmi2Fatal`` (see the
    module doc); the fault is logged and refuses the next step (see :func:`faults`).
    """
    try:
        return compute()
    except Exception as exc:  # noqa: BLE001 - an exception in fmi2GetReal would be fmi2Fatal
        slave.__dict__["_fault"] = f"computing {what} failed: {one_line(exc)}"
        return math.nan


def guarded_exit_init(slave: Fmi2Slave, start) -> None:
    """Call ``start()`` (which sets the start state) and log every parameter problem found."""
    try:
        start()
    except Exception as exc:  # noqa: BLE001 - see module doc
        slave.__dict__["_fault"] = f"initialisation failed: {one_line(exc)}"
    for problem in slave.problems():
        log_error(slave, f"{slave.instance_name}: {problem}")


def snapshot(slave: Fmi2Slave, internal: dict) -> dict:
    """An FMU state: every parameter and input, plus the slave's internal state."""
    state = {v.name: v.getter() for v in slave.vars.values() if v.causality in (PARAMETER, INPUT)}
    state["_internal"] = internal
    state["_sequence"] = {k: slave.__dict__[k] for k in ("_fmi_state", "_fmi_time") if k in slave.__dict__}
    return state


def restore(slave: Fmi2Slave, state: dict) -> dict:
    """Set parameters and inputs from :func:`snapshot`'s state; returns its internal part."""
    by_name = {v.name: v for v in slave.vars.values()}
    for name, value in state.items():
        if name not in ("_internal", "_sequence"):
            by_name[name].setter(value)
    slave.__dict__.update(state.get("_sequence", {}))
    return state["_internal"]


def finite_or_nan(value) -> float:
    """``float(value)``, NaN for anything that is not a finite number."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return math.nan
    return value if math.isfinite(value) else math.nan


def rng_state(rng) -> dict | None:
    """The bit generator state of a NumPy Generator (JSON-ready), None for no generator."""
    return None if rng is None else rng.bit_generator.state


def rng_from_state(state: dict | None):
    """A NumPy Generator continuing exactly from :func:`rng_state`'s state."""
    if state is None:
        return None
    import numpy as np

    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


class NoiseStream:
    """One seeded stream of standard normals, one draw per sample, with its ``seed``/``run`` parameters.

    The sensor and odometry FMUs each own one: stream ``index`` of ``generators(seed, run)``
    (``ikf.core.readings.noise_generators``: 0 odometry, 1 IR), so that sample ``k`` of a
    co-simulation sees the ``k``-th draw, as ``ikf.models.rig.simulate_batch`` draws them. The
    draw of the current sample is made once, when first needed, and consumed by
    :meth:`advance` whether or not anybody read it. (A helper object, not a base class:
    pythonfmu needs each slave to be a literal ``class Name(Fmi2Slave):``.)
    """

    def __init__(self, generators, index: int):
        self._generators = generators
        self._index = index
        self.seed = 0
        self.run = 0
        self.steps = 0
        self._rng = None  # built from (seed, run) when the first draw is needed
        self._draw = None  # the standard normal of the current sample, drawn once

    def register(self, slave: Fmi2Slave) -> None:
        """Register the ``seed`` and ``run`` parameters (Integer, fixed) on ``slave``."""
        for name, text in (("seed", "root seed of the noise (>= 0)"), ("run", "run number within the seed (>= 0)")):
            register(slave, "Integer", name, causality=PARAMETER, variability=FIXED,
                     getter=lambda name=name: getattr(self, name),
                     setter=lambda value, name=name: self._set(name, value), description=text)

    def _set(self, name: str, value) -> None:
        setattr(self, name, int(value))
        self._rng = self._draw = None

    def problems(self) -> list[str]:
        """What is wrong with ``seed`` and ``run`` (each must be >= 0)."""
        return [f"parameter {name} must be >= 0, got {getattr(self, name)}"
                for name in ("seed", "run") if getattr(self, name) < 0]

    def normal(self) -> float:
        """The standard normal of the current sample."""
        if self._draw is None:
            if self._rng is None:
                self._rng = self._generators(self.seed, self.run)[self._index]
            self._draw = float(self._rng.standard_normal())
        return self._draw

    def restart(self) -> None:
        """Back to the first draw (draws made while previewing outputs in initialisation do not count)."""
        self._rng = self._draw = None
        self.steps = 0

    def advance(self) -> bool:
        """End the sample: its draw is consumed even if nobody read it."""
        self.normal()
        self._draw = None
        self.steps += 1
        return True

    def state(self) -> dict:
        """The stream's position, JSON-ready (for :func:`snapshot`)."""
        return {"rng": rng_state(self._rng), "draw": self._draw, "steps": self.steps}

    def restore(self, internal: dict) -> None:
        """Continue exactly from :meth:`state`'s position."""
        self._rng = rng_from_state(internal["rng"])
        self._draw, self.steps = internal["draw"], int(internal["steps"])


# -- setters that invalidate what the slave computed from the values they set ---------------

def attribute_setter(slave: Fmi2Slave, name: str, forget: tuple, cast=None):
    """A setter of the slave attribute ``name`` (cast by ``cast``, if given) that sets the
    attributes ``forget`` (the slave's caches of what depends on it) to None."""
    def setter(value):
        setattr(slave, name, value if cast is None else cast(value))
        for attribute in forget:
            setattr(slave, attribute, None)
    return setter


def element_setter(slave: Fmi2Slave, values: list, i: int, forget: tuple):
    """A setter of ``values[i]`` (a float) that sets the attributes ``forget`` to None."""
    def setter(value):
        values[i] = float(value)
        for attribute in forget:
            setattr(slave, attribute, None)
    return setter


# -- the fused estimator's noise modes (the Python and the native fused FMUs alike) -----------

#: Values of the fused estimator's ``noise_mode``: each sensor's pooled R (the conventional
#: filter), each sensor's R of the voltage bin its predicted position falls in (the
#: proposed filter), each sensor's continuous noise fit at its predicted position.
FUSED_CONSTANT_R, FUSED_PER_BIN_R, FUSED_CONTINUOUS_R = 0, 1, 2
#: The one-sensor estimators' ``update`` parameter (:data:`ikf.core.kalman.UPDATES`, in order).
UPDATE_TEXT = ("update of the proposed filter (noise_mode 1 or 3), as ikf run --update: 0 distance (the paper's, on "
               "the inverted reading, R in m^2); 1 voltage (in the sensor's own units, linearised at the prediction, "
               "R = sigma_V^2 of the predicted bin, or of the continuous noise fit there); noise modes 0 and 2 always "
               "update in distance")
#: Values of the one-sensor estimators' ``noise_mode`` (the Python and the native FMUs alike).
CONSTANT_R, PER_BIN_R, PER_BIN_BY_READING, CONTINUOUS_R = 0, 1, 2, 3
NOISE_MODE_TEXT = ("measurement noise: 0 constant R_const (conventional); 1 R of the predicted position's voltage bin "
                   "(proposed); 2 R of the reading's voltage bin (paper's literal rule); 3 R of the continuous noise "
                   "fit at the predicted position (proposed, ikf run --r-rule continuous; needs a model with a "
                   "continuous fit)")
#: The descriptions of the one-sensor estimators' continuous-fit parameters (noise mode 3; a
#: :class:`ikf.core.noise_table.NoiseFit`: ``std(x) = exp(p(t))``, ``t`` the span mapped onto [-1, 1]).
FIT_TEXT = ("continuous noise fit (noise_mode 3): coefficient {i} of the polynomial of the log noise std, highest "
            "power first (finite)")
FIT_SPAN_TEXT = ("continuous noise fit (noise_mode 3): {end} of the fitted span of the {what} (finite, "
                 "fit_span[0] < fit_span[1]; beyond it the std stays at the nearer end's)")


def fit_parameters(table: dict) -> list[tuple]:
    """The one-sensor estimators' continuous-fit parameters of a build's noise table (``to_dict``'s):
    ``(name, unit, start, description)`` each, none when the table has no continuous fit."""
    fit = table.get("continuous_std")
    if fit is None:
        return []
    reading = fit.get("variable", "reading") == "reading"
    unit, what = ("V", "noise-free reading") if reading else ("m", "distance")
    rows = [(f"fit_coefficients[{i}]", None, float(c), FIT_TEXT.format(i=i)) for i, c in enumerate(fit["coefficients"])]
    rows += [(f"fit_span[{i}]", unit, float(x), FIT_SPAN_TEXT.format(end=end, what=what))
             for i, (x, end) in enumerate(zip(fit["span"], ("lower end", "upper end")))]
    return rows
FUSED_NOISE_MODE_TEXT = ("measurement noise: 0 each sensor's pooled R (conventional); 1 each sensor's R of the bin "
                         "its predicted position falls in (proposed); 2 each sensor's continuous noise fit at its "
                         "predicted position (proposed, continuous R rule)")


#: The fused estimator's per-sensor outputs: (suffix, FMI type, unit, description).
FUSED_SENSOR_OUTPUTS = (("status", "Integer", None, "0 used, 1 missed, 2 not observable by prediction, 3 off the "
                         "branch while predicted inside, 4 fold-back resolved, 5 rejected by the gate"),
                        ("R", "Real", "m2", "measurement noise variance used (NaN if not used)"),
                        ("K", "Real", None, "Kalman gain of this reading (0 if not used)"),
                        ("innovation", "Real", "m", "z - error estimate before this reading (NaN if not used)"))


#: The one-sensor estimator's ``drive_lag``: the drive follows the commanded ``v_odo`` (``ikf run --drive-lag``).
DRIVE_LAG_TEXT = ("time constant of the drive's first-order lag behind the commanded v_odo, s (>= 0; 0: none); "
                  "dead reckoning and Q's speed term take the lagged velocity, as ikf run --drive-lag")

#: The one-sensor estimator's ``error_model``: its values are the indices of :data:`ikf.core.kalman.ERROR_MODELS`.
ERROR_MODEL_TEXT = ("the error model, as ikf run --model: 0 random walk (the paper's), 1 scale (a drift d of the "
                    "commanded velocity's scale: e' = e + v h d), 2 bias (a velocity bias d, m/s: e' = e + h d)")
DRIFT_Q_TEXT = ("the drift's random-walk variance per second (> 0; error_model 1 or 2): a step of h s adds "
                "drift_q h to its variance")
P_DRIFT0_TEXT = ("prior variance of the drift at the start (>= 0; 0: the error model's default, 0.2^2 for scale, "
                 "0.05^2 (m/s)^2 for bias)")
DRIFT_OUTPUT_TEXT = ("the drift estimate after the update (error_model 1: the fraction of the command not travelled; "
                     "2: m/s; NaN: error_model 0)")


def drift_q_start(config: dict) -> float:
    """The start value of ``drift_q``: the build's ``drift_q_per_s``, else its error model's default."""
    if config.get("drift_q_per_s") is not None:
        return float(config["drift_q_per_s"])
    model = config.get("error_model", "random-walk")
    return float(DRIFT_PRIORS["scale" if model == "random-walk" else model][0])


def drift_prior_variance(error_model: int, p_drift0: float) -> float:
    """The drift's prior variance: ``p_drift0``, or with 0 the error model's (1 scale, 2 bias) default."""
    if p_drift0 > 0:
        return p_drift0
    return DRIFT_PRIORS[ERROR_MODELS[error_model]][1] ** 2


#: The fused estimator's ``q1``: a step's Q grows with the distance dead reckoning travels in it.
Q1_TEXT = ("speed-dependent process noise: a step of h s at v_odo has Q + q1 (v_odo h)^2 (>= 0; 0: constant Q; "
           "ikf run's default is 3)")


def fused_input_text(name: str, curve) -> str:
    """The description of the fused estimator's input ``NAME_voltage``."""
    return f"output of sensor {name} ({curve.name}), {curve.unit}"


def fused_noise_models(curve, table) -> tuple[dict, dict]:
    """One sensor's R rule in each noise mode of the fused estimator, and why it cannot run the others.

    Returns
    -------
    models : dict of int to NoiseModel
        ``ConstantR`` (pooled R), ``BinnedR`` and ``ContinuousR``
        (:func:`ikf.core.noise.continuous_r`), for the modes the sensor's model allows.
    problems : dict of int to str
        For the modes it does not: why (a bin whose R is not finite, no continuous fit).
    """
    import numpy as np

    from ikf.core.errors import IkfError
    from ikf.core.noise import BinnedR, ConstantR, continuous_r, pooled_r

    models, problems = {FUSED_CONSTANT_R: ConstantR(pooled_r(curve, table))}, {}
    for mode, make in ((FUSED_PER_BIN_R, lambda: BinnedR.from_table(curve, table)),
                       (FUSED_CONTINUOUS_R, lambda: continuous_r(curve, table, name="proposed"))):
        try:
            model = make()
        except IkfError as exc:
            problems[mode] = str(exc)
            continue
        if not np.isfinite(model.r_bins).all():
            problems[mode] = "a bin's R is not finite"
        else:
            models[mode] = model
    return models, problems
