/* Quadrotor plant physics (paper section 2; ../shared/reference.md): defaults, parameter and
 * state checks, the equations f(xi, u, d) and their forward-mode derivative, and the RK4
 * integrator with the exact rotor lag. The instance, its calls and FMU states: instance.c. */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "model.h"

#define DEG (3.14159265358979323846 / 180.0)
/* |theta| beyond this (cos theta below cos 85 deg) is refused: W(eta) becomes singular at 90 deg. */
#define THETA_LIMIT (85.0 * DEG)
/* A state this large has diverged: no quadrotor flies 1000 km away or at 10 km/s. */
#define STATE_LIMIT 1.0e6

/* the table's groups have the sizes of the core's arrays (a compile error otherwise) */
typedef char check_states[VR_STATE_LAST - VR_STATE_FIRST + 1 == NX ? 1 : -1];
typedef char check_rotors[VR_ROTOR_LAST - VR_ROTOR_FIRST + 1 == NU ? 1 : -1];
typedef char check_accelerations[2 * (VR_ACCELERATION_LAST - VR_ACCELERATION_FIRST + 1) == NX ? 1 : -1];

/* ------------------------------------------------------------------ parameters and state */

double *model_parameter_slot(Parameters *p, unsigned int vr) {
    switch (vr) {
#define X(name) case vr_##name: return &p->name;
    FOR_EACH_PARAMETER(X)
#undef X
    default: return NULL;
    }
}

/* Start values of the variable table; the rotors start at the hover speed of the parameters. */
void model_set_defaults(ModelData *d) {
    int i;
    memset(d, 0, sizeof(*d));
    for (i = 0; i < N_PARAMETERS; i++) *model_parameter_slot(&d->p, parameter_info[i].vr) = parameter_info[i].start;
    for (i = 0; i < NX; i++) d->x[i] = state_start[i];
    for (i = 0; i < NU; i++) {
        d->omega_cmd[i] = model_omega_hover(&d->p);
        d->omega_act[i] = d->omega_cmd[i];
    }
}

/* hover speed: b sum(omega^2) = m g */
double model_omega_hover(const Parameters *p) {
    return sqrt(p->m * p->g / (4.0 * p->b));
}

const char *model_check_parameters(ModelInstance *c, const Parameters *p, char *buf, size_t len) {
    int i;
    for (i = 0; i < N_PARAMETERS; i++) {
        const ParameterInfo *info = &parameter_info[i];
        double v = *model_parameter_slot((Parameters *)p, info->vr);
        int bad = info->strict ? !(v > info->low) : !(v >= info->low);
        if (bad || !isfinite(v)) {
            snprintf(buf, len, "parameter %s = %s is invalid: it must be finite and %s %s",
                     variable_names[info->vr], model_num(c, v), info->strict ? ">" : ">=", model_num(c, info->low));
            return buf;
        }
    }
    if (!isfinite(model_omega_hover(p)) || !isfinite(p->omega_max * p->omega_max * p->b)) {
        snprintf(buf, len, "parameters m = %s, g = %s, b = %s give a non-finite hover speed sqrt(m g / (4 b)) "
                 "or thrust: they must be of physical size", model_num(c, p->m), model_num(c, p->g), model_num(c, p->b));
        return buf;
    }
    return NULL;
}

const char *model_check_state(ModelInstance *c, const double *x, char *buf, size_t len) {
    int i;
    for (i = 0; i < NX; i++) {
        if (!isfinite(x[i]) || fabs(x[i]) > STATE_LIMIT) {
            snprintf(buf, len, "state %s = %s has diverged (allowed: finite, |value| <= %s)",
                     variable_names[VR_STATE_FIRST + i], model_num(c, x[i]), model_num(c, STATE_LIMIT));
            return buf;
        }
    }
    if (fabs(cos(x[vr_theta - VR_STATE_FIRST])) < cos(THETA_LIMIT)) {
        snprintf(buf, len, "theta = %s deg reaches the Euler-angle singularity at +-90 deg "
                 "(allowed: |theta| < 85 deg)", model_num(c, x[vr_theta - VR_STATE_FIRST] / DEG));
        return buf;
    }
    return NULL;
}

void model_effective_rotor(const ModelData *d, const double *omega_act, double *omega) {
    int i;
    for (i = 0; i < NU; i++) {
        omega[i] = d->p.tau_rotor > 0.0 ? omega_act[i] : d->omega_cmd[i];
        omega[i] = model_clamp(omega[i], 0.0, d->p.omega_max);
    }
}

/* ------------------------------------------------------------------ equations */

