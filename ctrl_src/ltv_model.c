/* RK4 of eq. (1) and its forward-mode directional derivatives (ltv_model.h). At each stage the
 * model's few nonzero partial derivatives are formed once (positions drive nothing, the
 * translational accelerations depend only on attitude, thrust and their own velocity, the angular
 * ones only on the angles phi, theta, their rates and the rotors), then applied to every
 * direction: the tangents cost about 45 multiply-adds per direction and stage. */
#include <math.h>
#include <string.h>
#include "ltv_model.h"

/* The stage whose partials serve all four with LTVModel.frozen: the third, at x + h/2 k_2 (measured
 * on the eight and step30's closed loops against the exact A, B: 1.2e-4 and 2.4e-6 of them off in
 * the median, 4e-3 at worst; the first stage's, 5e-3 and 1.6e-4, 0.18 at worst) */
#define FROZEN_STAGE 2

/* The nonzero partial derivatives of f at one point (besides the identity rows x_dot = v). */
typedef struct {
    double kT[3];       /* d a / d T: the thrust direction over m */
    double Tu[4];       /* d T / d u_j = 2 b u_j */
    double ka[3][3];    /* d a / d (phi, theta, psi) */
    double kv[3];       /* d a_i / d v_i = -A_i / m */
    double ja[3][5];    /* d (phi_dd, theta_dd, psi_dd) / d (phi, theta, phi_dot, theta_dot, psi_dot) */
    double ju[3][4];    /* d (phi_dd, theta_dd, psi_dd) / d u */
} Partials;

/* f(s, u) + B_d d of eq. (1) (the plant's Newton-Euler form, fmu_src/model.c: body rates
 * nu = W eta_dot, I nu_dot = tau - nu x I nu - gyroscopic term, eta_dd = W^-1 (nu_dot - W_dot
 * eta_dot)), and its partials into J when J is not NULL; trig: sin and cos of phi, theta, psi. */
