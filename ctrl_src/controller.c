/* The MPC step (eqs. 9, 17, 25 of the paper, condensed as in controller/qp.py). */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "controller.h"
#include "ctrl_data.h"

static const QPProblem problem = {
    CTRL_NZ, CTRL_NROWS, ctrl_M, ctrl_Rinv, ctrl_has_lo, ctrl_has_hi, CTRL_MAX_ITER, CTRL_TOL_PRIMAL, NULL
};

unsigned long ctrl_sizeof(void) { return (unsigned long)sizeof(Controller); }

/* the rotor speed of a virtual command nu (controller.offset_free.from_virtual); the identity
 * when the MPC works on the rotor speeds */
static double from_virtual(double nu) {
    double q = 2.0 * CTRL_LOOP_OMEGA_H * nu - CTRL_LOOP_OMEGA_H * CTRL_LOOP_OMEGA_H;
    if (!CTRL_LOOP_VIRTUAL) return nu;
    return sqrt(q > 0.0 ? q : 0.0);
}

void ctrl_reset(Controller *c) {
    int i;
    memcpy(c->u_prev, ctrl_u_eq, sizeof(c->u_prev));
    memcpy(c->u, ctrl_u_eq, sizeof(c->u));
    for (i = 0; i < CTRL_NU; i++) c->omega[i] = from_virtual(ctrl_u_eq[i]);
    memset(c->z, 0, sizeof(c->z));
    c->have_plan = 0;
    c->shift = 0;
    c->status = 0;
    c->iterations = 0;
    c->slack = 0.0;
    memset(c->xhat, 0, sizeof(c->xhat));
    c->have_estimate = 0;
    qp_init(&c->qp, CTRL_NZ, CTRL_NROWS, c->qp_store.bytes);
}

int ctrl_set_angle_limit(Controller *c, double deg, char *msg, int len) {
    double dlim;
    int j;
    if (!(deg > CTRL_ANGLE_BACKOFF_DEG && deg < 85.0)) {
        snprintf(msg, (size_t)len, "angle_limit_deg = %g is invalid: allowed (%g, 85) degrees "
                 "(above the export's angle_backoff_deg)", deg, CTRL_ANGLE_BACKOFF_DEG);
        return -1;
    }
    c->angle_limit_deg = deg;
    /* the limit enters the angle rows' bounds linearly (eqs. 14-15): c = c(lim0) + (lim - lim0) dc */
    dlim = (deg - CTRL_ANGLE_LIMIT_DEG) * (3.14159265358979323846 / 180.0);
    for (j = 0; j < CTRL_NROWS; j++) {
        c->lo0[j] = ctrl_c_lo[j] + dlim * ctrl_dc_lo[j];
        c->hi0[j] = ctrl_c_hi[j] + dlim * ctrl_dc_hi[j];
    }
    memcpy(c->lo, c->lo0, sizeof(c->lo));
    memcpy(c->hi, c->hi0, sizeof(c->hi));
    return 0;
}

static void apply_plan(Controller *c) {
    /* never fail mid-flight: the previous plan shifted by one step, clipped (as MPC.step) */
    int i, r, k;
    c->shift++;
    k = c->shift < CTRL_N - 1 ? c->shift : CTRL_N - 1;
    for (i = 0; i < CTRL_NU; i++) {
        double u = ctrl_u_eq[i];
        if (c->have_plan) {
            const double *row = ctrl_to_moves + (size_t)(k * CTRL_NU + i) * CTRL_NZ;
            for (r = 0; r < CTRL_NZ; r++) u += row[r] * c->z[r];
        }
        c->u[i] = u < CTRL_U_MIN ? CTRL_U_MIN : (u > CTRL_U_MAX ? CTRL_U_MAX : u);
    }
}

