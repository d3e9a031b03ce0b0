/*
 * The ikf estimator of one sensor as a native FMU (C99): FMI 2.0 co-simulation, or FMI 3.0
 * co-simulation when compiled with -DIKF_FMI3, from this one source.
 *
 * Only the FMU's model side is written here: its variables, its state, its parameter
 * checks and the calling sequence of a filter cycle; the FMI interface, the log and the
 * FMU-state copies are the shell the estimators share (estimator_shell.h/.inc). The
 * arithmetic of a filter cycle (the reading's inverse through the sensor curve, its bins,
 * R, the screening, the update (in distance or, with update 1, in volts) and the prediction;
 * with noise mode 3 the continuous noise fit's fine bins and their R, ikf_configure_fit, and
 * the update on them, ikf_update_fit) is ikf_generated.c, which CasADi
 * generated from ikf.core.kalman and the sensor model (ikf.estimation.codegen);
 * ikf_model.h (written by ikf.cosim.native_build) holds the value references, the start
 * values and the build's constants.
 *
 * Timing is that of the Python estimator FMU (ikf.cosim.estimator_slave): at
 * communication point t_k the outputs are one filter cycle on the current inputs
 * (direct feedthrough from ir_voltage), and fmi*DoStep commits it: the dead-reckoned
 * position moves by h * v_odo (accumulated as x0 + sum(h v), the sum
 * ikf.core.odometry.dead_reckoning takes) and the prior becomes the prediction, with the
 * process noise Q + q1 (h v_odo)^2 (ikf run's per-step Q; q1 = 0: a constant Q). With
 * drive_lag > 0 (ikf run --drive-lag) both take the drive's velocity instead of v_odo: a
 * first-order lag behind it, stepped by ikf_drive_lag (generated from ikf.core.odometry.lag_step),
 * its state (v_drive) part of the FMU state. With error_model 1 (scale) or 2 (bias), ikf run --model,
 * the error has a second state, a drift d of the odometry: the update is ikf_update_drift
 * (ikf_update_drift_fit in noise mode 3; the same screening, then ikf.core.kalman.update_drift) and
 * the prediction ikf_predict_drift (ikf.core.kalman.predict_drift) with g = v h (scale; v the
 * velocity dead reckoning takes) or h (bias) and the drift's Q drift_q h; d, P01 and P11 are part
 * of the FMU state.
 */
#include "ikf_model.h"
#include "ikf_generated.h"
#include "estimator_shell.h"

#define N_UPDATE_OUT 16
enum { U_STATUS, U_P_ADDED, U_RUN, U_R, U_ERR_POST, U_P_POST, U_GAIN, U_INNOVATION, U_S, U_OBSERVED, U_BIN,
       U_DISTANCE, U_Z_LAST, U_DRIFT_POST, U_P01_POST, U_P11_POST };
#define N_UPDATE_IN 22
#define N_UPDATE_DRIFT_IN 25
enum { O_PLAIN_DISTANCE, O_PLAIN_BIN, O_BRANCH_DISTANCE, O_BRANCH_BIN, O_NEAR, N_OBSERVE_OUT };

/* Everything an FMU state holds: parameters, inputs, the calling-sequence state and the filter's. */
struct State {
    IKF_STATE_FIELDS
    double run;                   /* consecutive gate rejections */
    double z_last;                /* z of the last rejected reading (NaN: none) */
    double drift, p01, p11;       /* the two-state error model's prior (error_model 1 or 2): drift, P01, P11 */
};

#define STATE_MAGIC 0x696b6631u

typedef struct {
    double edges_m[IKF_N_BINS + 1], mean_m[IKF_N_BINS], r_bins[IKF_N_BINS];
    double rule_edges[IKF_N_BINS + 1], rule_r[IKF_N_BINS], lo, hi, rule_var[IKF_N_BINS];
#if IKF_N_FIT
    /* The continuous R rule (noise mode 3): fine distance bins, each one's R and reading variance. */
    double fit_edges[IKF_N_FIT_BINS + 1], fit_r[IKF_N_FIT_BINS], fit_var[IKF_N_FIT_BINS];
#endif
} Config;