static void model_f(const LTVModel *mdl, const double *s, const double *u, const double *d, const double *trig,
                    double *f, Partials *J) {
    const double *p = mdl->p;
    const double l = p[LTV_L], b = p[LTV_B], dr = p[LTV_D], g = p[LTV_G], Jr = p[LTV_JR];
    const double Ixx = p[LTV_IXX], Iyy = p[LTV_IYY], Izz = p[LTV_IZZ];
    /* reciprocals: a product where the equations divide (the same to rounding, several times faster) */
    const double im = mdl->inv[0], iIxx = mdl->inv[1], iIyy = mdl->inv[2], iIzz = mdl->inv[3];
    const double w0 = u[0] * u[0], w1 = u[1] * u[1], w2 = u[2] * u[2], w3 = u[3] * u[3];
    const double T = b * (w0 + w1 + w2 + w3);
    const double tau0 = l * b * (w3 - w1), tau1 = l * b * (w2 - w0), tau2 = dr * (-w0 + w1 - w2 + w3);
    const double Om = u[0] - u[1] + u[2] - u[3];
    const double dphi = s[7], dth = s[9], dpsi = s[11];
    const double sph = trig[0], cph = trig[1], sth = trig[2], cth = trig[3], sps = trig[4], cps = trig[5];
    const double icth = 1.0 / cth;
    const double ex = cph * sth * cps + sph * sps, ey = cph * sth * sps - sph * cps, ez = cph * cth;
    const double nu0 = dphi - sth * dpsi;
    const double nu1 = cph * dth + sph * cth * dpsi;
    const double nu2 = -sph * dth + cph * cth * dpsi;
    const double wd0 = -cth * dth * dpsi;
    const double wd1 = -sph * dphi * dth + (cph * cth * dphi - sph * sth * dth) * dpsi;
    const double wd2 = -cph * dphi * dth + (-sph * cth * dphi - cph * sth * dth) * dpsi;
    const double r0 = tau0 - (Izz - Iyy) * nu1 * nu2 - Jr * Om * nu1;
    const double r1 = tau1 - (Ixx - Izz) * nu2 * nu0 + Jr * Om * nu0;
    const double r2 = tau2 - (Iyy - Ixx) * nu0 * nu1;
    const double n0 = r0 * iIxx - wd0, n1 = r1 * iIyy - wd1, n2 = r2 * iIzz - wd2;
    const double ddpsi = (sph * n1 + cph * n2) * icth;
    const double ddth = cph * n1 - sph * n2;
    const double ddphi = n0 + sth * ddpsi;
    int k;
    f[0] = s[1];
    f[1] = (T * ex - p[LTV_AX] * s[1]) * im + d[0];
    f[2] = s[3];
    f[3] = (T * ey - p[LTV_AY] * s[3]) * im + d[1];
    f[4] = s[5];
    f[5] = (T * ez - p[LTV_AZ] * s[5]) * im - g + d[2];
    f[6] = dphi;
    f[7] = ddphi + d[3];
    f[8] = dth;
    f[9] = ddth + d[4];
    f[10] = dpsi;
    f[11] = ddpsi + d[5];
    if (!J) return;
    {
        /* the partials over (phi, theta, phi_dot, theta_dot, psi_dot): of nu = W eta_dot (Dnu), of
         * W_dot eta_dot (Dw), then of the body accelerations n = I^-1 (tau - nu x I nu - gyro) - W_dot
         * eta_dot (Dn); the zeros of Dnu0 and Dw0 written out */
        const double Tm = T * im, sc = sph * cth, cc = cph * cth, ss = sph * sth, cs = cph * sth;
        const double Dnu1[5] = {-sph * dth + cc * dpsi, -ss * dpsi, 0.0, cph, sc};
        const double Dnu2[5] = {-cph * dth - sc * dpsi, -cs * dpsi, 0.0, -sph, cc};
        const double Dw1[5] = {-cph * dphi * dth - (sc * dphi + cs * dth) * dpsi, -(cs * dphi + sc * dth) * dpsi, Dnu1[0],
                               -sph * dphi - ss * dpsi, cc * dphi - ss * dth};
        const double Dw2[5] = {sph * dphi * dth + (ss * dth - cc * dphi) * dpsi, (ss * dphi - cc * dth) * dpsi, Dnu2[0],
                               -cph * dphi - cs * dpsi, -sc * dphi - cs * dth};
        const double jo = Jr * Om, a0 = Izz - Iyy, a1 = Ixx - Izz, a2 = Iyy - Ixx;
        /* Dn0 = c01 Dnu1 + c02 Dnu2 - Dw0, Dn1 = c10 Dnu0 + c12 Dnu2 - Dw1, Dn2 = c20 Dnu0 + c21 Dnu1 - Dw2 */
        const double c01 = -(a0 * nu2 + jo) * iIxx, c02 = -a0 * nu1 * iIxx;
        const double c10 = (jo - a1 * nu2) * iIyy, c12 = -a1 * nu0 * iIyy;
        const double c20 = -a2 * nu1 * iIzz, c21 = -a2 * nu0 * iIzz;
        const double sci = sph * icth, cci = cph * icth;
        double Dn0[5], Dn1[5], Dn2[5], Un0[4], Un1[4], Un2[4];
        const double lb2 = 2.0 * l * b, dr2 = 2.0 * dr, g0 = Jr * nu1 * iIxx, g1 = Jr * nu0 * iIyy;
        for (k = 0; k < 5; k++) {
            Dn0[k] = c01 * Dnu1[k] + c02 * Dnu2[k];
            Dn1[k] = c12 * Dnu2[k] - Dw1[k];
            Dn2[k] = c21 * Dnu1[k] - Dw2[k];
        }
        /* Dnu0 = (0, -cth dpsi, 1, 0, -sth), Dw0 = (0, sth dth dpsi, 0, -cth dpsi, -cth dth) */
        Dn0[1] -= sth * dth * dpsi;
        Dn0[3] += cth * dpsi;
        Dn0[4] += cth * dth;
        Dn1[1] += c10 * (-cth * dpsi);
        Dn1[2] += c10;
        Dn1[4] += c10 * (-sth);
        Dn2[1] += c20 * (-cth * dpsi);
        Dn2[2] += c20;
        Dn2[4] += c20 * (-sth);
        /* the rotors: tau's and Omega's partials (Omega_u = 1, -1, 1, -1) */
        Un0[0] = -g0;
        Un0[1] = -lb2 * u[1] * iIxx + g0;
        Un0[2] = -g0;
        Un0[3] = lb2 * u[3] * iIxx + g0;
        Un1[0] = -lb2 * u[0] * iIyy + g1;
        Un1[1] = -g1;
        Un1[2] = lb2 * u[2] * iIyy + g1;
        Un1[3] = -g1;
        Un2[0] = -dr2 * u[0] * iIzz;
        Un2[1] = dr2 * u[1] * iIzz;
        Un2[2] = -dr2 * u[2] * iIzz;
        Un2[3] = dr2 * u[3] * iIzz;
        J->kT[0] = ex * im;
        J->kT[1] = ey * im;
        J->kT[2] = ez * im;
        for (k = 0; k < 4; k++) J->Tu[k] = 2.0 * b * u[k];
        J->ka[0][0] = Tm * (cph * sps - ss * cps);
        J->ka[0][1] = Tm * (cc * cps);
        J->ka[0][2] = Tm * (sph * cps - cs * sps);
        J->ka[1][0] = Tm * (-ss * sps - cph * cps);
        J->ka[1][1] = Tm * (cc * sps);
        J->ka[1][2] = Tm * ex;
        J->ka[2][0] = -Tm * sc;
        J->ka[2][1] = -Tm * cs;
        J->ka[2][2] = 0.0;
        J->kv[0] = -p[LTV_AX] * im;
        J->kv[1] = -p[LTV_AY] * im;
        J->kv[2] = -p[LTV_AZ] * im;
        for (k = 0; k < 5; k++) {            /* eta_dd = W^-1 (nu_dot - W_dot eta_dot) and W's own partials */
            J->ja[2][k] = sci * Dn1[k] + cci * Dn2[k];
            J->ja[1][k] = cph * Dn1[k] - sph * Dn2[k];
        }
        J->ja[2][0] += (cph * n1 - sph * n2) * icth;
        J->ja[2][1] += ddpsi * sth * icth;
        J->ja[1][0] += -sph * n1 - cph * n2;
        for (k = 0; k < 5; k++) J->ja[0][k] = Dn0[k] + sth * J->ja[2][k];
        J->ja[0][1] += cth * ddpsi;
        for (k = 0; k < 4; k++) {
            J->ju[2][k] = sci * Un1[k] + cci * Un2[k];
            J->ju[1][k] = cph * Un1[k] - sph * Un2[k];
            J->ju[0][k] = Un0[k] + sth * J->ju[2][k];
        }
    }
}

