/* The in-process QP back-end solver = "native" (controller/solvers/native_solver.py): the dual
 * active-set solver of qp.c on one QP, and MPC.step's whole solver part in one call -- the QP's
 * vectors from w = [xi; y_ref; u_prev; 1], the warm-started solve, u(k) and the largest slack.
 * Built as a shared library by controller/native.py; the caller owns every array it passes (it
 * keeps them alive), this side allocates only its workspace. */
#include <stdlib.h>
#include <string.h>
#include "qp.h"

#define NATIVE_OUTSIDE 2       /* native_step: a guard row is negative, nothing solved */

typedef struct {
    QPProblem P;
    QPWork ws;
    void *store;               /* the workspace's storage */
    double *f, *lo, *hi;       /* nz, nrows, nrows: the QP's vectors (scaled bounds) */
    double *info;              /* 4: iterations, objective 1/2 z'Hz + f'z, largest slack, 1 when the
                                  hard QP of native_step_hard_first solved it */
    double *zt;                /* nz: the solver's point before it is known to be optimal */
    /* the maps of native_bind: head = W w, f = head[:nz], then the moving scaled bounds */
    int nw, nmove, nuniq, nguard, nu, nslack;
    const double *Wt;          /* nw x nh: W column-major (head = W w as nw column sweeps) */
    double *head;              /* nh = nz + nuniq + nguard: f, the distinct state maps of the moving
                                  bounds (an angle's two sides share theirs), the guard rows */
    const int *move;           /* per moving bound: row j's upper bound as j, its lower as -1 - j */
    const int *uniq;           /* per moving bound: its state map, head[nz + uniq] */
    const double *mscale, *mconst;   /* per moving bound: scaled bound = mscale head[nz + uniq] + mconst */
    const double *first;       /* nu x nz: u(k) - u_eq = first z (eq. 25: v = P p, first move) */
    const double *u_eq;
    double *z, *u;             /* nz, nu: the last optimal solution and its command */
} NativeQP;

void native_free(NativeQP *q) {
    if (!q) return;
    free(q->store);
    free(q->zt);
    free(q->head);
    free(q);
}

/* A solver for the least-distance form M (nrows x nz, unit rows), Rinv (nz x nz): see qp.h. */
NativeQP *native_new(int nz, int nrows, int max_iter, double tol_primal, const double *M, const double *Mt,
                     const double *Rinv, const unsigned char *has_lo, const unsigned char *has_hi, double *f,
                     double *lo, double *hi, double *info) {
    NativeQP *q;
    if (nz < 1 || nrows < 0) return NULL;
    q = (NativeQP *)calloc(1, sizeof(NativeQP));
    if (!q) return NULL;
    q->store = malloc(QP_WORK_BYTES(nz, nrows));   /* malloc aligns for any type, long double too */
    q->zt = (double *)malloc(sizeof(double) * (size_t)nz);
    if (!q->store || !q->zt) {
        native_free(q);
        return NULL;
    }
    q->P.nz = nz;
    q->P.nrows = nrows;
    q->P.M = M;
    q->P.Mt = Mt;
    q->P.Rinv = Rinv;
    q->P.has_lo = has_lo;
    q->P.has_hi = has_hi;
    q->P.max_iter = max_iter;
    q->P.tol_primal = tol_primal;
    q->f = f;
    q->lo = lo;
    q->hi = hi;
    q->info = info;
    qp_init(&q->ws, nz, nrows, q->store);
    return q;
}

/* The maps of MPC.step (see NativeQP); z and u receive each optimal step's solution and command.
 * The last nguard rows of W are a guard: where one is negative at w, this QP does not hold (the
 * MPC's rows were reduced for a range of w). Returns 0, or -1 without memory. */
int native_bind(NativeQP *q, int nw, int nmove, int nuniq, int nguard, const double *Wt, const int *move,
                const int *uniq, const double *mscale, const double *mconst, int nu, const double *first,
                const double *u_eq, int nslack, double *z, double *u) {
    free(q->head);
    q->head = (double *)malloc(sizeof(double) * (size_t)(q->P.nz + nuniq + nguard));
    if (!q->head) return -1;
    q->nw = nw;
    q->nmove = nmove;
    q->nuniq = nuniq;
    q->nguard = nguard;
    q->Wt = Wt;
    q->move = move;
    q->uniq = uniq;
    q->mscale = mscale;
    q->mconst = mconst;
    q->nu = nu;
    q->first = first;
    q->u_eq = u_eq;
    q->nslack = nslack;
    q->z = z;
    q->u = u;
    return 0;
}

void native_reset(NativeQP *q) { qp_reset(&q->ws); }

