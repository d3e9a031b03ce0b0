/* The FMI shell of the native estimator FMUs (see estimator_shell.h), included at the end
 * of estimator.c and fused_estimator.c. */

/* The shortest "%g" form of x that reads back as x (what Python's repr shows), in one of
 * the instance's rotating buffers (a message may show several numbers). */
static const char *num(Instance *inst, double x) {
    char *buffer = inst->numbers[inst->next_number++ % 8];
    int digits;
    for (digits = 1; digits <= 17; digits++) {
        snprintf(buffer, 32, "%.*g", digits, x);
        if (!isfinite(x) || strtod(buffer, NULL) == x) break;
    }
    return buffer;
}

static void log_message(Instance *inst, int error, const char *format, ...) {
    char buffer[1024];
    va_list args;
    if (!error && !inst->logging) return;
    va_start(args, format);
    vsnprintf(buffer, sizeof buffer, format, args);
    va_end(args);
#ifdef IKF_FMI3
    if (inst->logger)
        inst->logger(inst->env, error ? fmi3Error : fmi3OK, error ? "logStatusError" : "logAll", buffer);
#else
    if (inst->callbacks.logger)
        inst->callbacks.logger(inst->callbacks.componentEnvironment, inst->name, error ? fmi2Error : fmi2OK,
                               error ? "logStatusError" : "logAll", "%s", buffer);
#endif
}

static int problem(Instance *inst, const char *format, ...) {
    char buffer[768];
    va_list args;
    va_start(args, format);
    vsnprintf(buffer, sizeof buffer, format, args);
    va_end(args);
    log_message(inst, LOG_ERROR, "%s: %s", inst->name, buffer);
    return 1;
}

static void set_start(State *s) {
    static const double REAL_START[IKF_N_REAL_IN] = IKF_REAL_START;
    static const int INT_START[IKF_N_INT_IN] = IKF_INT_START;
    memset(s, 0, sizeof *s);
    s->magic = STATE_MAGIC;
    memcpy(s->real, REAL_START, sizeof REAL_START);
    memcpy(s->integer, INT_START, sizeof INT_START);
    s->phase = INSTANTIATED;
    s->err = s->p = s->x_start = s->v_drive = NAN;
    start_model(s);
}

/* The filter's start from the parameters, at the end of ExitInitializationMode. */
static void start_filter(Instance *inst) {
    State *s = &inst->state;
    s->x_start = s->real[IKF_VR_X0];
    s->travelled = 0.0;
    s->err = s->real[IKF_VR_ERR0];
    s->p = s->real[IKF_VR_P0];
    s->v_drive = NAN;
    s->steps = 0;
    s->started = 1;
    s->phase = STEPPING;
    invalidate(inst, 1);
}

/* The end of a step from t by h: the prior of the next sample is the prediction of this
 * one's posterior with process noise q (generated: ikf_predict), the dead-reckoned position
 * moves by h v (the paper's eq. (1), summed as ikf.core.odometry.dead_reckoning sums it; v the
 * odometry's velocity, or the drive's when it lags behind it). */
static void advance(Instance *inst, double err_post, double p_post, double q, double v, double t, double h) {
    State *s = &inst->state;
    double next[2];
    inst->arg[0] = &err_post; inst->arg[1] = &p_post; inst->arg[2] = &q;
    inst->res[0] = next; inst->res[1] = next + 1;
    (void)ikf_predict(inst->arg, inst->res, inst->iw, inst->w, 0);
    s->travelled += h * v;
    s->err = next[0];
    s->p = next[1];
    s->steps++;
    s->time = t + h;
    invalidate(inst, 0);
}

/* The drive's lag behind the commanded v_odo (ikf run --drive-lag): the parameter's check (how
 * many problems; logged unless quiet), the velocity dead reckoning and Q's speed term take in this
 * step (v_odo, or with drive_lag > 0 the drive's, which starts at the first command, as
 * ikf.core.odometry.lagged_velocity), and the drive a step of h later, answering this command
 * (generated from ikf.core.odometry.lag_step: ikf_drive_lag). */
