/*
 * The ikf estimator of several range sensors as a native FMU (C99): FMI 2.0
 * co-simulation, or FMI 3.0 co-simulation when compiled with -DIKF_FMI3.
 *
 * Only the FMU's model side is written here: its variables, its state (with the lag
 * history), its parameter checks and the calling sequence of a filter cycle; the FMI
 * interface, the log and the FMU-state copies are the shell the estimators share
 * (estimator_shell.h/.inc). The arithmetic is ikf_generated.c, which CasADi generated
 * (ikf.estimation.codegen.fused_functions): ikf_cycle_m<mode> is one communication point,
 * every sensor's reading inverted through its own curve, given its R and screened and
 * used in turn by ikf.core.kalman.sensor_update, as ikf.estimation.filtering.fusion_pass
 * does; ikf_predict the prediction; ikf_lag the interpolation of ikf.core.delay.value_at.
 * ikf_model.h (written by ikf.cosim.native_build) holds the value references, the start
 * values, the sensor names and the build's constants.
 *
 * Timing is that of the Python fused estimator FMU (ikf.cosim.fused_estimator_slave):
 * at t_k the outputs are one filter cycle on the current inputs, and fmi*DoStep commits
 * it (the prediction with Q + q1 (h v_odo)^2, ikf run's per-step Q): the dead-reckoned
 * position moves by h * v_odo (accumulated as x0 + sum(h v), the
 * sum ikf.core.odometry.dead_reckoning takes) and the prior becomes the prediction. A
 * sensor that lags by L s compares its reading with the dead-reckoned position at t - L,
 * from a history of (t, x_dr) kept back to the longest lag (IKF_HISTORY samples at most).
 * With drive_lag > 0 (ikf run --sensor ... --drive-lag) dead reckoning and Q's speed term take
 * the drive's velocity instead of v_odo: a first-order lag behind it (the shell's
 * drive_velocity and drive_follows, ikf_drive_lag generated from ikf.core.odometry.lag_step, as
 * the one-sensor estimator), its state (v_drive) part of the FMU state.
 */
#include "ikf_model.h"
#include "ikf_generated.h"
#include "estimator_shell.h"

#define S IKF_N_SENSORS

/* Everything an FMU state holds: parameters, inputs, the calling-sequence state, the filter's
 * and the lag history (a ring of IKF_HISTORY samples, oldest at `head`). */
struct State {
    IKF_STATE_FIELDS
    double run[S];                /* each sensor's consecutive gate rejections */
    double z_last[S];             /* each sensor's z of its last rejected reading (NaN: none) */
    double max_lag;               /* the longest lag, fixed at initialisation */
    int head, count;
    double history_t[IKF_HISTORY], history_x[IKF_HISTORY];
};

#define STATE_MAGIC 0x696b6632u

typedef int (*Generated)(const double **arg, double **res, long long *iw, double *w, int mem);
static const Generated CYCLES[3] = IKF_CYCLES;
static const Work CYCLE_WORK[3] = IKF_CYCLE_WORK;
static const char *SENSOR_NAME[S] = IKF_SENSOR_NAMES;
/* Why a sensor cannot run a noise mode (NULL: it can), by sensor and mode. */
static const char *MODE_PROBLEM[S][3] = IKF_MODE_PROBLEMS;

/* What one cycle gives (the generated cycle's outputs). */
typedef struct {
    double err, p, gain[S], innovation[S], r[S], status[S], run[S], z_last[S];
} Cycle;

struct Instance {
    State state;
    IKF_SHELL_FIELDS
    double x_dr;
    Cycle out;
};

static void start_model(State *s) {
    int i;
    for (i = 0; i < S; i++) s->z_last[i] = NAN;
}

static int generated_fits(void) {
    int m;
    for (m = 0; m < 3; m++)
        if (CYCLE_WORK[m] && !work_fits(CYCLE_WORK[m])) return 0;
    return work_fits(ikf_predict_work) && work_fits(ikf_lag_work) && work_fits(ikf_step_q_work)
        && work_fits(ikf_drive_lag_work);
}