/* The QP of f, lo, hi into z when optimal (z untouched otherwise); its status (QP_*). */
int native_solve(NativeQP *q, double *z) {
    int i, it = 0, st, nz = q->P.nz;
    qreal obj = 0.0L;
    st = qp_solve(&q->P, &q->ws, q->f, q->lo, q->hi, q->zt, &it);
    q->info[0] = (double)it;
    if (st != QP_OPTIMAL) return st;
    /* 1/2 z'Hz + f'z = 1/2 |w + v|^2 - 1/2 |v|^2 with w = R z, v = R^-T f (qp.c's least-distance form) */
    for (i = 0; i < nz; i++) obj += q->ws.w[i] * (0.5L * q->ws.w[i] + q->ws.v[i]);
    q->info[1] = (double)obj;
    memcpy(z, q->zt, sizeof(double) * (size_t)nz);
    return st;
}

/* One MPC.step: the QP of w (f_extra, if not NULL, added to f: a reference preview), solved
 * warm; when optimal, z, u = u_eq + first z and the largest slack (info[2]). Its status (QP_*),
 * or NATIVE_OUTSIDE when the guard says this QP does not hold at w. */
int native_step(NativeQP *q, const double *w, const double *f_extra) {
    const int nz = q->P.nz, nw = q->nw, nh = q->P.nz + q->nuniq + q->nguard;
    int i, r, st;
    double *restrict h = q->head;
    /* f (eq. 9, F(k)) and the moving bounds (eq. 17, B_ineq(k)): head = W w, column by column */
    for (i = 0; i < nh; i++) h[i] = 0.0;
    for (r = 0; r < nw; r++) {                  /* two rows at a time: one SIMD register at -O2 */
        const double *restrict col = q->Wt + (size_t)r * nh;
        const double wr = w[r];
        if (wr == 0.0) continue;
        for (i = 0; i + 1 < nh; i += 2) {
            h[i] += col[i] * wr;
            h[i + 1] += col[i + 1] * wr;
        }
        if (nh % 2) h[nh - 1] += col[nh - 1] * wr;
    }
    for (i = nh - q->nguard; i < nh; i++)
        if (h[i] < 0.0) return NATIVE_OUTSIDE;
    for (i = 0; i < nz; i++) q->f[i] = f_extra ? h[i] + f_extra[i] : h[i];
    for (i = 0; i < q->nmove; i++) {
        const int j = q->move[i];
        const double b = q->mscale[i] * h[nz + q->uniq[i]] + q->mconst[i];
        if (j >= 0) q->hi[j] = b;
        else q->lo[-1 - j] = b;
    }
    st = native_solve(q, q->z);
    if (st != QP_OPTIMAL) return st;
    for (i = 0; i < q->nu; i++) {
        const double *row = q->first + (size_t)i * nz;
        double s = 0.0;
        for (r = 0; r < nz; r++) s += row[r] * q->z[r];
        q->u[i] = q->u_eq[i] + s;
    }
    q->info[2] = 0.0;
    for (i = nz - q->nslack; i < nz; i++)
        if (q->z[i] > q->info[2]) q->info[2] = q->z[i];
    q->info[3] = 0.0;
    return st;
}

/* One MPC.step on the soft QP, trying first its hard twin (the same QP without the slacks, the
 * last variables of z, bound with the same w and f_extra): where that one is feasible, the exact
 * penalty makes the soft solution the hard one with zero slack. Its iterations count on top when
 * the soft QP is solved after all. Status as native_step's. */
int native_step_hard_first(NativeQP *hard, NativeQP *soft, const double *w, const double *f_extra) {
    int i, st = native_step(hard, w, f_extra);
    double it;
    if (st == QP_OPTIMAL) {
        for (i = 0; i < soft->P.nz; i++) soft->z[i] = i < hard->P.nz ? hard->z[i] : 0.0;
        for (i = 0; i < soft->nu; i++) soft->u[i] = hard->u[i];
        soft->info[0] = hard->info[0];
        soft->info[1] = hard->info[1];
        soft->info[2] = 0.0;
        soft->info[3] = 1.0;
        return st;
    }
    if (st == NATIVE_OUTSIDE) return st;
    it = hard->info[0];
    st = native_step(soft, w, f_extra);
    soft->info[0] += it;
    return st;
}

/* The active rows of the last solve (kept-row indices) and their sides (+1 upper, -1 lower). */
int native_active_set(const NativeQP *q, int *rows, int *sides) {
    int i;
    for (i = 0; i < q->ws.nact; i++) {
        rows[i] = q->ws.act[i];
        sides[i] = q->ws.sgn[i];
    }
    return q->ws.nact;
}
