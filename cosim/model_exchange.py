"""A model-exchange FMU behind the fixed-step master: integrated by SUNDIALS CVode.

An FMI 2.0 model-exchange FMU computes derivatives, event indicators and event updates;
the importer integrates it. :class:`ModelExchangeStepper` gives such an FMU (one
:class:`~ikf.cosim.fmi.FmuUnit`, instantiated as model exchange) the master's stepping
call, :meth:`~ModelExchangeStepper.do_step` ``(component, now, step, flag) -> status``, the
signature of ``fmi2DoStep``, so the master's loop steps it as it steps a co-simulation
FMU. What a step from ``t`` to ``t + h`` does:

- The inputs the master set at ``t`` are held over the step (zero-order hold, as the
  master feeds a co-simulation FMU). Inputs that changed since the last step are a
  discontinuity: the FMU goes through event mode at ``t`` and the integrator restarts.
- CVode (BDF, variable order and step, dense Newton; SUNDIALS 7 as FMPy ships it,
  :mod:`fmpy.sundials`) integrates the continuous states one internal step at a time
  with the stop time at ``t + h`` (it never steps past a communication point, nor past the
  FMU's next time event), relative tolerance ``rtol``, absolute tolerance ``rtol`` times each
  state's nominal value.
- Time events (``nextEventTime``) are stepped to exactly; state events (an event
  indicator changing sign) are located by CVode's root finding within the internal step;
  a step event (``fmi2CompletedIntegratorStep`` asking for event mode, called after every
  internal step when the FMU declares ``needsCompletedIntegratorStep``) is handled at the
  step's end. At each: ``fmi2EnterEventMode``, ``fmi2NewDiscreteStates`` until no new
  discrete states are needed, ``fmi2EnterContinuousTimeMode``, the states read back and
  the integrator restarted from them.

CVode, not :func:`scipy.integrate.solve_ivp`: it is compiled (the internal steps and the
root finding run in C, only the FMU's right-hand side and event indicators call back into
Python), handles stiff plants (BDF), finds roots on its own interpolant to within about
``100 eps`` of the time, and keeps its step history from one communication step to the next
while nothing is discontinuous (a plant with no input steps on without restarts).

Every FMI call is checked: one that fails raises the :class:`~ikf.core.errors.CosimError` of
:meth:`~ikf.cosim.fmi.FmuUnit.fail`, naming the FMU, the call and the time.
"""

from __future__ import annotations

import ctypes
import math

from ikf.core.errors import CosimError
from ikf.cosim.fmi import FmuUnit, experiment_value

#: The relative tolerance of the integration when neither the system file (``tolerance``)
#: nor the FMU's DefaultExperiment gives one.
DEFAULT_TOLERANCE = 1e-6
#: Events (time, state and step events, and restarts for changed inputs) in one
#: communication step before the run is refused as chattering.
MAX_EVENTS_PER_STEP = 1000
#: ``fmi2NewDiscreteStates`` calls in one event iteration before it is refused as not converging.
MAX_EVENT_ITERATIONS = 1000
#: Internal integrator steps in one communication step before the run is refused.
MAX_INTEGRATOR_STEPS = 100_000

_CV_BDF, _CV_ONE_STEP, _CV_ROOT_RETURN = 2, 2, 2
_SUNDIALS: dict = {}


def integration_tolerance(spec_tolerance: float | None, md) -> float:
    """The relative tolerance an ME FMU is integrated with: the system file's, else the
    FMU's DefaultExperiment tolerance, else :data:`DEFAULT_TOLERANCE`."""
    if spec_tolerance is not None:
        return float(spec_tolerance)
    value = experiment_value(md, "tolerance")
    if value is not None and 0.0 < value < 1.0:
        return value
    return DEFAULT_TOLERANCE