struct Instance {
    State state;
    Config config;
    double x_dr, plain_bin, out[N_UPDATE_OUT];
    IKF_SHELL_FIELDS
};

static void start_model(State *s) { s->z_last = NAN; s->drift = s->p01 = s->p11 = NAN; }

/* The drift's prior variance: P_drift0, or with 0 the error model's default (ikf.core.kalman.DRIFT_PRIORS). */
static double drift_prior(const State *s) {
    double p = s->real[IKF_VR_P_DRIFT0];
    if (p > 0) return p;
    return s->integer[IKF_INT_ERROR_MODEL] == 2 ? IKF_DRIFT_P0_BIAS : IKF_DRIFT_P0_SCALE;
}

/* ---- the configuration: the bins as distances, each bin's R, the checks ------------------- */

/* Check every parameter, log each problem (naming the parameter), return how many. */
static int check_parameters(Instance *inst, int quiet) {
    const State *s = &inst->state;
    const double *r = s->real;
    Config *c = &inst->config;
    int n = 0, k;
#define PROBLEM(...) (n += quiet ? 1 : problem(inst, __VA_ARGS__))
    if (s->integer[IKF_INT_ACCEPT] != 0 && s->integer[IKF_INT_ACCEPT] != 1)
        PROBLEM("parameter accept must be 0 (by the reading) or 1 (by the prediction), got %d",
                s->integer[IKF_INT_ACCEPT]);
    if (s->integer[IKF_INT_UPDATE] != 0 && s->integer[IKF_INT_UPDATE] != 1)
        PROBLEM("parameter update must be 0 (distance: the paper's, on the inverted reading) or 1 (voltage: in "
                "the sensor's own units, linearised at the prediction), got %d", s->integer[IKF_INT_UPDATE]);
    if (!(isfinite(r[IKF_VR_GATE]) && r[IKF_VR_GATE] >= 0))
        PROBLEM("parameter gate must be finite and >= 0 (0 = off), got %s", num(inst, r[IKF_VR_GATE]));
    if (!(isfinite(r[IKF_VR_Q]) && r[IKF_VR_Q] > 0))
        PROBLEM("parameter Q must be finite and > 0 m^2, got %s", num(inst, r[IKF_VR_Q]));
    if (!(isfinite(r[IKF_VR_Q1]) && r[IKF_VR_Q1] >= 0))
        PROBLEM("parameter q1 must be finite and >= 0, got %s", num(inst, r[IKF_VR_Q1]));
    if (!(isfinite(r[IKF_VR_R_CONST]) && r[IKF_VR_R_CONST] > 0))
        PROBLEM("parameter R_const must be finite and > 0 m^2, got %s", num(inst, r[IKF_VR_R_CONST]));
    if (!(isfinite(r[IKF_VR_P0]) && r[IKF_VR_P0] > 0))
        PROBLEM("parameter P0 must be finite and > 0 m^2, got %s", num(inst, r[IKF_VR_P0]));
    n += drive_lag_problems(inst, quiet);
    if (s->integer[IKF_INT_ERROR_MODEL] < 0 || s->integer[IKF_INT_ERROR_MODEL] > 2)
        PROBLEM("parameter error_model must be 0 (random walk), 1 (scale: a drift of the velocity's scale) or 2 "
                "(bias: a velocity bias), got %d", s->integer[IKF_INT_ERROR_MODEL]);
    if (!(isfinite(r[IKF_VR_DRIFT_Q]) && r[IKF_VR_DRIFT_Q] > 0))
        PROBLEM("parameter drift_q must be finite and > 0 (the drift's variance per second), got %s",
                num(inst, r[IKF_VR_DRIFT_Q]));
    if (!(isfinite(r[IKF_VR_P_DRIFT0]) && r[IKF_VR_P_DRIFT0] >= 0))
        PROBLEM("parameter P_drift0 must be finite and >= 0 (0: the error model's default), got %s",
                num(inst, r[IKF_VR_P_DRIFT0]));
    if (!isfinite(r[IKF_VR_X0])) PROBLEM("parameter x0 must be finite m, got %s", num(inst, r[IKF_VR_X0]));
    if (!isfinite(r[IKF_VR_ERR0])) PROBLEM("parameter err0 must be finite m, got %s", num(inst, r[IKF_VR_ERR0]));
    if (s->integer[IKF_INT_NOISE_MODE] < 0 || s->integer[IKF_INT_NOISE_MODE] > 3)
        PROBLEM("parameter noise_mode must be 0 (constant R), 1 (R of the predicted bin), 2 (R of the "
                "reading's bin) or 3 (R of the continuous noise fit), got %d", s->integer[IKF_INT_NOISE_MODE]);
#if IKF_N_FIT
    {
        const double *coefficients = r + IKF_VR_FIT_COEFFICIENTS, *span = r + IKF_VR_FIT_SPAN;
        for (k = 0; k < IKF_N_FIT; k++)
            if (!isfinite(coefficients[k]))
                PROBLEM("parameter fit_coefficients[%d] must be finite, got %s", k, num(inst, coefficients[k]));
        for (k = 0; k < 2; k++)
            if (!isfinite(span[k])) PROBLEM("parameter fit_span[%d] must be finite, got %s", k, num(inst, span[k]));
        if (isfinite(span[0]) && isfinite(span[1]) && !(span[1] > span[0]))
            PROBLEM("parameter fit_span[1] = %s must be above fit_span[0] = %s (the continuous noise fit's span)",
                    num(inst, span[1]), num(inst, span[0]));
    }
#else
    if (s->integer[IKF_INT_NOISE_MODE] == 3)
        PROBLEM("parameter noise_mode 3 (R of the continuous noise fit) needs a model with a continuous noise fit; "
                "this FMU was built from a noise table without one (recalibrate with ikf calibrate)");
#endif
    {
        int table_ok = 1;
        const double *edges = r + IKF_VR_EDGES_V, *mean = r + IKF_VR_MEAN_V, *std = r + IKF_VR_STD_V;
        for (k = 0; k <= IKF_N_BINS; k++) {
            if (!isfinite(edges[k])) { PROBLEM("parameter edges_v[%d] must be finite V, got %s", k, num(inst, edges[k])); table_ok = 0; }
            else if (k > 0 && !(edges[k] > edges[k - 1])) {
                PROBLEM("parameter edges_v[%d] = %s V must be above edges_v[%d] = %s V (the bin edges "
                        "strictly increase)", k, num(inst, edges[k]), k - 1, num(inst, edges[k - 1]));
                table_ok = 0;
            }
        }
        for (k = 0; k < IKF_N_BINS; k++) {
            if (!isfinite(mean[k])) { PROBLEM("parameter mean_v[%d] must be finite V, got %s", k, num(inst, mean[k])); table_ok = 0; }
            if (!(isfinite(std[k]) && std[k] > 0)) {
                PROBLEM("parameter std_v[%d] must be finite and > 0 V (a bin without noise cannot be weighed "
                        "by a Kalman filter), got %s", k, num(inst, std[k]));
                table_ok = 0;
            }
        }
        if (table_ok) {
            inst->arg[0] = edges; inst->arg[1] = mean; inst->arg[2] = std;
            inst->res[0] = c->edges_m; inst->res[1] = c->mean_m; inst->res[2] = c->r_bins;
            inst->res[3] = c->rule_edges; inst->res[4] = c->rule_r; inst->res[5] = &c->lo; inst->res[6] = &c->hi;
            inst->res[7] = c->rule_var;
            if (ikf_configure(inst->arg, inst->res, inst->iw, inst->w, 0)) PROBLEM("the generated configure failed");
            for (k = 0; k <= IKF_N_BINS; k++)
                if (!isfinite(c->edges_m[k]))
                    PROBLEM("parameter edges_v[%d] = %s V lies off the sensor curve's valid branch "
                            "(%.6g-%.6g V): the noise table does not match the sensor", k, num(inst, edges[k]), IKF_V_BRANCH_LO, IKF_V_BRANCH_HI);
            for (k = 0; k < IKF_N_BINS; k++)
                if (mean[k] < IKF_V_BRANCH_LO - std[k] || mean[k] > IKF_V_BRANCH_HI + std[k])  /* ikf.core.noise.bin_r's rule */
                    PROBLEM("parameter mean_v[%d] = %s V lies off the sensor curve's valid branch "
                            "(%.6g-%.6g V) by more than its std: the noise table does not match the sensor", k, num(inst, mean[k]), IKF_V_BRANCH_LO, IKF_V_BRANCH_HI);
            if (n == 0 && s->integer[IKF_INT_NOISE_MODE] == 1)
                for (k = 0; k < IKF_N_BINS; k++)
                    if (!isfinite(c->r_bins[k])) {
                        PROBLEM("parameter std_v[%d] = %s V gives bin %d an R that is not finite; noise_mode 1 "
                                "needs a finite R in every bin", k, num(inst, std[k]), k);
                        break;
                    }
#if IKF_N_FIT
            if (n == 0) {
                inst->arg[0] = edges; inst->arg[1] = r + IKF_VR_FIT_COEFFICIENTS; inst->arg[2] = r + IKF_VR_FIT_SPAN;
                inst->res[0] = c->fit_edges; inst->res[1] = c->fit_r; inst->res[2] = c->fit_var;
                if (ikf_configure_fit(inst->arg, inst->res, inst->iw, inst->w, 0))
                    PROBLEM("the generated configure_fit failed");
                if (n == 0 && s->integer[IKF_INT_NOISE_MODE] == 3)
                    for (k = 0; k < IKF_N_FIT_BINS; k++)
                        if (!(isfinite(c->fit_r[k]) && c->fit_r[k] > 0 && isfinite(c->fit_var[k]) && c->fit_var[k] > 0)) {
                            PROBLEM("parameters fit_coefficients and fit_span give the continuous noise fit's fine "
                                    "bin %d (at %.6g m) an R that is not finite and > 0; noise_mode 3 needs a finite "
                                    "R in every fine bin", k, 0.5 * (c->fit_edges[k] + c->fit_edges[k + 1]));
                            break;
                        }
            }
#endif
        }
    }
#undef PROBLEM
    return n;
}

