/* The least-distance QPs of the parametrized LTV step (ltv_qp.h), solved by qp.c. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "ltv_qp.h"

#define DEPENDENT 1e-12          /* as qp.c: a row whose projection is below this is dependent */

void ltv_ldp_free(LDP *q) {
    free(q->store);
    free(q->H);
    free(q->Rinv);
    free(q->M);
    free(q->lo);
    free(q->hi);
    free(q->f);
    free(q->z);
    free(q->chol);
    free(q->has_lo);
    free(q->has_hi);
    free(q->orig);
    free(q->prev);
    free(q->pos);
}

int ltv_ldp_new(LDP *q, int nz, int nrows, int max_iter, double tol) {
    q->nz = nz;
    q->nrows = nrows;
    q->store = malloc(QP_WORK_BYTES(nz, nrows));
    q->H = (double *)calloc((size_t)nz * nz, sizeof(double));
    q->Rinv = (double *)calloc((size_t)nz * nz, sizeof(double));
    q->M = (double *)calloc((size_t)nrows * nz, sizeof(double));
    q->lo = (double *)calloc((size_t)nrows, sizeof(double));
    q->hi = (double *)calloc((size_t)nrows, sizeof(double));
    q->f = (double *)calloc((size_t)nz, sizeof(double));
    q->z = (double *)calloc((size_t)nz, sizeof(double));
    q->chol = (double *)calloc((size_t)nz * nz, sizeof(double));
    q->has_lo = (unsigned char *)calloc((size_t)nrows, 1);
    q->has_hi = (unsigned char *)calloc((size_t)nrows, 1);
    q->orig = (int *)calloc((size_t)nrows, sizeof(int));
    q->prev = (int *)calloc((size_t)nrows, sizeof(int));
    q->pos = (int *)calloc((size_t)nrows, sizeof(int));
    if (!q->store || !q->H || !q->Rinv || !q->M || !q->lo || !q->hi || !q->f || !q->z || !q->chol || !q->has_lo
        || !q->has_hi || !q->orig || !q->prev || !q->pos)
        return -1;
    q->P.nz = nz;
    q->P.nrows = nrows;
    q->P.M = q->M;
    q->P.Mt = NULL;
    q->P.Rinv = q->Rinv;
    q->P.has_lo = q->has_lo;
    q->P.has_hi = q->has_hi;
    q->P.max_iter = max_iter;
    q->P.tol_primal = tol;
    qp_init(&q->ws, nz, nrows, q->store);
    return 0;
}

/* H = R'R (R upper) and Rinv = R^-1 (upper, row-major); 0, or -1 when H is not positive definite. */
int ltv_ldp_factor(LDP *q) {
    const int n = q->nz;
    double *L = q->chol, *Ri = q->Rinv;          /* L lower with H = L L', so R = L' */
    int i, j, k;
    for (j = 0; j < n; j++) {
        double s = q->H[j * n + j];
        for (k = 0; k < j; k++) s -= L[j * n + k] * L[j * n + k];
        if (!(s > 0.0)) return -1;
        L[j * n + j] = sqrt(s);
        for (i = j + 1; i < n; i++) {
            double t = q->H[i * n + j];
            for (k = 0; k < j; k++) t -= L[i * n + k] * L[j * n + k];
            L[i * n + j] = t / L[j * n + j];
        }
    }
    /* R^-1 = (L')^-1 = (L^-1)': solve L Y = I column by column (Y lower), Rinv = Y' */
    memset(Ri, 0, sizeof(double) * (size_t)n * n);
    for (j = 0; j < n; j++)
        for (i = j; i < n; i++) {
            double s = i == j ? 1.0 : 0.0;
            for (k = j; k < i; k++) s -= L[i * n + k] * Ri[j * n + k];
            Ri[j * n + i] = s / L[i * n + i];     /* Y[i][j] stored transposed */
        }
    return 0;
}

/* Finish row j of the least-distance form whose unscaled a R^-1 is in M_j: scaled to unit norm,
 * its bounds alike. A row without variables is dropped (its sides absent); returns -1 when its
 * bounds cannot hold then, else 0. */
int ltv_ldp_scale(LDP *q, int j, double lo, double hi, int has_lo, int has_hi) {
    const int n = q->nz;
    double *m = q->M + (size_t)j * n, nn = 0.0, s;
    int c;
    for (c = 0; c < n; c++) nn += m[c] * m[c];
    if (!(nn > 0.0)) {
        q->has_lo[j] = q->has_hi[j] = 0;
        return (has_lo && lo > 0.0) || (has_hi && hi < 0.0) ? -1 : 0;
    }
    s = 1.0 / sqrt(nn);
    for (c = 0; c < n; c++) m[c] *= s;
    q->has_lo[j] = (unsigned char)has_lo;
    q->has_hi[j] = (unsigned char)has_hi;
    q->lo[j] = has_lo ? lo * s : 0.0;
    q->hi[j] = has_hi ? hi * s : 0.0;
    return 0;
}

