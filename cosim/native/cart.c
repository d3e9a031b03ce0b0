/*
 * The rail cart of the paper's rig as a native FMI 2.0 co-simulation FMU (C99).
 *
 * A double integrator x'' = a. Mode 1 (default): the paper's motion, a rest, a
 * trapezoidal leg of forward_m towards the sensor, a dwell, a leg of back_m away from
 * it, a rest; mode 0: a = the drive input, held over the step. Within a step the
 * acceleration is piecewise constant, so the state is integrated exactly, segment by
 * segment. Outputs at a communication point are the state there (no direct
 * feedthrough, except a = drive in mode 0). Units: m, s.
 *
 * Written against the FMI 2.0 headers only; every function of the co-simulation
 * interface is present, the optional ones report fmi2Error. A bad parameter makes
 * fmi2ExitInitializationMode return fmi2Error with a log message naming it.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{5f0c2a4e-7a0b-4c55-9a8e-1c0a2b7d3e61}"

enum { VR_X, VR_V, VR_A, VR_DRIVE, VR_X0, VR_V0, VR_FORWARD, VR_BACK, VR_SPEED, VR_ACCEL,
       VR_REST, VR_DWELL, N_REAL };
enum { VR_MODE, N_INTEGER };
enum { MAX_SEGMENTS = 16 };

static const char *REAL_NAMES[N_REAL] = {"x", "v", "a", "drive", "x0", "v0", "forward_m", "back_m",
                                         "speed_mps", "accel_mps2", "rest_s", "dwell_s"};
static const double REAL_START[N_REAL] = {1.05, 0.0, 0.0, 0.0, 1.05, 0.0, 0.60, 0.35, 0.10, 0.25, 0.5, 1.0};

typedef enum { INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED } Phase;

typedef struct {
    double real[N_REAL];
    fmi2Integer integer[N_INTEGER];
    double time;
    Phase phase;
    int n_segments;
    double seg_end[MAX_SEGMENTS]; /* end time of each constant-acceleration segment, s */
    double seg_accel[MAX_SEGMENTS];
} State;

typedef struct {
    State state;
    char *name;
    fmi2CallbackFunctions callbacks;
    fmi2Boolean logging;
} Instance;

static void log_message(Instance *inst, fmi2Status status, const char *category, const char *format, ...) {
    char buffer[512];
    va_list args;
    if (!inst->callbacks.logger) return;
    if (status == fmi2OK && !inst->logging) return;
    va_start(args, format);
    vsnprintf(buffer, sizeof buffer, format, args);
    va_end(args);
    inst->callbacks.logger(inst->callbacks.componentEnvironment, inst->name, status, category, "%s", buffer);
}

static void set_start(State *s) {
    memcpy(s->real, REAL_START, sizeof REAL_START);
    s->integer[VR_MODE] = 1;
    s->time = 0.0;
    s->phase = INSTANTIATED;
    s->n_segments = 0;
}

/* Append the three segments (ramp, cruise, ramp) of a leg of `distance` in direction `sign`. */
static void add_leg(State *s, double *t, double distance, double sign) {
    double speed = s->real[VR_SPEED], accel = s->real[VR_ACCEL];
    double ramp = speed / accel, cruise;
    if (distance < speed * ramp) { /* too short to reach the cruise speed: a triangle */
        ramp = sqrt(distance / accel);
        cruise = 0.0;
    } else {
        cruise = (distance - speed * ramp) / speed;
    }
    *t += ramp;   s->seg_end[s->n_segments] = *t; s->seg_accel[s->n_segments++] = sign * accel;
    *t += cruise; s->seg_end[s->n_segments] = *t; s->seg_accel[s->n_segments++] = 0.0;
    *t += ramp;   s->seg_end[s->n_segments] = *t; s->seg_accel[s->n_segments++] = -sign * accel;
}

static void build_profile(State *s) {
    double t = s->real[VR_REST];
    s->n_segments = 0;
    s->seg_end[s->n_segments] = t; s->seg_accel[s->n_segments++] = 0.0;
    add_leg(s, &t, s->real[VR_FORWARD], -1.0);
    t += s->real[VR_DWELL];
    s->seg_end[s->n_segments] = t; s->seg_accel[s->n_segments++] = 0.0;
    add_leg(s, &t, s->real[VR_BACK], +1.0);
}

/* Index of the segment that holds time t (n_segments: after the profile, a = 0). */
static int segment_at(const State *s, double t) {
    int i;
    for (i = 0; i < s->n_segments; i++)
        if (t < s->seg_end[i] - 1e-12) return i;
    return s->n_segments;
}

