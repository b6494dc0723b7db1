/* The parametrized MPC's real-time iteration of prediction = "ltv" in one call (ltv_step.h): the same
 * QP as controller/ltv.py's LTVMPC.build (its reference, solved there by DAQP), formed and solved
 * here. Row order of the hard QP: the angle rows (eqs. 14-15, two-sided), the rotor bounds
 * (eq. 20) and the rate limits (eqs. 16, 19) on u = u_t + E p; the soft QP splits each angle row
 * into an upper and a lower one with its slack, and bounds the slacks below by 0. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "ltv_step.h"
#include "ltv_qp.h"

#define NX LTV_NX
#define NU LTV_NU

static const int REGULATED[4] = {0, 2, 4, 10};   /* x, y, z, psi */
static const int CONSTRAINED[2] = {6, 8};        /* phi, theta */

typedef struct {
    LTVStepConfig c;
    LTVModel mdl;
    int nc, ld;                  /* directions np + 1 (p, then the affine response), their row stride */
    int *pair_in;                /* per pair of directions: the one input its du uses, or -1 (ltv_rk4) */
    double *E;                   /* N x 4 x np: the basis rows E_i (eq. 22) */
    double *Hu;                  /* np x np: E' (I_N kron Q_u) E */
    double *PN;                  /* 12 x 12: the terminal weight (terminal) */
    double hover_dx[NX * LTV_ND], hover_du[NU * LTV_ND];
    int hover_sens;              /* the hover feed-forward's sensitivities are set */
    int *cnnz, *ccol;            /* the constant rows (rotor bounds, rates): nonzeros, their columns */
    double *cval;
    double *clo, *chi;           /* their bounds this sample */
    unsigned char *ckeep;        /* kept this sample (not implied by the others) */
    int pcol[2 * NU];            /* each rotor's two basis columns (-1: not two; its rows all kept) */
    double *pw;                  /* 2 per constant row: it as w1 (a_0 p) + w2 (a_1 p) of its rotor */
    double *arow;                /* np + 2: a soft row */
    double *tS, *tW;             /* 12 x ld each: the terminal cost's T S_N and P_N T S_N */
    /* the caller's buffers */
    const double *xi, *r, *ffx, *ffu, *dxdd, *dudd, *uprev;
    double *u, *info, *plan, *planx;
    /* the plan between samples */
    int have_plan, shift;
    double u_last[NU];
    /* work */
    double *hx, *hu, *ut, *Xb, *Ub, *xhat, *G, *Ein, *dx0;
    double xt[NX];
    LDP hard, soft;
} LTVStep;

void ltv_step_free(LTVStep *s) {
    if (!s) return;
    free(s->E);
    free(s->Hu);
    free(s->PN);
    free(s->cnnz);
    free(s->ccol);
    free(s->cval);
    free(s->clo);
    free(s->chi);
    free(s->ckeep);
    free(s->pw);
    free(s->arow);
    free(s->tS);
    free(s->tW);
    free(s->pair_in);
    free(s->hx);
    free(s->hu);
    free(s->ut);
    free(s->Xb);
    free(s->Ub);
    free(s->xhat);
    free(s->G);
    free(s->Ein);
    free(s->dx0);
    ltv_ldp_free(&s->hard);
    ltv_ldp_free(&s->soft);
    free(s);
}

void ltv_step_reset(LTVStep *s) {
    int q;
    s->have_plan = 0;
    s->shift = 0;
    for (q = 0; q < NU; q++) s->u_last[q] = s->c.omega_hover;
    qp_reset(&s->hard.ws);
    if (s->c.soft) qp_reset(&s->soft.ws);
}

/* A controller: its settings, the model (p: LTV_NP parameters, tau, substeps), the basis rows E
 * (N x 4 x np), Hu (np x np), P_N (12 x 12, or NULL), the hover feed-forward's sensitivities by
 * the disturbances (12 x 6, 4 x 6; or NULL). NULL without memory or on a bad size. */
