/* The linearisation of prediction = "ltv" (controller/ltv.py) in C: the nonlinear model's sample map
 * and its discrete Jacobians at every point of the linearisation trajectory (ltv_model.c: RK4 of
 * eq. 1 with its tangents carried through the stages), and the time-varying prediction's
 * sensitivities G_{i+1} = A_i G_i + B_i E_i (O(N) for the parametrized MPC's few columns), with the
 * free response from the measured state and the multiple-shooting defects in column 0; the full
 * MPC's condensed cost. Row-major arrays owned by the caller, no allocation. The parametrized MPC's
 * whole step is ltv_step.c. */
#include <string.h>
#include "ltv_model.h"

#define NX LTV_NX
#define NU LTV_NU
#define LD 14             /* the directions of A and B: the 9 states positions do not drive, 4 inputs */

static const int SEED_STATES[9] = {1, 3, 5, 6, 7, 8, 9, 10, 11};

/* At each point (X_i, U_i) of the linearisation trajectory (N x 12, N x 4): Fx_i = F(X_i, U_i, d)
 * (N x 12) and, when A is not NULL, its Jacobians A_i, B_i (N x 12 x 12, N x 12 x 4). p: the
 * model's parameters (LTV_NP, ltv_model.h's order), tau: the sample, substeps: RK4 steps in it.
 * Returns 0, or i + 1 for the first point where F is not finite. */
int ltv_linearise(int N, const double *X, const double *U, const double *d, const double *p, double tau,
                  int substeps, double *Fx, double *A, double *B) {
    LTVModel mdl;
    double dx[NX * LD], du[NU * LD], dxn[NX * LD];
    int i, r, c;
    ltv_model_init(&mdl, p, tau, substeps);
    memset(dx, 0, sizeof dx);
    memset(du, 0, sizeof du);
    for (c = 0; c < 9; c++) dx[SEED_STATES[c] * LD + c] = 1.0;
    for (c = 0; c < NU; c++) du[c * LD + 9 + c] = 1.0;
    for (i = 0; i < N; i++) {
        double *Fi = Fx + (size_t)i * NX;
        ltv_rk4(&mdl, X + (size_t)i * NX, U + (size_t)i * NU, d, A ? 13 : 0, LD, dx, du, NULL, Fi, dxn);
        for (r = 0; r < NX; r++)
            if (!(Fi[r] - Fi[r] == 0.0)) return i + 1;
        if (!A) continue;
        for (r = 0; r < NX; r++) {
            double *Ar = A + (size_t)i * NX * NX + r * NX;
            for (c = 0; c < NX; c++) Ar[c] = 0.0;
            for (c = 0; c < 9; c++) Ar[SEED_STATES[c]] = dxn[r * LD + c];
            for (c = 0; c < NU; c++) B[(size_t)i * NX * NU + r * NU + c] = dxn[r * LD + 9 + c];
        }
        A[(size_t)i * NX * NX + 0 * NX + 0] = 1.0;            /* positions: x_next moves with them, exactly */
        A[(size_t)i * NX * NX + 2 * NX + 2] = 1.0;
        A[(size_t)i * NX * NX + 4 * NX + 4] = 1.0;
    }
    return 0;
}

/* G (N x 12 x nc): the response of x_1..x_N to the inputs' columns, G_0 = A_0 G_-1 + B_0 E_0,
 * G_{i} = A_i G_{i-1} + B_i E_i, with E (N x 4 x nc); column 0 is affine: G_-1 = g0 there (0 in
 * the others) and the defect c_i (N x 12) is added at each step (multiple shooting). The zeros of
 * A (about half: positions drive nothing) are skipped. */
void ltv_propagate(int N, int nc, const double *A, const double *B, const double *E, const double *g0,
                   const double *c_def, double *G) {
    int i, r, k, c;
    for (i = 0; i < N; i++) {
        const double *Ai = A + (size_t)i * NX * NX, *Bi = B + (size_t)i * NX * NU, *Ei = E + (size_t)i * NU * nc;
        const double *G0 = i ? G + (size_t)(i - 1) * NX * nc : NULL;
        double *G1 = G + (size_t)i * NX * nc;
        for (r = 0; r < NX; r++) {
            double *g = G1 + (size_t)r * nc;
            for (c = 0; c < nc; c++) g[c] = 0.0;
            g[0] = c_def[(size_t)i * NX + r];
            if (G0)
                for (k = 0; k < NX; k++) {
                    const double a = Ai[r * NX + k], *h = G0 + (size_t)k * nc;
                    if (a == 0.0) continue;
                    for (c = 0; c < nc; c++) g[c] += a * h[c];
                }
            else
                for (k = 0; k < NX; k++) g[0] += Ai[r * NX + k] * g0[k];
            for (k = 0; k < NU; k++) {
                const double b = Bi[r * NU + k], *e = Ei + (size_t)k * nc;
                if (b == 0.0) continue;
                for (c = 0; c < nc; c++) g[c] += b * e[c];
            }
        }
    }
}

/* The full MPC's prediction matrix: G (N x 12 x (1 + 4 N)), column 0 the affine response (to g0,
 * the defects c and du (N x 4), as ltv_propagate's), column 1 + 4 j + q the response to move q of
 * step j: block-lower-triangular (G_{i+1} = A_i G_i plus B_i in the columns of step i), formed on
 * the nonzero columns only. */
