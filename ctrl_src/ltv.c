/* The linearisation of prediction = "ltv" (controller/ltv.py) in C: the nonlinear model's sample map
 * and its discrete Jacobians at every point of the linearisation trajectory (the function
 * ltv_FJ that CasADi generates from controller/ltv_model.py into the cache, compiled with this
 * file by controller/ltv_native.py), and the time-varying prediction's sensitivities
 * G_{i+1} = A_i G_i + B_i E_i (O(N) for the parametrized MPC's few columns), with the free
 * response from the measured state and the multiple-shooting defects in column 0. Row-major arrays
 * owned by the caller; no allocation beyond the generated function's small work vectors. */
#include <string.h>

typedef long long ltv_int;   /* the generator's casadi_int (controller/ltv_native.py sets it) */
int ltv_FJ(const double **arg, double **res, ltv_int *iw, double *w, int mem);
int ltv_FJ_work(ltv_int *sz_arg, ltv_int *sz_res, ltv_int *sz_iw, ltv_int *sz_w);

#define NX 12
#define NU 4
#define NW_MAX 1024       /* the generated function's work vector (checked by ltv_work_ok) */

/* 1 when the generated function's work vectors fit the fixed ones here. */
int ltv_work_ok(void) {
    ltv_int a, r, i, w;
    ltv_FJ_work(&a, &r, &i, &w);
    return a <= 5 && r <= 3 && i <= 64 && w <= NW_MAX;
}

/* At each point (X_i, U_i) of the linearisation trajectory (N x 12, N x 4): Fx_i = F(X_i, U_i, d)
 * (N x 12), A_i, B_i its Jacobians (N x 12 x 12, N x 12 x 4). p: the model's parameters, tau:
 * the sample. Returns 0, or i + 1 for the first point where F is not finite. */
int ltv_linearise(int N, const double *X, const double *U, const double *d, const double *p, double tau,
                  double *Fx, double *A, double *B) {
    double w[NW_MAX];
    ltv_int iw[64];
    double Acm[NX * NX], Bcm[NX * NU];
    const double *arg[5];
    double *res[3];
    int i, r, c;
    arg[2] = d;
    arg[3] = p;
    arg[4] = &tau;
    res[1] = Acm;
    res[2] = Bcm;
    for (i = 0; i < N; i++) {
        arg[0] = X + (size_t)i * NX;
        arg[1] = U + (size_t)i * NU;
        res[0] = Fx + (size_t)i * NX;
        ltv_FJ(arg, res, iw, w, 0);
        for (r = 0; r < NX; r++) {            /* the generator writes column-major */
            for (c = 0; c < NX; c++) A[(size_t)i * NX * NX + r * NX + c] = Acm[c * NX + r];
            for (c = 0; c < NU; c++) B[(size_t)i * NX * NU + r * NU + c] = Bcm[c * NX + r];
        }
        for (r = 0; r < NX; r++)
            if (!(Fx[(size_t)i * NX + r] - Fx[(size_t)i * NX + r] == 0.0)) return i + 1;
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
