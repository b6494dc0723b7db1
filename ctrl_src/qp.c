/* Dual active-set solver of qp.h: the Goldfarb-Idnani method on the least-distance form. */
#include <math.h>
#include <string.h>
#include "qp.h"

#define DEPENDENT 1e-12   /* |projection|^2 of a unit row below this: linearly dependent */

/* The row scan's dot product in two interleaved sums (pairs of lanes the compiler can keep in
 * one SIMD register). */
static double dot_row(const double *a, const double *b, int n) {
    double s0 = 0.0, s1 = 0.0;
    int i;
    for (i = 0; i + 1 < n; i += 2) {
        s0 += a[i] * b[i];
        s1 += a[i + 1] * b[i + 1];
    }
    if (n % 2) s0 += a[n - 1] * b[n - 1];
    return s0 + s1;
}

/* val = M w for every row from the column-major copy: sweeps of independent lanes, two columns
 * per sweep and two rows at a time (pairs the compiler packs into one SIMD register at -O2). */
static void scan_columns(const QPProblem *P, QPWork *ws) {
    const int nz = P->nz, nrows = P->nrows;
    int c, r;
    double *restrict val = ws->val;
    for (r = 0; r < nrows; r++) val[r] = 0.0;
    for (c = 0; c < nz; c += 2) {
        const double *restrict a = P->Mt + (size_t)c * nrows;
        const double wa = ws->wd[c];
        if (c + 1 < nz) {
            const double *restrict b = a + nrows;
            const double wb = ws->wd[c + 1];
            for (r = 0; r + 1 < nrows; r += 2) {
                const double v0 = val[r] + (a[r] * wa + b[r] * wb), v1 = val[r + 1] + (a[r + 1] * wa + b[r + 1] * wb);
                val[r] = v0;
                val[r + 1] = v1;
            }
            if (nrows % 2) val[nrows - 1] += a[nrows - 1] * wa + b[nrows - 1] * wb;
        } else {
            for (r = 0; r + 1 < nrows; r += 2) {
                const double v0 = val[r] + a[r] * wa, v1 = val[r + 1] + a[r + 1] * wa;
                val[r] = v0;
                val[r + 1] = v1;
            }
            if (nrows % 2) val[nrows - 1] += a[nrows - 1] * wa;
        }
    }
}

/* The long-double dot products in two interleaved sums: half the dependency chain (they set the
 * pace of an iteration once many rows are active). */
static qreal dotl(const double *a, const qreal *b, int n) {
    qreal s0 = 0.0L, s1 = 0.0L;
    int i;
    for (i = 0; i + 1 < n; i += 2) {
        s0 += a[i] * b[i];
        s1 += a[i + 1] * b[i + 1];
    }
    if (n % 2) s0 += a[n - 1] * b[n - 1];
    return s0 + s1;
}

static qreal dotrr(const double *a, const double *b, int n) {
    qreal s0 = 0.0L, s1 = 0.0L;
    int i;
    for (i = 0; i + 1 < n; i += 2) {
        s0 += (qreal)a[i] * b[i];
        s1 += (qreal)a[i + 1] * b[i + 1];
    }
    if (n % 2) s0 += (qreal)a[n - 1] * b[n - 1];
    return s0 + s1;
}

void qp_init(QPWork *ws, int nz, int nrows, void *mem) {
    qreal *r = (qreal *)mem;
    double *dd;
    int *ii;
    ws->nz = nz;
    ws->nrows = nrows;
    ws->L = r;
    r += (size_t)nz * nz;
    ws->lam = r; r += nz;
    ws->v = r; r += nz;
    ws->w = r; r += nz;
    ws->d = r; r += nz;
    ws->q = r; r += nz;
    ws->p = r; r += nz;
    dd = (double *)r;
    ws->wd = dd;
    ws->val = dd + nz;
    ii = (int *)(dd + nz + nrows);
    ws->act = ii;
    ws->sgn = (signed char *)(ii + nz);
    ws->in_set = ws->sgn + nz;
    qp_reset(ws);
}

void qp_reset(QPWork *ws) {
    memset(ws->in_set, 0, (size_t)ws->nrows);
    ws->nact = 0;
}

/* Solve L y = b in place (forward), and L' x = y (backward). */
static void forward(const QPWork *ws, qreal *b) {
    int i, l, nz = ws->nz;
    for (i = 0; i < ws->nact; i++) {
        qreal s = b[i];
        for (l = 0; l < i; l++) s -= ws->L[i * nz + l] * b[l];
        b[i] = s / ws->L[i * nz + i];
    }
}

static void backward(const QPWork *ws, qreal *y) {
    int i, l, nz = ws->nz;
    for (i = ws->nact - 1; i >= 0; i--) {
        qreal s = y[i];
        for (l = i + 1; l < ws->nact; l++) s -= ws->L[l * nz + i] * y[l];
        y[i] = s / ws->L[i * nz + i];
    }
}

/* Active row i leaves; the Cholesky factor L of K = N_W N_W' follows in O(k^2): rows above i
 * stay, the rows below lose column i, and their trailing block B gets the rank-one update
 * B B' + c c' = B~ B~' (c: the column removed) by Givens rotations. Never singular: a subset of
 * independent rows is independent. */
