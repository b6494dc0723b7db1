/* The linearisation of prediction = "ltv" (controller/ltv.py) in C: the nonlinear model rolled out
 * along the linearisation inputs and its discrete Jacobians at every horizon step (the function
 * ltv_FJ that CasADi generates from controller/ltv_model.py into the cache, compiled with this
 * file by controller/ltv_native.py), and the time-varying prediction's sensitivities
 * G_{i+1} = A_i G_i + B_i E_i (O(N) for the parametrized MPC's few columns). Row-major arrays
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

/* X (N + 1 x 12): X_0 = x0, X_{i+1} = F(X_i, U_i, d); A (N x 12 x 12), B (N x 12 x 4) the Jacobians
 * of F at (X_i, U_i). p: the model's parameters, tau: the sample. Returns 0, or the step + 1 at
 * which the state stopped being finite (the rest left as it is). */
int ltv_linearise(int N, const double *x0, const double *U, const double *d, const double *p, double tau,
                  double *X, double *A, double *B) {
    double w[NW_MAX];
    ltv_int iw[64];
    double Acm[NX * NX], Bcm[NX * NU];
    const double *arg[5];
    double *res[3];
    int i, r, c;
    memcpy(X, x0, sizeof(double) * NX);
    arg[2] = d;
    arg[3] = p;
    arg[4] = &tau;
    res[1] = Acm;
    res[2] = Bcm;
    for (i = 0; i < N; i++) {
        arg[0] = X + (size_t)i * NX;
        arg[1] = U + (size_t)i * NU;
        res[0] = X + (size_t)(i + 1) * NX;
        ltv_FJ(arg, res, iw, w, 0);
        for (r = 0; r < NX; r++) {            /* the generator writes column-major */
            for (c = 0; c < NX; c++) A[(size_t)i * NX * NX + r * NX + c] = Acm[c * NX + r];
            for (c = 0; c < NU; c++) B[(size_t)i * NX * NU + r * NU + c] = Bcm[c * NX + r];
        }
        for (r = 0; r < NX; r++)
            if (!(X[(size_t)(i + 1) * NX + r] - X[(size_t)(i + 1) * NX + r] == 0.0)) return i + 1;
    }
    return 0;
}

/* G (N x 12 x nc): the response of x_1..x_N to the inputs' columns, G_1 = B_0 E_0,
 * G_{i+1} = A_i G_i + B_i E_i, with E (N x 4 x nc). The zeros of A (about half: positions drive
 * nothing) are skipped. */
void ltv_propagate(int N, int nc, const double *A, const double *B, const double *E, double *G) {
    int i, r, k, c;
    for (i = 0; i < N; i++) {
        const double *Ai = A + (size_t)i * NX * NX, *Bi = B + (size_t)i * NX * NU, *Ei = E + (size_t)i * NU * nc;
        const double *G0 = i ? G + (size_t)(i - 1) * NX * nc : NULL;
        double *G1 = G + (size_t)i * NX * nc;
        for (r = 0; r < NX; r++) {
            double *g = G1 + (size_t)r * nc;
            for (c = 0; c < nc; c++) g[c] = 0.0;
            if (G0)
                for (k = 0; k < NX; k++) {
                    const double a = Ai[r * NX + k], *h = G0 + (size_t)k * nc;
                    if (a == 0.0) continue;
                    for (c = 0; c < nc; c++) g[c] += a * h[c];
                }
            for (k = 0; k < NU; k++) {
                const double b = Bi[r * NU + k], *e = Ei + (size_t)k * nc;
                if (b == 0.0) continue;
                for (c = 0; c < nc; c++) g[c] += b * e[c];
            }
        }
    }
}

/* The full MPC's prediction matrix: G (N x 12 x (1 + 4 N)), column 0 the response to du (N x 4),
 * column 1 + 4 j + q the response to move q of step j: block-lower-triangular (G_{i+1} = A_i G_i
 * plus B_i in the columns of step i), formed on the nonzero columns only. */
void ltv_propagate_full(int N, const double *A, const double *B, const double *du, double *G) {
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
            if (G0)
                for (k = 0; k < NX; k++) {
                    const double a = Ai[r * NX + k], *h = G0 + (size_t)k * nc;
                    if (a == 0.0) continue;
                    for (c = 0; c < used; c++) g[c] += a * h[c];
                }
            for (k = 0; k < NU; k++) {
                g[0] += Bi[r * NU + k] * du[i * NU + k];
                g[used + k] = Bi[r * NU + k];
            }
        }
    }
}