/* xi_dot = f(xi, u): paper eq. (1), Euler-Lagrange model of reference.md. */
void model_derivatives(const ModelData *d, const double *x, const double *omega, double *dx) {
    const Parameters *p = &d->p;
    double w2[NU], T, tau[3], Om;
    double phi = x[6], dphi = x[7], theta = x[8], dtheta = x[9], psi = x[10], dpsi = x[11];
    double sph = sin(phi), cph = cos(phi), sth = sin(theta), cth = cos(theta);
    double sps = sin(psi), cps = cos(psi);
    double nu[3], Wd_eta[3], Inu[3], rhs[3], nud[3];
    int i;

    for (i = 0; i < NU; i++) w2[i] = omega[i] * omega[i];
    T = p->b * (w2[0] + w2[1] + w2[2] + w2[3]);
    /* "+" configuration torques; rotors 1/3 and 2/4 counter-rotate */
    tau[0] = p->l * p->b * (w2[3] - w2[1]) + d->tau_ext[0];
    tau[1] = p->l * p->b * (w2[2] - w2[0]) + d->tau_ext[1];
    tau[2] = p->d * (-w2[0] + w2[1] - w2[2] + w2[3]) + d->tau_ext[2];
    Om = omega[0] - omega[1] + omega[2] - omega[3];

    /* translation in the inertial frame */
    dx[0] = x[1];
    dx[1] = (T * (cph * sth * cps + sph * sps) - p->A_x * x[1] + d->F_ext[0]) / p->m;
    dx[2] = x[3];
    dx[3] = (T * (cph * sth * sps - sph * cps) - p->A_y * x[3] + d->F_ext[1]) / p->m;
    dx[4] = x[5];
    dx[5] = (T * cph * cth - p->A_z * x[5] + d->F_ext[2]) / p->m - p->g;

    /* Rotation: J(eta) eta_dd + C(eta, eta_d) eta_d = W^T tau_B, J = W^T I W.
     * With nu = W eta_d (body rates), C eta_d = W^T (I W_dot eta_d + nu x I nu), so the
     * exact solution is eta_dd = W^-1 (I^-1 (tau_B - nu x I nu) - W_dot eta_d).
     * The rotor gyroscopic torque -Jr Om (nu x e_z) is part of tau_B. */
    nu[0] = dphi - sth * dpsi;
    nu[1] = cph * dtheta + sph * cth * dpsi;
    nu[2] = -sph * dtheta + cph * cth * dpsi;
    Wd_eta[0] = -cth * dtheta * dpsi;
    Wd_eta[1] = -sph * dphi * dtheta + (cph * cth * dphi - sph * sth * dtheta) * dpsi;
    Wd_eta[2] = -cph * dphi * dtheta + (-sph * cth * dphi - cph * sth * dtheta) * dpsi;
    Inu[0] = p->Ixx * nu[0];
    Inu[1] = p->Iyy * nu[1];
    Inu[2] = p->Izz * nu[2];
    rhs[0] = tau[0] - (nu[1] * Inu[2] - nu[2] * Inu[1]) - p->Jr * Om * nu[1];
    rhs[1] = tau[1] - (nu[2] * Inu[0] - nu[0] * Inu[2]) + p->Jr * Om * nu[0];
    rhs[2] = tau[2] - (nu[0] * Inu[1] - nu[1] * Inu[0]);
    nud[0] = rhs[0] / p->Ixx - Wd_eta[0];
    nud[1] = rhs[1] / p->Iyy - Wd_eta[1];
    nud[2] = rhs[2] / p->Izz - Wd_eta[2];
    /* W^-1: psi_d = (sph q + cph r)/cth, theta_d = cph q - sph r, phi_d = p + sth psi_d */
    dx[6] = dphi;
    dx[11] = (sph * nud[1] + cph * nud[2]) / cth;
    dx[9] = cph * nud[1] - sph * nud[2];
    dx[7] = nud[0] + sth * dx[11];
    dx[8] = dtheta;
    dx[10] = dpsi;
}

/* RK4 over [0, h] in n equal sub-steps of the body, paper eq. (1). The first-order rotor lag
 * omega_dot = (sat(omega_cmd) - omega) / tau_rotor has, for the command held over the step,
 * the exact solution omega(s) = c + (omega_0 - c) exp(-s / tau_rotor): the body sees it at each
 * RK4 stage time, and the rotor state is updated exactly (never unstable, however stiff).
 * Returns NULL, or a message (in buf) when the state leaves the valid region, where it stops. */