static void remove_active(QPWork *ws, int i) {
    int l, r, j, k = ws->nact, nz = ws->nz;
    qreal *L = ws->L, *c = ws->d;                 /* d is free here: each iteration forms it anew */
    ws->in_set[ws->act[i]] = 0;
    for (l = i + 1; l < k; l++) {
        ws->act[l - 1] = ws->act[l];
        ws->sgn[l - 1] = ws->sgn[l];
        ws->lam[l - 1] = ws->lam[l];
    }
    for (r = i + 1; r < k; r++) {                 /* row r moves up to r - 1 without its column i */
        c[r - i - 1] = L[r * nz + i];
        for (l = 0; l < i; l++) L[(r - 1) * nz + l] = L[r * nz + l];
        for (l = i; l < r; l++) L[(r - 1) * nz + l] = L[r * nz + l + 1];
    }
    for (j = i; j < k - 1; j++) {
        qreal a = L[j * nz + j], b = c[j - i], h = sqrtl(a * a + b * b), ct = h / a, st = b / a;
        L[j * nz + j] = h;
        for (l = j + 1; l < k - 1; l++) {
            L[l * nz + j] = (L[l * nz + j] + st * c[l - i]) / ct;
            c[l - i] = ct * c[l - i] - st * L[l * nz + j];
        }
    }
    ws->nact = k - 1;
}

/* The signed bound beta_i of active row i: N_i w <= beta_i. */
static double beta(const QPWork *ws, int i, const double *lo, const double *hi) {
    return ws->sgn[i] > 0 ? hi[ws->act[i]] : -lo[ws->act[i]];
}

/* y += a N_W' c = a sum_i c_i sgn_i m_i over the active rows, four rows per sweep of y (fewer
 * long-double loads and stores of y: with many rows active this sets the pace of an iteration). */
static void add_active(const QPProblem *P, const QPWork *ws, const qreal *c, qreal a, qreal *y) {
    const int nz = P->nz, k = ws->nact;
    int i, r;
    for (i = 0; i + 3 < k; i += 4) {
        const double *m0 = P->M + (size_t)ws->act[i] * nz, *m1 = P->M + (size_t)ws->act[i + 1] * nz,
                     *m2 = P->M + (size_t)ws->act[i + 2] * nz, *m3 = P->M + (size_t)ws->act[i + 3] * nz;
        const qreal c0 = a * ws->sgn[i] * c[i], c1 = a * ws->sgn[i + 1] * c[i + 1],
                    c2 = a * ws->sgn[i + 2] * c[i + 2], c3 = a * ws->sgn[i + 3] * c[i + 3];
        for (r = 0; r < nz; r++) y[r] += (c0 * m0[r] + c1 * m1[r]) + (c2 * m2[r] + c3 * m3[r]);
    }
    for (; i < k; i++) {
        const double *mi = P->M + (size_t)ws->act[i] * nz;
        const qreal ci = a * ws->sgn[i] * c[i];
        for (r = 0; r < nz; r++) y[r] += ci * mi[r];
    }
}

/* w = -v - N_W' lam: the primal point of the current dual iterate (and its double copy). */
static void primal(const QPProblem *P, QPWork *ws) {
    int r, nz = P->nz;
    for (r = 0; r < nz; r++) ws->w[r] = -ws->v[r];
    add_active(P, ws, ws->lam, -1.0L, ws->w);
    for (r = 0; r < nz; r++) ws->wd[r] = (double)ws->w[r];
}

/* Multipliers of the equality problem on the active set: K lam = -(beta_W + N_W v). Rows whose
 * multiplier comes out negative leave (the most negative first) until all are >= 0. L still
 * factors K: the set is the previous solve's, and the rows M are the problem's constants. */
static void warm_start(const QPProblem *P, QPWork *ws, const double *lo, const double *hi, int *iters) {
    int nz = P->nz;
    while (ws->nact) {
        int i, worst = -1;
        qreal most = 0.0L;
        for (i = 0; i < ws->nact; i++)
            ws->lam[i] = -(beta(ws, i, lo, hi) + ws->sgn[i] * dotl(P->M + (size_t)ws->act[i] * nz, ws->v, nz));
        forward(ws, ws->lam);
        backward(ws, ws->lam);
        for (i = 0; i < ws->nact; i++)
            if (ws->lam[i] < most) { most = ws->lam[i]; worst = i; }
        if (worst < 0) break;
        remove_active(ws, worst);
        ++*iters;
    }
}

/* Iterative refinement on the final active set: re-impose N_W w = beta_W. */
static void refine(const QPProblem *P, QPWork *ws, const double *lo, const double *hi) {
    int i, nz = P->nz;
    if (!ws->nact) return;
    for (i = 0; i < ws->nact; i++)
        ws->q[i] = ws->sgn[i] * dotl(P->M + (size_t)ws->act[i] * nz, ws->w, nz) - beta(ws, i, lo, hi);
    forward(ws, ws->q);
    backward(ws, ws->q);
    for (i = 0; i < ws->nact; i++) ws->lam[i] += ws->q[i];
    primal(P, ws);
}

