/* Quadrotor equations (paper section 2; ../shared/reference.md), variable access by
 * value reference and the RK4 integrator. Nothing here knows the FMI call sequence. */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "model.h"

#define DEG (3.14159265358979323846 / 180.0)
/* |theta| beyond this (cos theta below cos 85 deg) is refused: W(eta) becomes singular at 90 deg. */
#define THETA_LIMIT (85.0 * DEG)
/* A state this large has diverged: no quadrotor flies 1000 km away or at 10 km/s. */
#define STATE_LIMIT 1.0e6

static const char *const names[N_VARIABLES] = {
    "time",
    "x", "x_dot", "y", "y_dot", "z", "z_dot",
    "phi", "phi_dot", "theta", "theta_dot", "psi", "psi_dot",
    "x_ddot", "y_ddot", "z_ddot", "phi_ddot", "theta_ddot", "psi_ddot",
    "omega1", "omega2", "omega3", "omega4",
    "F_ext_x", "F_ext_y", "F_ext_z", "tau_ext_phi", "tau_ext_theta", "tau_ext_psi",
    "omega1_actual", "omega2_actual", "omega3_actual", "omega4_actual",
    "m", "l", "b", "d", "Ixx", "Iyy", "Izz", "Jr", "g",
    "A_x", "A_y", "A_z", "omega_max", "tau_rotor", "max_step",
    "omega_hover"
};

void model_set_defaults(ModelData *d) {
    int i;
    memset(d, 0, sizeof(*d));
    /* Madani & Benallegue (2006) vehicle, see reference.md "Physical parameters". */
    d->p.m = 0.486;
    d->p.l = 0.25;
    d->p.b = 2.9842e-5;
    d->p.d = 3.2320e-7;
    d->p.Ixx = 3.8278e-3;
    d->p.Iyy = 3.8278e-3;
    d->p.Izz = 7.6566e-3;
    d->p.Jr = 2.8385e-5;
    d->p.g = 9.81;
    d->p.A_x = 0.0;
    d->p.A_y = 0.0;
    d->p.A_z = 0.0;
    d->p.omega_max = 250.0;
    d->p.tau_rotor = 0.0;
    d->p.max_step = 1.0e-3;
    d->x[vr_z - vr_x] = 10.0; /* hover at z = 10 m */
    for (i = 0; i < NU; i++) {
        d->omega_cmd[i] = 199.85208322798385; /* omega_hover of the defaults */
        d->omega_act[i] = d->omega_cmd[i];
    }
}

VariableKind model_variable_kind(fmi2ValueReference vr) {
    if (vr == vr_time) return kind_independent;
    if (vr >= vr_x && vr <= vr_psi_dot) return kind_state;
    if (vr >= vr_x_ddot && vr <= vr_psi_ddot) return kind_calculated;
    if (vr >= vr_omega1 && vr <= vr_tau_ext_psi) return kind_input;
    if (vr >= vr_omega1_actual && vr <= vr_omega4_actual) return kind_calculated;
    if (vr >= vr_m && vr <= vr_max_step) return kind_parameter;
    if (vr == vr_omega_hover) return kind_calculated_parameter;
    return kind_unknown;
}

const char *model_variable_name(fmi2ValueReference vr) {
    return vr < N_VARIABLES ? names[vr] : "(unknown)";
}

static double *parameter_slot(Parameters *p, fmi2ValueReference vr) {
    switch (vr) {
    case vr_m: return &p->m;
    case vr_l: return &p->l;
    case vr_b: return &p->b;
    case vr_d: return &p->d;
    case vr_Ixx: return &p->Ixx;
    case vr_Iyy: return &p->Iyy;
    case vr_Izz: return &p->Izz;
    case vr_Jr: return &p->Jr;
    case vr_g: return &p->g;
    case vr_A_x: return &p->A_x;
    case vr_A_y: return &p->A_y;
    case vr_A_z: return &p->A_z;
    case vr_omega_max: return &p->omega_max;
    case vr_tau_rotor: return &p->tau_rotor;
    case vr_max_step: return &p->max_step;
    default: return NULL;
    }
}

static double clamp(double v, double lo, double hi) {
    return v < lo ? lo : (v > hi ? hi : v);
}

void model_effective_rotor(const ModelData *d, const double *omega_act, double *omega) {
    int i;
    for (i = 0; i < NU; i++) {
        omega[i] = d->p.tau_rotor > 0.0 ? omega_act[i] : d->omega_cmd[i];
        omega[i] = clamp(omega[i], 0.0, d->p.omega_max);
    }
}

int model_get_real(const ModelData *d, fmi2ValueReference vr, double *value) {
    double dx[NX], omega[NU];
    if (vr == vr_time) { *value = d->time; return 1; }
    if (vr >= vr_x && vr <= vr_psi_dot) { *value = d->x[vr - vr_x]; return 1; }
    if (vr >= vr_x_ddot && vr <= vr_psi_ddot) {
        model_effective_rotor(d, d->omega_act, omega);
        model_derivatives(d, d->x, omega, dx);
        *value = dx[2 * (vr - vr_x_ddot) + 1];
        return 1;
    }
    if (vr >= vr_omega1 && vr <= vr_omega4) { *value = d->omega_cmd[vr - vr_omega1]; return 1; }
    if (vr >= vr_F_ext_x && vr <= vr_F_ext_z) { *value = d->F_ext[vr - vr_F_ext_x]; return 1; }
    if (vr >= vr_tau_ext_phi && vr <= vr_tau_ext_psi) { *value = d->tau_ext[vr - vr_tau_ext_phi]; return 1; }
    if (vr >= vr_omega1_actual && vr <= vr_omega4_actual) {
        model_effective_rotor(d, d->omega_act, omega);
        *value = omega[vr - vr_omega1_actual];
        return 1;
    }
    if (vr == vr_omega_hover) {
        /* hover speed: b sum(omega^2) = m g */
        *value = sqrt(d->p.m * d->p.g / (4.0 * d->p.b));
        return 1;
    }
    {
        double *slot = parameter_slot((Parameters *)&d->p, vr);
        if (slot) { *value = *slot; return 1; }
    }
    return 0;
}