static const char *rk4(ModelInstance *c, double *x, double *w0, const double *wc, int lag, double h, long n,
                       char *buf, size_t len) {
    ModelData *d = &c->data;
    double k1[NX], k2[NX], k3[NX], k4[NX], tmp[NX], wh[NU], w1[NU], dt = h / (double)n;
    double e_half = lag ? exp(-0.5 * dt / d->p.tau_rotor) : 0.0, e_full = lag ? exp(-dt / d->p.tau_rotor) : 0.0;
    const char *msg;
    long k;
    int i;
    for (k = 0; k < n; k++) {
        for (i = 0; i < NU; i++) {
            wh[i] = lag ? wc[i] + (w0[i] - wc[i]) * e_half : wc[i];
            w1[i] = lag ? wc[i] + (w0[i] - wc[i]) * e_full : wc[i];
        }
        model_derivatives(d, x, w0, k1);
        for (i = 0; i < NX; i++) tmp[i] = x[i] + 0.5 * dt * k1[i];
        model_derivatives(d, tmp, wh, k2);
        for (i = 0; i < NX; i++) tmp[i] = x[i] + 0.5 * dt * k2[i];
        model_derivatives(d, tmp, wh, k3);
        for (i = 0; i < NX; i++) tmp[i] = x[i] + dt * k3[i];
        model_derivatives(d, tmp, w1, k4);
        for (i = 0; i < NX; i++) x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        memcpy(w0, w1, sizeof(w1));
        /* checked at every sub-step: near theta = 90 deg the next one would blow up */
        if ((msg = model_check_state(c, x, buf, len)) != NULL) return msg;
    }
    return NULL;
}

/* Sub-step counts for [0, h]: n1 steps over the rotor transient [0, h1], where a lag shorter
 * than max_step is resolved with sub-steps of tau_rotor / 4 (after 40 tau_rotor it has decayed
 * below double precision), then n2 equal steps no longer than max_step. The communication
 * point is hit exactly. Returns the total as a double, checked before any conversion. */
static double split(const ModelData *d, double h, double *h1, double *n1, double *n2) {
    double dt1 = d->p.max_step;
    int i, transient = 0;
    *h1 = 0.0;
    if (d->p.tau_rotor > 0.0 && d->p.tau_rotor < 4.0 * d->p.max_step) {
        for (i = 0; i < NU; i++)
            if (d->omega_act[i] != model_clamp(d->omega_cmd[i], 0.0, d->p.omega_max)) transient = 1;
        if (transient) {
            *h1 = 40.0 * d->p.tau_rotor < h ? 40.0 * d->p.tau_rotor : h;
            dt1 = 0.25 * d->p.tau_rotor;
        }
    }
    *n1 = *h1 > 0.0 ? ceil(*h1 / dt1 * (1.0 - 1e-12)) : 0.0;
    *n2 = h - *h1 > 0.0 ? ceil((h - *h1) / d->p.max_step * (1.0 - 1e-12)) : 0.0;
    if (*n1 == 0.0 && *n2 < 1.0) *n2 = 1.0;
    if (*h1 > 0.0 && *n1 < 1.0) *n1 = 1.0;
    return *n1 + *n2;
}

/* Integrate the instance's state over [t, t + h] (the caller has bounded model_substeps). */
const char *model_integrate(ModelInstance *c, double h, char *buf, size_t len) {
    ModelData *d = &c->data;
    const char *msg = NULL;
    double x[NX], w0[NU], wc[NU], h1, n1, n2;
    int lag = d->p.tau_rotor > 0.0, i;
    split(d, h, &h1, &n1, &n2);
    memcpy(x, d->x, sizeof(x));
    for (i = 0; i < NU; i++) {
        wc[i] = model_clamp(d->omega_cmd[i], 0.0, d->p.omega_max);
        w0[i] = lag ? d->omega_act[i] : wc[i];
    }
    if (n1 > 0.0) msg = rk4(c, x, w0, wc, lag, h1, (long)n1, buf, len);
    if (!msg && n2 > 0.0) msg = rk4(c, x, w0, wc, lag, h - h1, (long)n2, buf, len);
    memcpy(d->x, x, sizeof(x));
    if (lag) memcpy(d->omega_act, w0, sizeof(w0));
    return msg;
}

double model_substeps(const ModelData *d, double h) {
    double h1, n1, n2;
    return split(d, h, &h1, &n1, &n2);
}

/* ------------------------------------------------------------------ directional derivatives */

#define D model_constant
static Dual dadd(Dual a, Dual b) { Dual r; r.v = a.v + b.v; r.d = a.d + b.d; return r; }
static Dual dsub(Dual a, Dual b) { Dual r; r.v = a.v - b.v; r.d = a.d - b.d; return r; }
static Dual dmul(Dual a, Dual b) { Dual r; r.v = a.v * b.v; r.d = a.d * b.v + a.v * b.d; return r; }
static Dual ddiv(Dual a, Dual b) { Dual r; r.v = a.v / b.v; r.d = (a.d * b.v - a.v * b.d) / (b.v * b.v); return r; }
static Dual dscale(double k, Dual a) { Dual r; r.v = k * a.v; r.d = k * a.d; return r; }
static Dual dneg(Dual a) { Dual r; r.v = -a.v; r.d = -a.d; return r; }
static Dual dsin(Dual a) { Dual r; r.v = sin(a.v); r.d = cos(a.v) * a.d; return r; }
static Dual dcos(Dual a) { Dual r; r.v = cos(a.v); r.d = -sin(a.v) * a.d; return r; }

