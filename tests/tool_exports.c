/*
 * A small FMI 2.0 plant with the habits of other tools' exports, for
 * tests/test_cosim_tool_exports.py (C99; co-simulation, or model exchange with -DTE_ME).
 *
 * The plant: a cart on a rail, s = s0 + A sin(w t), v = ds/dt, in the length unit the
 * model description declares (-DTE_UNIT=1000: its lengths in mm). In co-simulation it is the
 * closed form at the end of each step; in model exchange the states s and v with
 * s' = v, v' = -w^2 (s - s0), started on the closed form at the start time.
 *
 * Habits, each a define:
 *   TE_START=T        its clock starts at T s whatever fmi2SetupExperiment says (Simulink's
 *                     FMI Kit compiles the start time in), and fmi2DoStep at any other
 *                     currentCommunicationPoint than where its clock is returns fmi2Error
 *   TE_FIXED_STEP=H   fmi2DoStep of any other size than H returns fmi2Error (a fixed-step export)
 *   TE_SIMULINK_LOOP  with TE_FIXED_STEP: fmi2DoStep as Simulink's FMI Kit (grtfmi) writes it: as many
 *                     whole steps of H as end before t + h from its own clock, no check of t or h
 *                     (a step that is no multiple of H drifts, a shorter one stands still)
 *   TE_WARN_EVERY=N   every N-th fmi2DoStep returns fmi2Warning, logged
 *   TE_DISCARD_AT=T   a step from t >= T returns fmi2Discard, logged (a message with % and a
 *                     Windows-1252 degree sign); with TE_DISCARD_ENDS, fmi2GetBooleanStatus then
 *                     says fmi2Terminated (the FMU ends the simulation, as a Modelica terminate()),
 *                     without it the call returns fmi2Discard (the Reference FMUs' answer)
 *   TE_LOG_EVERY_STEP every step logs a message at fmi2OK (with %, %% and a non-UTF-8 byte)
 *   TE_EXTRA=N        N more local Reals (value: their value reference)
 * Always: a Real's index is the low 24 bits of its value reference (the high bits free for a
 * type code, as Dymola's value references have them), fmi2SetDebugLogging, fmi2GetFMUstate and friends return fmi2Error (as FMI Kit's do),
 * value references start at 0 for Reals and Integers, the GUID is checked, a fixed parameter
 * cannot be set after initialisation, and fmi2DoStep before initialisation or past the stop
 * time given to fmi2SetupExperiment returns fmi2Error (the Reference FMUs' checks).
 */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

#ifndef TE_GUID
#define TE_GUID "{5e1c7a20-7d3b-4c55-9f6e-tool-exports}"
#endif
#ifndef TE_UNIT
#define TE_UNIT 1.0
#endif
#ifndef TE_EXTRA
#define TE_EXTRA 0
#endif

enum { S, V, S0, AMP, OMEGA, S_MAX, S_NEG, TIME, ACC, N_FIXED_REAL };
/* A value reference's index: its low 24 bits (Dymola puts a type code in the high bits). */
#define INDEX(vr) ((vr) & 0xFFFFFFu)
#define N_REAL (N_FIXED_REAL + TE_EXTRA)
enum { STEPS, N_INTEGER };
enum Mode { INSTANTIATED, INITIALISATION, RUNNING, TERMINATED };

typedef struct {
    fmi2CallbackFunctions cb;
    char name[128];
    enum Mode mode;
    double time, stop;
    int stop_defined;
    double r[N_REAL];
    int i[N_INTEGER];
    fmi2Boolean ended;
} Model;

static void say(Model *m, fmi2Status status, const char *category, const char *text) {
    if (m->cb.logger) m->cb.logger(m->cb.componentEnvironment, m->name, status, category, "%s", text);
}

static fmi2Status refuse(Model *m, const char *text) {
    say(m, fmi2Error, "logStatusError", text);
    return fmi2Error;
}

static void closed_form(Model *m) { /* the co-simulation outputs at m->time */
    double w = m->r[OMEGA], t = m->time;
    m->r[S] = m->r[S0] + m->r[AMP] * sin(w * t);
    m->r[V] = m->r[AMP] * w * cos(w * t);
}

