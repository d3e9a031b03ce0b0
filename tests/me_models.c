/*
 * Small FMI 2.0 model-exchange-only FMUs for tests/test_cosim_model_exchange.py (C99).
 *
 * -DME_OSCILLATOR: a damped oscillator driven by a force input,
 *     x' = v,  v' = -omega^2 (x - x_eq) - 2 zeta omega v + force   (unit mass)
 *   with a parameter fail_after: fmi2GetDerivatives returns fmi2Error (logged) after it.
 * -DME_END_STOP: a cart x' = v, v' = a (a0 before t_switch, a1 from it: a time event)
 *   hitting an end stop at x_wall (event indicator x - x_wall: a state event; v -> -e v),
 *   and a step event: the first fmi2CompletedIntegratorStep at or after step_event_after
 *   asks for event mode, whose event iteration notes the time.
 * -DME_CLOCK: no continuous states, a time event every `period` s counting ticks; from
 *   terminate_at on, the event iteration asks to terminate the simulation.
 *
 * Both check FMI 2.0's state machine for model exchange: a call in a mode where the
 * standard does not allow it returns fmi2Error with a log message naming it, so a master
 * calling out of order fails the tests.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

enum Mode { INSTANTIATED, INITIALISATION, EVENT, CONTINUOUS, TERMINATED };

#ifdef ME_OSCILLATOR
#define GUID "{0b6f3c9e-4a1d-4f0e-9a51-me-oscillator}"
enum { X, DX, V, DV, FORCE, X_EQ, OMEGA, ZETA, X0, V0, FAIL_AFTER, N_REAL };
enum { N_INTEGER = 1 };
#define N_STATES 2
#define N_INDICATORS 0
static const double REAL_START[N_REAL] = {0, 0, 0, 0, 0, 0.8, 2.0, 0.1, 1.1, 0.0, 1e300};
#elif defined(ME_CLOCK)
#define GUID "{c1a2b3d4-0000-4000-8000-me-clock}"
enum { PERIOD, T_LAST, TERMINATE_AT, X, DX, V, DV, N_REAL };
enum { TICKS, N_INTEGER };
#define N_STATES 0
#define N_INDICATORS 0
static const double REAL_START[N_REAL] = {0.25, -1, 1e300, 0, 0, 0, 0};
#else
#define GUID "{7d2e9a40-15c3-4b8e-8f0d-me-end-stop}"
enum { X, DX, V, DV, X_WALL, E, A0, A1, T_SWITCH, X0, V0, T_HIT, T_SWITCHED, T_STEP_EVENT, STEP_EVENT_AFTER,
       N_REAL };
enum { HITS, COMPLETED, N_INTEGER };
#define N_STATES 2
#define N_INDICATORS 1
static const double REAL_START[N_REAL] = {0, 0, 0, 0, 0.5, 0.8, 0.0, -0.1, 3.3037, 1.0, -0.23, -1, -1, -1, 1.2345};
#endif

typedef struct {
    fmi2CallbackFunctions cb;
    fmi2String name;
    enum Mode mode;
    double time;
    double r[N_REAL];
    int i[N_INTEGER];
    int switched, step_pending, step_done;
    double next_tick;
} Model;

#define IS_STATE(vr) ((vr) == X || (vr) == DX || (vr) == V || (vr) == DV)

static void say(Model *m, fmi2Status status, const char *text) {
    if (m->cb.logger) m->cb.logger(m->cb.componentEnvironment, m->name, status, "logError", "%s", text);
}

static fmi2Status misuse(Model *m, const char *call) {
    char text[160];
    static const char *MODES[] = {"instantiated", "initialisation", "event", "continuous-time", "terminated"};
    snprintf(text, sizeof text, "%s is not allowed in %s mode", call, MODES[m->mode]);
    say(m, fmi2Error, text);
    return fmi2Error;
}

#define ALLOW(m, call, cond) do { if (!(cond)) return misuse((m), (call)); } while (0)

static void compute(Model *m) { /* derivatives from the states, time, inputs */
    m->r[DX] = m->r[V];
