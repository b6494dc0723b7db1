/* The prediction model of prediction = "ltv" in C (controller/ltv_model.py is its CasADi twin, the
 * reference the tests hold this one to): one sample of eq. (1) in the plant's Newton-Euler form
 * with the six offset-free disturbance accelerations, RK4 with the inputs held, and its
 * directional derivatives carried through the four stages (forward mode): any number of
 * directions (dx, du) at once, each giving A dx + B du exactly. */
#ifndef QUADMPC_LTV_MODEL_H
#define QUADMPC_LTV_MODEL_H

#define LTV_NX 12
#define LTV_NU 4
#define LTV_ND 6

/* The parameter vector's order: controller.ltv_model.PARAMETERS (checked by controller/ltv_native.py). */
enum { LTV_M, LTV_L, LTV_B, LTV_D, LTV_IXX, LTV_IYY, LTV_IZZ, LTV_JR, LTV_G, LTV_AX, LTV_AY, LTV_AZ, LTV_NP };

typedef struct {
    double p[LTV_NP];
    double tau;              /* the sample [s] */
    int substeps;            /* RK4 steps per sample */
    double inv[4];           /* 1/m, 1/Ixx, 1/Iyy, 1/Izz (ltv_model_init) */
    int frozen;              /* 0: the tangents exact (each stage's partials); 1: with the third stage's
                                partials at all four (the sample's midpoint: 1e-4 of A, B off, a quarter
                                of the partials' cost) */
} LTVModel;

/* The model of parameters p (LTV_NP), sample tau and RK4 sub-steps into mdl. */
void ltv_model_init(LTVModel *mdl, const double *p, double tau, int substeps);

/* x_next = F(x, u, d) (12) and, for nd directions, dxn = A dx + B du: dx (12 x ld), du (4 x ld)
 * row-major with row stride ld (column c one direction; du NULL: no input part), dxn (12 x ld).
 * Directions go in pairs: ld must be even and >= nd, and when nd is odd column nd is computed too
 * (keep it finite: zeros stay zeros). pair_in (NULL: all dense): for pair k (columns 2k, 2k + 1)
 * the one input whose du row is nonzero there, or -1. nd = 0: F alone. */
void ltv_rk4(const LTVModel *mdl, const double *x, const double *u, const double *d, int nd, int ld,
             const double *dx, const double *du, const int *pair_in, double *xn, double *dxn);

#endif