void ctrl_step(Controller *c, const double *x, const double *ref) {
    double z[CTRL_NZ];
    int i, j, r, st;
    for (i = 0; i < CTRL_NX; i++) c->g[i] = x[i] - ctrl_x_eq[i];
    for (i = 0; i < CTRL_NU; i++) c->g[CTRL_NX + i] = c->u_prev[i] - ctrl_u_eq[i];
    /* F(k) = F1 dxi + F2 y_ref + f_c (eq. 9; reduced F_r = P'F, eq. 25); the reference is
       held over the horizon, so F2's N blocks are summed at export */
    for (i = 0; i < CTRL_NZ; i++) {
        double s = ctrl_f_c[i];
        const double *fx = ctrl_F_x + (size_t)i * CTRL_NX, *fr = ctrl_F_r + (size_t)i * CTRL_NREF;
        for (r = 0; r < CTRL_NX; r++) s += fx[r] * c->g[r];
        for (r = 0; r < CTRL_NREF; r++) s += fr[r] * ref[r];
        c->f[i] = s;
    }
    /* B_ineq(k) = c + G1 xi(k) + G2 u(k-1) (eq. 17): only the leading rows depend on them, and
       the upper and lower angle rows share their G rows, so each distinct row is formed once */
    for (j = 0; j < CTRL_NGU; j++) {
        const double *gj = ctrl_G + (size_t)j * (CTRL_NX + CTRL_NU);
        double s0 = 0.0, s1 = 0.0;
        for (r = 0; r + 1 < CTRL_NX + CTRL_NU; r += 2) {
            s0 += gj[r] * c->g[r];
            s1 += gj[r + 1] * c->g[r + 1];
        }
        if ((CTRL_NX + CTRL_NU) % 2) s0 += gj[CTRL_NX + CTRL_NU - 1] * c->g[CTRL_NX + CTRL_NU - 1];
        c->gval[j] = s0 + s1;
    }
    for (j = 0; j < CTRL_NDYN; j++) {
        c->lo[j] = c->lo0[j] + c->gval[ctrl_G_row[j]];
        c->hi[j] = c->hi0[j] + c->gval[ctrl_G_row[j]];
    }
    st = qp_solve(&problem, &c->qp, c->f, c->lo, c->hi, z, &c->iterations);
    c->status = st;
    if (st == QP_OPTIMAL) {
        memcpy(c->z, z, sizeof(z));
        c->have_plan = 1;
        c->shift = 0;
        for (i = 0; i < CTRL_NU; i++) {            /* u(k) = u_eq + first move (eq. 25: v = P p) */
            const double *row = ctrl_to_moves + (size_t)i * CTRL_NZ;
            double u = ctrl_u_eq[i];
            for (r = 0; r < CTRL_NZ; r++) u += row[r] * z[r];
            c->u[i] = u;
        }
        c->slack = 0.0;
        for (i = CTRL_NZ - CTRL_NSLACK; i < CTRL_NZ; i++)
            if (z[i] > c->slack) c->slack = z[i];
    } else {
        apply_plan(c);
    }
    memcpy(c->u_prev, c->u, sizeof(c->u));
}