static double acceleration(const State *s) {
    int i;
    if (s->integer[VR_MODE] == 0) return s->real[VR_DRIVE];
    i = segment_at(s, s->time);
    return i < s->n_segments ? s->seg_accel[i] : 0.0;
}

static void advance(State *s, double h) {
    double t = s->time, end = s->time + h;
    while (t < end - 1e-12) {
        double a = 0.0, until = end, dt;
        if (s->integer[VR_MODE] == 0) {
            a = s->real[VR_DRIVE];
        } else {
            int i = segment_at(s, t);
            if (i < s->n_segments) {
                a = s->seg_accel[i];
                if (s->seg_end[i] < until) until = s->seg_end[i];
            }
        }
        dt = until - t;
        s->real[VR_X] += s->real[VR_V] * dt + 0.5 * a * dt * dt;
        s->real[VR_V] += a * dt;
        t = until;
    }
    s->time = end;
    s->real[VR_A] = acceleration(s);
}

/* Check the parameters; log every problem (naming the parameter) and count them. */
static int check_parameters(Instance *inst) {
    const State *s = &inst->state;
    int problems = 0, vr;
    static const int positive[] = {VR_SPEED, VR_ACCEL};
    static const int nonnegative[] = {VR_FORWARD, VR_BACK, VR_REST, VR_DWELL};
    for (vr = 0; vr < N_REAL; vr++) {
        if (!isfinite(s->real[vr])) {
            log_message(inst, fmi2Error, "logStatusError", "%s: parameter %s must be finite, got %g",
                        inst->name, REAL_NAMES[vr], s->real[vr]);
            problems++;
        }
    }
    for (vr = 0; vr < 2; vr++) {
        if (!(s->real[positive[vr]] > 0)) {
            log_message(inst, fmi2Error, "logStatusError", "%s: parameter %s must be > 0, got %g",
                        inst->name, REAL_NAMES[positive[vr]], s->real[positive[vr]]);
            problems++;
        }
    }
    for (vr = 0; vr < 4; vr++) {
        if (s->real[nonnegative[vr]] < 0) {
            log_message(inst, fmi2Error, "logStatusError", "%s: parameter %s must be >= 0, got %g",
                        inst->name, REAL_NAMES[nonnegative[vr]], s->real[nonnegative[vr]]);
            problems++;
        }
    }
    if (s->integer[VR_MODE] != 0 && s->integer[VR_MODE] != 1) {
        log_message(inst, fmi2Error, "logStatusError",
                    "%s: parameter mode must be 0 (drive input) or 1 (paper profile), got %d",
                    inst->name, (int)s->integer[VR_MODE]);
        problems++;
    }
    return problems;
}

static fmi2Status bad_reference(Instance *inst, const char *function, fmi2ValueReference vr) {
    log_message(inst, fmi2Error, "logStatusError", "%s: %s: no variable with value reference %u",
                inst->name, function, (unsigned)vr);
    return fmi2Error;
}

