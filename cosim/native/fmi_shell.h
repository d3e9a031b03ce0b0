/*
 * The FMI shell of ikf's hand-written native FMUs (cart.c, noise_unit.c), C99: every
 * function of the FMI 2.0 co-simulation interface, or of FMI 3.0's with -DIKF_FMI3, from
 * this one source. A model defines IKF_SHELL_GUID (its GUID, FMI 3.0's instantiation
 * token), includes this header first, and defines the hooks declared below: its start,
 * its initialisation, its step and its variables. The shell does the rest the same way
 * for every model: the calling sequence (phases), the log ("name: message", errors under
 * logStatusError), the value-reference loops, and the FMU state (a copy of the model's
 * State, which starts with an IkfHead: get/set, serialise, each checked by its magic).
 * Functions of the interface a model does not offer report an error naming themselves.
 */
#ifndef IKF_FMI_SHELL_H
#define IKF_FMI_SHELL_H

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef IKF_FMI3
#include "fmi3Functions.h"
#define IKF_FMI "fmi3"
#else
#include "fmi2Functions.h"
#define IKF_FMI "fmi2"
#endif

#ifndef IKF_SHELL_GUID
#error "define IKF_SHELL_GUID (the model's GUID / instantiation token) before including fmi_shell.h"
#endif

typedef enum { IKF_INSTANTIATED, IKF_INITIALIZATION, IKF_STEPPING, IKF_TERMINATED } IkfPhase;
static const char *IKF_PHASE_TEXT[] = {"before " IKF_FMI "EnterInitializationMode",
                                       "in initialisation mode (call " IKF_FMI "ExitInitializationMode first)",
                                       "in step mode", "after " IKF_FMI "Terminate"};

/* The first member of every model's State (what an FMU state holds). */
typedef struct {
    unsigned magic;
    IkfPhase phase;
    double time;
} IkfHead;

/* The first member of every model's Instance. */
typedef struct {
    IkfHead *state;    /* the instance's State */
    size_t state_size; /* sizeof that State */
    char *name;
    int logging;
#ifdef IKF_FMI3
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logger;
#else
    fmi2CallbackFunctions callbacks;
#endif
} IkfShell;

enum { IKF_LOG_OK, IKF_LOG_DISCARD, IKF_LOG_ERROR };

/* ---- the hooks each model defines -------------------------------------------------------- */

/* A new instance (calloc'ed, its shell's state and state_size set, the state at its start
 * values), or NULL if the model cannot run (its log: the shell's). */
static IkfShell *ikf_model_new(void);
/* Back to the start values (fmi*Reset). */
static void ikf_model_reset(IkfShell *shell);
/* Leave initialisation mode: 1, or 0 with every problem logged (naming the parameter). */
static int ikf_model_exit_initialization(IkfShell *shell);
/* One communication step from t of size h in step mode: 1, or 0 with the reason logged
 * (ikf_step_allowed checks the calling sequence and the step). */
static int ikf_model_do_step(IkfShell *shell, double t, double h);
/* A variable's value: 1, or 0 if the model has no such variable of that type. */
static int ikf_model_get_real(IkfShell *shell, unsigned vr, double *value);
static int ikf_model_get_int(IkfShell *shell, unsigned vr, int *value);
/* Set a variable: 1; 0 if there is no such settable variable of that type; -1 if the
 * value is refused now (the reason logged). */
static int ikf_model_set_real(IkfShell *shell, unsigned vr, double value);
static int ikf_model_set_int(IkfShell *shell, unsigned vr, int value);

/* ---- what the models use ------------------------------------------------------------------ */