def _sundials() -> dict:
    """The SUNDIALS functions this module calls, bound once (FMPy binds only some of them)."""
    if _SUNDIALS:
        return _SUNDIALS
    from fmpy.sundials import libraries as lib

    p, i, d, li = ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_long
    real_p = ctypes.POINTER(d)
    rhs = ctypes.CFUNCTYPE(i, d, p, p, p)
    root = ctypes.CFUNCTYPE(i, d, p, real_p, p)
    handler = ctypes.CFUNCTYPE(None, i, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, i, p, p)
    table = {  # name: (library, argtypes, restype)
        "SUNContext_Create": (lib.sundials_core, [p, ctypes.POINTER(p)], i),
        "SUNContext_Free": (lib.sundials_core, [ctypes.POINTER(p)], i),
        "SUNContext_PushErrHandler": (lib.sundials_core, [p, handler, p], i),
        "SUNContext_ClearErrHandlers": (lib.sundials_core, [p], i),
        "N_VNew_Serial": (lib.sundials_nvecserial, [ctypes.c_int64, p], p),
        "N_VDestroy": (lib.sundials_core, [p], None),
        "N_VGetArrayPointer": (lib.sundials_core, [p], real_p),
        "SUNDenseMatrix": (lib.sundials_sunmatrixdense, [ctypes.c_int64, ctypes.c_int64, p], p),
        "SUNMatDestroy": (lib.sundials_core, [p], None),
        "SUNLinSol_Dense": (lib.sundials_sunlinsoldense, [p, p, p], p),
        "SUNLinSolFree": (lib.sundials_core, [p], i),
        "CVodeCreate": (lib.sundials_cvode, [i, p], p),
        "CVodeInit": (lib.sundials_cvode, [p, rhs, d, p], i),
        "CVodeReInit": (lib.sundials_cvode, [p, d, p], i),
        "CVodeSVtolerances": (lib.sundials_cvode, [p, d, p], i),
        "CVodeRootInit": (lib.sundials_cvode, [p, i, root], i),
        "CVodeSetLinearSolver": (lib.sundials_cvode, [p, p, p], i),
        "CVodeSetMaxNumSteps": (lib.sundials_cvode, [p, li], i),
        "CVodeSetNoInactiveRootWarn": (lib.sundials_cvode, [p], i),
        "CVodeSetStopTime": (lib.sundials_cvode, [p, d], i),
        "CVode": (lib.sundials_cvode, [p, d, p, real_p, i], i),
        "CVodeFree": (lib.sundials_cvode, [ctypes.POINTER(p)], None),
    }
    for name, (library, argtypes, restype) in table.items():
        function = library[name]  # a function object of its own: FMPy's bindings keep their types
        function.argtypes, function.restype = argtypes, restype
        _SUNDIALS[name] = function
    _SUNDIALS.update(rhs=rhs, root=root, handler=handler)
    return _SUNDIALS


