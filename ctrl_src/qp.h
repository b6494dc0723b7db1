/* Dense dual active-set QP solver (Goldfarb-Idnani) for the controller FMU.
 *
 *   min 1/2 z'Hz + f'z   s.t.  lo_j <= a_j' z <= hi_j   (rows j; a side may be absent)
 *
 * solved as the least-distance problem in w = R z (H = R'R): every row is stored as
 * m_j = a_j' R^-1 / |a_j' R^-1| (unit norm, the bounds scaled alike), so one tolerance fits all
 * rows. Dual feasible throughout: starts from the previous solution's active set (warm start)
 * and adds the most violated row until none is violated. Fixed-size workspace, no allocation. */
#ifndef QUADMPC_QP_H
#define QUADMPC_QP_H

#include "ctrl_config.h"   /* CTRL_NZ, CTRL_NROWS: sizes of this export */

#define QP_OPTIMAL 1
#define QP_INFEASIBLE (-1)
#define QP_ITERATION_LIMIT (-4)
#define QP_NOT_FINITE (-7)

typedef struct {
    int nz, nrows;
    const double *M;         /* nrows x nz, row-major, unit rows: a_j' R^-1 scaled */
    const double *Rinv;      /* nz x nz, upper triangular, row-major: z = R^-1 w */
    const unsigned char *has_lo, *has_hi;   /* 0: that side is infinite */
    int max_iter;
    double tol_primal;       /* allowed violation in scaled units */
} QPProblem;

/* The small dense algebra (multipliers, Cholesky factor, the point w) runs in long double: the
 * slack price (~1e7) makes w = -v - N_W' lam a difference of large terms. The row scans, where
 * the time goes, use a double copy of w. */
typedef long double qreal;

typedef struct {
    int nact;                        /* active rows, their sides (+1 upper, -1 lower) */
    int act[CTRL_NZ];
    signed char sgn[CTRL_NZ];
    qreal lam[CTRL_NZ];              /* multipliers >= 0 */
    qreal L[CTRL_NZ * CTRL_NZ];      /* Cholesky factor of N_W N_W', row-major lower */
    signed char in_set[CTRL_NROWS];  /* side of row j in the active set, 0 when inactive */
    qreal v[CTRL_NZ], w[CTRL_NZ], d[CTRL_NZ], q[CTRL_NZ], p[CTRL_NZ];
    double wd[CTRL_NZ];              /* w rounded to double, for the row scans */
} QPWork;

void qp_reset(QPWork *ws);
/* Solve with the linear term f and scaled bounds lo, hi (nrows); z gets the solution.
 * Returns a QP_* status; *iterations counts active-set changes. */
int qp_solve(const QPProblem *P, QPWork *ws, const double *f, const double *lo, const double *hi,
             double *z, int *iterations);

#endif