LTVStep *ltv_step_new(const LTVStepConfig *cfg, const double *p, double tau, int substeps, const double *E,
                      const double *Hu, const double *PN, const double *hover_dx, const double *hover_du) {
    const int N = cfg->N, np = cfg->np;
    LTVStep *s;
    int i, q, k, row;
    if (N < 1 || np < 1 || substeps < 1 || cfg->max_iter < 1) return NULL;
    s = (LTVStep *)calloc(1, sizeof(LTVStep));
    if (!s) return NULL;
    s->c = *cfg;
    ltv_model_init(&s->mdl, p, tau, substeps);
    s->nc = 1 + np;
    s->ld = s->nc + (s->nc & 1);                      /* even: pairs of directions */
    s->E = (double *)malloc(sizeof(double) * (size_t)N * NU * np);
    s->Hu = (double *)malloc(sizeof(double) * (size_t)np * np);
    s->PN = (double *)calloc(NX * NX, sizeof(double));
    s->cnnz = (int *)calloc((size_t)8 * N, sizeof(int));
    s->ccol = (int *)calloc((size_t)8 * N * np, sizeof(int));
    s->cval = (double *)calloc((size_t)8 * N * np, sizeof(double));
    s->clo = (double *)calloc((size_t)8 * N, sizeof(double));
    s->chi = (double *)calloc((size_t)8 * N, sizeof(double));
    s->ckeep = (unsigned char *)calloc((size_t)8 * N, 1);
    s->pw = (double *)calloc((size_t)16 * N, sizeof(double));
    s->arow = (double *)calloc((size_t)np + 2, sizeof(double));
    s->tS = (double *)calloc((size_t)NX * s->ld, sizeof(double));
    s->tW = (double *)calloc((size_t)NX * s->ld, sizeof(double));
    s->pair_in = (int *)calloc((size_t)s->ld / 2, sizeof(int));
    s->hx = (double *)calloc((size_t)(N + 1) * NX, sizeof(double));
    s->hu = (double *)calloc((size_t)N * NU, sizeof(double));
    s->ut = (double *)calloc((size_t)N * NU, sizeof(double));
    s->Xb = (double *)calloc((size_t)N * NX, sizeof(double));
    s->Ub = (double *)calloc((size_t)N * NU, sizeof(double));
    s->xhat = (double *)calloc((size_t)N * NX, sizeof(double));
    s->G = (double *)calloc((size_t)N * NX * s->ld, sizeof(double));
    s->Ein = (double *)calloc((size_t)N * NU * s->ld, sizeof(double));
    s->dx0 = (double *)calloc((size_t)NX * s->ld, sizeof(double));
    if (!s->E || !s->Hu || !s->PN || !s->cnnz || !s->ccol || !s->cval || !s->clo || !s->chi || !s->ckeep || !s->pw
        || !s->arow || !s->tS || !s->tW || !s->pair_in || !s->hx || !s->hu || !s->ut || !s->Xb
        || !s->Ub || !s->xhat || !s->G || !s->Ein || !s->dx0
        || ltv_ldp_new(&s->hard, np, 10 * N, cfg->max_iter, cfg->tol_primal)
        || (cfg->soft && ltv_ldp_new(&s->soft, np + 2, 12 * N + 2, cfg->max_iter, cfg->tol_primal))) {
        ltv_step_free(s);
        return NULL;
    }
    memcpy(s->E, E, sizeof(double) * (size_t)N * NU * np);
    memcpy(s->Hu, Hu, sizeof(double) * (size_t)np * np);
    if (cfg->terminal && PN) memcpy(s->PN, PN, sizeof(double) * NX * NX);
    if (hover_dx && hover_du) {
        memcpy(s->hover_dx, hover_dx, sizeof s->hover_dx);
        memcpy(s->hover_du, hover_du, sizeof s->hover_du);
        s->hover_sens = 1;
    }
    for (i = 0; i < N; i++) {
        for (q = 0; q < NU; q++) {
            for (k = 0; k < np; k++) s->Ein[((size_t)i * NU + q) * s->ld + k] = E[((size_t)i * NU + q) * np + k];
            s->hu[i * NU + q] = cfg->omega_hover;
        }
    }
    /* the constant rows' nonzeros: rotor bounds E_i[q], then rates E_i[q] - E_{i-1}[q] */
    for (row = 0; row < 8 * N; row++) {
        const int rate = row >= 4 * N, i = (rate ? row - 4 * N : row) / NU, qq = row % NU;
        const double *e = E + ((size_t)i * NU + qq) * np, *ep = i ? E + ((size_t)(i - 1) * NU + qq) * np : NULL;
        for (k = 0; k < np; k++) {
            const double v = rate && ep ? e[k] - ep[k] : e[k];
            if (v == 0.0) continue;
            s->ccol[(size_t)row * np + s->cnnz[row]] = k;
            s->cval[(size_t)row * np + s->cnnz[row]] = v;
            s->cnnz[row]++;
        }
    }
    for (k = 0; k < s->ld / 2; k++) {  /* pairs of parameter columns that move one rotor only */
        int used = -1, many = 0;
        for (q = 0; q < NU; q++)
            for (i = 0; i < N; i++) {
                const int c0 = 2 * k, c1 = 2 * k + 1;
                const double *e = E + ((size_t)i * NU + q) * np;
                if ((c0 < np && e[c0] != 0.0) || (c1 < np && e[c1] != 0.0)) {
                    many |= used >= 0 && used != q;
                    used = q;
                }
            }
        s->pair_in[k] = 2 * k + 1 >= np || many ? -1 : used;
    }
    for (q = 0; q < NU; q++) {        /* a rotor with exactly two basis columns, the same at every step */
        int n = 0, c1 = -1, c2 = -1;
        for (k = 0; k < np; k++) {
            int used = 0;
            for (i = 0; i < N; i++) used |= E[((size_t)i * NU + q) * np + k] != 0.0;
            if (!used) continue;
            if (n == 0) c1 = k; else c2 = k;
            n++;
        }
        s->pcol[2 * q] = n == 2 ? c1 : -1;
        s->pcol[2 * q + 1] = n == 2 ? c2 : -1;
        if (n == 2 && N >= 3) {           /* each row of the rotor as w1 (a_0 p) + w2 (a_1 p) */
            const double *e0 = E + (size_t)q * np, *e1 = E + ((size_t)NU + q) * np;
            const double a0x = e0[c1], a0y = e0[c2], a1x = e1[c1], a1y = e1[c2], det = a0x * a1y - a0y * a1x;
            if (!(fabs(det) > 1e-12)) {
                s->pcol[2 * q] = s->pcol[2 * q + 1] = -1;
                continue;
            }
            for (i = 0; i < N; i++) {
                const double *ei = E + ((size_t)i * NU + q) * np, *ep = i ? ei - (size_t)NU * np : NULL;
                int side;
                for (side = 0; side < 2; side++) {
                    const int rw = side ? 4 * N + i * NU + q : i * NU + q;
                    const double vx = side && ep ? ei[c1] - ep[c1] : ei[c1], vy = side && ep ? ei[c2] - ep[c2] : ei[c2];
                    s->pw[2 * rw] = (vx * a1y - vy * a1x) / det;
                    s->pw[2 * rw + 1] = (vy * a0x - vx * a0y) / det;
                }
            }
        }
    }
    ltv_step_reset(s);
    return s;
}

