/*
 * The FMI shell the native estimator FMUs share (C99): the one-sensor estimator
 * (estimator.c) and the fused estimator of several sensors (fused_estimator.c). Each
 * defines its struct State (an FMU state: flat, beginning with IKF_STATE_FIELDS) and its
 * struct Instance (members state and IKF_SHELL_FIELDS), with STATE_MAGIC, IKF_REAL_START
 * and IKF_INT_START, and the
 * model functions declared below; estimator_shell.inc, included at its end, writes the
 * rest: logging, instances, FMU-state copies, and the FMI 2.0 interface (or FMI 3.0's,
 * estimator_fmi3.inc, when compiled with -DIKF_FMI3).
 */
#ifndef IKF_ESTIMATOR_SHELL_H
#define IKF_ESTIMATOR_SHELL_H

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef IKF_FMI3
#include "fmi3Functions.h"
#define FMI "fmi3"
#else
#include "fmi2Functions.h"
#define FMI "fmi2"
#endif

typedef enum { INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED } Phase;
static const char *PHASE_TEXT[] = {"before " FMI "EnterInitializationMode", "in initialisation mode "
                                   "(call " FMI "ExitInitializationMode first)", "", "after " FMI "Terminate"};

#ifdef IKF_FMI3
#define IKF_HOST_FIELDS fmi3InstanceEnvironment env; fmi3LogMessageCallback logger;
#else
#define IKF_HOST_FIELDS fmi2CallbackFunctions callbacks;
#endif
/* What the shell keeps in every instance: its name and log, and whether the parameters
 * were checked since they last changed (and found n_problems) and the outputs computed
 * since an input or a parameter last changed. */
#define IKF_SHELL_FIELDS char *name; int logging; char numbers[8][32]; int next_number; \
    int config_valid, n_problems, cycle_valid; IKF_HOST_FIELDS \
    const double *arg[IKF_ARG]; double *res[IKF_RES]; long long iw[IKF_IW]; double w[IKF_WORK];
/* What every State begins with: its tag, the real inputs and parameters (by value reference),
 * the integer parameters, the calling sequence, the filter's start and prior, and the drive's
 * velocity (drive_lag > 0, after the first step; every model has v_odo and drive_lag). */
#define IKF_STATE_FIELDS unsigned magic; double real[IKF_N_REAL_IN]; int integer[IKF_N_INT_IN]; double time; \
    Phase phase; int started; \
    double x_start, travelled; /* x_dr = x_start + travelled */ \
    double err, p;             /* the prior of the current sample */ \
    double v_drive;            /* the drive's velocity at the current sample */ \
    long long steps;

typedef struct State State;       /* defined by the model: an FMU state */
typedef struct Instance Instance; /* defined by the model */
enum { LOG_OK, LOG_ERROR };

/* A generated function's work-memory query (CasADi's *_work). */
typedef int (*Work)(long long *n_arg, long long *n_res, long long *n_iw, long long *n_w);

/* The shell's, for the model. */
static const char *num(Instance *inst, double x);
static void log_message(Instance *inst, int error, const char *format, ...);
static int problem(Instance *inst, const char *format, ...);
static void invalidate(Instance *inst, int parameters);
static int configured(Instance *inst);
static int exit_allowed(Instance *inst);
static int step_allowed(Instance *inst, double t, double h);
static int work_fits(Work work);
static void set_start(State *s);
static void start_filter(Instance *inst);
static void advance(Instance *inst, double err_post, double p_post, double q, double v, double t, double h);
static int drive_lag_problems(Instance *inst, int quiet);
static double drive_velocity(const State *s);
static void drive_follows(Instance *inst, double v_drive, double h);

/* The model's, for the shell: 1 on success, 0 on an error (already logged). */
static void start_model(State *s); /* after the shell's start values: the model's own */
static int check_parameters(Instance *inst, int quiet); /* how many problems; logged unless quiet */
static int exit_initialization(Instance *inst);
static int do_step(Instance *inst, double t, double h);
/* The variables: the shell keeps the real inputs and parameters (value references 0 to
 * IKF_N_REAL_IN - 1 in State.real, the parameters from IKF_VR_Q on) and the integer
 * parameters (IKF_N_INT_IN from IKF_VR_NOISE_MODE on, in State.integer); the model says
 * which parameters are fixed after initialisation (their names; NULL: not fixed) and gives
 * the outputs (0: no output of that type has that value reference). */
static const char *fixed_parameter(unsigned vr);
static int output_real(Instance *inst, unsigned vr, double *value);
static int output_int(Instance *inst, unsigned vr, int *value);
static int get_bool(Instance *inst, unsigned vr, int *value);
static int generated_fits(void);

#endif