static int drive_lag_problems(Instance *inst, int quiet) {
    double lag = inst->state.real[IKF_VR_DRIVE_LAG];
    if (isfinite(lag) && lag >= 0) return 0;
    return quiet ? 1 : problem(inst, "parameter drive_lag must be finite and >= 0 s (0 = none), got %s", num(inst, lag));
}

static double drive_velocity(const State *s) {
    return s->real[IKF_VR_DRIVE_LAG] > 0 && s->steps > 0 ? s->v_drive : s->real[IKF_VR_V_ODO];
}

static void drive_follows(Instance *inst, double v_drive, double h) {
    State *s = &inst->state;
    if (!(s->real[IKF_VR_DRIVE_LAG] > 0)) return;
    inst->arg[0] = &v_drive; inst->arg[1] = &s->real[IKF_VR_V_ODO]; inst->arg[2] = &h;
    inst->arg[3] = &s->real[IKF_VR_DRIVE_LAG]; inst->res[0] = &s->v_drive;
    (void)ikf_drive_lag(inst->arg, inst->res, inst->iw, inst->w, 0);
}

static int work_fits(Work work) {
    long long n_arg, n_res, n_iw, n_w;
    (void)work(&n_arg, &n_res, &n_iw, &n_w);
    return n_arg <= IKF_ARG && n_res <= IKF_RES && n_iw <= IKF_IW && n_w <= IKF_WORK;
}

static void invalidate(Instance *inst, int parameters) {
    inst->cycle_valid = 0;
    if (parameters) inst->config_valid = 0;
}

static int configured(Instance *inst) {
    if (!inst->config_valid) {
        inst->n_problems = check_parameters(inst, 1);
        inst->config_valid = 1;
    }
    return inst->n_problems == 0;
}

/* Whether ExitInitializationMode may start the filter: the calling sequence and the parameters. */
static int exit_allowed(Instance *inst) {
    if (inst->state.phase != INITIALIZATION) {
        log_message(inst, LOG_ERROR, "%s: " FMI "ExitInitializationMode %s is not allowed by the FMI calling sequence",
                    inst->name, PHASE_TEXT[inst->state.phase]);
        return 0;
    }
    invalidate(inst, 1);
    return check_parameters(inst, 0) == 0;
}

/* Whether a step from t by h may be taken: the calling sequence, the time, the step size and
 * the parameters (each problem logged). */
static int step_allowed(Instance *inst, double t, double h) {
    const State *s = &inst->state;
    if (s->phase != STEPPING) {
        log_message(inst, LOG_ERROR, "%s: " FMI "DoStep %s is not allowed by the FMI calling sequence", inst->name,
                    PHASE_TEXT[s->phase]);
        return 0;
    }
    if (!(fabs(t - s->time) <= fmax(1e-9 * fmax(fabs(t), fabs(s->time)), 1e-12))) {
        log_message(inst, LOG_ERROR, "%s: " FMI "DoStep at currentCommunicationPoint %s s, but the FMU is at t = "
                    "%s s (each step must start where the last one ended)", inst->name, num(inst, t), num(inst, s->time));
        return 0;
    }
    if (!(isfinite(h) && h > 0)) {
        log_message(inst, LOG_ERROR, "%s: refuses the step size %s s at t = %s s: the communication step "
                    "must be finite and > 0", inst->name, num(inst, h), num(inst, t));
        return 0;
    }
    if (!configured(inst)) {
        (void)check_parameters(inst, 0);
        return 0;
    }
    return 1;
}