/* model_derivatives (eq. 1), statement for statement, on dual numbers: the exact directional
 * derivative of f. Tested against central differences of f and the CasADi model's A and B. */
void model_derivatives_dual(const ModelData *d, const Dual *x, const Dual *omega, const Dual *F_ext,
                            const Dual *tau_ext, Dual *dx) {
    const Parameters *p = &d->p;
    Dual w2[NU], T, tau[3], Om;
    Dual phi = x[6], dphi = x[7], theta = x[8], dtheta = x[9], psi = x[10], dpsi = x[11];
    Dual sph = dsin(phi), cph = dcos(phi), sth = dsin(theta), cth = dcos(theta);
    Dual sps = dsin(psi), cps = dcos(psi);
    Dual nu[3], Wd_eta[3], Inu[3], rhs[3], nud[3];
    int i;

    for (i = 0; i < NU; i++) w2[i] = dmul(omega[i], omega[i]);
    T = dscale(p->b, dadd(dadd(dadd(w2[0], w2[1]), w2[2]), w2[3]));
    tau[0] = dadd(dscale(p->l * p->b, dsub(w2[3], w2[1])), tau_ext[0]);
    tau[1] = dadd(dscale(p->l * p->b, dsub(w2[2], w2[0])), tau_ext[1]);
    tau[2] = dadd(dscale(p->d, dadd(dsub(dadd(dneg(w2[0]), w2[1]), w2[2]), w2[3])), tau_ext[2]);
    Om = dsub(dadd(dsub(omega[0], omega[1]), omega[2]), omega[3]);

    dx[0] = x[1];
    dx[1] = ddiv(dadd(dsub(dmul(T, dadd(dmul(dmul(cph, sth), cps), dmul(sph, sps))), dscale(p->A_x, x[1])), F_ext[0]), D(p->m));
    dx[2] = x[3];
    dx[3] = ddiv(dadd(dsub(dmul(T, dsub(dmul(dmul(cph, sth), sps), dmul(sph, cps))), dscale(p->A_y, x[3])), F_ext[1]), D(p->m));
    dx[4] = x[5];
    dx[5] = dsub(ddiv(dadd(dsub(dmul(dmul(T, cph), cth), dscale(p->A_z, x[5])), F_ext[2]), D(p->m)), D(p->g));

    nu[0] = dsub(dphi, dmul(sth, dpsi));
    nu[1] = dadd(dmul(cph, dtheta), dmul(dmul(sph, cth), dpsi));
    nu[2] = dadd(dmul(dneg(sph), dtheta), dmul(dmul(cph, cth), dpsi));
    Wd_eta[0] = dmul(dmul(dneg(cth), dtheta), dpsi);
    Wd_eta[1] = dadd(dmul(dmul(dneg(sph), dphi), dtheta),
                     dmul(dsub(dmul(dmul(cph, cth), dphi), dmul(dmul(sph, sth), dtheta)), dpsi));
    Wd_eta[2] = dadd(dmul(dmul(dneg(cph), dphi), dtheta),
                     dmul(dsub(dmul(dmul(dneg(sph), cth), dphi), dmul(dmul(cph, sth), dtheta)), dpsi));
    Inu[0] = dscale(p->Ixx, nu[0]);
    Inu[1] = dscale(p->Iyy, nu[1]);
    Inu[2] = dscale(p->Izz, nu[2]);
    rhs[0] = dsub(dsub(tau[0], dsub(dmul(nu[1], Inu[2]), dmul(nu[2], Inu[1]))), dmul(dscale(p->Jr, Om), nu[1]));
    rhs[1] = dadd(dsub(tau[1], dsub(dmul(nu[2], Inu[0]), dmul(nu[0], Inu[2]))), dmul(dscale(p->Jr, Om), nu[0]));
    rhs[2] = dsub(tau[2], dsub(dmul(nu[0], Inu[1]), dmul(nu[1], Inu[0])));
    nud[0] = dsub(ddiv(rhs[0], D(p->Ixx)), Wd_eta[0]);
    nud[1] = dsub(ddiv(rhs[1], D(p->Iyy)), Wd_eta[1]);
    nud[2] = dsub(ddiv(rhs[2], D(p->Izz)), Wd_eta[2]);
    dx[6] = dphi;
    dx[11] = ddiv(dadd(dmul(sph, nud[1]), dmul(cph, nud[2])), cth);
    dx[9] = dsub(dmul(cph, nud[1]), dmul(sph, nud[2]));
    dx[7] = dadd(nud[0], dmul(sth, dx[11]));
    dx[8] = dtheta;
    dx[10] = dpsi;
}