#ifdef ME_OSCILLATOR
    double w = m->r[OMEGA];
    m->r[DV] = -w * w * (m->r[X] - m->r[X_EQ]) - 2 * m->r[ZETA] * w * m->r[V] + m->r[FORCE];
#elif defined(ME_END_STOP)
    m->r[DV] = m->switched ? m->r[A1] : m->r[A0];
#endif
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    Model *m;
    (void)location; (void)visible; (void)logging;
    if (type != fmi2ModelExchange || strcmp(guid, GUID) != 0) return NULL;
    m = calloc(1, sizeof *m);
    if (!m) return NULL;
    m->cb = *cb;
    m->name = name;
    m->mode = INSTANTIATED;
    memcpy(m->r, REAL_START, sizeof REAL_START);
    return m;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    (void)c; (void)on; (void)n; (void)cats; return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol_defined, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stop_defined, fmi2Real stop) {
    Model *m = c;
    (void)tol_defined; (void)tol; (void)stop_defined; (void)stop;
    ALLOW(m, "fmi2SetupExperiment", m->mode == INSTANTIATED);
    m->time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Model *m = c;
    ALLOW(m, "fmi2EnterInitializationMode", m->mode == INSTANTIATED);
    m->mode = INITIALISATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Model *m = c;
    ALLOW(m, "fmi2ExitInitializationMode", m->mode == INITIALISATION);
#ifdef ME_OSCILLATOR
    if (!(m->r[OMEGA] > 0)) { say(m, fmi2Error, "parameter omega must be > 0"); return fmi2Error; }
#endif
#ifdef ME_CLOCK
    if (!(m->r[PERIOD] > 0)) { say(m, fmi2Error, "parameter period must be > 0"); return fmi2Error; }
    m->next_tick = m->time + m->r[PERIOD];
#else
    m->r[X] = m->r[X0];
    m->r[V] = m->r[V0];
#endif
    compute(m);
    m->mode = EVENT;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { ((Model *)c)->mode = TERMINATED; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Model *m = c;
    size_t k;
#ifndef ME_CLOCK
    if (m->mode == INITIALISATION) { /* the initial values, computed from the parameters as set so far */
        m->r[X] = m->r[X0];
        m->r[V] = m->r[V0];
        compute(m);
    }
#endif
    for (k = 0; k < n; k++) {
        if (vr[k] >= N_REAL) return fmi2Error;
        value[k] = m->r[vr[k]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    Model *m = c;
    size_t k;
    for (k = 0; k < n; k++) {
        if (vr[k] >= N_INTEGER) return fmi2Error;
        value[k] = m->i[vr[k]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Model *m = c;
    size_t k;
    for (k = 0; k < n; k++) {
#ifdef ME_OSCILLATOR
        int input = vr[k] == FORCE;
#else
        int input = 0;
#endif
        if (vr[k] >= N_REAL || IS_STATE(vr[k])) return misuse(m, "fmi2SetReal of a state or derivative");
        if (input) ALLOW(m, "fmi2SetReal of an input", m->mode != TERMINATED);
        else ALLOW(m, "fmi2SetReal of a parameter", m->mode == INSTANTIATED || m->mode == INITIALISATION);
        m->r[vr[k]] = value[k];
    }
    if (m->mode == CONTINUOUS || m->mode == EVENT) compute(m);
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)c; (void)s; (void)n; return fmi2Error;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)c; (void)s; (void)b; (void)n; return fmi2Error;
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)c; (void)b; (void)n; (void)s; return fmi2Error;
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                        fmi2Real df[]) {
    (void)c; (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)df; return fmi2Error;
}

/* -- model exchange ------------------------------------------------------------------- */
fmi2Status fmi2EnterEventMode(fmi2Component c) {
    Model *m = c;
    ALLOW(m, "fmi2EnterEventMode", m->mode == CONTINUOUS);
    m->mode = EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    Model *m = c;
    ALLOW(m, "fmi2NewDiscreteStates", m->mode == EVENT);
    memset(info, 0, sizeof *info);
#ifdef ME_END_STOP
    if (!m->switched && m->time >= m->r[T_SWITCH]) { m->switched = 1; m->r[T_SWITCHED] = m->time; }
    if (m->r[X] - m->r[X_WALL] <= 0 && m->r[V] < 0) {
        m->r[V] = -m->r[E] * m->r[V];
        m->r[T_HIT] = m->time;
        m->i[HITS]++;
        info->valuesOfContinuousStatesChanged = fmi2True;
    }
    if (m->step_pending) { m->step_pending = 0; m->step_done = 1; m->r[T_STEP_EVENT] = m->time; }
    if (!m->switched) { info->nextEventTimeDefined = fmi2True; info->nextEventTime = m->r[T_SWITCH]; }
#endif
#ifdef ME_CLOCK
    if (m->time >= m->next_tick) { m->i[TICKS]++; m->r[T_LAST] = m->time; m->next_tick += m->r[PERIOD]; }
    info->nextEventTimeDefined = fmi2True;
    info->nextEventTime = m->next_tick;
    if (m->time >= m->r[TERMINATE_AT]) info->terminateSimulation = fmi2True;
#endif
    compute(m);
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    Model *m = c;
    ALLOW(m, "fmi2EnterContinuousTimeMode", m->mode == EVENT);
    m->mode = CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean no_prior, fmi2Boolean *enter,
                                       fmi2Boolean *terminate) {
    Model *m = c;
    (void)no_prior;
    ALLOW(m, "fmi2CompletedIntegratorStep", m->mode == CONTINUOUS);
    *enter = fmi2False;
    *terminate = fmi2False;
#ifdef ME_END_STOP
    m->i[COMPLETED]++;
    if (!m->step_done && !m->step_pending && m->time >= m->r[STEP_EVENT_AFTER]) {
        m->step_pending = 1;
        *enter = fmi2True;
    }
#endif
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    Model *m = c;
    ALLOW(m, "fmi2SetTime", m->mode == EVENT || m->mode == CONTINUOUS);
    m->time = time;
    compute(m);
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    Model *m = c;
    ALLOW(m, "fmi2SetContinuousStates", m->mode == CONTINUOUS);
    if (nx != N_STATES) return misuse(m, "fmi2SetContinuousStates with a wrong number of states");
    if (N_STATES) { m->r[X] = x[0]; m->r[V] = x[1]; }
    compute(m);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t nx) {
    Model *m = c;
    ALLOW(m, "fmi2GetDerivatives", m->mode != INSTANTIATED);
    if (nx != N_STATES) return misuse(m, "fmi2GetDerivatives with a wrong number of states");
#ifdef ME_OSCILLATOR
    if (m->time > m->r[FAIL_AFTER]) {
        char text[120];
        snprintf(text, sizeof text, "the derivatives failed at t = %g s (fail_after)", m->time);
        say(m, fmi2Error, text);
        return fmi2Error;
    }
#endif
    if (N_STATES) { dx[0] = m->r[DX]; dx[1] = m->r[DV]; }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t nz) {
    Model *m = c;
    ALLOW(m, "fmi2GetEventIndicators", m->mode != INSTANTIATED);
    if (nz != N_INDICATORS) return misuse(m, "fmi2GetEventIndicators with a wrong number of indicators");
#ifdef ME_END_STOP
    z[0] = m->r[X] - m->r[X_WALL];
#else
    (void)z;
#endif
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    Model *m = c;
    ALLOW(m, "fmi2GetContinuousStates", m->mode != INSTANTIATED);
    if (nx != N_STATES) return misuse(m, "fmi2GetContinuousStates with a wrong number of states");
    if (N_STATES) { x[0] = m->r[X]; x[1] = m->r[V]; }
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real nominal[], size_t nx) {
    Model *m = c;
    ALLOW(m, "fmi2GetNominalsOfContinuousStates", m->mode != INSTANTIATED);
    if (nx != N_STATES) return misuse(m, "fmi2GetNominalsOfContinuousStates with a wrong number of states");
    if (N_STATES) nominal[0] = nominal[1] = 1.0;
    return fmi2OK;
}