/* sin and cos of a + e from those of a, for the small increments e of the RK4 stages (|e| < 0.3:
 * their series to e^13 and e^14 are exact to rounding there); libm beyond. */
static void turn(double sa, double ca, double a, double e, double *sn, double *cs) {
    if (fabs(e) < 0.3) {
        const double e2 = e * e;
        const double se = e * (1.0 + e2 * (-1.0 / 6 + e2 * (1.0 / 120 + e2 * (-1.0 / 5040 + e2 * (1.0 / 362880
                          + e2 * (-1.0 / 39916800 + e2 * (1.0 / 6227020800.0)))))));
        const double ce = 1.0 + e2 * (-0.5 + e2 * (1.0 / 24 + e2 * (-1.0 / 720 + e2 * (1.0 / 40320 + e2 * (-1.0 / 3628800
                          + e2 * (1.0 / 479001600.0 + e2 * (-1.0 / 87178291200.0)))))));
        *sn = sa * ce + ca * se;
        *cs = ca * ce - sa * se;
    } else {
        *sn = sin(a + e);
        *cs = cos(a + e);
    }
}

/* Two directions through the stages: the tangents dx (12 rows of stride ld, columns c, c + 1) with
 * the input's du (4 rows; NULL: none; only row `one` when one >= 0) to dxn = A dx + B du of one
 * RK4 step of length h whose stages' partials are J[0..3]. With GCC or Clang each quantity of the
 * pair is one SIMD register (their vector extension: 2 doubles, the baseline of x86-64 and
 * AArch64); elsewhere (or with LTV_SCALAR, for testing) two scalars. */