/* ---- one filter cycle on the current inputs (generated arithmetic) --------------------- */

static void cycle(Instance *inst) {
    State *s = &inst->state;
    double obs[N_OBSERVE_OUT], err, p, drift, p01, p11, x_dr, mode, accept, update;
    int i, two = s->integer[IKF_INT_ERROR_MODEL] != 0;
    if (inst->cycle_valid) return;
    inst->cycle_valid = 1;
    if (!configured(inst)) {
        inst->x_dr = NAN; inst->plain_bin = -1;
        for (i = 0; i < N_UPDATE_OUT; i++) inst->out[i] = NAN;
        inst->out[U_STATUS] = 1; inst->out[U_OBSERVED] = 0; inst->out[U_BIN] = -1;
        return;
    }
    if (s->started) { x_dr = s->x_start + s->travelled; err = s->err; p = s->p; drift = s->drift; p01 = s->p01; p11 = s->p11; }
    else {
        x_dr = s->real[IKF_VR_X0]; err = s->real[IKF_VR_ERR0]; p = s->real[IKF_VR_P0];
        drift = 0.0; p01 = 0.0; p11 = drift_prior(s);
    }
    inst->x_dr = x_dr;
    inst->arg[0] = &s->real[IKF_VR_IR_VOLTAGE]; inst->arg[1] = s->real + IKF_VR_EDGES_V; inst->arg[2] = s->real + IKF_VR_STD_V;
    for (i = 0; i < N_OBSERVE_OUT; i++) inst->res[i] = obs + i;
    (void)ikf_observe(inst->arg, inst->res, inst->iw, inst->w, 0);
    inst->plain_bin = obs[O_PLAIN_BIN];
    mode = s->integer[IKF_INT_NOISE_MODE];
    accept = s->integer[IKF_INT_ACCEPT];
    update = s->integer[IKF_INT_UPDATE];
    {
        const double *a[N_UPDATE_DRIFT_IN];
        a[0] = &err; a[1] = &p; a[2] = &x_dr; a[3] = &s->real[IKF_VR_IR_VOLTAGE];
        a[4] = obs + O_PLAIN_DISTANCE; a[5] = obs + O_PLAIN_BIN; a[6] = obs + O_BRANCH_DISTANCE;
        a[7] = obs + O_BRANCH_BIN; a[8] = obs + O_NEAR; a[9] = &mode; a[10] = &accept;
        a[11] = &s->real[IKF_VR_R_CONST]; a[12] = &s->real[IKF_VR_GATE]; a[13] = &s->run;
        a[14] = inst->config.r_bins; a[15] = inst->config.rule_edges; a[16] = inst->config.rule_r;
        a[17] = &inst->config.lo; a[18] = &inst->config.hi; a[19] = &s->z_last;
        a[20] = &update; a[21] = inst->config.rule_var;
        a[22] = &drift; a[23] = &p01; a[24] = &p11;  /* update_drift only */
#if IKF_N_FIT
        if (s->integer[IKF_INT_NOISE_MODE] == 3) {  /* the continuous rule: its fine bins in the rule's place */
            a[14] = inst->config.fit_r; a[15] = inst->config.fit_edges; a[16] = inst->config.fit_r;
            a[21] = inst->config.fit_var;
        }
#endif
        for (i = 0; i < (two ? N_UPDATE_DRIFT_IN : N_UPDATE_IN); i++) inst->arg[i] = a[i];
        for (i = 0; i < N_UPDATE_OUT; i++) inst->res[i] = inst->out + i;
        if (!two) inst->out[U_DRIFT_POST] = inst->out[U_P01_POST] = inst->out[U_P11_POST] = NAN;
#if IKF_N_FIT
        if (s->integer[IKF_INT_NOISE_MODE] == 3)
            (void)(two ? ikf_update_drift_fit : ikf_update_fit)(inst->arg, inst->res, inst->iw, inst->w, 0);
        else
#endif
        (void)(two ? ikf_update_drift : ikf_update)(inst->arg, inst->res, inst->iw, inst->w, 0);
    }
}