class ModelExchangeStepper:
    """One model-exchange FMU integrated by CVode, stepped by the master like ``fmi2DoStep``.

    Parameters
    ----------
    unit : FmuUnit
        Instantiated as model exchange (``unit.kind == "me"``), in initialisation mode
        until :meth:`start`.
    tolerance : float
        Relative tolerance of the integration (:func:`integration_tolerance`).
    inputs : sequence of ctypes arrays
        The buffers the master sets the FMU's connected inputs from: a change between two
        steps is a discontinuity (event mode, integrator restart).
    """

    def __init__(self, unit: FmuUnit, tolerance: float, inputs=()):
        self.unit, self.name, self.tolerance = unit, unit.name, float(tolerance)
        self.nx = len(unit.md.derivatives)
        self.nz = int(unit.md.numberOfEventIndicators or 0)
        self.completed = bool(unit.md.modelExchange.needsCompletedIntegratorStep)
        self.inputs = tuple(inputs)
        self.memory = None
        self.failure = None  # (call, status) of an FMI call failing inside a callback

    # -- the FMI calls, raw, with their arguments prepared --------------------------------
    def _bind(self) -> None:
        from fmpy.fmi2 import fmi2EventInfo

        unit = self.unit
        p, d, size = ctypes.c_void_p, ctypes.c_double, ctypes.c_size_t
        real_p, int_p = ctypes.POINTER(d), ctypes.POINTER(ctypes.c_int)
        self.c = ctypes.c_void_p(unit.component)
        self.set_time = unit.raw("fmi2SetTime", [p, d])
        self.set_x = unit.raw("fmi2SetContinuousStates", [p, real_p, size])
        self.get_x = unit.raw("fmi2GetContinuousStates", [p, real_p, size])
        self.get_dx = unit.raw("fmi2GetDerivatives", [p, real_p, size])
        self.get_z = unit.raw("fmi2GetEventIndicators", [p, real_p, size])
        self.get_nominals = unit.raw("fmi2GetNominalsOfContinuousStates", [p, real_p, size])
        self.enter_event = unit.raw("fmi2EnterEventMode", [p])
        self.new_discrete = unit.raw("fmi2NewDiscreteStates", [p, ctypes.POINTER(fmi2EventInfo)])
        self.enter_continuous = unit.raw("fmi2EnterContinuousTimeMode", [p])
        self.completed_step = unit.raw("fmi2CompletedIntegratorStep", [p, ctypes.c_int, int_p, int_p])
        self.info = fmi2EventInfo()
        self.enter, self.terminate = ctypes.c_int(0), ctypes.c_int(0)
        self.n_x, self.n_z = size(self.nx), size(self.nz)

    def _check(self, what: str, status: int, t: float) -> None:
        if status > 1:
            self.unit.fail(f"{what} at t = {t:.6g} s", status)

    # -- initialisation -------------------------------------------------------------------
    def start(self, t0: float) -> None:
        """After ``fmi2ExitInitializationMode`` (the FMU in event mode): the initial event
        iteration, continuous-time mode, and the integrator from the FMU's initial states."""
        self._bind()
        self.t = float(t0)
        self._iterate(self.t)
        sun = _sundials()
        n = max(self.nx, 1)  # an FMU without continuous states: one dummy state, x' = 0
        self.context = ctypes.c_void_p()
        if sun["SUNContext_Create"](None, ctypes.byref(self.context)) != 0:
            raise CosimError(f"{self.name}: the integrator (CVode) could not be set up")
        self.y = sun["N_VNew_Serial"](n, self.context)
        self.abstol = sun["N_VNew_Serial"](n, self.context)
        self.py = sun["N_VGetArrayPointer"](self.y)
        self.pabstol = sun["N_VGetArrayPointer"](self.abstol)
        self.message = ""
        self._handler = sun["handler"](self._sundials_error)
        # Only ours: SUNDIALS' default handler would print its own line on stderr beside the error.
        sun["SUNContext_ClearErrHandlers"](self.context)
        sun["SUNContext_PushErrHandler"](self.context, self._handler, None)
        self._rhs_callback, self._root_callback = sun["rhs"](self._rhs), sun["root"](self._roots)
        self._read_states()
        self.memory = sun["CVodeCreate"](_CV_BDF, self.context)
        self.matrix = sun["SUNDenseMatrix"](n, n, self.context)
        self.solver = sun["SUNLinSol_Dense"](self.y, self.matrix, self.context)
        for name, args in (("CVodeInit", (self._rhs_callback, self.t, self.y)),
                           ("CVodeSVtolerances", (self.tolerance, self.abstol)),
                           ("CVodeRootInit", (self.nz, self._root_callback)),
                           ("CVodeSetLinearSolver", (self.solver, self.matrix)),
                           ("CVodeSetMaxNumSteps", (MAX_INTEGRATOR_STEPS,)),
                           ("CVodeSetNoInactiveRootWarn", ())):
            if sun[name](self.memory, *args) != 0:
                raise CosimError(f"{self.name}: the integrator (CVode) could not be set up ({name}: "
                                 f"{self.message or 'failed'})")
        self.tret = ctypes.c_double(self.t)
        self.held = self._inputs_now()

    def _read_states(self, nominals: bool = True) -> None:
        """The FMU's continuous states into the integrator's vector (and, with ``nominals``,
        the absolute tolerances: ``rtol`` times each state's nominal value)."""
        if self.nx == 0:
            self.py[0], self.pabstol[0] = 0.0, self.tolerance
            return
        self._check("fmi2GetContinuousStates", self.get_x(self.c, self.py, self.n_x), self.t)
        if nominals:
            self._check("fmi2GetNominalsOfContinuousStates", self.get_nominals(self.c, self.pabstol, self.n_x), self.t)
            for j in range(self.nx):
                nominal = abs(self.pabstol[j])
                self.pabstol[j] = self.tolerance * (nominal if math.isfinite(nominal) and nominal > 0 else 1.0)

    def _inputs_now(self) -> tuple:
        return tuple(bytes(buffer) for buffer in self.inputs)

    # -- events ---------------------------------------------------------------------------
    def _iterate(self, t: float) -> bool:
        """The event iteration at ``t`` (the FMU in event mode), then continuous-time mode;
        whether the nominal values of the states changed."""
        info, c = self.info, self.c
        nominals = False
        for _ in range(MAX_EVENT_ITERATIONS):
            self._check("fmi2NewDiscreteStates", self.new_discrete(c, ctypes.byref(info)), t)
            if info.terminateSimulation:
                raise CosimError(f"{self.name}: the FMU asked to terminate the simulation at t = {t:.6g} s "
                                 "(fmi2NewDiscreteStates); the master runs every FMU to the stop time")
            nominals = nominals or bool(info.nominalsOfContinuousStatesChanged)
            if not info.newDiscreteStatesNeeded:
                break
        else:
            raise CosimError(f"{self.name}: the event iteration at t = {t:.6g} s did not converge in "
                             f"{MAX_EVENT_ITERATIONS} calls of fmi2NewDiscreteStates")
        self._check("fmi2EnterContinuousTimeMode", self.enter_continuous(c), t)
        self.next_event = float(info.nextEventTime) if info.nextEventTimeDefined else math.inf
        return nominals

    def _event(self, t: float) -> None:
        """Event mode at ``t``, the event iteration, and the integrator restarted from the
        states the FMU has after it."""
        self._check("fmi2EnterEventMode", self.enter_event(self.c), t)
        nominals = self._iterate(t)
        self._read_states(nominals)
        if _sundials()["CVodeReInit"](self.memory, t, self.y) != 0:
            raise CosimError(f"{self.name}: the integrator (CVode) could not restart at t = {t:.6g} s "
                             f"({self.message or 'CVodeReInit failed'})")

    # -- the callbacks CVode calls --------------------------------------------------------
    def _sundials_error(self, line, function, file, message, code, user_data, context) -> None:
        self.message = (message or b"").decode("utf-8", "replace")

    def _rhs(self, t, y, ydot, user_data) -> int:
        """``ydot = f(t, y)`` through fmi2SetTime, fmi2SetContinuousStates, fmi2GetDerivatives."""
        c, data = self.c, _SUNDIALS["N_VGetArrayPointer"]
        status, what = self.set_time(c, t), "fmi2SetTime"
        if status <= 1 and not self.nx:
            data(ydot)[0] = 0.0  # the dummy state of an FMU without continuous states
        elif status <= 1:
            status, what = self.set_x(c, data(y), self.n_x), "fmi2SetContinuousStates"
            if status <= 1:
                status, what = self.get_dx(c, data(ydot), self.n_x), "fmi2GetDerivatives"
        return 0 if status <= 1 else self._failed(what, status, t)

    def _roots(self, t, y, gout, user_data) -> int:
        """The event indicators at ``(t, y)``, through fmi2GetEventIndicators."""
        c = self.c
        status, what = self.set_time(c, t), "fmi2SetTime"
        if status <= 1 and self.nx:
            status, what = self.set_x(c, _SUNDIALS["N_VGetArrayPointer"](y), self.n_x), "fmi2SetContinuousStates"
        if status <= 1:
            status, what = self.get_z(c, gout, self.n_z), "fmi2GetEventIndicators"
        return 0 if status <= 1 else self._failed(what, status, t)

    def _failed(self, what: str, status: int, t: float) -> int:
        """A failing call inside a callback: fmi2Discard asks CVode for a smaller step
        (recoverable, 1), anything worse stops it (-1) and is raised after it returns."""
        if status == 2:
            return 1
        self.failure = (f"{what} at t = {t:.6g} s", status)
        return -1

    # -- the step -------------------------------------------------------------------------
    def do_step(self, component, now, step, no_set_state_prior) -> int:
        """Integrate from the communication point ``now`` over ``step`` (ctypes doubles, as
        the master passes them to ``fmi2DoStep``); returns fmi2OK (0) or raises CosimError."""
        sun = _SUNDIALS
        c, y, tret, completed = self.c, self.y, self.tret, self.completed
        t, target = self.t, now.value + step.value
        eps = 1e-12 * max(1.0, abs(target))
        events = 0
        held = self._inputs_now()
        if held != self.held:  # a changed input: a discontinuity at t
            self.held = held
            self._event(t)
            events += 1
        steps = 0
        while True:
            if self.next_event <= t + eps:  # a time event due (the integrator stopped at it)
                events += 1
                if events > MAX_EVENTS_PER_STEP:
                    self._chattering(now.value, target)
                self._event(t)
                continue
            if t >= target - eps:
                break
            stop = min(target, self.next_event)
            sun["CVodeSetStopTime"](self.memory, stop)
            flag = sun["CVode"](self.memory, stop, y, ctypes.byref(tret), _CV_ONE_STEP)
            if flag < 0:
                self._integrator_failed(flag, t, target)
            t = tret.value
            if stop - t <= eps:
                t = stop
            event = flag == _CV_ROOT_RETURN
            if completed or event or t == stop:  # the FMU at the step's (or root's) solution
                self._check("fmi2SetTime", self.set_time(c, t), t)
                if self.nx:
                    self._check("fmi2SetContinuousStates", self.set_x(c, self.py, self.n_x), t)
            if completed:
                self._check("fmi2CompletedIntegratorStep",
                            self.completed_step(c, 1, ctypes.byref(self.enter), ctypes.byref(self.terminate)), t)
                if self.terminate.value:
                    raise CosimError(f"{self.name}: the FMU asked to terminate the simulation at t = {t:.6g} s "
                                     "(fmi2CompletedIntegratorStep); the master runs every FMU to the stop time")
                event = event or bool(self.enter.value)
            if event:
                events += 1
                if events > MAX_EVENTS_PER_STEP:
                    self._chattering(now.value, target)
                self._event(t)
            steps += 1
            if steps > MAX_INTEGRATOR_STEPS:
                raise CosimError(f"{self.name}: the integrator took more than {MAX_INTEGRATOR_STEPS} steps from "
                                 f"t = {now.value:.6g} s to {target:.6g} s (a stiff or chattering plant); "
                                 "use a larger tolerance ([fmus.NAME] tolerance) or a smaller communication step")
        if t != target:  # within rounding of the communication point
            self._check("fmi2SetTime", self.set_time(c, target), target)
        self.t = target
        return 0

    def _chattering(self, start: float, end: float):
        raise CosimError(f"{self.name}: more than {MAX_EVENTS_PER_STEP} events between t = {start:.6g} s and "
                         f"{end:.6g} s (chattering, or a Zeno model such as a bouncing ball at rest)")

    def _integrator_failed(self, flag: int, t: float, target: float):
        if self.failure is not None:
            what, status = self.failure
            self.failure = None
            self.unit.fail(what, status)
        raise CosimError(f"{self.name}: the integrator (CVode) failed at t = {t:.6g} s in the step to "
                         f"{target:.6g} s (flag {flag}: {self.message or 'no message'}); try a larger tolerance "
                         "([fmus.NAME] tolerance) or check the model")

    def free(self) -> None:
        """Release the integrator's memory (the FMU itself is freed by its unit)."""
        if not hasattr(self, "context"):
            return
        sun = _sundials()
        if getattr(self, "memory", None):
            sun["CVodeFree"](ctypes.byref(ctypes.c_void_p(self.memory)))
        for name, free in (("solver", "SUNLinSolFree"), ("matrix", "SUNMatDestroy"), ("y", "N_VDestroy"),
                           ("abstol", "N_VDestroy")):
            if getattr(self, name, None):
                sun[free](getattr(self, name))
        sun["SUNContext_Free"](ctypes.byref(self.context))
        del self.context
        self.memory = None