/* The caller's buffers: in xi (12, or 18 offset-free), r (N x 4: the reference at k+1..k+N), ffx
 * ((N+1) x 12), ffu (N x 4), dxdd (12 x 6: the terminal state's sensitivities), dudd (N x 4 x 6),
 * uprev (4); out u (4), info (LTV_INFO), plan (N x 4), planx ((N+1) x 12). */
void ltv_step_bind(LTVStep *s, const double *xi, const double *r, const double *ffx, const double *ffu,
                   const double *dxdd, const double *dudd, const double *uprev, double *u, double *info,
                   double *plan, double *planx) {
    s->xi = xi;
    s->r = r;
    s->ffx = ffx;
    s->ffu = ffu;
    s->dxdd = dxdd;
    s->dudd = dudd;
    s->uprev = uprev;
    s->u = u;
    s->info = info;
    s->plan = plan;
    s->planx = planx;
}

static double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* psi - ref wrapped into [-pi, pi), added back to ref: psi the short way to its reference. */
static double short_way(double psi, double ref) {
    const double two_pi = 6.283185307179586, a = psi - ref + 3.141592653589793;
    return ref + (a - two_pi * floor(a / two_pi)) - 3.141592653589793;
}

/* The targets: u_t (N x 4) and x_t (12), the feed-forward corrected to first order for d (the
 * rotor speeds through their squares), u_t kept target_margin inside the rotor range. */
static void targets(LTVStep *s, const double *ffx, const double *ffu, const double *dxdd, const double *dudd,
                    const double *d, int use_d) {
    const int N = s->c.N;
    const double lo = s->c.u_min + s->c.target_margin, hi = s->c.u_max - s->c.target_margin;
    int i, j, k;
    for (i = 0; i < N * NU; i++) {
        double u = ffu[i];
        if (use_d) {
            double du = 0.0, w2;
            for (k = 0; k < LTV_ND; k++) du += dudd[(size_t)i * LTV_ND + k] * d[k];
            w2 = u * (u + 2.0 * du);
            u = sqrt(w2 > 0.0 ? w2 : 0.0);
        }
        s->ut[i] = clip(u, lo, hi);
    }
    for (j = 0; j < NX; j++) {
        double x = ffx[(size_t)N * NX + j];
        if (use_d)
            for (k = 0; k < LTV_ND; k++) x += dxdd[j * LTV_ND + k] * d[k];
        s->xt[j] = x;
    }
}

