/* The parametrized MPC's whole real-time iteration of prediction = "ltv" in one call
 * (controller/ltv_native.py's LTVStep, used by controller/ltv.py LTVMPC with solver = "native"):
 * the linearisation trajectory (the last plan shifted, the feed-forward beyond it), the model and
 * its sensitivities along it (ltv_model.c, forward mode: S_{i+1} = A_i S_i + B_i E_i without forming
 * A_i, B_i), the condensed cost and constraints, one QP solved warm by qp.c's dual active-set solver
 * (the hard QP first, the soft one where it is infeasible), the plan kept for the next sample. */
#ifndef QUADMPC_LTV_STEP_H
#define QUADMPC_LTV_STEP_H

#include "ltv_model.h"

/* Settings of one controller (mirrored by controller/ltv_native.py's ctypes Structure: keep the order). */
typedef struct {
    int N;                     /* horizon */
    int np;                    /* parameters p of the exponential basis (eq. 22) */
    int soft;                  /* 1: the angle rows have slacks (the soft QP where the hard one fails) */
    int offset_free;           /* 1: xi is [x; d_hat] (18), d_hat entering the model (offset-free) */
    int terminal;              /* 1: the terminal cost P_N (turned into the terminal yaw) */
    int max_iter;              /* active-set changes per QP */
    double limit;              /* the angle box [rad] (after margins) */
    double u_min, u_max;       /* rotor bounds [rad/s] */
    double delta_min, delta_max;   /* rate limits per sample [rad/s] */
    double target_margin;      /* the input target is kept this far inside [u_min, u_max] */
    double omega_hover;        /* the hover command (the feed-forward when none is given) */
    double slack_weight, slack_quadratic;  /* the soft rows' slack price: linear, quadratic */
    double tol_primal;         /* qp.c's allowed violation of a unit-scaled row */
    double qy[4];              /* Q_y's diagonal (x, y, z, psi) */
} LTVStepConfig;

/* ltv_step_run's flags */
#define LTV_FEEDFORWARD 1      /* ffx, ffu hold the horizon's feed-forward (else hover at the reference) */
#define LTV_SENSITIVITIES 2    /* dxdd, dudd hold the feed-forward's derivatives by the disturbances */
#define LTV_ITERATE 4          /* linearise along the current plan itself (no shift): one more SQP iteration */
#define LTV_UPREV 8            /* u_prev holds the previous command (else the last one returned) */
#define LTV_MIDPOINT 16        /* the sensitivities with the sample's midpoint partials (LTVModel.frozen) */

/* ltv_step_run's results (info[0]) */
#define LTV_SOLVED 0           /* a QP solved: u is its first move */
#define LTV_FALLBACK 1         /* no QP solved: u is the shifted plan's (clipped) */
#define LTV_BAD_STATE (-1)     /* xi has a non-finite entry (info[1]: its index) */
#define LTV_BAD_REFERENCE (-2) /* r or the feed-forward has a non-finite entry */
#define LTV_BAD_TRAJECTORY (-3)   /* the model is not finite along the linearisation trajectory */
#define LTV_BAD_UPREV (-4)     /* u_prev has a non-finite entry */

#define LTV_INFO 8             /* info: status, iterations, objective, largest slack, 1 if the hard QP
                                  solved it, largest |plan - linearisation inputs|, first bad point */

#endif