void ctrl_estimate(Controller *c, const double *y, double *x) {
#if CTRL_EST
    /* Steady-state filter in deviations s = x - x_eq, in the frame turned by the measured psi:
       s(k) = x-(k) + L (e - C x-(k)),  x-(k) = A R s(k-1) + B (v(k-1) - u_eq),  e = R (y(k) - y_eq),
       R turning the listed pairs by -psi; the estimate is kept in the inertial frame (R' after).
       v = u, or the virtual command (u^2 + w_h^2) / (2 w_h) when the model is in it. */
    double sr[CTRL_NX], xm[CTRL_NX], e[CTRL_NY], du[CTRL_NU];
    int i, r;
#if CTRL_EST_NYAW
    const double cp = cos(y[CTRL_EST_YAW_INDEX]), sp = sin(y[CTRL_EST_YAW_INDEX]);
#endif
    if (!c->have_estimate) {   /* the first sample: the measurement itself, no disturbance */
        for (i = 0; i < CTRL_NX; i++) c->xhat[i] = i < CTRL_NY ? y[i] - ctrl_est_y_eq[i] : 0.0;
        for (i = 0; i < CTRL_NX; i++) x[i] = ctrl_x_eq[i] + c->xhat[i];
        c->have_estimate = 1;
        return;
    }
    memcpy(sr, c->xhat, sizeof(sr));
    for (i = 0; i < CTRL_NY; i++) e[i] = y[i] - ctrl_est_y_eq[i];
#if CTRL_EST_NYAW
    for (i = 0; i < CTRL_EST_NYAW; i++) {
        int a = ctrl_est_yaw_pairs[2 * i], b = ctrl_est_yaw_pairs[2 * i + 1];
        sr[a] = cp * c->xhat[a] + sp * c->xhat[b];
        sr[b] = -sp * c->xhat[a] + cp * c->xhat[b];
        if (b < CTRL_NY) {
            double ea = e[a], eb = e[b];
            e[a] = cp * ea + sp * eb;
            e[b] = -sp * ea + cp * eb;
        }
    }
#endif
    for (r = 0; r < CTRL_NU; r++) {
        double u = c->omega[r];   /* the rotor speeds applied since the last sample */
        du[r] = (CTRL_EST_OMEGA_H > 0.0 ? (u * u + CTRL_EST_OMEGA_H * CTRL_EST_OMEGA_H) / (2.0 * CTRL_EST_OMEGA_H)
                 : u) - ctrl_u_eq[r];
    }
    for (i = 0; i < CTRL_NX; i++) {
        double s = 0.0;
        for (r = 0; r < CTRL_NX; r++) s += ctrl_est_A[i * CTRL_NX + r] * sr[r];
        for (r = 0; r < CTRL_NU; r++) s += ctrl_est_B[i * CTRL_NU + r] * du[r];
        xm[i] = s;
    }
    for (i = 0; i < CTRL_NY; i++)
        for (r = 0; r < CTRL_NX; r++) e[i] -= ctrl_est_C[i * CTRL_NX + r] * xm[r];
    for (i = 0; i < CTRL_NX; i++) {
        double s = xm[i];
        for (r = 0; r < CTRL_NY; r++) s += ctrl_est_L[i * CTRL_NY + r] * e[r];
        c->xhat[i] = s;
    }
#if CTRL_EST_NYAW
    for (i = 0; i < CTRL_EST_NYAW; i++) {           /* back to the inertial frame */
        int a = ctrl_est_yaw_pairs[2 * i], b = ctrl_est_yaw_pairs[2 * i + 1];
        double sa = c->xhat[a], sb = c->xhat[b];
        c->xhat[a] = cp * sa - sp * sb;
        c->xhat[b] = sp * sa + cp * sb;
    }
#endif
    for (i = 0; i < CTRL_NX; i++) x[i] = ctrl_x_eq[i] + c->xhat[i];
#else
    (void)c;
    memcpy(x, y, sizeof(double) * CTRL_NX);   /* the measured states are the MPC's state */
#endif
}

void ctrl_predict(const Controller *c, const double *x, double *x_next) {
    int i, r;
    for (i = 0; i < CTRL_NX; i++) {        /* xi(k+1) = x_eq + A (xi(k) - x_eq) + B (u(k) - u_eq), eq. 2 */
        const double *a = ctrl_A + (size_t)i * CTRL_NX, *b = ctrl_B + (size_t)i * CTRL_NU;
        double s = ctrl_x_eq[i];
        for (r = 0; r < CTRL_NX; r++) s += a[r] * (x[r] - ctrl_x_eq[r]);
        for (r = 0; r < CTRL_NU; r++) s += b[r] * (c->u[r] - ctrl_u_eq[r]);
        x_next[i] = s;
    }
}