/* The sensitivities along (Xb, Ub) from x0: xhat_i and S_i (G_i's columns 0..np-1; column np holds
 * xhat_i - Xb_{i+1}, the next point's affine direction). Returns 0, or i + 1 where F is not finite. */
static int propagate(LTVStep *s, const double *x0, const double *d) {
    const int N = s->c.N, ld = s->ld, nc = s->nc, np = s->c.np;
    double xn[NX];
    int i, r, q;
    memset(s->dx0, 0, sizeof(double) * NX * (size_t)ld);
    for (r = 0; r < NX; r++) s->dx0[r * ld + np] = x0[r] - s->Xb[r];
    for (i = 0; i < N; i++) {
        const double *dx = i ? s->G + (size_t)(i - 1) * NX * ld : s->dx0;
        double *Gi = s->G + (size_t)i * NX * ld, *Ei = s->Ein + (size_t)i * NU * ld, *xh = s->xhat + (size_t)i * NX;
        for (q = 0; q < NU; q++) Ei[q * ld + np] = s->ut[i * NU + q] - s->Ub[i * NU + q];
        ltv_rk4(&s->mdl, s->Xb + (size_t)i * NX, s->Ub + (size_t)i * NU, d, nc, ld, dx, Ei, s->pair_in, xn, Gi);
        for (r = 0; r < NX; r++) {
            if (!(xn[r] - xn[r] == 0.0)) return i + 1;
            xh[r] = xn[r] + Gi[r * ld + np];
            Gi[r * ld + np] = i + 1 < N ? xh[r] - s->Xb[(size_t)(i + 1) * NX + r] : 0.0;
        }
    }
    return 0;
}

/* The hard QP's cost: H (doubled as the QP takes it) and f from the sensitivities (eqs. 8-13). */
static void cost(LTVStep *s) {
    const int N = s->c.N, np = s->c.np, ld = s->ld;
    LDP *q = &s->hard;
    double *H = q->H, *f = q->f;
    int i, a, b;
    for (a = 0; a < np; a++) {
        f[a] = 0.0;
        for (b = a; b < np; b++) H[a * np + b] = s->Hu[a * np + b];
    }
    for (i = 0; i < N; i++) {                /* H += R_i' Q_y R_i, R_i = S_i's regulated rows: 4 at once */
        const double *Gi = s->G + (size_t)i * NX * ld, *xh = s->xhat + (size_t)i * NX, *ri = s->r + (size_t)i * 4;
        const double *R0 = Gi + 0 * ld, *R1 = Gi + 2 * ld, *R2 = Gi + 4 * ld, *R3 = Gi + 10 * ld;
        const double w0 = s->c.qy[0], w1 = s->c.qy[1], w2 = s->c.qy[2], w3 = s->c.qy[3];
        const double e0 = w0 * (xh[0] - ri[0]), e1 = w1 * (xh[2] - ri[1]), e2 = w2 * (xh[4] - ri[2]),
                     e3 = w3 * (xh[10] - ri[3]);
        for (a = 0; a < np; a++) {
            const double q0 = w0 * R0[a], q1 = w1 * R1[a], q2 = w2 * R2[a], q3 = w3 * R3[a];
            double *Ha = H + a * np;
            f[a] += e0 * R0[a] + e1 * R1[a] + e2 * R2[a] + e3 * R3[a];
            for (b = a; b < np; b++) Ha[b] += q0 * R0[b] + q1 * R1[b] + q2 * R2[b] + q3 * R3[b];
        }
    }
    if (s->c.terminal) {          /* the terminal cost in the terminal yaw's frame: x' T' P_N T x, T x cheap */
        const double cp = cos(s->xt[10]), sp = sin(s->xt[10]);
        const double *SN = s->G + (size_t)(N - 1) * NX * ld, *xh = s->xhat + (size_t)(N - 1) * NX;
        double *St = s->tS, *W = s->tW, e[NX];
        int r, m;
        for (r = 0; r < NX; r++) e[r] = xh[r] - s->xt[r];
        memcpy(St, SN, sizeof(double) * NX * (size_t)ld);
        for (r = 0; r < 2; r++) {            /* the x-y position and velocity pairs (0, 2) and (1, 3) */
            const double *s0 = SN + (size_t)r * ld, *s2 = SN + (size_t)(r + 2) * ld, e0 = e[r], e2 = e[r + 2];
            for (a = 0; a < np; a++) {
                St[(size_t)r * ld + a] = cp * s0[a] + sp * s2[a];
                St[(size_t)(r + 2) * ld + a] = -sp * s0[a] + cp * s2[a];
            }
            e[r] = cp * e0 + sp * e2;
            e[r + 2] = -sp * e0 + cp * e2;
        }
        for (r = 0; r < NX; r++) {           /* W = P_N (T S_N), P_N's zeros skipped */
            double *wr = W + (size_t)r * ld;
            for (a = 0; a < np; a++) wr[a] = 0.0;
            for (m = 0; m < NX; m++) {
                const double pm = s->PN[r * NX + m], *sm = St + (size_t)m * ld;
                if (pm == 0.0) continue;
                for (a = 0; a < np; a++) wr[a] += pm * sm[a];
            }
        }
        for (a = 0; a < np; a++) {
            double fa = 0.0;
            for (r = 0; r < NX; r++) fa += W[(size_t)r * ld + a] * e[r];
            f[a] += fa;
            for (b = 0; b <= a; b++) {
                double acc = 0.0;
                for (r = 0; r < NX; r++) acc += St[(size_t)r * ld + b] * W[(size_t)r * ld + a];
                H[b * np + a] += acc;
            }
        }
    }
    for (a = 0; a < np; a++) {
        f[a] *= 2.0;
        for (b = a; b < np; b++) {
            H[a * np + b] *= 2.0;
            H[b * np + a] = H[a * np + b];
        }
    }
}

