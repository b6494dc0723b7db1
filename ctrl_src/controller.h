/* The parametrized MPC step of the controller FMU: forms F(k) and B_ineq(k) from the measured
 * state and the reference, solves the QP (qp.c), applies the first move or, when the QP fails,
 * the shifted previous plan. All matrices come from the generated ctrl_data.h. */
#ifndef QUADMPC_CONTROLLER_H
#define QUADMPC_CONTROLLER_H

#include "ctrl_config.h"
#include "qp.h"

typedef struct {
    double angle_limit_deg;            /* parameter: enters the angle rows' bounds only */
    double u_prev[CTRL_NU];            /* u(k-1) of the rate constraints, in the MPC's input */
    double u[CTRL_NU];                 /* u(k) from the QP, in the MPC's input */
    double omega[CTRL_NU];             /* the rotor speed commands output [rad/s] */
    double omega_before[CTRL_NU];      /* the output before that (what a Jacobi engine applies now) */
    double z[CTRL_NZ];                 /* last QP solution (the plan) */
    double f[CTRL_NZ];
    double g[CTRL_NX + CTRL_NU];       /* [xi - x_eq; u(k-1) - u_eq] */
    double gval[CTRL_NGU];             /* G g for the distinct rows of G */
    double lo0[CTRL_NROWS], hi0[CTRL_NROWS];   /* constant parts of the scaled bounds */
    double lo[CTRL_NROWS], hi[CTRL_NROWS];
    double preview[CTRL_PREVIEW ? CTRL_N * CTRL_NREF : 1];   /* the reference over the horizon */
    double xhat[CTRL_NX];              /* estimate, deviation from x_eq, inertial frame (CTRL_EST) */
    int have_estimate;
    int have_plan, shift;              /* steps since the plan was computed */
    int status, iterations;            /* of the last step (QP_* codes, 0 before the first) */
    double slack;                      /* largest angle slack used [rad] */
    QPWork qp;                         /* points into qp_store (laid out by ctrl_reset) */
    union { qreal align; unsigned char bytes[QP_WORK_BYTES(CTRL_NZ, CTRL_NROWS)]; } qp_store;
} Controller;

/* Back to hover: u(k-1) = u_eq, no plan, cold solver (also lays out the solver's workspace:
 * call it before anything else). */
void ctrl_reset(Controller *c);
/* Set the angle limit [deg]; returns 0, or -1 (out of range: message in msg). */
int ctrl_set_angle_limit(Controller *c, double deg, char *msg, int len);
/* The MPC's state (CTRL_NX, absolute) from the measurement y (CTRL_NY): y itself without an
 * estimator; with one (CTRL_EST), the steady-state filter on the exported linear model, whose
 * time update uses the rotor speeds u_applied (CTRL_NU) applied since the last sample. */
void ctrl_estimate(Controller *c, const double *y, const double *u_applied, double *x);
/* One MPC iteration from the state x (CTRL_NX) and the reference r (CTRL_NREF, held over the
 * horizon), or with r NULL the reference over the horizon in c->preview (CTRL_PREVIEW). */
void ctrl_step(Controller *c, const double *x, const double *r);
/* The controller as the loop runs it (controller.offset_free.LoopController when CTRL_LOOP):
 * yaw frame, input target, virtual input around ctrl_step; sets omega. */
void ctrl_loop_step(Controller *c, const double *x, const double *r);
/* The same for the plan of sample k of the embedded reference table: with CTRL_PREVIEW the
 * reference over the horizon is its rows k+1 .. k+N (held at the end; k < 0: r held). */
void ctrl_loop_step_at(Controller *c, const double *x, const double *r, long k);
/* x(k+1) predicted by the discrete model (eq. 2) from x(k) and the command applied over
 * [t_k, t_k+1) (the last output), in the yaw frame of x's psi and on the model's input (the
 * virtual one when the loop or the estimator uses it): what an engine that applies each output
 * one sample later needs. */
void ctrl_predict(const Controller *c, const double *x, double *x_next);
/* The reference of the embedded scenario table at sample k (held at the ends). */
const double *ctrl_reference_at(long k);
/* The QP alone, for tests: f (nz), bounds of [z; A z] as build_qp gives them (unscaled). */
int ctrl_solve_qp(Controller *c, const double *f, const double *lo, const double *hi, double *z, int *iters);
/* The active rows of the last QP as indices into [z; A z] and their sides (+1 upper, -1 lower). */
int ctrl_active_set(const Controller *c, int *rows, int *sides);
unsigned long ctrl_sizeof(void);

#endif