void ctrl_loop_step(Controller *c, const double *x, const double *ref) {
#if CTRL_LOOP
    double xr[CTRL_NX], rr[CTRL_NREF], du_s[CTRL_NU];
    int i;
    memcpy(xr, x, sizeof(xr));
    memcpy(rr, ref, sizeof(rr));
#if CTRL_LOOP_YAW
    {   /* the state and the reference seen from the frame turned by the state's psi; the psi
           reference moved the short way round from psi */
        const double psi = x[10], cp = cos(psi), sp = sin(psi), pi = 3.14159265358979323846;
        double d;
        for (i = 0; i < CTRL_LOOP_NYAW; i++) {
            int a = ctrl_loop_yaw_pairs[2 * i], b = ctrl_loop_yaw_pairs[2 * i + 1];
            xr[a] = cp * x[a] + sp * x[b];
            xr[b] = -sp * x[a] + cp * x[b];
        }
        rr[0] = cp * ref[0] + sp * ref[1];
        rr[1] = -sp * ref[0] + cp * ref[1];
        d = fmod(ref[3] - psi + pi, 2.0 * pi);   /* Python's % : the result takes the divisor's sign */
        if (d < 0.0) d += 2.0 * pi;
        rr[3] = psi + (d - pi);
    }
#endif
#if CTRL_LOOP_OFFSET
    {   /* the input target u_s - u_eq = M_d d (the disturbances' steady state), pulled back inside
           the rotor range with a margin when the rotors cannot hold it */
        double k = 1.0;
        int r;
        for (i = 0; i < CTRL_NU; i++) {
            double s = 0.0;
            for (r = 0; r < CTRL_NX - CTRL_NY; r++) s += ctrl_loop_Md[i * (CTRL_NX - CTRL_NY) + r] * xr[CTRL_NY + r];
            du_s[i] = s;
            if (s > ctrl_loop_t_hi[i]) { if (ctrl_loop_t_hi[i] / s < k) k = ctrl_loop_t_hi[i] / s; }
            else if (s < ctrl_loop_t_lo[i]) { if (ctrl_loop_t_lo[i] / s < k) k = ctrl_loop_t_lo[i] / s; }
        }
        if (k < 0.0) k = 0.0;
        if (k < 1.0) {
            for (r = CTRL_NY + 2; r < CTRL_NX; r++) xr[r] *= k;   /* d_z, d_phi, d_theta, d_psi */
            for (i = 0; i < CTRL_NU; i++) {
                double s = 0.0;
                for (r = 0; r < CTRL_NX - CTRL_NY; r++) s += ctrl_loop_Md[i * (CTRL_NX - CTRL_NY) + r] * xr[CTRL_NY + r];
                du_s[i] = s;
            }
        }
    }
#else
    for (i = 0; i < CTRL_NU; i++) du_s[i] = 0.0;
#endif
    ctrl_step(c, xr, rr);
    for (i = 0; i < CTRL_NU; i++) {
        double v = c->u[i] + du_s[i];
        if (c->status != QP_OPTIMAL) v = v < CTRL_U_MIN ? CTRL_U_MIN : (v > CTRL_U_MAX ? CTRL_U_MAX : v);
        c->u_prev[i] = v;                  /* the MPC's previous input is what was applied */
        c->omega[i] = from_virtual(v);
    }
#else
    ctrl_step(c, x, ref);
    memcpy(c->omega, c->u, sizeof(c->omega));
#endif
}

const double *ctrl_reference_at(long k) {
    if (k < 0) k = 0;
    if (k >= CTRL_NREFTAB) k = CTRL_NREFTAB - 1;
    return ctrl_ref_table + (size_t)k * CTRL_NREF;
}

int ctrl_solve_qp(Controller *c, const double *f, const double *lo, const double *hi, double *z, int *iters) {
    int j;
    for (j = 0; j < CTRL_NROWS; j++) {
        int s = ctrl_row_src[j];
        c->lo[j] = lo[s] * ctrl_row_scale[j];
        c->hi[j] = hi[s] * ctrl_row_scale[j];
    }
    return qp_solve(&problem, &c->qp, f, c->lo, c->hi, z, iters);
}

int ctrl_active_set(const Controller *c, int *rows, int *sides) {
    int i;
    for (i = 0; i < c->qp.nact; i++) {
        rows[i] = ctrl_row_src[c->qp.act[i]];
        sides[i] = c->qp.sgn[i];
    }
    return c->qp.nact;
}