/* ---- the variables the model adds to the shell's (see estimator_shell.h) ------------------ */

static const char *fixed_parameter(unsigned vr) {
    return vr == IKF_VR_X0 ? "x0" : vr == IKF_VR_P0 ? "P0" : vr == IKF_VR_ERR0 ? "err0"
        : vr == IKF_VR_DRIVE_LAG ? "drive_lag" : vr == IKF_VR_P_DRIFT0 ? "P_drift0"
        : vr == IKF_VR_ERROR_MODEL ? "error_model" : NULL;
}

static int output_real(Instance *inst, unsigned vr, double *value) {
    if (vr < IKF_N_REAL_IN || vr >= IKF_N_REAL) return 0;
    cycle(inst);
    switch (vr) {
    case IKF_VR_X_HAT: *value = inst->x_dr - inst->out[U_ERR_POST]; break;
    case IKF_VR_ERR_HAT: *value = inst->out[U_ERR_POST]; break;
    case IKF_VR_P: *value = inst->out[U_P_POST]; break;
    case IKF_VR_K: *value = inst->out[U_GAIN]; break;
    case IKF_VR_INNOVATION: *value = inst->out[U_INNOVATION]; break;
    case IKF_VR_X_DR: *value = inst->x_dr; break;
    case IKF_VR_IR_DISTANCE: *value = inst->out[U_DISTANCE]; break;
    case IKF_VR_DRIFT: *value = inst->out[U_DRIFT_POST]; break;
    case IKF_VR_P_DRIFT: *value = inst->out[U_P11_POST]; break;
    default: *value = inst->out[U_R]; /* IKF_VR_R */
    }
    return 1;
}