static void compute(Model *m) { /* what follows from the states (or the closed form) */
    double w = m->r[OMEGA];
    m->r[ACC] = -w * w * (m->r[S] - m->r[S0]);
    m->r[S_MAX] = m->r[S0] + m->r[AMP];
    m->r[S_NEG] = -m->r[S];
    m->r[TIME] = m->time;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    Model *m;
    int k;
    (void)location; (void)visible; (void)logging;
#ifdef TE_ME
    if (type != fmi2ModelExchange) return NULL;
#else
    if (type != fmi2CoSimulation) return NULL;
#endif
    if (!guid || strcmp(guid, TE_GUID) != 0) return NULL;
    m = calloc(1, sizeof *m);
    if (!m) return NULL;
    m->cb = *cb;
    snprintf(m->name, sizeof m->name, "%s", name ? name : "");
    m->mode = INSTANTIATED;
    m->r[S0] = 0.6 * TE_UNIT;
    m->r[AMP] = 0.3 * TE_UNIT;
    m->r[OMEGA] = 0.8;
    for (k = N_FIXED_REAL; k < N_REAL; k++) m->r[k] = k;
#ifdef TE_START
    m->time = TE_START;
#endif
    return m;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    (void)c; (void)on; (void)n; (void)cats;
    return fmi2Error;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol_defined, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stop_defined, fmi2Real stop) {
    Model *m = c;
    (void)tol_defined; (void)tol;
    if (m->mode != INSTANTIATED) return refuse(m, "fmi2SetupExperiment after fmi2EnterInitializationMode");
    if (stop_defined && stop <= start) return refuse(m, "fmi2SetupExperiment: stop time before start time");
#ifndef TE_START
    m->time = start;
#endif
    m->stop_defined = stop_defined;
    m->stop = stop;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Model *m = c;
    if (m->mode != INSTANTIATED) return refuse(m, "fmi2EnterInitializationMode called twice");
    m->mode = INITIALISATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Model *m = c;
    if (m->mode != INITIALISATION) return refuse(m, "fmi2ExitInitializationMode outside initialisation mode");
    closed_form(m);
    compute(m);
    m->mode = RUNNING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { ((Model *)c)->mode = TERMINATED; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Model *m = c;
    size_t k;
    if (m->mode == INITIALISATION) { closed_form(m); compute(m); } /* from the parameters as set so far */
    for (k = 0; k < n; k++) {
        if (INDEX(vr[k]) >= N_REAL) return refuse(m, "fmi2GetReal: no such value reference");
        value[k] = m->r[INDEX(vr[k])];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    Model *m = c;
    size_t k;
    for (k = 0; k < n; k++) {
        if (vr[k] >= N_INTEGER) return refuse(m, "fmi2GetInteger: no such value reference");
        value[k] = m->i[vr[k]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    (void)vr; (void)value; return n ? refuse(c, "fmi2GetBoolean: no Boolean variables") : fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    (void)vr; (void)value; return n ? refuse(c, "fmi2GetString: no String variables") : fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Model *m = c;
    size_t k;
    for (k = 0; k < n; k++) {
        unsigned i = INDEX(vr[k]);
        if (i != S0 && i != AMP && i != OMEGA) return refuse(m, "fmi2SetReal: not a parameter");
        if (i != AMP && m->mode != INSTANTIATED && m->mode != INITIALISATION)
            return refuse(m, "fmi2SetReal: a fixed parameter is set before fmi2ExitInitializationMode only");
        m->r[i] = value[k];
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    (void)vr; (void)value; return n ? refuse(c, "fmi2SetInteger: no settable Integer") : fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    (void)vr; (void)value; return n ? refuse(c, "fmi2SetBoolean: no Boolean variables") : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    (void)vr; (void)value; return n ? refuse(c, "fmi2SetString: no String variables") : fmi2OK;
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

/* -- co-simulation ---------------------------------------------------------------------- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)c; (void)vr; (void)n; (void)order; (void)value; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)c; (void)vr; (void)n; (void)order; (void)value; return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior) {
    Model *m = c;
    char text[256];
    fmi2Status status = fmi2OK;
    (void)no_prior;
    if (m->mode != RUNNING) return refuse(m, "fmi2DoStep before fmi2ExitInitializationMode or after fmi2Terminate");
#ifdef TE_SIMULINK_LOOP
    { /* FMI Kit's grtfmi loop: whole fixed steps while they end before t + h, whatever t is */
        double next = t + h, eps = (1.0 + fabs(m->time)) * 2 * DBL_EPSILON;
        while (m->time + TE_FIXED_STEP < next + eps) { m->i[STEPS]++; m->time += TE_FIXED_STEP; }
        closed_form(m);
        compute(m);
        return fmi2OK;
    }
#endif
    if (fabs(t - m->time) > 1e-9 * (1.0 + fabs(t))) {
        snprintf(text, sizeof text, "Expected currentCommunicationPoint = %.16g but was %.16g.", m->time, t);
        return refuse(m, text);
    }
#if defined(TE_FIXED_STEP) && !defined(TE_SIMULINK_LOOP)
    if (fabs(h - TE_FIXED_STEP) > 1e-12 * TE_FIXED_STEP) {
        snprintf(text, sizeof text, "the fixed-step solver takes steps of %g s only, not %g s", TE_FIXED_STEP, h);
        return refuse(m, text);
    }
#endif
    if (m->stop_defined && t + h > m->stop + 1e-9 * (1.0 + fabs(m->stop))) {
        snprintf(text, sizeof text, "At communication point %.16g a step size of %.16g was requested but stop time "
                 "is %.16g.", t, h, m->stop);
        return refuse(m, text);
    }
#ifdef TE_DISCARD_AT
    if (t >= TE_DISCARD_AT - 1e-9) {
        snprintf(text, sizeof text, "the cart left the rail at t = %g s (100%% of its travel used, bearing at 85 \xb0"
                 "C)", t);
        say(m, fmi2Discard, "logStatusDiscard", text);
        m->ended = fmi2True;
        return fmi2Discard;
    }
#endif
    m->i[STEPS]++;
    m->time = t + h;
    closed_form(m);
    compute(m);
#ifdef TE_WARN_EVERY
    if (m->i[STEPS] % TE_WARN_EVERY == 0) {
        snprintf(text, sizeof text, "step %d: the solver's error estimate is 120%% of its tolerance", m->i[STEPS]);
        say(m, fmi2Warning, "logStatusWarning", text);
        status = fmi2Warning;
    }
#endif
#ifdef TE_LOG_EVERY_STEP
    if (m->cb.logger)  /* a format with arguments, as FMI 2.0 allows: %% and %s of bytes that are not UTF-8 */
        m->cb.logger(m->cb.componentEnvironment, m->name, fmi2OK, "logAll", "step %d at t = %g s: 50%% done, %s",
                     m->i[STEPS], m->time, "housing at 20 \xb0" "C, 100% duty");
#endif
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
#ifdef TE_DISCARD_ENDS
    if (s == fmi2Terminated) { *value = ((Model *)c)->ended; return fmi2OK; }
#endif
    (void)c; (void)s; (void)value; return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}

/* -- model exchange: states s and v ------------------------------------------------------ */
fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    (void)c;
    memset(info, 0, sizeof *info);
    return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean no_prior, fmi2Boolean *enter,
                                       fmi2Boolean *terminate) {
    (void)c; (void)no_prior;
    *enter = fmi2False;
    *terminate = fmi2False;
    return fmi2OK;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    Model *m = c;
    m->time = time;
    compute(m);
    return fmi2OK;
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    Model *m = c;
    if (nx != 2) return refuse(m, "fmi2SetContinuousStates: two states");
    m->r[S] = x[0];
    m->r[V] = x[1];
    compute(m);
    return fmi2OK;
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t nx) {
    Model *m = c;
    if (nx != 2) return refuse(m, "fmi2GetDerivatives: two states");
    dx[0] = m->r[V];
    dx[1] = m->r[ACC];
    return fmi2OK;
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t nz) {
    (void)z; return nz ? refuse(c, "fmi2GetEventIndicators: none") : fmi2OK;
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    Model *m = c;
    if (nx != 2) return refuse(m, "fmi2GetContinuousStates: two states");
    x[0] = m->r[S];
    x[1] = m->r[V];
    return fmi2OK;
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real nominal[], size_t nx) {
    Model *m = c;
    if (nx != 2) return refuse(m, "fmi2GetNominalsOfContinuousStates: two states");
    nominal[0] = nominal[1] = TE_UNIT;
    return fmi2OK;
}