/* The constant rows' bounds (rotor bounds, then rates, on u = u_t + E p; u_base = u_t) and which
 * of them this sample keeps: for a rotor whose basis has two modes, the rows at steps 0 and 1
 * bound its (p_1, p_2) in a parallelogram, and a later row that holds over all of it is implied
 * (dropping it leaves the QP and its solution as they are; on the paper's basis ~90 % of them). */
static void constant_bounds(LTVStep *s, const double *up) {
    const int N = s->c.N;
    const double eps = 1e-6;       /* rad/s: a row this close to binding over the parallelogram stays */
    int row, q, i;
    for (row = 0; row < 8 * N; row++) {
        const int rate = row >= 4 * N, k = rate ? row - 4 * N : row;
        const double ub = s->ut[k];
        if (rate) {
            const double Du = ub - (k >= NU ? s->ut[k - NU] : up[k]);
            s->clo[row] = s->c.delta_min - Du;
            s->chi[row] = s->c.delta_max - Du;
        } else {
            s->clo[row] = s->c.u_min - ub;
            s->chi[row] = s->c.u_max - ub;
        }
        s->ckeep[row] = 1;
    }
    if (N < 3) return;
    for (q = 0; q < NU; q++) {
        const int b0 = q, b1 = NU + q, r0 = 4 * N + q, r1 = 4 * N + NU + q;
        double L1, U1, L2, U2;
        if (s->pcol[2 * q] < 0) continue;
        L1 = s->clo[b0] > s->clo[r0] ? s->clo[b0] : s->clo[r0];   /* both rows along a_0: the rate row 0 is E_0 */
        U1 = s->chi[b0] < s->chi[r0] ? s->chi[b0] : s->chi[r0];
        L2 = s->clo[r1] + L1;                                    /* (a_1 - a_0) p and a_0 p bound a_1 p */
        U2 = s->chi[r1] + U1;
        if (s->clo[b1] > L2) L2 = s->clo[b1];
        if (s->chi[b1] < U2) U2 = s->chi[b1];
        if (!(L1 <= U1 && L2 <= U2)) continue;   /* no room: the QP says so */
        for (i = 2; i < N; i++) {                /* the rows of steps 0, 1 make the parallelogram */
            int side;
            for (side = 0; side < 2; side++) {
                const int rw = side ? 4 * N + i * NU + q : i * NU + q;
                const double w1 = s->pw[2 * rw], w2 = s->pw[2 * rw + 1];
                const double hi = (w1 > 0.0 ? w1 * U1 : w1 * L1) + (w2 > 0.0 ? w2 * U2 : w2 * L2);
                const double lo = (w1 > 0.0 ? w1 * L1 : w1 * U1) + (w2 > 0.0 ? w2 * L2 : w2 * U2);
                s->ckeep[rw] = !(hi <= s->chi[rw] - eps && lo >= s->clo[rw] + eps);
            }
        }
    }
}

/* The kept constant rows into q as least-distance rows, orig0 + their index in the full order.
 * Returns -1 when an empty row cannot hold. */
