/* The MPC controller as the block of its FMU (block.h): its variables (the generated enum of
 * block_config.h), the plausibility check of the measured states, and one sample: estimate,
 * (predict), MPC step, and the status a sample reports. The MPC itself is controller.c. */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "block.h"
#include "controller.h"

#define CTRL_NIN (CTRL_NY + CTRL_NREF + CTRL_NNOISE)   /* Real inputs: states, references, noise */

struct Block {
    double inputs[CTRL_NIN];
    int use_reference_table, predict_one_sample;
    int failures;                      /* consecutive samples without a solved QP */
    double first_failure;              /* the time of the first of them */
    Controller ctrl;
};

unsigned long block_size(void) { return (unsigned long)sizeof(Block); }

void block_reset(Block *b) {
    char msg[8];
    int i;
    for (i = 0; i < CTRL_NIN; i++) b->inputs[i] = ctrl_input_start[i];
    b->use_reference_table = CTRL_USE_REFERENCE_TABLE;
    b->predict_one_sample = CTRL_PREDICT_ONE_SAMPLE;
    b->failures = 0;
    b->first_failure = 0.0;
    ctrl_reset(&b->ctrl);
    ctrl_set_angle_limit(&b->ctrl, CTRL_ANGLE_LIMIT_DEG, msg, (int)sizeof(msg));
}

int block_get_real(const Block *b, unsigned int vr, double *v) {
    if (vr < CTRL_NIN) { *v = b->inputs[vr]; return BLOCK_OK; }
    if (vr >= vr_omega1 && vr < vr_omega1 + CTRL_NU) { *v = b->ctrl.omega[vr - vr_omega1]; return BLOCK_OK; }
    if (vr == vr_slack) { *v = b->ctrl.slack; return BLOCK_OK; }
    if (vr == vr_angle_limit_deg) { *v = b->ctrl.angle_limit_deg; return BLOCK_OK; }
    if (vr >= CTRL_FIRST_CONSTANT && vr < CTRL_FIRST_CONSTANT + CTRL_N_CONSTANTS) {
        *v = ctrl_constants[vr - CTRL_FIRST_CONSTANT];
        return BLOCK_OK;
    }
    return BLOCK_UNKNOWN;
}

int block_set_real(Block *b, unsigned int vr, double v, int phase, char *msg, int len) {
    (void)phase;
    if (vr < CTRL_NIN) {
        const double bound = ctrl_input_bound[vr];
        if (!isfinite(v)) {
            snprintf(msg, (size_t)len, "input %s = %g is not finite", ctrl_input_names[vr], v);
            return BLOCK_REFUSED;
        }
        if (bound > 0.0 && !(fabs(v) <= bound)) {   /* no quadrotor reaches it: a corrupt measurement */
            snprintf(msg, (size_t)len, "input %s = %g %s is implausible: a measured state must lie within "
                     "+-%g %s", ctrl_input_names[vr], v, ctrl_input_units[vr], bound, ctrl_input_units[vr]);
            return BLOCK_REFUSED;
        }
        b->inputs[vr] = v;
        return BLOCK_OK;
    }
    if (vr == vr_angle_limit_deg) {
        if (!isfinite(v)) {
            snprintf(msg, (size_t)len, "angle_limit_deg is not finite");
            return BLOCK_REFUSED;
        }
        return ctrl_set_angle_limit(&b->ctrl, v, msg, len) == 0 ? BLOCK_OK : BLOCK_REFUSED;
    }
    return BLOCK_UNKNOWN;
}

int block_get_integer(const Block *b, unsigned int vr, int *v) {
    if (vr == vr_status) *v = b->ctrl.status;
    else if (vr == vr_iterations) *v = b->ctrl.iterations;
    else if (vr == vr_horizon) *v = CTRL_N;
    else return BLOCK_UNKNOWN;
    return BLOCK_OK;
}

int block_get_boolean(const Block *b, unsigned int vr, int *v) {
    if (vr == vr_use_reference_table) *v = b->use_reference_table;
    else if (vr == vr_predict_one_sample) *v = b->predict_one_sample;
    else return BLOCK_UNKNOWN;
    return BLOCK_OK;
}

int block_set_boolean(Block *b, unsigned int vr, int v, int phase, char *msg, int len) {
    int *p;
    if (vr == vr_use_reference_table) p = &b->use_reference_table;
    else if (vr == vr_predict_one_sample) p = &b->predict_one_sample;
    else return BLOCK_UNKNOWN;
    if (phase != BLOCK_BEFORE_INIT) {
        snprintf(msg, (size_t)len, "%s is a fixed parameter: settable before fmi2ExitInitializationMode only",
                 vr == vr_use_reference_table ? "use_reference_table" : "predict_one_sample");
        return BLOCK_REFUSED;
    }
    *p = v ? 1 : 0;
    return BLOCK_OK;
}

static const char *status_text(int st) {
    switch (st) {
    case QP_INFEASIBLE: return "infeasible";
    case QP_ITERATION_LIMIT: return "iteration limit";
    case QP_NOT_FINITE: return "not finite";
    default: return "not solved";
    }
}

int block_sample(Block *b, long k, double t, char *msg, int len) {
    /* predict_one_sample: the engine applies this sample's output from the next one on (a Jacobi
       master), so the filter's time update takes the output before the last, and the MPC plans
       from the state predicted for the next sample with that sample's reference */
    Controller *c = &b->ctrl;
    const int ahead = b->predict_one_sample;
    const long kr = k + (ahead ? 1 : 0);
    double y[CTRL_NY], x[CTRL_NX], x_next[CTRL_NX];
    int i;
    for (i = 0; i < CTRL_NY; i++)   /* the measurement: the state, plus the noise input where exported */
        y[i] = CTRL_NNOISE ? b->inputs[i] + b->inputs[CTRL_NY + CTRL_NREF + i] : b->inputs[i];
    ctrl_estimate(c, y, ahead ? c->omega_before : c->omega, x);
    if (ahead) {
        ctrl_predict(c, x, x_next);
        memcpy(x, x_next, sizeof(x));
    }
    ctrl_loop_step_at(c, x, b->use_reference_table ? ctrl_reference_at(kr) : b->inputs + CTRL_NY,
                      b->use_reference_table ? kr : -1);
    if (c->status == QP_OPTIMAL) {
        b->failures = 0;
        return BLOCK_OK;
    }
    if (b->failures++ == 0) b->first_failure = t;
    if (b->failures >= CTRL_N) {   /* the shifted plan is used up: the command would freeze */
        snprintf(msg, (size_t)len, "no QP solved for %d samples since t = %g (last: %s, status %d): the previous "
                 "plan is used up and the controller cannot go on", b->failures, b->first_failure,
                 status_text(c->status), c->status);
        return BLOCK_ERROR;
    }
    snprintf(msg, (size_t)len, "the QP was not solved (%s, status %d); the previous plan shifted by %d samples "
             "is applied (%d more before it is used up)", status_text(c->status), c->status, b->failures,
             CTRL_N - b->failures);
    return BLOCK_WARNING;
}