static void ikf_log(IkfShell *shell, int level, const char *format, ...) {
    char text[768], message[1024];
    va_list args;
    if (level == IKF_LOG_OK && !shell->logging) return;
    va_start(args, format);
    vsnprintf(text, sizeof text, format, args);
    va_end(args);
    snprintf(message, sizeof message, "%s: %s", shell->name ? shell->name : "", text);
#ifdef IKF_FMI3
    if (shell->logger)
        shell->logger(shell->env, level == IKF_LOG_ERROR ? fmi3Error : level == IKF_LOG_DISCARD ? fmi3Discard : fmi3OK,
                      level == IKF_LOG_ERROR ? "logStatusError" : level == IKF_LOG_DISCARD ? "logStatusDiscard"
                                                                                         : "logAll", message);
#else
    if (shell->callbacks.logger)
        shell->callbacks.logger(shell->callbacks.componentEnvironment, shell->name,
                                level == IKF_LOG_ERROR ? fmi2Error : level == IKF_LOG_DISCARD ? fmi2Discard : fmi2OK,
                                level == IKF_LOG_ERROR ? "logStatusError" : level == IKF_LOG_DISCARD
                                ? "logStatusDiscard" : "logAll", "%s", message);
#endif
}

static int ikf_bad_reference(IkfShell *shell, const char *function, unsigned vr) {
    ikf_log(shell, IKF_LOG_ERROR, "%s: no variable with value reference %u of that type (or not settable)", function,
            vr);
    return 0;
}

/* Whether a step from t of size h may be taken now (in step mode, h finite and > 0 and, if
 * `contiguous`, t where the last step ended); logs why not. */
static int ikf_step_allowed(IkfShell *shell, double t, double h, int contiguous) {
    const IkfHead *s = shell->state;
    if (s->phase != IKF_STEPPING) {
        ikf_log(shell, IKF_LOG_ERROR, IKF_FMI "DoStep %s is not allowed by the FMI calling sequence",
                IKF_PHASE_TEXT[s->phase]);
        return 0;
    }
    if (contiguous && !(fabs(t - s->time) <= fmax(1e-9 * fmax(fabs(t), fabs(s->time)), 1e-12))) {
        ikf_log(shell, IKF_LOG_ERROR, IKF_FMI "DoStep at currentCommunicationPoint %g s, but the FMU is at t = %g s "
                "(each step must start where the last one ended)", t, s->time);
        return 0;
    }
    if (!(isfinite(h) && h > 0)) {
        ikf_log(shell, IKF_LOG_ERROR, "refuses the step size %g s at t = %g s: the communication step must be "
                "finite and > 0", h, t);
        return 0;
    }
    return 1;
}

/* ---- the shell: calling sequence, state, value-reference loops --------------------------- */

static IkfShell *ikf_new_instance(const char *name, int logging) {
    IkfShell *shell = ikf_model_new();
    if (!shell) return NULL;
    shell->name = (char *)malloc(strlen(name ? name : "") + 1);
    if (!shell->name) { free(shell); return NULL; }
    strcpy(shell->name, name ? name : "");
    shell->logging = logging;
    return shell;
}

static void ikf_free_instance(IkfShell *shell) {
    if (!shell) return;
    free(shell->name);
    free(shell);
}

static int ikf_enter_initialization(IkfShell *shell) {
    if (shell->state->phase != IKF_INSTANTIATED) {
        ikf_log(shell, IKF_LOG_ERROR, IKF_FMI "EnterInitializationMode %s is not allowed",
                IKF_PHASE_TEXT[shell->state->phase]);
        return 0;
    }
    shell->state->phase = IKF_INITIALIZATION;
    return 1;
}

static int ikf_exit_initialization(IkfShell *shell) {
    if (shell->state->phase != IKF_INITIALIZATION) {
        ikf_log(shell, IKF_LOG_ERROR, IKF_FMI "ExitInitializationMode %s is not allowed",
                IKF_PHASE_TEXT[shell->state->phase]);
        return 0;
    }
    if (!ikf_model_exit_initialization(shell)) return 0;
    shell->state->phase = IKF_STEPPING;
    return 1;
}