int qp_solve(const QPProblem *P, QPWork *ws, const double *f, const double *lo, const double *hi,
             double *z, int *iterations) {
    const int nz = P->nz, nrows = P->nrows;
    int i, r, iters = 0;
    /* v = R^-T f, so that 1/2 z'Hz + f'z = 1/2 |w + v|^2 + const */
    for (i = 0; i < nz; i++) {
        qreal s = 0.0L;
        for (r = 0; r <= i; r++) s += (qreal)P->Rinv[r * nz + i] * f[r];
        ws->v[i] = s;
    }
    warm_start(P, ws, lo, hi, &iters);
    primal(P, ws);
    for (;;) {
        int j = -1, s = 0;
        double worst = P->tol_primal;
        qreal viol, lam_new = 0.0L;
        const double *mj;
        /* the most violated row (in scaled units) */
        if (P->Mt) {                 /* absent sides are infinite bounds here: one branch per row */
            scan_columns(P, ws);
            for (r = 0; r < nrows; r++) {
                const double val = ws->val[r], eh = val - hi[r], el = lo[r] - val, e = eh > el ? eh : el;
                if (e > worst && !ws->in_set[r]) { worst = e; j = r; s = eh > el ? 1 : -1; }
            }
        } else {
            for (r = 0; r < nrows; r++) {
                double val;
                if (ws->in_set[r]) continue;
                val = dot_row(P->M + (size_t)r * nz, ws->wd, nz);
                if (P->has_hi[r] && val - hi[r] > worst) { worst = val - hi[r]; j = r; s = 1; }
                if (P->has_lo[r] && lo[r] - val > worst) { worst = lo[r] - val; j = r; s = -1; }
            }
        }
        if (j < 0) break;
        if (!isfinite(worst)) { qp_reset(ws); *iterations = iters; return QP_NOT_FINITE; }
        mj = P->M + (size_t)j * nz;
        viol = s > 0 ? dotl(mj, ws->w, nz) - hi[j] : lo[j] - dotl(mj, ws->w, nz);
        /* raise its multiplier until it is satisfied, dropping rows whose multipliers reach 0 */
        for (;;) {
            qreal delta, t_full, t_dual = HUGE_VALL, t;
            int k = ws->nact, block = -1;
            if (++iters > P->max_iter) { qp_reset(ws); *iterations = iters; return QP_ITERATION_LIMIT; }
            for (i = 0; i < k; i++)
                ws->q[i] = s * ws->sgn[i] * dotrr(P->M + (size_t)ws->act[i] * nz, mj, nz);
            forward(ws, ws->q);                                /* l = L^-1 N_W n_j */
            delta = dotrr(mj, mj, nz);                         /* |n_j projected off span N_W|^2 */
            for (i = 0; i < k; i++) delta -= ws->q[i] * ws->q[i];
            for (i = 0; i < k; i++) ws->p[i] = -ws->q[i];
            backward(ws, ws->p);                               /* p = -K^-1 N_W n_j */
            for (r = 0; r < nz; r++) ws->d[r] = s * mj[r];     /* d = n_j + N_W' p */
            add_active(P, ws, ws->p, 1.0L, ws->d);
            t_full = delta > DEPENDENT ? viol / delta : HUGE_VALL;
            for (i = 0; i < k; i++)
                if (ws->p[i] < 0.0L) {
                    qreal ratio = ws->lam[i] / -ws->p[i];
                    if (ratio < t_dual) { t_dual = ratio; block = i; }
                }
            if (t_full == HUGE_VALL && block < 0) {   /* no dual direction bounded: primal infeasible */
                qp_reset(ws);
                *iterations = iters;
                return QP_INFEASIBLE;
            }
            t = t_full <= t_dual ? t_full : t_dual;
            for (r = 0; r < nz; r++) ws->w[r] -= t * ws->d[r];
            for (i = 0; i < k; i++) ws->lam[i] += t * ws->p[i];
            lam_new += t;
            viol -= t * delta;
            if (t_full <= t_dual) {                            /* row j joins: extend the factor */
                for (i = 0; i < k; i++) ws->L[k * nz + i] = ws->q[i];
                ws->L[k * nz + k] = sqrtl(delta);
                ws->act[k] = j;
                ws->sgn[k] = (signed char)s;
                ws->lam[k] = lam_new;
                ws->in_set[j] = (signed char)s;
                ws->nact = k + 1;
                primal(P, ws);                                 /* keep w consistent with lam */
                break;
            }
            remove_active(ws, block);                          /* a multiplier reached 0 */
        }
    }
    refine(P, ws, lo, hi);
    for (i = 0; i < nz; i++) {                                 /* z = R^-1 w */
        qreal acc = 0.0L;
        for (r = i; r < nz; r++) acc += P->Rinv[i * nz + r] * ws->w[r];
        z[i] = (double)acc;
        if (!isfinite(z[i])) { qp_reset(ws); *iterations = iters; return QP_NOT_FINITE; }
    }
    *iterations = iters;
    return QP_OPTIMAL;
}