int model_set_real(ModelData *d, fmi2ValueReference vr, double value) {
    double *slot;
    if (vr >= vr_x && vr <= vr_psi_dot) { d->x[vr - vr_x] = value; return 1; }
    if (vr >= vr_omega1 && vr <= vr_omega4) { d->omega_cmd[vr - vr_omega1] = value; return 1; }
    if (vr >= vr_F_ext_x && vr <= vr_F_ext_z) { d->F_ext[vr - vr_F_ext_x] = value; return 1; }
    if (vr >= vr_tau_ext_phi && vr <= vr_tau_ext_psi) { d->tau_ext[vr - vr_tau_ext_phi] = value; return 1; }
    slot = parameter_slot(&d->p, vr);
    if (slot) { *slot = value; return 1; }
    return 0;
}

const char *model_check_parameters(const Parameters *p, char *buf, size_t len) {
    struct { const char *name; double value; int strictly; } pos[] = {
        {"m", p->m, 1}, {"l", p->l, 1}, {"b", p->b, 1}, {"d", p->d, 0},
        {"Ixx", p->Ixx, 1}, {"Iyy", p->Iyy, 1}, {"Izz", p->Izz, 1}, {"Jr", p->Jr, 0},
        {"A_x", p->A_x, 0}, {"A_y", p->A_y, 0}, {"A_z", p->A_z, 0},
        {"omega_max", p->omega_max, 1}, {"tau_rotor", p->tau_rotor, 0}, {"max_step", p->max_step, 1}
    };
    size_t i;
    for (i = 0; i < sizeof(pos) / sizeof(pos[0]); i++) {
        int bad = pos[i].strictly ? !(pos[i].value > 0.0) : !(pos[i].value >= 0.0);
        if (bad || !isfinite(pos[i].value)) {
            snprintf(buf, len, "parameter %s = %g is invalid: it must be finite and %s 0",
                     pos[i].name, pos[i].value, pos[i].strictly ? ">" : ">=");
            return buf;
        }
    }
    if (!isfinite(p->g)) {
        snprintf(buf, len, "parameter g = %g is invalid: it must be finite", p->g);
        return buf;
    }
    return NULL;
}

const char *model_check_state(const double *x, char *buf, size_t len) {
    int i;
    for (i = 0; i < NX; i++) {
        if (!isfinite(x[i]) || fabs(x[i]) > STATE_LIMIT) {
            snprintf(buf, len, "state %s = %g has diverged (allowed: finite, |value| <= %g)",
                     names[vr_x + i], x[i], STATE_LIMIT);
            return buf;
        }
    }
    if (fabs(cos(x[vr_theta - vr_x])) < cos(THETA_LIMIT)) {
        snprintf(buf, len, "theta = %g deg reaches the Euler-angle singularity at +-90 deg "
                 "(allowed: |theta| < 85 deg)", x[vr_theta - vr_x] / DEG);
        return buf;
    }
    return NULL;
}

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

/* Rigid body plus, when tau_rotor > 0, the first-order rotor lag. */
static void full_derivatives(const ModelData *d, const double *s, double *ds) {
    double omega[NU];
    int i;
    model_effective_rotor(d, s + NX, omega);
    model_derivatives(d, s, omega, ds);
    for (i = 0; i < NU; i++) {
        ds[NX + i] = d->p.tau_rotor > 0.0
            ? (clamp(d->omega_cmd[i], 0.0, d->p.omega_max) - s[NX + i]) / d->p.tau_rotor
            : 0.0;
    }
}

const char *model_integrate(ModelData *d, double h, char *buf, size_t len) {
    enum { NS = NX + NU };
    double s[NS], k1[NS], k2[NS], k3[NS], k4[NS], tmp[NS], dt;
    const char *msg = NULL;
    long n, k;
    int i;
    /* equal sub-steps no longer than max_step, so the communication point is hit exactly */
    n = (long)ceil(h / d->p.max_step * (1.0 - 1e-12));
    if (n < 1) n = 1;
    dt = h / (double)n;
    memcpy(s, d->x, sizeof(d->x));
    memcpy(s + NX, d->omega_act, sizeof(d->omega_act));
    for (k = 0; k < n; k++) {
        full_derivatives(d, s, k1);
        for (i = 0; i < NS; i++) tmp[i] = s[i] + 0.5 * dt * k1[i];
        full_derivatives(d, tmp, k2);
        for (i = 0; i < NS; i++) tmp[i] = s[i] + 0.5 * dt * k2[i];
        full_derivatives(d, tmp, k3);
        for (i = 0; i < NS; i++) tmp[i] = s[i] + dt * k3[i];
        full_derivatives(d, tmp, k4);
        for (i = 0; i < NS; i++) s[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        /* checked at every sub-step: near theta = 90 deg the next one would blow up */
        msg = model_check_state(s, buf, len);
        if (msg) break;
    }
    memcpy(d->x, s, sizeof(d->x));
    memcpy(d->omega_act, s + NX, sizeof(d->omega_act));
    return msg;
}
