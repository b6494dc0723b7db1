/* The MPC step (eqs. 9, 17, 25 of the paper, condensed as in controller/qp.py). */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "controller.h"
#include "loop.h"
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
    for (i = 0; i < CTRL_NU; i++) c->omega[i] = c->omega_before[i] = from_virtual(ctrl_u_eq[i]);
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

/* preview: ref is NULL and c->preview holds the reference over the horizon (N x nref, row-major) */
void ctrl_step(Controller *c, const double *x, const double *ref) {
    double z[CTRL_NZ];
    int i, j, r, st;
    for (i = 0; i < CTRL_NX; i++) c->g[i] = x[i] - ctrl_x_eq[i];
    for (i = 0; i < CTRL_NU; i++) c->g[CTRL_NX + i] = c->u_prev[i] - ctrl_u_eq[i];
    /* F(k) = F1 dxi + F2 y_ref + f_c (eq. 9; reduced F_r = P'F, eq. 25), + F_u (u(k-1) - u_eq) with
       an input-rate weight (zeros without); the reference is
       held over the horizon, so F2's N blocks are summed at export */
    for (i = 0; i < CTRL_NZ; i++) {
        double s = ctrl_f_c[i];
        const double *fx = ctrl_F_x + (size_t)i * (CTRL_NX + CTRL_NU), *fr = ctrl_F_r + (size_t)i * CTRL_NREF;
        for (r = 0; r < CTRL_NX; r++) s += fx[r] * c->g[r];
        for (r = CTRL_NX; r < CTRL_NX + CTRL_NU; r++) s += fx[r] * c->g[r];   /* an input-rate weight's u(k-1) */
        if (ref) {
            for (r = 0; r < CTRL_NREF; r++) s += fr[r] * ref[r];
        } else {
#if CTRL_PREVIEW   /* F2 y_ref with the reference over the horizon (eq. 9) */
            const double *fy = ctrl_F_y + (size_t)i * CTRL_N * CTRL_NREF;
            for (r = 0; r < CTRL_N * CTRL_NREF; r++) s += fy[r] * c->preview[r];
#endif
        }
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

#if CTRL_EST
static const KalmanData kalman = {
    CTRL_NX, CTRL_NY, CTRL_NU, CTRL_EST_NYAW,
#if CTRL_EST_NYAW
    ctrl_est_yaw_pairs, CTRL_EST_YAW_INDEX,
#else
    0, -1,
#endif
    ctrl_est_W, ctrl_x_eq, ctrl_est_y_eq, ctrl_u_eq, CTRL_EST_OMEGA_H
};
#endif

void ctrl_estimate(Controller *c, const double *y, const double *u_applied, double *x) {
#if CTRL_EST
    /* the steady-state filter (loop.c kf_update) on the rotor speeds applied over the last sample */
    int i;
    if (!c->have_estimate) {   /* the first sample: the measurement itself, no disturbance */
        for (i = 0; i < CTRL_NX; i++) c->xhat[i] = i < CTRL_NY ? y[i] - ctrl_est_y_eq[i] : 0.0;
        for (i = 0; i < CTRL_NX; i++) x[i] = ctrl_x_eq[i] + c->xhat[i];
        c->have_estimate = 1;
        return;
    }
    kf_update(&kalman, c->xhat, y, u_applied, x);
#else
    (void)c;
    (void)u_applied;
    memcpy(x, y, sizeof(double) * CTRL_NX);   /* the measured states are the MPC's state */
#endif
}

static void turn(double *v, double cs, double sn) {
    /* the (x, y) pairs of the yaw frame: a' = c a + s b, b' = -s a + c b (sn = -sin: back) */
#if CTRL_PRED_NYAW
    int i;
    for (i = 0; i < CTRL_PRED_NYAW; i++) {
        const int a = ctrl_pred_yaw_pairs[2 * i], b = ctrl_pred_yaw_pairs[2 * i + 1];
        const double pa = v[a], pb = v[b];
        v[a] = cs * pa + sn * pb;
        v[b] = -sn * pa + cs * pb;
    }
#else
    (void)v; (void)cs; (void)sn;
#endif
}

void ctrl_predict(const Controller *c, const double *x, double *x_next) {
    /* s(k+1) = A s(k) + B (v(k) - u_eq), eq. 2, in the frame of x's psi where the hover model
       holds; v(k) the last output on the model's input (nu = (w^2 + w_h^2) / (2 w_h) if virtual) */
    double s[CTRL_NX], v[CTRL_NU];
    const double cs = cos(x[10]), sn = sin(x[10]), h = CTRL_PRED_OMEGA_H;
    int i, r;
    for (i = 0; i < CTRL_NX; i++) s[i] = x[i] - ctrl_x_eq[i];
    turn(s, cs, sn);
    for (i = 0; i < CTRL_NU; i++) {
        const double w = c->omega[i];
        v[i] = (h > 0.0 ? (w * w + h * h) / (2.0 * h) : w) - ctrl_u_eq[i];
    }
    for (i = 0; i < CTRL_NX; i++) {
        const double *a = ctrl_A + (size_t)i * CTRL_NX, *b = ctrl_B + (size_t)i * CTRL_NU;
        double acc = 0.0;
        for (r = 0; r < CTRL_NX; r++) acc += a[r] * s[r];
        for (r = 0; r < CTRL_NU; r++) acc += b[r] * v[r];
        x_next[i] = acc;
    }
    turn(x_next, cs, -sn);
    for (i = 0; i < CTRL_NX; i++) x_next[i] += ctrl_x_eq[i];
}

#if CTRL_LOOP
static const LoopData loop = {
    CTRL_NX, CTRL_NU, CTRL_NREF, CTRL_LOOP_YAW, CTRL_LOOP_NYAW,
#if CTRL_LOOP_YAW
    ctrl_loop_yaw_pairs,
#else
    0,
#endif
#if CTRL_LOOP_OFFSET
    CTRL_NX - CTRL_NY, ctrl_loop_Md, ctrl_loop_t_lo, ctrl_loop_t_hi,
#else
    0, 0, 0, 0,
#endif
    CTRL_NY + 2,   /* d_z, d_phi, d_theta, d_psi scale with the target's pull-back */
    CTRL_LOOP_VIRTUAL ? CTRL_LOOP_OMEGA_H : 0.0, CTRL_U_MIN, CTRL_U_MAX
};
#endif

void ctrl_loop_step(Controller *c, const double *x, const double *ref) {
    ctrl_loop_step_at(c, x, ref, -1);
}

void ctrl_loop_step_at(Controller *c, const double *x, const double *ref, long k) {
    const int preview = CTRL_PREVIEW && k >= 0;
    memcpy(c->omega_before, c->omega, sizeof(c->omega));
#if CTRL_LOOP
    {   /* loop.c: yaw frame and input target before the MPC, target and virtual input after */
        double xr[CTRL_NX], rr[CTRL_NREF], du_s[CTRL_NU];
        long i;
        loop_pre(&loop, x, ref, xr, rr, du_s);
        for (i = 0; preview && i < CTRL_N; i++)   /* rows k+1 .. k+N, each into the yaw frame */
            loop_pre(&loop, x, ctrl_reference_at(k + 1 + i), xr, c->preview + i * CTRL_NREF, du_s);
        ctrl_step(c, xr, preview ? NULL : rr);
        loop_post(&loop, c->u, du_s, c->status != QP_OPTIMAL, c->u_prev, c->omega);
    }
#else
    {
        long i;
        for (i = 0; preview && i < CTRL_N; i++)
            memcpy(c->preview + i * CTRL_NREF, ctrl_reference_at(k + 1 + i), sizeof(double) * CTRL_NREF);
        ctrl_step(c, x, preview ? NULL : ref);
        memcpy(c->omega, c->u, sizeof(c->omega));
    }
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