/* ---- FMI 2.0 co-simulation interface ------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    (void)n; (void)categories;
    ((Instance *)c)->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *inst;
    (void)resources; (void)visible;
    if (!functions || !functions->logger) return NULL;
    if (type != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "%s: this FMU supports co-simulation only", name);
        return NULL;
    }
    if (!guid || strcmp(guid, MODEL_GUID) != 0) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "%s: GUID %s does not match this FMU's %s", name, guid ? guid : "(null)", MODEL_GUID);
        return NULL;
    }
    inst = (Instance *)calloc(1, sizeof(Instance));
    if (!inst) return NULL;
    inst->name = (char *)malloc(strlen(name) + 1);
    if (!inst->name) { free(inst); return NULL; }
    strcpy(inst->name, name);
    inst->callbacks = *functions;
    inst->logging = loggingOn;
    set_start(&inst->state);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!inst) return;
    free(inst->name);
    free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ((Instance *)c)->state.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ((Instance *)c)->state.phase = INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    State *s = &inst->state;
    double start = s->time;
    if (check_parameters(inst) > 0) return fmi2Error;
    s->real[VR_X] = s->real[VR_X0];
    s->real[VR_V] = s->integer[VR_MODE] == 0 ? s->real[VR_V0] : 0.0;
    build_profile(s);
    /* The profile's clock starts at the experiment's start time. */
    {
        int i;
        for (i = 0; i < s->n_segments; i++) s->seg_end[i] += start;
    }
    s->real[VR_A] = acceleration(s);
    s->phase = STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ((Instance *)c)->state.phase = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    set_start(&((Instance *)c)->state);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    State *s = &inst->state;
    size_t i;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_REAL) return bad_reference(inst, "fmi2GetReal", vr[i]);
        if (s->phase < STEPPING && vr[i] == VR_X) value[i] = s->real[VR_X0]; /* the start state */
        else if (s->phase < STEPPING && vr[i] == VR_V) value[i] = s->integer[VR_MODE] == 0 ? s->real[VR_V0] : 0.0;
        else if (vr[i] == VR_A && s->integer[VR_MODE] == 0) value[i] = s->real[VR_DRIVE];
        else value[i] = s->real[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_INTEGER) return bad_reference(inst, "fmi2GetInteger", vr[i]);
        value[i] = inst->state.integer[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)value;
    return nvr ? bad_reference((Instance *)c, "fmi2GetBoolean", vr[0]) : fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)value;
    return nvr ? bad_reference((Instance *)c, "fmi2GetString", vr[0]) : fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_REAL) return bad_reference(inst, "fmi2SetReal", vr[i]);
        if (vr[i] < VR_DRIVE) {
            log_message(inst, fmi2Error, "logStatusError", "%s: fmi2SetReal: %s is an output",
                        inst->name, REAL_NAMES[vr[i]]);
            return fmi2Error;
        }
        if (vr[i] > VR_DRIVE && inst->state.phase == STEPPING) {
            log_message(inst, fmi2Error, "logStatusError",
                        "%s: fmi2SetReal: parameter %s is fixed after initialisation", inst->name, REAL_NAMES[vr[i]]);
            return fmi2Error;
        }
        inst->state.real[vr[i]] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_INTEGER) return bad_reference(inst, "fmi2SetInteger", vr[i]);
        if (inst->state.phase == STEPPING) {
            log_message(inst, fmi2Error, "logStatusError", "%s: fmi2SetInteger: parameter mode is fixed "
                        "after initialisation", inst->name);
            return fmi2Error;
        }
        inst->state.integer[vr[i]] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)value;
    return nvr ? bad_reference((Instance *)c, "fmi2SetBoolean", vr[0]) : fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)value;
    return nvr ? bad_reference((Instance *)c, "fmi2SetString", vr[0]) : fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    State *copy = (State *)malloc(sizeof(State));
    if (!copy) return fmi2Error;
    *copy = ((Instance *)c)->state;
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    if (!FMUstate) return fmi2Error;
    ((Instance *)c)->state = *(State *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    if (FMUstate) { free(*FMUstate); *FMUstate = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)c; (void)FMUstate;
    *size = sizeof(State);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[], size_t size) {
    if (size != sizeof(State)) {
        log_message((Instance *)c, fmi2Error, "logStatusError", "serialized state needs %u bytes", (unsigned)sizeof(State));
        return fmi2Error;
    }
    memcpy(bytes, FMUstate, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *FMUstate) {
    State *copy;
    if (size != sizeof(State)) {
        log_message((Instance *)c, fmi2Error, "logStatusError", "serialized state has %u bytes, expected %u",
                    (unsigned)size, (unsigned)sizeof(State));
        return fmi2Error;
    }
    copy = (State *)malloc(sizeof(State));
    if (!copy) return fmi2Error;
    memcpy(copy, bytes, sizeof(State));
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    log_message((Instance *)c, fmi2Error, "logStatusError", "fmi2GetDirectionalDerivative is not supported");
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_message((Instance *)c, fmi2Error, "logStatusError", "fmi2SetRealInputDerivatives is not supported");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_message((Instance *)c, fmi2Error, "logStatusError", "fmi2GetRealOutputDerivatives is not supported");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentCommunicationPoint) {
    Instance *inst = (Instance *)c;
    (void)noSetFMUStatePriorToCurrentCommunicationPoint;
    if (inst->state.phase != STEPPING) {
        log_message(inst, fmi2Error, "logStatusError", "%s: fmi2DoStep before initialisation ended", inst->name);
        return fmi2Error;
    }
    if (!(communicationStepSize > 0) || !isfinite(communicationStepSize)) {
        log_message(inst, fmi2Error, "logStatusError",
                    "%s: refuses the step size %g s at t = %g s: the step must be finite and > 0",
                    inst->name, communicationStepSize, currentCommunicationPoint);
        return fmi2Error;
    }
    inst->state.time = currentCommunicationPoint;
    advance(&inst->state, communicationStepSize);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    log_message((Instance *)c, fmi2Error, "logStatusError", "fmi2CancelStep is not supported (steps are synchronous)");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    log_message((Instance *)c, fmi2Discard, "logStatusDiscard", "fmi2GetStatus: no asynchronous status");
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s == fmi2LastSuccessfulTime) { *value = ((Instance *)c)->state.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)c;
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}