static int output_int(Instance *inst, unsigned vr, int *value) {
    if (vr != IKF_VR_BIN && vr != IKF_VR_READING_BIN && vr != IKF_VR_STATUS) return 0;
    cycle(inst);
    *value = (int)(vr == IKF_VR_BIN ? inst->out[U_BIN] : vr == IKF_VR_READING_BIN ? inst->plain_bin
                   : inst->out[U_STATUS]);
    return 1;
}

/* ---- the calling sequence, shared by both FMI versions --------------------------------- */

static int exit_initialization(Instance *inst) {
    State *s = &inst->state;
    if (!exit_allowed(inst)) return 0;
    s->run = 0;
    s->z_last = NAN;
    s->drift = 0.0; s->p01 = 0.0; s->p11 = drift_prior(s);
    start_filter(inst);
    return 1;
}

static int do_step(Instance *inst, double t, double h) {
    State *s = &inst->state;
    double q, g, q_drift, next[5];
    int model = s->integer[IKF_INT_ERROR_MODEL];
    /* The velocity dead reckoning takes: the odometry's, or with a drive lag the drive's. */
    double v_drive = drive_velocity(s);
    if (!step_allowed(inst, t, h)) return 0;
    cycle(inst);
    inst->arg[0] = &v_drive; inst->arg[1] = &h; inst->arg[2] = &s->real[IKF_VR_Q];
    inst->arg[3] = &s->real[IKF_VR_Q1]; inst->res[0] = &q;
    (void)ikf_step_q(inst->arg, inst->res, inst->iw, inst->w, 0);  /* Q + q1 (v h)^2, ikf run's per-step Q */
    advance(inst, inst->out[U_ERR_POST], inst->out[U_P_POST], q, v_drive, t, h);
    if (model) {  /* the two-state prediction instead (generated: ikf_predict_drift), as ikf run --model */
        g = model == 1 ? v_drive * h : h;           /* ikf.estimation.study.drift_model: v dt, or dt */
        q_drift = s->real[IKF_VR_DRIFT_Q] * h;      /* its Q per step: q_per_s dt */
        inst->arg[0] = &inst->out[U_ERR_POST]; inst->arg[1] = &inst->out[U_DRIFT_POST];
        inst->arg[2] = &inst->out[U_P_POST]; inst->arg[3] = &inst->out[U_P01_POST];
        inst->arg[4] = &inst->out[U_P11_POST]; inst->arg[5] = &g; inst->arg[6] = &q; inst->arg[7] = &q_drift;
        for (int i = 0; i < 5; i++) inst->res[i] = next + i;
        (void)ikf_predict_drift(inst->arg, inst->res, inst->iw, inst->w, 0);
        s->err = next[0]; s->drift = next[1]; s->p = next[2]; s->p01 = next[3]; s->p11 = next[4];
    }
    drive_follows(inst, v_drive, h);  /* the drive a step later, answering this command */
    s->run = inst->out[U_RUN];
    s->z_last = inst->out[U_Z_LAST];
    return 1;
}

static int get_bool(Instance *inst, unsigned vr, int *value) {
    if (vr != IKF_VR_OBSERVED) return 0;
    cycle(inst);
    *value = inst->out[U_OBSERVED] != 0;
    return 1;
}

static int generated_fits(void) {
    return work_fits(ikf_observe_work) && work_fits(ikf_update_work) && work_fits(ikf_configure_work)
        && work_fits(ikf_predict_work) && work_fits(ikf_step_q_work) && work_fits(ikf_drive_lag_work)
        && work_fits(ikf_update_drift_work) && work_fits(ikf_predict_drift_work)
#if IKF_N_FIT
        && work_fits(ikf_configure_fit_work) && work_fits(ikf_update_fit_work) && work_fits(ikf_update_drift_fit_work)
#endif
        ;
}

#include "estimator_shell.inc"