void ltv_propagate_full(int N, const double *A, const double *B, const double *du, const double *g0,
                        const double *c_def, double *G) {
    const int nc = 1 + NU * N;
    int i, r, k, c;
    for (i = 0; i < N; i++) {
        const double *Ai = A + (size_t)i * NX * NX, *Bi = B + (size_t)i * NX * NU;
        const double *G0 = i ? G + (size_t)(i - 1) * NX * nc : NULL;
        double *G1 = G + (size_t)i * NX * nc;
        const int used = 1 + NU * i;          /* nonzero columns of G0 */
        for (r = 0; r < NX; r++) {
            double *g = G1 + (size_t)r * nc;
            for (c = 0; c < nc; c++) g[c] = 0.0;
            g[0] = c_def[(size_t)i * NX + r];
            if (G0)
                for (k = 0; k < NX; k++) {
                    const double a = Ai[r * NX + k], *h = G0 + (size_t)k * nc;
                    if (a == 0.0) continue;
                    for (c = 0; c < used; c++) g[c] += a * h[c];
                }
            else
                for (k = 0; k < NX; k++) g[0] += Ai[r * NX + k] * g0[k];
            for (k = 0; k < NU; k++) {
                g[0] += Bi[r * NU + k] * du[i * NU + k];
                g[used + k] = Bi[r * NU + k];
            }
        }
    }
}

/* The full MPC's condensed cost by the backward recursion (O(N^2) instead of the dense product's
 * O(N^3)): with the stage weight W (12 x 12, C_r' Q_y C_r) on x_1..x_N, W + P on x_N, and the
 * gradient weights q (N x 12) of x_1..x_N (q_i = W x_hat_i - C_r' Q_y r_i, + P (x_hat_N - x_t)),
 *   V_N = W + P, V_i = W + A_i' V_{i+1} A_i;  lambda_N = q_N, lambda_i = q_i + A_i' lambda_{i+1};
 *   H_jk = B_j' V_{j+1} Psi_{j+1,k} (k <= j, Psi = G's move columns), f_j = B_j' lambda_{j+1}:
 * half of 1/2 z'Hz + f'z's matrices (the caller doubles them). H (4N x 4N) gets both triangles.
 * work: 2 x 12 x 12 + 12 doubles. */
void ltv_condense_full(int N, const double *A, const double *B, const double *G, const double *W,
                       const double *P, const double *q, double *H, double *f, double *work) {
    const int nc = 1 + NU * N, n = NU * N;
    double *V = work, *T = work + NX * NX, *lam = work + 2 * NX * NX;
    double BV[NU * NX], AV[NX * NX];
    int j, r, c, k, s;
    for (r = 0; r < NX * NX; r++) V[r] = W[r] + P[r];           /* V_N */
    for (r = 0; r < NX; r++) lam[r] = q[(size_t)(N - 1) * NX + r];
    for (j = N - 1; j >= 0; j--) {
        /* V holds V_{j+1}, lam lambda_{j+1} (x_{j+1} = row j of G) */
        const double *Aj = A + (size_t)j * NX * NX, *Bj = B + (size_t)j * NX * NU, *Gj = G + (size_t)j * NX * nc;
        for (r = 0; r < NU; r++)
            for (c = 0; c < NX; c++) {
                double acc = 0.0;
                for (k = 0; k < NX; k++) acc += Bj[k * NU + r] * V[k * NX + c];
                BV[r * NX + c] = acc;
            }
        for (r = 0; r < NU; r++) {
            double acc = 0.0;
            for (k = 0; k < NX; k++) acc += Bj[k * NU + r] * lam[k];
            f[j * NU + r] = acc;
            for (s = 0; s <= j; s++)                             /* H_js = B_j' V_{j+1} Psi_{j+1,s} */
                for (c = 0; c < NU; c++) {
                    double h = 0.0;
                    for (k = 0; k < NX; k++) h += BV[r * NX + k] * Gj[(size_t)k * nc + 1 + NU * s + c];
                    H[(size_t)(j * NU + r) * n + s * NU + c] = h;
                    H[(size_t)(s * NU + c) * n + j * NU + r] = h;
                }
        }
        if (j == 0) break;
        /* V_j = W + A_j' V_{j+1} A_j, lambda_j = q_j + A_j' lambda_{j+1} (A_j maps x_j to x_{j+1}) */
        for (r = 0; r < NX; r++)
            for (c = 0; c < NX; c++) {
                double acc = 0.0;
                for (k = 0; k < NX; k++) acc += V[r * NX + k] * Aj[k * NX + c];
                AV[r * NX + c] = acc;                            /* V A */
            }
        for (r = 0; r < NX; r++) {
            double acc = q[(size_t)(j - 1) * NX + r];
            for (k = 0; k < NX; k++) acc += Aj[k * NX + r] * lam[k];
            T[r] = acc;
        }
        for (r = 0; r < NX; r++) lam[r] = T[r];
        for (r = 0; r < NX; r++)
            for (c = 0; c < NX; c++) {
                double acc = W[r * NX + c];
                for (k = 0; k < NX; k++) acc += Aj[k * NX + r] * AV[k * NX + c];
                T[r * NX + c] = acc;
            }
        for (r = 0; r < NX * NX; r++) V[r] = T[r];
    }
}