static int ikf_get_reals(IkfShell *shell, const char *function, const unsigned *vr, size_t n, double *value) {
    size_t i;
    for (i = 0; i < n; i++)
        if (!ikf_model_get_real(shell, vr[i], &value[i])) return ikf_bad_reference(shell, function, vr[i]);
    return 1;
}

static int ikf_set_reals(IkfShell *shell, const char *function, const unsigned *vr, size_t n, const double *value) {
    size_t i;
    for (i = 0; i < n; i++) {
        int done = ikf_model_set_real(shell, vr[i], value[i]);
        if (done <= 0) return done == 0 ? ikf_bad_reference(shell, function, vr[i]) : 0;
    }
    return 1;
}

static int ikf_get_ints(IkfShell *shell, const char *function, const unsigned *vr, size_t n, int *value) {
    size_t i;
    for (i = 0; i < n; i++)
        if (!ikf_model_get_int(shell, vr[i], &value[i])) return ikf_bad_reference(shell, function, vr[i]);
    return 1;
}

static int ikf_set_ints(IkfShell *shell, const char *function, const unsigned *vr, size_t n, const int *value) {
    size_t i;
    for (i = 0; i < n; i++) {
        int done = ikf_model_set_int(shell, vr[i], value[i]);
        if (done <= 0) return done == 0 ? ikf_bad_reference(shell, function, vr[i]) : 0;
    }
    return 1;
}

static void *ikf_get_state(IkfShell *shell) {
    void *copy = malloc(shell->state_size);
    if (copy) memcpy(copy, shell->state, shell->state_size);
    return copy;
}

static int ikf_is_state(IkfShell *shell, const void *state, size_t size) {
    return state && size == shell->state_size && ((const IkfHead *)state)->magic == shell->state->magic;
}

static int ikf_set_state(IkfShell *shell, const void *state) {
    if (!ikf_is_state(shell, state, shell->state_size)) {
        ikf_log(shell, IKF_LOG_ERROR, "not a state of this FMU");
        return 0;
    }
    memcpy(shell->state, state, shell->state_size);
    return 1;
}

static int ikf_serialize(IkfShell *shell, const void *state, char *bytes, size_t size) {
    if (!ikf_is_state(shell, state, size)) {
        ikf_log(shell, IKF_LOG_ERROR, "a serialized state needs %u bytes (and a state of this FMU)",
                (unsigned)shell->state_size);
        return 0;
    }
    memcpy(bytes, state, size);
    return 1;
}

static void *ikf_deserialize(IkfShell *shell, const char *bytes, size_t size) {
    void *copy;
    if (!ikf_is_state(shell, bytes, size)) {
        ikf_log(shell, IKF_LOG_ERROR, "a serialized state of this FMU has %u bytes, got %u (or not ours)",
                (unsigned)shell->state_size, (unsigned)size);
        return NULL;
    }
    copy = malloc(size);
    if (copy) memcpy(copy, bytes, size);
    return copy;
}

static int ikf_unsupported(IkfShell *shell, const char *function) {
    if (shell) ikf_log(shell, IKF_LOG_ERROR, "%s is not supported by this FMU", function);
    return 0;
}

#ifndef IKF_FMI3
/* ==== FMI 2.0 co-simulation ================================================================ */

#define IKF_SHELL2 ((IkfShell *)c)
#define IKF_STATUS2(ok) ((ok) ? fmi2OK : fmi2Error)

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    (void)n; (void)categories;
    IKF_SHELL2->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean loggingOn) {
    IkfShell *shell;
    (void)resources; (void)visible;
    if (!functions || !functions->logger) return NULL;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, IKF_SHELL_GUID) != 0) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError", "%s: %s", name,
                          type != fmi2CoSimulation ? "this FMU supports co-simulation only"
                                                   : "the GUID does not match this FMU's " IKF_SHELL_GUID);
        return NULL;
    }
    shell = ikf_new_instance(name, loggingOn);
    if (!shell) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "%s: cannot be instantiated (out of memory, or generated code larger than the shell)", name);
        return NULL;
    }
    shell->callbacks = *functions;
    return shell;
}