/* ---- the parameter checks ------------------------------------------------------------------ */

/* Check every parameter, log each problem (naming the parameter), return how many. */
static int check_parameters(Instance *inst, int quiet) {
    const State *s = &inst->state;
    const double *r = s->real;
    int n = 0, k, mode = s->integer[IKF_INT_NOISE_MODE];
#define PROBLEM(...) (n += quiet ? 1 : problem(inst, __VA_ARGS__))
    if (s->integer[IKF_INT_ACCEPT] != 0 && s->integer[IKF_INT_ACCEPT] != 1)
        PROBLEM("parameter accept must be 0 (by the reading) or 1 (by the prediction), got %d",
                s->integer[IKF_INT_ACCEPT]);
    if (mode < 0 || mode > 2)
        PROBLEM("parameter noise_mode must be 0 (each sensor's pooled R), 1 (each sensor's R of the predicted "
                "bin) or 2 (each sensor's continuous noise fit), got %d", mode);
    if (!(isfinite(r[IKF_VR_GATE]) && r[IKF_VR_GATE] >= 0))
        PROBLEM("parameter gate must be finite and >= 0 (0 = off), got %s", num(inst, r[IKF_VR_GATE]));
    if (!(isfinite(r[IKF_VR_Q]) && r[IKF_VR_Q] > 0))
        PROBLEM("parameter Q must be finite and > 0 m^2, got %s", num(inst, r[IKF_VR_Q]));
    if (!(isfinite(r[IKF_VR_Q1]) && r[IKF_VR_Q1] >= 0))
        PROBLEM("parameter q1 must be finite and >= 0, got %s", num(inst, r[IKF_VR_Q1]));
    if (!(isfinite(r[IKF_VR_P0]) && r[IKF_VR_P0] > 0))
        PROBLEM("parameter P0 must be finite and > 0 m^2, got %s", num(inst, r[IKF_VR_P0]));
    if (!isfinite(r[IKF_VR_X0])) PROBLEM("parameter x0 must be finite m, got %s", num(inst, r[IKF_VR_X0]));
    if (!isfinite(r[IKF_VR_ERR0])) PROBLEM("parameter err0 must be finite m, got %s", num(inst, r[IKF_VR_ERR0]));
    n += drive_lag_problems(inst, quiet);
    for (k = 0; k < S; k++) {
        double lag = r[IKF_VR_LAG + k];
        if (!(isfinite(lag) && lag >= 0))
            PROBLEM("parameter %s.lag must be finite and >= 0 s, got %s", SENSOR_NAME[k], num(inst, lag));
        if (mode >= 0 && mode <= 2 && MODE_PROBLEM[k][mode])
            PROBLEM("sensor %s: noise_mode %d cannot run with its model: %s", SENSOR_NAME[k], mode,
                    MODE_PROBLEM[k][mode]);
    }
#undef PROBLEM
    return n;
}

/* ---- one filter cycle on the current inputs (generated arithmetic) --------------------- */

/* The dead-reckoned position at `at`, as ikf.core.delay.value_at takes it from the history
 * (the interval found here, the interpolation generated). */
