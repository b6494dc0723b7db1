/* The loop around the MPC's QP (loop.h): Kalman filter update and offset-free wrapper. */
#include <math.h>
#include <stddef.h>
#include "loop.h"

#define LOOP_PI 3.14159265358979323846
#define LOOP_MAX 64   /* largest state, measurement or input size these buffers hold */

void kf_update(const KalmanData *K, double *s, const double *y, const double *u, double *x) {
    /* s(k) = A_L R s(k-1) + B_L (v(k-1) - u_eq) + L R (y(k) - x_eq), then R' back: R turns the
       listed pairs by the measured psi (the frame in which the hover model holds) */
    double v[3 * LOOP_MAX];
    const int na = K->n_a, nu = K->n_u, ny = K->n_y, nv = na + nu + ny;
    double c = 1.0, sn = 0.0;
    int i, r;
    for (i = 0; i < na; i++) v[i] = s[i];
    for (i = 0; i < nu; i++) {
        const double q = u[i], h = K->omega_h;
        v[na + i] = (h > 0.0 ? (q * q + h * h) / (2.0 * h) : q) - K->u_eq[i];
    }
    for (i = 0; i < ny; i++) v[na + nu + i] = y[i] - K->y_eq[i];
    if (K->yaw_index >= 0) {
        c = cos(y[K->yaw_index]);
        sn = sin(y[K->yaw_index]);
        for (i = 0; i < K->n_pairs; i++) {
            const int a = K->pairs[2 * i], b = K->pairs[2 * i + 1];
            double pa = v[a], pb = v[b];
            v[a] = c * pa + sn * pb;
            v[b] = -sn * pa + c * pb;
            if (b < ny) {
                pa = v[na + nu + a];
                pb = v[na + nu + b];
                v[na + nu + a] = c * pa + sn * pb;
                v[na + nu + b] = -sn * pa + c * pb;
            }
        }
    }
    for (i = 0; i < na; i++) {
        const double *w = K->W + (size_t)i * (size_t)nv;
        double acc = 0.0;
        for (r = 0; r < nv; r++) acc += w[r] * v[r];
        s[i] = acc;
    }
    if (K->yaw_index >= 0) {
        for (i = 0; i < K->n_pairs; i++) {     /* back to the inertial frame */
            const int a = K->pairs[2 * i], b = K->pairs[2 * i + 1];
            const double pa = s[a], pb = s[b];
            s[a] = c * pa - sn * pb;
            s[b] = sn * pa + c * pb;
        }
    }
    for (i = 0; i < na; i++) x[i] = s[i] + K->x_eq[i];
}

static void input_target(const LoopData *L, const double *x, double *du_s) {
    int i, r;
    const double *d = x + (L->n - L->n_d);
    for (i = 0; i < L->n_u; i++) {
        const double *row = L->Md + (size_t)i * (size_t)L->n_d;
        double acc = 0.0;
        for (r = 0; r < L->n_d; r++) acc += row[r] * d[r];
        du_s[i] = acc;
    }
}

void loop_pre(const LoopData *L, const double *x, const double *r, double *xr, double *rr, double *du_s) {
    int i;
    for (i = 0; i < L->n; i++) xr[i] = x[i];
    for (i = 0; i < L->n_ref; i++) rr[i] = r[i];
    if (L->yaw) {   /* the frame turned by the state's psi; the psi reference the short way round */
        const double psi = x[10], c = cos(psi), sn = sin(psi);
        double d;
        for (i = 0; i < L->n_pairs; i++) {
            const int a = L->pairs[2 * i], b = L->pairs[2 * i + 1];
            xr[a] = c * x[a] + sn * x[b];
            xr[b] = -sn * x[a] + c * x[b];
        }
        rr[0] = c * r[0] + sn * r[1];
        rr[1] = -sn * r[0] + c * r[1];
        d = fmod(r[3] - psi + LOOP_PI, 2.0 * LOOP_PI);   /* Python's %: the divisor's sign */
        if (d < 0.0) d += 2.0 * LOOP_PI;
        rr[3] = psi + (d - LOOP_PI);
    }
    for (i = 0; i < L->n_u; i++) du_s[i] = 0.0;
    if (L->n_d > 0) {   /* the disturbances' steady-state input, pulled back inside the rotor range */
        double k = 1.0;
        input_target(L, xr, du_s);
        for (i = 0; i < L->n_u; i++) {
            const double v = du_s[i];
            if (v > L->t_hi[i]) { if (L->t_hi[i] / v < k) k = L->t_hi[i] / v; }
            else if (v < L->t_lo[i]) { if (L->t_lo[i] / v < k) k = L->t_lo[i] / v; }
        }
        if (k < 0.0) k = 0.0;
        if (k < 1.0) {
            for (i = L->scaled_from; i < L->n; i++) xr[i] *= k;
            input_target(L, xr, du_s);
        }
    }
}

void loop_post(const LoopData *L, const double *v_mpc, const double *du_s, int fallback, double *v, double *w) {
    int i;
    for (i = 0; i < L->n_u; i++) {
        double q = v_mpc[i];
        if (L->n_d > 0) {
            q += du_s[i];
            if (fallback) q = q < L->u_min ? L->u_min : (q > L->u_max ? L->u_max : q);
        }
        v[i] = q;
        if (L->omega_h > 0.0) {
            const double h = L->omega_h, p = 2.0 * h * q - h * h;
            w[i] = sqrt(p > 0.0 ? p : 0.0);
        } else {
            w[i] = q;
        }
    }
}