static int constant_rows(LTVStep *s, LDP *q, int orig0) {
    const int N = s->c.N, np = s->c.np;
    int row, bad = 0;
    for (row = 0; row < 8 * N; row++) {
        int j;
        if (!s->ckeep[row]) continue;
        j = ltv_ldp_add(q, orig0 + row);
        ltv_ldp_sparse(q, j, s->cnnz[row], s->ccol + (size_t)row * np, s->cval + (size_t)row * np);
        bad |= ltv_ldp_scale(q, j, s->clo[row], s->chi[row], 1, 1);
    }
    return bad;
}

/* The unconstrained minimiser of the hard QP (H factored) into its z when it satisfies every row:
 * then it is the QP's solution, no rows formed (the warm start's set is then empty). 1 if so. */
static int unconstrained(LTVStep *s, double *obj) {
    const int N = s->c.N, np = s->c.np, ld = s->ld;
    LDP *q = &s->hard;
    const double *Ri = q->Rinv, *f = q->f;
    double *z = q->z, *v = q->chol;            /* chol's first row is free once Rinv is formed */
    double of = 0.0;
    int i, j, k, r;
    for (j = 0; j < np; j++) {                 /* z = -H^-1 f = -Rinv (Rinv' f) */
        double acc = 0.0;
        for (r = 0; r <= j; r++) acc += Ri[r * np + j] * f[r];
        v[j] = acc;
    }
    for (r = np - 1; r >= 0; r--) {
        double acc = 0.0;
        for (j = r; j < np; j++) acc += Ri[r * np + j] * v[j];
        z[r] = -acc;
    }
    for (i = 0; i < N; i++)
        for (j = 0; j < 2; j++) {
            const double *a = s->G + ((size_t)i * NX + CONSTRAINED[j]) * ld;
            double val = s->xhat[(size_t)i * NX + CONSTRAINED[j]];
            for (k = 0; k < np; k++) val += a[k] * z[k];
            if (!(val <= s->c.limit && val >= -s->c.limit)) return 0;
        }
    for (r = 0; r < 8 * N; r++) {
        double val = 0.0;
        if (!s->ckeep[r]) continue;
        for (k = 0; k < s->cnnz[r]; k++) val += s->cval[(size_t)r * np + k] * z[s->ccol[(size_t)r * np + k]];
        if (!(val <= s->chi[r] && val >= s->clo[r])) return 0;
    }
    for (k = 0; k < np; k++) of += f[k] * z[k];
    *obj = 0.5 * of;                           /* 1/2 z'Hz + f'z with H z = -f */
    q->ws.nact = 0;
    return 1;
}

/* The hard QP (no slacks; each angle's bounds one two-sided row). -1 when it cannot be feasible. */
static int hard_rows(LTVStep *s) {
    const int N = s->c.N, ld = s->ld;
    LDP *q = &s->hard;
    int i, j, bad = 0;
    ltv_ldp_begin(q);
    for (i = 0; i < N; i++)
        for (j = 0; j < 2; j++) {
            const double c = s->xhat[(size_t)i * NX + CONSTRAINED[j]];
            const int r = ltv_ldp_add(q, 2 * i + j);
            ltv_ldp_dense(q, r, s->G + ((size_t)i * NX + CONSTRAINED[j]) * ld, s->c.np);
            bad |= ltv_ldp_scale(q, r, -s->c.limit - c, s->c.limit - c, 1, 1);
        }
    return bad | constant_rows(s, q, 2 * N);
}

/* The soft QP: [p; s_phi; s_theta], H and f from the hard one's, the angles' upper rows (hi only),
 * lower rows (lo only), the constant rows, the slacks' lower bounds. */
static int soft_rows(LTVStep *s) {
    const int N = s->c.N, np = s->c.np, n = np + 2, ld = s->ld;
    LDP *q = &s->soft, *h = &s->hard;
    int i, j, k, bad = 0, side;
    memset(q->H, 0, sizeof(double) * (size_t)n * n);
    for (i = 0; i < np; i++) {
        for (k = 0; k < np; k++) q->H[i * n + k] = h->H[i * np + k];
        q->f[i] = h->f[i];
    }
    for (j = 0; j < 2; j++) {
        q->H[(np + j) * n + np + j] = s->c.slack_quadratic;
        q->f[np + j] = s->c.slack_weight;
    }
    if (ltv_ldp_factor(q)) return -2;
    ltv_ldp_begin(q);
    for (side = 0; side < 2; side++)
        for (i = 0; i < N; i++)
            for (j = 0; j < 2; j++) {
                const double c = s->xhat[(size_t)i * NX + CONSTRAINED[j]];
                const int r = ltv_ldp_add(q, side * 2 * N + 2 * i + j);
                double *a = s->arow;
                memcpy(a, s->G + ((size_t)i * NX + CONSTRAINED[j]) * ld, sizeof(double) * (size_t)np);
                a[np] = a[np + 1] = 0.0;
                a[np + j] = side ? 1.0 : -1.0;
                ltv_ldp_dense(q, r, a, n);
                bad |= side ? ltv_ldp_scale(q, r, -s->c.limit - c, 0.0, 1, 0) : ltv_ldp_scale(q, r, 0.0, s->c.limit - c, 0, 1);
            }
    bad |= constant_rows(s, q, 4 * N);
    for (j = 0; j < 2; j++) {
        const int r = ltv_ldp_add(q, 12 * N + j);
        double *a = s->arow;
        memset(a, 0, sizeof(double) * (size_t)n);
        a[np + j] = 1.0;
        ltv_ldp_dense(q, r, a, n);
        bad |= ltv_ldp_scale(q, r, 0.0, 0.0, 1, 0);
    }
    return bad;
}