static double position_at(Instance *inst, double at) {
    const State *s = &inst->state;
    int lo = 0, hi = s->count, i;
    double t0, t1, x0, x1, x;
    if (s->count == 1) return s->history_x[s->head];
    while (lo < hi) {  /* how many samples are at or before `at` (numpy.searchsorted, side right) */
        int mid = (lo + hi) / 2;
        if (s->history_t[(s->head + mid) % IKF_HISTORY] <= at) lo = mid + 1;
        else hi = mid;
    }
    i = lo - 1 < 0 ? 0 : lo - 1 > s->count - 2 ? s->count - 2 : lo - 1;
    t0 = s->history_t[(s->head + i) % IKF_HISTORY]; t1 = s->history_t[(s->head + i + 1) % IKF_HISTORY];
    x0 = s->history_x[(s->head + i) % IKF_HISTORY]; x1 = s->history_x[(s->head + i + 1) % IKF_HISTORY];
    inst->arg[0] = &t0; inst->arg[1] = &t1; inst->arg[2] = &x0; inst->arg[3] = &x1; inst->arg[4] = &at;
    inst->res[0] = &x;
    (void)ikf_lag(inst->arg, inst->res, inst->iw, inst->w, 0);
    return x;
}

static void cycle(Instance *inst) {
    State *s = &inst->state;
    double err, p, x_dr, x_dr_s[S], run[S], z_last[S], accept;
    int i, mode;
    if (inst->cycle_valid) return;
    inst->cycle_valid = 1;
    if (!configured(inst)) {
        inst->x_dr = inst->out.err = inst->out.p = NAN;
        for (i = 0; i < S; i++) {
            inst->out.gain[i] = inst->out.innovation[i] = inst->out.r[i] = NAN;
            inst->out.status[i] = 1;
        }
        return;
    }
    if (s->started) {
        x_dr = s->x_start + s->travelled; err = s->err; p = s->p;
        for (i = 0; i < S; i++) {
            double lag = s->real[IKF_VR_LAG + i];
            x_dr_s[i] = lag == 0.0 ? x_dr : position_at(inst, s->time - lag);
            run[i] = s->run[i]; z_last[i] = s->z_last[i];
        }
    } else {  /* initialisation mode: the start from the current parameters, a history of one sample */
        x_dr = s->real[IKF_VR_X0]; err = s->real[IKF_VR_ERR0]; p = s->real[IKF_VR_P0];
        for (i = 0; i < S; i++) { x_dr_s[i] = x_dr; run[i] = 0; z_last[i] = NAN; }
    }
    inst->x_dr = x_dr;
    mode = s->integer[IKF_INT_NOISE_MODE];
    accept = s->integer[IKF_INT_ACCEPT];
    inst->arg[0] = &err; inst->arg[1] = &p; inst->arg[2] = s->real + IKF_VR_VOLTAGE; inst->arg[3] = x_dr_s;
    inst->arg[4] = &accept; inst->arg[5] = &s->real[IKF_VR_GATE]; inst->arg[6] = run; inst->arg[7] = z_last;
    inst->res[0] = &inst->out.err; inst->res[1] = &inst->out.p; inst->res[2] = inst->out.gain;
    inst->res[3] = inst->out.innovation; inst->res[4] = inst->out.r; inst->res[5] = inst->out.status;
    inst->res[6] = inst->out.run; inst->res[7] = inst->out.z_last;
    (void)CYCLES[mode](inst->arg, inst->res, inst->iw, inst->w, 0);
}

/* ---- the calling sequence -------------------------------------------------------------- */

static int exit_initialization(Instance *inst) {
    State *s = &inst->state;
    int i;
    if (!exit_allowed(inst)) return 0;
    s->max_lag = 0.0;
    for (i = 0; i < S; i++) {
        s->run[i] = 0;
        s->z_last[i] = NAN;
        if (s->real[IKF_VR_LAG + i] > s->max_lag) s->max_lag = s->real[IKF_VR_LAG + i];
    }
    s->head = 0;
    s->count = 1;
    s->history_t[0] = s->time;
    s->history_x[0] = s->real[IKF_VR_X0];
    start_filter(inst);
    return 1;
}