static int set_real(Instance *inst, unsigned vr, double value) {
    const char *fixed;
    if (vr >= IKF_N_REAL_IN) {
        log_message(inst, LOG_ERROR, "%s: variable %u is an output and cannot be set", inst->name, vr);
        return 0;
    }
    fixed = fixed_parameter(vr);
    if (inst->state.phase == STEPPING && fixed) {
        log_message(inst, LOG_ERROR, "%s: parameter %s is fixed after initialisation", inst->name, fixed);
        return 0;
    }
    inst->state.real[vr] = value;
    invalidate(inst, vr >= IKF_VR_Q);
    return 1;
}

static int get_real(Instance *inst, unsigned vr, double *value) {
    if (vr < IKF_N_REAL_IN) *value = inst->state.real[vr];
    else if (vr == IKF_VR_TIME) *value = inst->state.time;
    else return output_real(inst, vr, value);
    return 1;
}

static int set_int(Instance *inst, unsigned vr, int value) {
    const char *fixed;
    if (vr < IKF_VR_NOISE_MODE || vr >= IKF_VR_NOISE_MODE + IKF_N_INT_IN) return 0;
    fixed = fixed_parameter(vr);
    if (inst->state.phase == STEPPING && fixed) {
        log_message(inst, LOG_ERROR, "%s: parameter %s is fixed after initialisation", inst->name, fixed);
        return 0;
    }
    inst->state.integer[vr - IKF_VR_NOISE_MODE] = value;
    invalidate(inst, 1);
    return 1;
}

static int get_int(Instance *inst, unsigned vr, int *value) {
    if (vr < IKF_VR_NOISE_MODE || vr >= IKF_VR_NOISE_MODE + IKF_N_INT_IN) return output_int(inst, vr, value);
    *value = inst->state.integer[vr - IKF_VR_NOISE_MODE];
    return 1;
}

static Instance *instantiate(const char *name, int logging) {
    Instance *inst = (Instance *)calloc(1, sizeof(Instance));
    if (!inst) return NULL;
    inst->name = (char *)malloc(strlen(name ? name : "") + 1);
    if (!inst->name) { free(inst); return NULL; }
    strcpy(inst->name, name ? name : "");
    inst->logging = logging;
    set_start(&inst->state);
    return inst;
}

static void free_instance(Instance *inst) {
    if (!inst) return;
    free(inst->name);
    free(inst);
}

static int bad_reference(Instance *inst, const char *function, unsigned vr) {
    log_message(inst, LOG_ERROR, "%s: %s: no variable with value reference %u of that type (or not settable)",
                inst->name, function, vr);
    return 0;
}

static void *get_state(Instance *inst) {
    State *copy = (State *)malloc(sizeof(State));
    if (copy) *copy = inst->state;
    return copy;
}

static int set_state(Instance *inst, const void *state) {
    const State *s = (const State *)state;
    if (!s || s->magic != STATE_MAGIC) {
        log_message(inst, LOG_ERROR, "%s: not a state of this FMU", inst->name);
        return 0;
    }
    inst->state = *s;
    invalidate(inst, 1);
    return 1;
}

static void *deserialize(Instance *inst, const char *bytes, size_t size) {
    State *copy;
    if (size != sizeof(State) || ((const State *)(const void *)bytes)->magic != STATE_MAGIC) {
        log_message(inst, LOG_ERROR, "%s: a serialized state of this FMU has %u bytes, got %u (or not ours)",
                    inst->name, (unsigned)sizeof(State), (unsigned)size);
        return NULL;
    }
    copy = (State *)malloc(sizeof(State));
    if (copy) memcpy(copy, bytes, sizeof(State));
    return copy;
}

#ifndef IKF_FMI3
/* ==== FMI 2.0 co-simulation ================================================================ */

#define INST ((Instance *)c)
#define STATUS(ok) ((ok) ? fmi2OK : fmi2Error)

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    (void)n; (void)categories;
    INST->logging = loggingOn;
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
    if (!guid || strcmp(guid, IKF_GUID) != 0) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "%s: GUID %s does not match this FMU's %s", name, guid ? guid : "(null)", IKF_GUID);
        return NULL;
    }
    if (!generated_fits()) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "%s: the generated code needs more work memory than the shell has", name);
        return NULL;
    }
    inst = instantiate(name, loggingOn);
    if (!inst) return NULL;
    inst->callbacks = *functions;
    return inst;
}

