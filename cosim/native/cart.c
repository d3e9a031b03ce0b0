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
 * Only the model's part is written here; fmi_shell.h holds the FMI 2.0 interface (every
 * function of co-simulation, the optional ones reporting fmi2Error). A bad parameter makes
 * fmi2ExitInitializationMode return fmi2Error with a log message naming it.
 */
#define IKF_SHELL_GUID "{5f0c2a4e-7a0b-4c55-9a8e-1c0a2b7d3e61}"
#include "fmi_shell.h"

enum { VR_X, VR_V, VR_A, VR_DRIVE, VR_X0, VR_V0, VR_FORWARD, VR_BACK, VR_SPEED, VR_ACCEL,
       VR_REST, VR_DWELL, N_REAL };
enum { VR_MODE, N_INTEGER };
enum { MAX_SEGMENTS = 16 };

static const char *REAL_NAMES[N_REAL] = {"x", "v", "a", "drive", "x0", "v0", "forward_m", "back_m",
                                         "speed_mps", "accel_mps2", "rest_s", "dwell_s"};
static const double REAL_START[N_REAL] = {1.05, 0.0, 0.0, 0.0, 1.05, 0.0, 0.60, 0.35, 0.10, 0.25, 0.5, 1.0};

typedef struct {
    IkfHead head;
    double real[N_REAL];
    int integer[N_INTEGER];
    int n_segments;
    double seg_end[MAX_SEGMENTS]; /* end time of each constant-acceleration segment, s */
    double seg_accel[MAX_SEGMENTS];
} State;

#define STATE_MAGIC 0x696b6633u

typedef struct {
    IkfShell shell;
    State state;
} Instance;

#define INST ((Instance *)shell)

static void set_start(State *s) {
    memset(s, 0, sizeof *s);
    s->head.magic = STATE_MAGIC;
    s->head.phase = IKF_INSTANTIATED;
    memcpy(s->real, REAL_START, sizeof REAL_START);
    s->integer[VR_MODE] = 1;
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
    i = segment_at(s, s->head.time);
    return i < s->n_segments ? s->seg_accel[i] : 0.0;
}

static void advance(State *s, double h) {
    double t = s->head.time, end = s->head.time + h;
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
    s->head.time = end;
    s->real[VR_A] = acceleration(s);
}

/* Check the parameters; log every problem (naming the parameter) and count them. */
static int check_parameters(IkfShell *shell) {
    const State *s = &INST->state;
    int problems = 0, vr;
    static const int positive[] = {VR_SPEED, VR_ACCEL};
    static const int nonnegative[] = {VR_FORWARD, VR_BACK, VR_REST, VR_DWELL};
    for (vr = 0; vr < N_REAL; vr++) {
        if (!isfinite(s->real[vr])) {
            ikf_log(shell, IKF_LOG_ERROR, "parameter %s must be finite, got %g", REAL_NAMES[vr], s->real[vr]);
            problems++;
        }
    }
    for (vr = 0; vr < 2; vr++) {
        if (!(s->real[positive[vr]] > 0)) {
            ikf_log(shell, IKF_LOG_ERROR, "parameter %s must be > 0, got %g", REAL_NAMES[positive[vr]],
                    s->real[positive[vr]]);
            problems++;
        }
    }
    for (vr = 0; vr < 4; vr++) {
        if (s->real[nonnegative[vr]] < 0) {
            ikf_log(shell, IKF_LOG_ERROR, "parameter %s must be >= 0, got %g", REAL_NAMES[nonnegative[vr]],
                    s->real[nonnegative[vr]]);
            problems++;
        }
    }
    if (s->integer[VR_MODE] != 0 && s->integer[VR_MODE] != 1) {
        ikf_log(shell, IKF_LOG_ERROR, "parameter mode must be 0 (drive input) or 1 (paper profile), got %d",
                s->integer[VR_MODE]);
        problems++;
    }
    return problems;
}

/* ---- the hooks of fmi_shell.h --------------------------------------------------------------- */

static IkfShell *ikf_model_new(void) {
    Instance *inst = (Instance *)calloc(1, sizeof(Instance));
    if (!inst) return NULL;
    inst->shell.state = &inst->state.head;
    inst->shell.state_size = sizeof(State);
    set_start(&inst->state);
    return &inst->shell;
}

static void ikf_model_reset(IkfShell *shell) { set_start(&INST->state); }

static int ikf_model_exit_initialization(IkfShell *shell) {
    State *s = &INST->state;
    double start = s->head.time;
    int i;
    if (check_parameters(shell) > 0) return 0;
    s->real[VR_X] = s->real[VR_X0];
    s->real[VR_V] = s->integer[VR_MODE] == 0 ? s->real[VR_V0] : 0.0;
    build_profile(s);
    /* The profile's clock starts at the experiment's start time. */
    for (i = 0; i < s->n_segments; i++) s->seg_end[i] += start;
    s->real[VR_A] = acceleration(s);
    return 1;
}

static int ikf_model_do_step(IkfShell *shell, double t, double h) {
    if (!ikf_step_allowed(shell, t, h, 0)) return 0;
    INST->state.head.time = t;
    advance(&INST->state, h);
    return 1;
}

static int ikf_model_get_real(IkfShell *shell, unsigned vr, double *value) {
    const State *s = &INST->state;
    if (vr >= N_REAL) return 0;
    if (s->head.phase < IKF_STEPPING && vr == VR_X) *value = s->real[VR_X0]; /* the start state */
    else if (s->head.phase < IKF_STEPPING && vr == VR_V) *value = s->integer[VR_MODE] == 0 ? s->real[VR_V0] : 0.0;
    else if (vr == VR_A && s->integer[VR_MODE] == 0) *value = s->real[VR_DRIVE];
    else *value = s->real[vr];
    return 1;
}

static int ikf_model_set_real(IkfShell *shell, unsigned vr, double value) {
    if (vr >= N_REAL) return 0;
    if (vr < VR_DRIVE) {
        ikf_log(shell, IKF_LOG_ERROR, "%s is an output and cannot be set", REAL_NAMES[vr]);
        return -1;
    }
    if (vr > VR_DRIVE && INST->state.head.phase == IKF_STEPPING) {
        ikf_log(shell, IKF_LOG_ERROR, "parameter %s is fixed after initialisation", REAL_NAMES[vr]);
        return -1;
    }
    INST->state.real[vr] = value;
    return 1;
}

static int ikf_model_get_int(IkfShell *shell, unsigned vr, int *value) {
    if (vr >= N_INTEGER) return 0;
    *value = INST->state.integer[vr];
    return 1;
}

static int ikf_model_set_int(IkfShell *shell, unsigned vr, int value) {
    if (vr >= N_INTEGER) return 0;
    if (INST->state.head.phase == IKF_STEPPING) {
        ikf_log(shell, IKF_LOG_ERROR, "parameter mode is fixed after initialisation");
        return -1;
    }
    INST->state.integer[vr] = value;
    return 1;
}