#if defined(__GNUC__) && !defined(LTV_SCALAR)
typedef double v2 __attribute__((vector_size(16)));
static v2 ld2(const double *p) {
    v2 r;
    memcpy(&r, p, sizeof r);
    return r;
}
static void st2(double *p, v2 v) { memcpy(p, &v, sizeof v); }

/* The partials with each value in both lanes: the pair's products read them as they are. */
typedef struct {
    v2 kT[3], Tu[4], ka[3][3], kv[3], ja[3][5], ju[3][4];
} Pairs;

static void broadcast(const Partials *J, Pairs *V) {
    const double *a = (const double *)J;
    v2 *b = (v2 *)V;
    size_t i;
    for (i = 0; i < sizeof(Partials) / sizeof(double); i++) {
        b[i][0] = a[i];
        b[i][1] = a[i];
    }
}
#define PAIR_PARTIALS Pairs
/* (Unrolling the four stages, with only k_1 and k_2 + k_3 kept, measured 10 % slower at -O2: the
 * compiler spills more.) */
static void tangent_pair(const Pairs *const *J, double h, const double *dx, const double *du, int one, int ld,
                         double *dxn) {
    static const double wts[4] = {1.0, 2.0, 2.0, 1.0}, cs[3] = {0.5, 0.5, 1.0};
    const v2 z = {0.0, 0.0};
    const v2 x1 = ld2(dx + ld), x3 = ld2(dx + 3 * ld), x5 = ld2(dx + 5 * ld), x6 = ld2(dx + 6 * ld);
    const v2 x7 = ld2(dx + 7 * ld), x8 = ld2(dx + 8 * ld), x9 = ld2(dx + 9 * ld), x10 = ld2(dx + 10 * ld);
    const v2 x11 = ld2(dx + 11 * ld);
    const v2 v0 = du && one < 0 ? ld2(du) : z, v1 = du && one < 0 ? ld2(du + ld) : z;
    const v2 v2_ = du && one < 0 ? ld2(du + 2 * ld) : z, v3 = du && one < 0 ? ld2(du + 3 * ld) : z;
    const v2 vo = du && one >= 0 ? ld2(du + one * ld) : z;
    v2 s1 = x1, s3 = x3, s5 = x5, s6 = x6, s7 = x7, s8 = x8, s9 = x9, s10 = x10, s11 = x11;
    v2 q0 = z, q1 = z, q2 = z, q3 = z, q4 = z, q5 = z, q6 = z, q7 = z, q8 = z, q9 = z, q10 = z, q11 = z;
    int q;
    for (q = 0; q < 4; q++) {
        const Pairs *P = J[q];
        const double w = wts[q];
        v2 dT, e0, e1, e2, k1, k3, k5, k7, k9, k11;
        if (one >= 0) {                          /* one input: its column of J_u */
            dT = P->Tu[one] * vo;
            e0 = P->ju[0][one] * vo;
            e1 = P->ju[1][one] * vo;
            e2 = P->ju[2][one] * vo;
        } else {
            dT = P->Tu[0] * v0 + P->Tu[1] * v1 + P->Tu[2] * v2_ + P->Tu[3] * v3;
            e0 = P->ju[0][0] * v0 + P->ju[0][1] * v1 + P->ju[0][2] * v2_ + P->ju[0][3] * v3;
            e1 = P->ju[1][0] * v0 + P->ju[1][1] * v1 + P->ju[1][2] * v2_ + P->ju[1][3] * v3;
            e2 = P->ju[2][0] * v0 + P->ju[2][1] * v1 + P->ju[2][2] * v2_ + P->ju[2][3] * v3;
        }
        k1 = P->kT[0] * dT + P->ka[0][0] * s6 + P->ka[0][1] * s8 + P->ka[0][2] * s10 + P->kv[0] * s1;
        k3 = P->kT[1] * dT + P->ka[1][0] * s6 + P->ka[1][1] * s8 + P->ka[1][2] * s10 + P->kv[1] * s3;
        k5 = P->kT[2] * dT + P->ka[2][0] * s6 + P->ka[2][1] * s8 + P->kv[2] * s5;
        k7 = e0 + P->ja[0][0] * s6 + P->ja[0][1] * s8 + P->ja[0][2] * s7 + P->ja[0][3] * s9 + P->ja[0][4] * s11;
        k9 = e1 + P->ja[1][0] * s6 + P->ja[1][1] * s8 + P->ja[1][2] * s7 + P->ja[1][3] * s9 + P->ja[1][4] * s11;
        k11 = e2 + P->ja[2][0] * s6 + P->ja[2][1] * s8 + P->ja[2][2] * s7 + P->ja[2][3] * s9 + P->ja[2][4] * s11;
        /* the stage's tangent: positions' rows are the velocities', the angles' the rates' */
        q0 += w * s1;
        q1 += w * k1;
        q2 += w * s3;
        q3 += w * k3;
        q4 += w * s5;
        q5 += w * k5;
        q6 += w * s7;
        q7 += w * k7;
        q8 += w * s9;
        q9 += w * k9;
        q10 += w * s11;
        q11 += w * k11;
        if (q == 3) break;
        {
            const double c = cs[q] * h;
            s6 = x6 + c * s7;                    /* this stage's rate tangents, before they are replaced */
            s8 = x8 + c * s9;
            s10 = x10 + c * s11;
            s1 = x1 + c * k1;
            s3 = x3 + c * k3;
            s5 = x5 + c * k5;
            s7 = x7 + c * k7;
            s9 = x9 + c * k9;
            s11 = x11 + c * k11;
        }
    }
    {
        const double w = h / 6.0;
        st2(dxn, ld2(dx) + w * q0);
        st2(dxn + ld, x1 + w * q1);
        st2(dxn + 2 * ld, ld2(dx + 2 * ld) + w * q2);
        st2(dxn + 3 * ld, x3 + w * q3);
        st2(dxn + 4 * ld, ld2(dx + 4 * ld) + w * q4);
        st2(dxn + 5 * ld, x5 + w * q5);
        st2(dxn + 6 * ld, x6 + w * q6);
        st2(dxn + 7 * ld, x7 + w * q7);
        st2(dxn + 8 * ld, x8 + w * q8);
        st2(dxn + 9 * ld, x9 + w * q9);
        st2(dxn + 10 * ld, x10 + w * q10);
        st2(dxn + 11 * ld, x11 + w * q11);
    }
}
#else
#define PAIR_PARTIALS Partials
static void broadcast(const Partials *J, Partials *V) { *V = *J; }
static void tangent_pair(const Partials *const *J, double h, const double *dx, const double *du, int one, int ld,
                         double *dxn) {
    static const double wts[4] = {1.0, 2.0, 2.0, 1.0}, cs[3] = {0.5, 0.5, 1.0};
    int j, q, r;
    for (j = 0; j < 2; j++) {
        double x[LTV_NX], s[LTV_NX], acc[LTV_NX] = {0.0}, v[LTV_NU] = {0.0};
        for (r = 0; r < LTV_NX; r++) s[r] = x[r] = dx[r * ld + j];
        if (du)
            for (r = 0; r < LTV_NU; r++) v[r] = one < 0 || r == one ? du[r * ld + j] : 0.0;
        for (q = 0; q < 4; q++) {
            const Partials *P = J[q];
            const double dT = P->Tu[0] * v[0] + P->Tu[1] * v[1] + P->Tu[2] * v[2] + P->Tu[3] * v[3];
            double k[LTV_NX];
            k[0] = s[1];
            k[2] = s[3];
            k[4] = s[5];
            k[6] = s[7];
            k[8] = s[9];
            k[10] = s[11];
            k[1] = P->kT[0] * dT + P->ka[0][0] * s[6] + P->ka[0][1] * s[8] + P->ka[0][2] * s[10] + P->kv[0] * s[1];
            k[3] = P->kT[1] * dT + P->ka[1][0] * s[6] + P->ka[1][1] * s[8] + P->ka[1][2] * s[10] + P->kv[1] * s[3];
            k[5] = P->kT[2] * dT + P->ka[2][0] * s[6] + P->ka[2][1] * s[8] + P->kv[2] * s[5];
            for (r = 0; r < 3; r++)
                k[7 + 2 * r] = P->ju[r][0] * v[0] + P->ju[r][1] * v[1] + P->ju[r][2] * v[2] + P->ju[r][3] * v[3]
                               + P->ja[r][0] * s[6] + P->ja[r][1] * s[8] + P->ja[r][2] * s[7] + P->ja[r][3] * s[9]
                               + P->ja[r][4] * s[11];
            for (r = 0; r < LTV_NX; r++) acc[r] += wts[q] * k[r];
            if (q < 3)
                for (r = 0; r < LTV_NX; r++) s[r] = x[r] + cs[q] * h * k[r];
        }
        for (r = 0; r < LTV_NX; r++) dxn[r * ld + j] = x[r] + h / 6.0 * acc[r];
    }
}
#endif