void fmi2FreeInstance(fmi2Component c) { free_instance(INST); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (INST->state.phase != INSTANTIATED) {
        log_message(INST, LOG_ERROR, "%s: fmi2SetupExperiment is allowed only after fmi2Instantiate", INST->name);
        return fmi2Error;
    }
    INST->state.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    if (INST->state.phase != INSTANTIATED) {
        log_message(INST, LOG_ERROR, "%s: fmi2EnterInitializationMode %s is not allowed", INST->name,
                    PHASE_TEXT[INST->state.phase]);
        return fmi2Error;
    }
    INST->state.phase = INITIALIZATION;
    invalidate(INST, 1);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return STATUS(exit_initialization(INST)); }

fmi2Status fmi2Terminate(fmi2Component c) {
    INST->state.phase = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    set_start(&INST->state);
    invalidate(INST, 1);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    size_t i;
    for (i = 0; i < nvr; i++)
        if (!get_real(INST, vr[i], &value[i])) return STATUS(bad_reference(INST, "fmi2GetReal", vr[i]));
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    size_t i;
    for (i = 0; i < nvr; i++) {
        int v;
        if (!get_int(INST, vr[i], &v)) return STATUS(bad_reference(INST, "fmi2GetInteger", vr[i]));
        value[i] = v;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    size_t i;
    for (i = 0; i < nvr; i++) {
        int v;
        if (!get_bool(INST, vr[i], &v)) return STATUS(bad_reference(INST, "fmi2GetBoolean", vr[i]));
        value[i] = v;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)value;
    return nvr ? STATUS(bad_reference(INST, "fmi2GetString", vr[0])) : fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    size_t i;
    for (i = 0; i < nvr; i++)
        if (!set_real(INST, vr[i], value[i])) return fmi2Error;
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    size_t i;
    for (i = 0; i < nvr; i++)
        if (!set_int(INST, vr[i], value[i])) return STATUS(bad_reference(INST, "fmi2SetInteger", vr[i]));
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)value;
    return nvr ? STATUS(bad_reference(INST, "fmi2SetBoolean", vr[0])) : fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)value;
    return nvr ? STATUS(bad_reference(INST, "fmi2SetString", vr[0])) : fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    *FMUstate = get_state(INST);
    return *FMUstate ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) { return STATUS(set_state(INST, FMUstate)); }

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
    if (size != sizeof(State) || !FMUstate) {
        log_message(INST, LOG_ERROR, "%s: a serialized state needs %u bytes", INST->name, (unsigned)sizeof(State));
        return fmi2Error;
    }
    memcpy(bytes, FMUstate, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *FMUstate) {
    *FMUstate = deserialize(INST, bytes, size);
    return *FMUstate ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    log_message(INST, LOG_ERROR, "%s: directional derivatives are not provided", INST->name);
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_message(INST, LOG_ERROR, "%s: input derivatives are not used", INST->name);
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_message(INST, LOG_ERROR, "%s: output derivatives are not provided", INST->name);
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    return STATUS(do_step(INST, currentCommunicationPoint, communicationStepSize));
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    log_message(INST, LOG_ERROR, "%s: fmi2CancelStep: steps are never asynchronous", INST->name);
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    log_message(INST, LOG_ERROR, "%s: fmi2GetStatus: steps are never asynchronous", INST->name);
    return fmi2Error;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s == fmi2LastSuccessfulTime) { *value = INST->state.time; return fmi2OK; }
    return fmi2Error;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value;
    return fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)c; (void)s; (void)value;
    return fmi2Error;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value;
    return fmi2Error;
}

#else
#include "estimator_fmi3.inc"
#endif