void fmi2FreeInstance(fmi2Component c) { ikf_free_instance(IKF_SHELL2); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    IKF_SHELL2->state->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return IKF_STATUS2(ikf_enter_initialization(IKF_SHELL2)); }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return IKF_STATUS2(ikf_exit_initialization(IKF_SHELL2)); }

fmi2Status fmi2Terminate(fmi2Component c) {
    IKF_SHELL2->state->phase = IKF_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ikf_model_reset(IKF_SHELL2);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    return IKF_STATUS2(ikf_get_reals(IKF_SHELL2, "fmi2GetReal", vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    return IKF_STATUS2(ikf_set_reals(IKF_SHELL2, "fmi2SetReal", vr, nvr, value));
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    return IKF_STATUS2(ikf_get_ints(IKF_SHELL2, "fmi2GetInteger", vr, nvr, value));
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    return IKF_STATUS2(ikf_set_ints(IKF_SHELL2, "fmi2SetInteger", vr, nvr, value));
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)value;
    return nvr ? IKF_STATUS2(ikf_bad_reference(IKF_SHELL2, "fmi2GetBoolean", vr[0])) : fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)value;
    return nvr ? IKF_STATUS2(ikf_bad_reference(IKF_SHELL2, "fmi2SetBoolean", vr[0])) : fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)value;
    return nvr ? IKF_STATUS2(ikf_bad_reference(IKF_SHELL2, "fmi2GetString", vr[0])) : fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)value;
    return nvr ? IKF_STATUS2(ikf_bad_reference(IKF_SHELL2, "fmi2SetString", vr[0])) : fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    *FMUstate = ikf_get_state(IKF_SHELL2);
    return *FMUstate ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    return IKF_STATUS2(ikf_set_state(IKF_SHELL2, FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    if (FMUstate) { free(*FMUstate); *FMUstate = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    *size = IKF_SHELL2->state_size;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[], size_t size) {
    return IKF_STATUS2(ikf_serialize(IKF_SHELL2, FMUstate, bytes, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *FMUstate) {
    *FMUstate = ikf_deserialize(IKF_SHELL2, bytes, size);
    return *FMUstate ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return IKF_STATUS2(ikf_unsupported(IKF_SHELL2, "fmi2GetDirectionalDerivative"));
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return IKF_STATUS2(ikf_unsupported(IKF_SHELL2, "fmi2SetRealInputDerivatives"));
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return IKF_STATUS2(ikf_unsupported(IKF_SHELL2, "fmi2GetRealOutputDerivatives"));
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    return IKF_STATUS2(ikf_model_do_step(IKF_SHELL2, currentCommunicationPoint, communicationStepSize));
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return IKF_STATUS2(ikf_unsupported(IKF_SHELL2, "fmi2CancelStep (steps are synchronous)"));
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    ikf_log(IKF_SHELL2, IKF_LOG_DISCARD, "fmi2GetStatus: no asynchronous status");
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s == fmi2LastSuccessfulTime) { *value = IKF_SHELL2->state->time; return fmi2OK; }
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

#else
/* ==== FMI 3.0 co-simulation ================================================================ */

#define IKF_SHELL3 ((IkfShell *)instance)
#define IKF_STATUS3(ok) ((ok) ? fmi3OK : fmi3Error)

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)nCategories; (void)categories;
    IKF_SHELL3->logging = loggingOn;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    IkfShell *shell = NULL;
    char message[256];
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    if (instantiationToken && strcmp(instantiationToken, IKF_SHELL_GUID) == 0 && !eventModeUsed)
        shell = ikf_new_instance(instanceName, loggingOn);
    if (!shell) {
        if (logMessage) {
            snprintf(message, sizeof message, "%s: %s", instanceName ? instanceName : "",
                     eventModeUsed ? "this FMU has no event mode"
                     : !instantiationToken || strcmp(instantiationToken, IKF_SHELL_GUID) != 0
                     ? "the instantiation token does not match this FMU's " IKF_SHELL_GUID
                     : "cannot be instantiated (out of memory, or generated code larger than the shell)");
            logMessage(instanceEnvironment, fmi3Error, "logStatusError", message);
        }
        return NULL;
    }
    shell->env = instanceEnvironment;
    shell->logger = logMessage;
    return shell;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)instanceEnvironment; (void)logMessage;
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)instanceEnvironment; (void)logMessage; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { ikf_free_instance(IKF_SHELL3); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (!ikf_enter_initialization(IKF_SHELL3)) return fmi3Error;
    IKF_SHELL3->state->time = startTime;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    return IKF_STATUS3(ikf_exit_initialization(IKF_SHELL3));
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    if (IKF_SHELL3->state->phase == IKF_STEPPING) return fmi3OK;
    return IKF_STATUS3(ikf_unsupported(IKF_SHELL3, "fmi3EnterStepMode outside step mode"));
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    IKF_SHELL3->state->phase = IKF_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    ikf_model_reset(IKF_SHELL3);
    return fmi3OK;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    (void)nValues;
    return IKF_STATUS3(ikf_get_reals(IKF_SHELL3, "fmi3GetFloat64", valueReferences, nValueReferences, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    (void)nValues;
    return IKF_STATUS3(ikf_set_reals(IKF_SHELL3, "fmi3SetFloat64", valueReferences, nValueReferences, values));
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues) {
    (void)nValues;
    return IKF_STATUS3(ikf_get_ints(IKF_SHELL3, "fmi3GetInt32", valueReferences, nValueReferences, values));
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues) {
    (void)nValues;
    return IKF_STATUS3(ikf_set_ints(IKF_SHELL3, "fmi3SetInt32", valueReferences, nValueReferences, values));
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Boolean values[], size_t nValues) {
    (void)values; (void)nValues;
    return nValueReferences ? IKF_STATUS3(ikf_bad_reference(IKF_SHELL3, "fmi3GetBoolean", valueReferences[0])) : fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Boolean values[], size_t nValues) {
    (void)values; (void)nValues;
    return nValueReferences ? IKF_STATUS3(ikf_bad_reference(IKF_SHELL3, "fmi3SetBoolean", valueReferences[0])) : fmi3OK;
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    *FMUState = ikf_get_state(IKF_SHELL3);
    return *FMUState ? fmi3OK : fmi3Error;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    return IKF_STATUS3(ikf_set_state(IKF_SHELL3, FMUState));
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    (void)instance;
    if (FMUState) { free(*FMUState); *FMUState = NULL; }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)FMUState;
    *size = IKF_SHELL3->state_size;
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    return IKF_STATUS3(ikf_serialize(IKF_SHELL3, FMUState, (char *)serializedState, size));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    *FMUState = ikf_deserialize(IKF_SHELL3, (const char *)serializedState, size);
    return *FMUState ? fmi3OK : fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    int ok;
    (void)noSetFMUStatePriorToCurrentPoint;
    ok = ikf_model_do_step(IKF_SHELL3, currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = IKF_SHELL3->state->time;
    return IKF_STATUS3(ok);
}

/* ---- the parts of FMI 3.0 these FMUs do not offer: an error naming the function ----------- */

#define IKF_UNSUPPORTED(function, parameters) \
    fmi3Status function parameters { return IKF_STATUS3(ikf_unsupported(IKF_SHELL3, #function)); }

IKF_UNSUPPORTED(fmi3ActivateModelPartition, (fmi3Instance instance, fmi3ValueReference clockReference,
                fmi3Float64 activationTime))
IKF_UNSUPPORTED(fmi3CompletedIntegratorStep, (fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation))
IKF_UNSUPPORTED(fmi3EnterConfigurationMode, (fmi3Instance instance))
IKF_UNSUPPORTED(fmi3EnterContinuousTimeMode, (fmi3Instance instance))
IKF_UNSUPPORTED(fmi3EnterEventMode, (fmi3Instance instance))
IKF_UNSUPPORTED(fmi3EvaluateDiscreteStates, (fmi3Instance instance))
IKF_UNSUPPORTED(fmi3ExitConfigurationMode, (fmi3Instance instance))
IKF_UNSUPPORTED(fmi3GetAdjointDerivative, (fmi3Instance instance, const fmi3ValueReference unknowns[],
                size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity))
IKF_UNSUPPORTED(fmi3GetBinary, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetClock, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Clock values[]))
IKF_UNSUPPORTED(fmi3GetContinuousStateDerivatives, (fmi3Instance instance, fmi3Float64 derivatives[],
                size_t nContinuousStates))
IKF_UNSUPPORTED(fmi3GetContinuousStates, (fmi3Instance instance, fmi3Float64 continuousStates[],
                size_t nContinuousStates))
IKF_UNSUPPORTED(fmi3GetDirectionalDerivative, (fmi3Instance instance, const fmi3ValueReference unknowns[],
                size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity))
IKF_UNSUPPORTED(fmi3GetEventIndicators, (fmi3Instance instance, fmi3Float64 eventIndicators[],
                size_t nEventIndicators))
IKF_UNSUPPORTED(fmi3GetFloat32, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Float32 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Int16 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Int64 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Int8 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetIntervalDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]))
IKF_UNSUPPORTED(fmi3GetIntervalFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                fmi3IntervalQualifier qualifiers[]))
IKF_UNSUPPORTED(fmi3GetNominalsOfContinuousStates, (fmi3Instance instance, fmi3Float64 nominals[],
                size_t nContinuousStates))
IKF_UNSUPPORTED(fmi3GetNumberOfContinuousStates, (fmi3Instance instance, size_t *nContinuousStates))
IKF_UNSUPPORTED(fmi3GetNumberOfEventIndicators, (fmi3Instance instance, size_t *nEventIndicators))
IKF_UNSUPPORTED(fmi3GetNumberOfVariableDependencies, (fmi3Instance instance, fmi3ValueReference valueReference,
                size_t *nDependencies))
IKF_UNSUPPORTED(fmi3GetOutputDerivatives, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetShiftDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3Float64 shifts[]))
IKF_UNSUPPORTED(fmi3GetShiftFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]))
IKF_UNSUPPORTED(fmi3GetString, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3String values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetUInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt16 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetUInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt32 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetUInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt64 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetUInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, fmi3UInt8 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3GetVariableDependencies, (fmi3Instance instance, fmi3ValueReference dependent,
                size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[], size_t nDependencies))
IKF_UNSUPPORTED(fmi3SetBinary, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetClock, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Clock values[]))
IKF_UNSUPPORTED(fmi3SetContinuousStates, (fmi3Instance instance, const fmi3Float64 continuousStates[],
                size_t nContinuousStates))
IKF_UNSUPPORTED(fmi3SetFloat32, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Float32 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Int16 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Int64 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Int8 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetIntervalDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Float64 intervals[]))
IKF_UNSUPPORTED(fmi3SetIntervalFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]))
IKF_UNSUPPORTED(fmi3SetShiftDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3Float64 shifts[]))
IKF_UNSUPPORTED(fmi3SetShiftFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]))
IKF_UNSUPPORTED(fmi3SetString, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3String values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetTime, (fmi3Instance instance, fmi3Float64 time))
IKF_UNSUPPORTED(fmi3SetUInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt16 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetUInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt32 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetUInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt64 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3SetUInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[],
                size_t nValueReferences, const fmi3UInt8 values[], size_t nValues))
IKF_UNSUPPORTED(fmi3UpdateDiscreteStates, (fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                fmi3Float64 *nextEventTime))

#endif /* IKF_FMI3 */
#endif /* IKF_FMI_SHELL_H */