void ltv_model_init(LTVModel *mdl, const double *p, double tau, int substeps) {
    memcpy(mdl->p, p, sizeof mdl->p);
    mdl->tau = tau;
    mdl->substeps = substeps;
    mdl->inv[0] = 1.0 / p[LTV_M];
    mdl->inv[1] = 1.0 / p[LTV_IXX];
    mdl->inv[2] = 1.0 / p[LTV_IYY];
    mdl->inv[3] = 1.0 / p[LTV_IZZ];
    mdl->frozen = 0;
}

void ltv_rk4(const LTVModel *mdl, const double *x, const double *u, const double *d, int nd, int ld,
             const double *dx, const double *du, const int *pair_in, double *xn, double *dxn) {
    static const double wts[4] = {1.0, 2.0, 2.0, 1.0}, cs[3] = {0.5, 0.5, 1.0};
    const double h = mdl->tau / mdl->substeps;
    double xc[LTV_NX], xs[LTV_NX], k[LTV_NX], ksum[LTV_NX], t0[6], t[6];
    Partials J;
    PAIR_PARTIALS JP[4];
    const PAIR_PARTIALS *Jq[4];          /* each stage's partials (all the third's when frozen) */
    int sub, q, r, c;
    memcpy(xc, x, sizeof xc);
    for (sub = 0; sub < mdl->substeps; sub++) {
        const double *src = sub ? dxn : dx;   /* the tangents so far (in place from the second sub-step on) */
        memcpy(xs, xc, sizeof xs);
        memset(ksum, 0, sizeof ksum);
        for (r = 0; r < 3; r++) {
            t0[2 * r] = t[2 * r] = sin(xc[6 + 2 * r]);
            t0[2 * r + 1] = t[2 * r + 1] = cos(xc[6 + 2 * r]);
        }
        for (q = 0; q < 4; q++) {             /* the nominal stages and their partials */
            if (nd && (!mdl->frozen || q == FROZEN_STAGE)) {
                model_f(mdl, xs, u, d, t, k, &J);
                broadcast(&J, JP + q);
            } else {
                model_f(mdl, xs, u, d, t, k, NULL);
            }
            for (r = 0; r < LTV_NX; r++) ksum[r] += wts[q] * k[r];
            if (q == 3) break;
            for (r = 0; r < LTV_NX; r++) xs[r] = xc[r] + cs[q] * h * k[r];
            for (r = 0; r < 3; r++)           /* the next stage's angles: this one's, turned by c h rate */
                turn(t0[2 * r], t0[2 * r + 1], xc[6 + 2 * r], cs[q] * h * k[6 + 2 * r], t + 2 * r, t + 2 * r + 1);
        }
        for (r = 0; r < LTV_NX; r++) xc[r] += h / 6.0 * ksum[r];
        for (q = 0; q < 4; q++) Jq[q] = JP + (mdl->frozen ? FROZEN_STAGE : q);
        for (c = 0; c < nd; c += 2)           /* each pair of directions through the four stages */
            tangent_pair(Jq, h, src + c, du ? du + c : NULL, pair_in ? pair_in[c / 2] : -1, ld, dxn + c);
    }
    memcpy(xn, xc, sizeof xc);
}
