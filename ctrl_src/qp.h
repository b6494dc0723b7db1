/* Dense dual active-set QP solver (Goldfarb-Idnani) for the controller FMU.
 *
 *   min 1/2 z'Hz + f'z   s.t.  lo_j <= a_j' z <= hi_j   (rows j; a side may be absent)
 *
 * solved as the least-distance problem in w = R z (H = R'R): every row is stored as
 * m_j = a_j' R^-1 / |a_j' R^-1| (unit norm, the bounds scaled alike), so one tolerance fits all
 * rows. Dual feasible throughout: starts from the previous solution's active set (warm start)
 * and adds the most violated row until none is violated. The sizes are runtime: the workspace points
 * into storage its owner provides (the controller FMU: a fixed array of its export's sizes; the
 * in-process back-end controller/solvers/native_solver.py: one block per problem), no allocation here. */
#ifndef QUADMPC_QP_H
#define QUADMPC_QP_H

#include <stddef.h>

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
    const double *Mt;        /* NULL, or M column-major (nz x nrows): the row scan as nz vectorisable
                                column sweeps instead of nrows short dot products (other rounding);
                                then an absent side is an infinite bound and has_lo/has_hi are unread */
} QPProblem;

/* The small dense algebra (multipliers, Cholesky factor, the point w) runs in long double: the
 * slack price (~1e7) makes w = -v - N_W' lam a difference of large terms. The row scans, where
 * the time goes, use a double copy of w. */
typedef long double qreal;

typedef struct {
    int nz, nrows;                   /* the sizes the storage was laid out for */
    int nact;                        /* active rows, their sides (+1 upper, -1 lower) */
    int *act;                        /* nz */
    signed char *sgn;                /* nz */
    qreal *lam;                      /* nz: multipliers >= 0 */
    qreal *L;                        /* nz x nz: Cholesky factor of N_W N_W', row-major lower */
    signed char *in_set;             /* nrows: side of row j in the active set, 0 when inactive */
    qreal *v, *w, *d, *q, *p;        /* nz each */
    double *wd;                      /* nz: w rounded to double, for the row scans */
    double *val;                     /* nrows: M w, when the scan sweeps Mt */
} QPWork;

/* Bytes of storage a workspace of nz variables and nrows rows needs (a constant expression, so a
 * fixed-size owner can declare it): the long doubles first, then doubles, ints and chars, so
 * every part is aligned when the block is aligned for long double. */
#define QP_WORK_BYTES(nz, nrows) ((size_t)(nz) * ((nz) + 6) * sizeof(qreal) \
    + (size_t)(nz) * (sizeof(double) + sizeof(int) + 1) + (size_t)(nrows) * (sizeof(double) + 1))

/* Lay the workspace out in mem (QP_WORK_BYTES(nz, nrows) bytes, aligned for long double) and
 * reset it; the storage must outlive the workspace. A workspace serves one problem (its factor of
 * the active rows carries over from one solve to the next). */
void qp_init(QPWork *ws, int nz, int nrows, void *mem);
void qp_reset(QPWork *ws);
/* Solve with the linear term f and scaled bounds lo, hi (nrows); z gets the solution.
 * Returns a QP_* status; *iterations counts active-set changes. */
int qp_solve(const QPProblem *P, QPWork *ws, const double *f, const double *lo, const double *hi,
             double *z, int *iterations);

#endif