static int do_step(Instance *inst, double t, double h) {
    State *s = &inst->state;
    double time, horizon, q;
    double v_drive = drive_velocity(s);  /* the odometry's velocity, or with a drive lag the drive's */
    int i, drop = 0;
    if (!step_allowed(inst, t, h)) return 0;
    /* The history after this step: later steps look back to t - lag or later, so a sample
     * whose successor is that old is never needed again (as the Python fused FMU keeps it). */
    time = t + h;
    horizon = time - s->max_lag;
    while (s->count - drop >= 2 && s->history_t[(s->head + drop + 1) % IKF_HISTORY] <= horizon) drop++;
    if (s->count - drop >= IKF_HISTORY) {
        log_message(inst, LOG_ERROR, "%s: the longest sensor lag, %s s, spans more than %d communication steps "
                    "of %s s: the native FMU keeps %d samples of the dead-reckoned position (take longer steps)",
                    inst->name, num(inst, s->max_lag), IKF_HISTORY - 1, num(inst, h), IKF_HISTORY);
        return 0;
    }
    cycle(inst);
    inst->arg[0] = &v_drive; inst->arg[1] = &h; inst->arg[2] = &s->real[IKF_VR_Q];
    inst->arg[3] = &s->real[IKF_VR_Q1]; inst->res[0] = &q;
    (void)ikf_step_q(inst->arg, inst->res, inst->iw, inst->w, 0);  /* Q + q1 (v h)^2 */
    advance(inst, inst->out.err, inst->out.p, q, v_drive, t, h);
    drive_follows(inst, v_drive, h);  /* the drive a step later, answering this command */
    for (i = 0; i < S; i++) { s->run[i] = inst->out.run[i]; s->z_last[i] = inst->out.z_last[i]; }
    s->head = (s->head + drop) % IKF_HISTORY;
    s->count -= drop;
    s->history_t[(s->head + s->count) % IKF_HISTORY] = time;
    s->history_x[(s->head + s->count) % IKF_HISTORY] = s->x_start + s->travelled;
    s->count++;
    while (s->count >= 2 && s->history_t[(s->head + 1) % IKF_HISTORY] <= horizon) {
        s->head = (s->head + 1) % IKF_HISTORY;
        s->count--;
    }
    return 1;
}

/* ---- the variables the model adds to the shell's (see estimator_shell.h) ------------------ */

static const char *fixed_parameter(unsigned vr) {
    static const char *LAG_NAME[S] = IKF_LAG_NAMES;
    if (vr >= IKF_VR_LAG && vr < IKF_VR_LAG + S) return LAG_NAME[vr - IKF_VR_LAG];
    return vr == IKF_VR_X0 ? "x0" : vr == IKF_VR_P0 ? "P0" : vr == IKF_VR_ERR0 ? "err0"
        : vr == IKF_VR_DRIVE_LAG ? "drive_lag" : NULL;
}

static int output_real(Instance *inst, unsigned vr, double *value) {
    if (vr < IKF_N_REAL_IN || vr >= IKF_N_REAL) return 0;
    cycle(inst);
    if (vr == IKF_VR_X_HAT) *value = inst->x_dr - inst->out.err;
    else if (vr == IKF_VR_ERR_HAT) *value = inst->out.err;
    else if (vr == IKF_VR_P) *value = inst->out.p;
    else if (vr == IKF_VR_X_DR) *value = inst->x_dr;
    else if (vr < IKF_VR_R + S) *value = inst->out.r[vr - IKF_VR_R];
    else if (vr < IKF_VR_K + S) *value = inst->out.gain[vr - IKF_VR_K];
    else *value = inst->out.innovation[vr - IKF_VR_INNOVATION];
    return 1;
}

static int output_int(Instance *inst, unsigned vr, int *value) {
    if (vr < IKF_VR_STATUS || vr >= IKF_VR_STATUS + S) return 0;
    cycle(inst);
    *value = (int)inst->out.status[vr - IKF_VR_STATUS];
    return 1;
}

static int get_bool(Instance *inst, unsigned vr, int *value) {
    (void)inst; (void)vr; (void)value;
    return 0;  /* no Boolean variables */
}

#include "estimator_shell.inc"