/* M_j = a R^-1 (unscaled) for a dense row a over the first na variables. */
void ltv_ldp_dense(LDP *q, int j, const double *a, int na) {
    const int n = q->nz;
    double *m = q->M + (size_t)j * n;
    int c, r;
    for (c = 0; c < n; c++) m[c] = 0.0;
    for (r = 0; r < na; r++) {
        const double ar = a[r], *Rr = q->Rinv + (size_t)r * n;
        if (ar == 0.0) continue;
        for (c = r; c < n; c++) m[c] += ar * Rr[c];
    }
}

/* M_j = a R^-1 (unscaled) for a sparse row: nnz values at columns col. */
void ltv_ldp_sparse(LDP *q, int j, int nnz, const int *col, const double *val) {
    const int n = q->nz;
    double *m = q->M + (size_t)j * n;
    int c, k;
    for (c = 0; c < n; c++) m[c] = 0.0;
    for (k = 0; k < nnz; k++) {
        const double v = val[k], *Rr = q->Rinv + (size_t)col[k] * n;
        for (c = col[k]; c < n; c++) m[c] += v * Rr[c];
    }
}

/* A new sample's rows: the last ones remembered for the warm start, none yet. */
void ltv_ldp_begin(LDP *q) {
    memcpy(q->prev, q->orig, sizeof(int) * (size_t)q->P.nrows);
    q->nprev = q->P.nrows;
    q->P.nrows = 0;
}

/* The next row, `orig` in the full row order (the same across samples); its index. */
int ltv_ldp_add(LDP *q, int orig) {
    q->orig[q->P.nrows] = orig;
    return q->P.nrows++;
}

/* The warm start: the last solve's active rows found among this sample's (those dropped leave),
 * and their factor L of N_W N_W' under this sample's M (qp.c keeps it across solves of constant
 * rows; here the rows change). Rows that became dependent leave the set too. */
static void refactor(LDP *q) {
    QPWork *ws = &q->ws;
    const int n = q->nz;
    int i = 0, k, l;
    for (k = 0; k < q->nrows; k++) q->pos[k] = -1;
    for (k = 0; k < q->P.nrows; k++) q->pos[q->orig[k]] = k;
    memset(ws->in_set, 0, (size_t)q->nrows);
    for (k = 0; k < ws->nact; k++) {
        const int j = q->pos[q->prev[ws->act[k]]];
        if (j < 0 || !(ws->sgn[k] > 0 ? q->has_hi[j] : q->has_lo[j])) continue;
        ws->act[i] = j;
        ws->sgn[i] = ws->sgn[k];
        i++;
    }
    ws->nact = i;
    for (k = 0; k < ws->nact; k++) ws->in_set[ws->act[k]] = ws->sgn[k];
    i = 0;
    while (i < ws->nact) {
        const double *mi = q->M + (size_t)ws->act[i] * n;
        qreal sq;
        for (k = 0; k < i; k++) {
            const double *mk = q->M + (size_t)ws->act[k] * n;
            qreal t = 0.0L;
            for (l = 0; l < n; l++) t += (qreal)mi[l] * mk[l];
            t *= ws->sgn[i] * ws->sgn[k];
            for (l = 0; l < k; l++) t -= ws->L[i * n + l] * ws->L[k * n + l];
            ws->L[i * n + k] = t / ws->L[k * n + k];
        }
        sq = 0.0L;
        for (l = 0; l < n; l++) sq += (qreal)mi[l] * mi[l];
        for (l = 0; l < i; l++) sq -= ws->L[i * n + l] * ws->L[i * n + l];
        if (sq > DEPENDENT) {
            ws->L[i * n + i] = sqrtl(sq);
            i++;
            continue;
        }
        ws->in_set[ws->act[i]] = 0;                  /* dependent now: it leaves */
        for (l = i + 1; l < ws->nact; l++) {
            ws->act[l - 1] = ws->act[l];
            ws->sgn[l - 1] = ws->sgn[l];
        }
        ws->nact--;
    }
}

/* Solve the filled QP warm; z and the objective 1/2 z'Hz + f'z when optimal. */
int ltv_ldp_solve(LDP *q, int *iters, double *obj) {
    int st, it = 0, i, k;
    refactor(q);
    st = qp_solve(&q->P, &q->ws, q->f, q->lo, q->hi, q->z, &it);
    *iters += it;
    if (st != QP_OPTIMAL) return st;
    *obj = 0.0;
    for (i = 0; i < q->nz; i++) {
        double hz = 0.0;
        for (k = 0; k < q->nz; k++) hz += q->H[i * q->nz + k] * q->z[k];
        *obj += q->z[i] * (0.5 * hz + q->f[i]);
    }
    return st;
}

