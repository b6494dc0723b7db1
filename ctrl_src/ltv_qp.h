/* One QP of the parametrized LTV step (ltv_step.c) in qp.c's least-distance form, refilled every
 * sample: its Hessian factored (H = R'R, R^-1), each row a R^-1 scaled to unit norm with its bounds,
 * the rows of a sample tagged with their place in the full row order so that the last solve's
 * active set carries over (qp.c keeps its factor across solves of constant rows; here the rows
 * change, so it is refactored for them). */
#ifndef QUADMPC_LTV_QP_H
#define QUADMPC_LTV_QP_H

#include "qp.h"

typedef struct {
    int nz, nrows;               /* variables, the most rows (P.nrows: this sample's) */
    QPProblem P;
    QPWork ws;
    void *store;
    double *H, *Rinv, *M, *lo, *hi, *f, *z, *chol;
    unsigned char *has_lo, *has_hi;
    int *orig, *prev, *pos;      /* this sample's rows in the full row order, the last solve's, and back */
    int nprev;
} LDP;

void ltv_ldp_free(LDP *q);
/* Storage for nz variables and up to nrows rows; 0, or -1 without memory. */
int ltv_ldp_new(LDP *q, int nz, int nrows, int max_iter, double tol);
/* R and R^-1 of the filled H; 0, or -1 when H is not positive definite. */
int ltv_ldp_factor(LDP *q);
/* A new sample's rows: none yet (the last ones kept for the warm start). */
void ltv_ldp_begin(LDP *q);
/* The next row, `orig` its place in the full row order (the same every sample); its index. */
int ltv_ldp_add(LDP *q, int orig);
/* Row j's a R^-1 (unscaled) from a dense row a over the first na variables, or a sparse one. */
void ltv_ldp_dense(LDP *q, int j, const double *a, int na);
void ltv_ldp_sparse(LDP *q, int j, int nnz, const int *col, const double *val);
/* Row j scaled to unit norm with its bounds (a side absent when has_lo / has_hi is 0); -1 for a row
 * without variables whose bounds cannot hold. */
int ltv_ldp_scale(LDP *q, int j, double lo, double hi, int has_lo, int has_hi);
/* The filled QP solved warm (qp.h's status); z and 1/2 z'Hz + f'z when optimal, iterations added. */
int ltv_ldp_solve(LDP *q, int *iters, double *obj);

#endif