/* One real-time iteration (flags LTV_*): reads the bound inputs, writes u, info, and (when a QP is
 * solved) plan and planx. Returns info[0]: LTV_SOLVED, LTV_FALLBACK or a negative LTV_BAD_*. */
int ltv_step_run(LTVStep *s, int flags) {
    const int N = s->c.N, np = s->c.np, nxi = s->c.offset_free ? NX + LTV_ND : NX;
    const double *ffx = s->ffx, *ffu = s->ffu, *dxdd = s->dxdd, *dudd = s->dudd, *up;
    double x0[NX], d[LTV_ND] = {0.0}, dxh[NX * LTV_ND], change = 0.0;
    int i, k, q, use_d = 0, st, iters = 0, bad, hard_ok = 0;
    double obj = 0.0, slack = 0.0;
    double *info = s->info;
    for (i = 0; i < LTV_INFO; i++) info[i] = 0.0;
    for (i = 0; i < nxi; i++)
        if (!(s->xi[i] - s->xi[i] == 0.0)) {
            info[0] = LTV_BAD_STATE;
            info[1] = i;
            return LTV_BAD_STATE;
        }
    for (i = 0; i < N * 4; i++)
        if (!(s->r[i] - s->r[i] == 0.0)) {
            info[0] = LTV_BAD_REFERENCE;
            return LTV_BAD_REFERENCE;
        }
    memcpy(x0, s->xi, sizeof x0);
    if (s->c.offset_free)
        for (k = 0; k < LTV_ND; k++) {
            d[k] = s->xi[NX + k];
            use_d |= d[k] != 0.0;
        }
    x0[10] = short_way(x0[10], s->r[3]);
    up = flags & LTV_UPREV ? s->uprev : s->u_last;
    for (q = 0; q < NU; q++)
        if (!(up[q] - up[q] == 0.0)) {
            info[0] = LTV_BAD_UPREV;
            return LTV_BAD_UPREV;
        }
    if (flags & LTV_FEEDFORWARD) {
        for (i = 0; i < (N + 1) * NX; i++)
            if (!(ffx[i] - ffx[i] == 0.0)) {
                info[0] = LTV_BAD_REFERENCE;
                return LTV_BAD_REFERENCE;
            }
        use_d &= (flags & LTV_SENSITIVITIES) != 0;
    } else {                         /* hover at the reference, held at r_0 for x_k */
        for (i = 0; i <= N; i++)
            for (k = 0; k < 4; k++) s->hx[(size_t)i * NX + REGULATED[k]] = s->r[(size_t)(i ? i - 1 : 0) * 4 + k];
        ffx = s->hx;
        ffu = s->hu;
        use_d &= s->hover_sens;
        if (use_d) {                 /* the tilt that holds d_x, d_y turns with psi */
            const double c = cos(s->r[(size_t)(N - 1) * 4 + 3]), sn = sin(s->r[(size_t)(N - 1) * 4 + 3]);
            memcpy(dxh, s->hover_dx, sizeof dxh);
            for (i = 0; i < NX; i++) {
                const double a0 = s->hover_dx[i * LTV_ND], a1 = s->hover_dx[i * LTV_ND + 1];
                dxh[i * LTV_ND] = a0 * c - a1 * sn;
                dxh[i * LTV_ND + 1] = a0 * sn + a1 * c;
            }
            dxdd = dxh;
            dudd = NULL;
        }
    }
    if (use_d && !dudd) {            /* hover: the same input sensitivities at every step */
        for (i = 0; i < N * NU; i++) {
            double du = 0.0, w2, u = ffu[i];
            for (k = 0; k < LTV_ND; k++) du += s->hover_du[(i % NU) * LTV_ND + k] * d[k];
            w2 = u * (u + 2.0 * du);
            s->ut[i] = clip(sqrt(w2 > 0.0 ? w2 : 0.0), s->c.u_min + s->c.target_margin, s->c.u_max - s->c.target_margin);
        }
        for (k = 0; k < NX; k++) {
            double x = ffx[(size_t)N * NX + k];
            for (q = 0; q < LTV_ND; q++) x += dxdd[k * LTV_ND + q] * d[q];
            s->xt[k] = x;
        }
    } else {
        targets(s, ffx, ffu, dxdd, dudd, d, use_d);
    }
    /* the linearisation trajectory: the plan shifted by the samples since it was made */
    k = flags & LTV_ITERATE ? 0 : s->shift + 1;
    if (!s->have_plan || k >= N) {
        memcpy(s->Xb, ffx, sizeof(double) * (size_t)N * NX);
        memcpy(s->Ub, s->ut, sizeof(double) * (size_t)N * NU);
    } else {
        memcpy(s->Xb, s->planx + (size_t)k * NX, sizeof(double) * (size_t)(k ? N + 1 - k : N) * NX);
        if (k > 1) memcpy(s->Xb + (size_t)(N + 1 - k) * NX, ffx + (size_t)(N + 1 - k) * NX, sizeof(double) * (size_t)(k - 1) * NX);
        memcpy(s->Ub, s->plan + (size_t)k * NU, sizeof(double) * (size_t)(N - k) * NU);
        memcpy(s->Ub + (size_t)(N - k) * NU, s->ut + (size_t)(N - k) * NU, sizeof(double) * (size_t)k * NU);
    }
    s->mdl.frozen = (flags & LTV_MIDPOINT) != 0;
    bad = propagate(s, x0, d);
    if (bad) {
        info[0] = LTV_BAD_TRAJECTORY;
        info[6] = bad - 1;
        return LTV_BAD_TRAJECTORY;
    }
    cost(s);
    constant_bounds(s, up);
    if (ltv_ldp_factor(&s->hard)) {
        st = QP_NOT_FINITE;
    } else if (unconstrained(s, &obj)) {
        st = QP_OPTIMAL;
    } else {
        st = hard_rows(s) ? QP_INFEASIBLE : ltv_ldp_solve(&s->hard, &iters, &obj);
    }
    if (st == QP_OPTIMAL) {
        hard_ok = 1;
    } else if (s->c.soft) {
        qp_reset(&s->hard.ws);
        st = soft_rows(s) ? QP_INFEASIBLE : ltv_ldp_solve(&s->soft, &iters, &obj);
        if (st == QP_OPTIMAL) slack = fmax(0.0, fmax(s->soft.z[np], s->soft.z[np + 1]));
    }
    info[1] = iters;
    if (st != QP_OPTIMAL) {          /* never fail mid-flight: the plan shifted on */
        s->shift++;
        for (q = 0; q < NU; q++) s->u[q] = s->u_last[q] = clip(s->Ub[q], s->c.u_min, s->c.u_max);
        info[0] = LTV_FALLBACK;
        info[7] = st;
        return LTV_FALLBACK;
    }
    {
        const double *z = hard_ok ? s->hard.z : s->soft.z;
        memcpy(s->planx, x0, sizeof x0);
        for (i = 0; i < N; i++) {
            const double *Ei = s->E + (size_t)i * NU * np, *Gi = s->G + (size_t)i * NX * s->ld;
            for (q = 0; q < NU; q++) {
                double v = s->ut[i * NU + q];
                for (k = 0; k < np; k++) v += Ei[q * np + k] * z[k];
                s->plan[i * NU + q] = v;
                v = fabs(v - s->Ub[i * NU + q]);
                if (v > change) change = v;
            }
            for (q = 0; q < NX; q++) {
                const double *g = Gi + (size_t)q * s->ld;
                double v0 = 0.0, v1 = 0.0;
                for (k = 0; k + 1 < np; k += 2) {
                    v0 += g[k] * z[k];
                    v1 += g[k + 1] * z[k + 1];
                }
                if (k < np) v0 += g[k] * z[k];
                s->planx[(size_t)(i + 1) * NX + q] = s->xhat[(size_t)i * NX + q] + (v0 + v1);
            }
        }
    }
    s->have_plan = 1;
    s->shift = 0;
    for (q = 0; q < NU; q++) s->u[q] = s->u_last[q] = s->plan[q];
    info[0] = LTV_SOLVED;
    info[2] = obj;
    info[3] = slack;
    info[4] = hard_ok;
    info[5] = change;
    return LTV_SOLVED;
}
