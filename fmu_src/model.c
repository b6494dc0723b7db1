/* Quadrotor plant core (paper section 2; ../shared/reference.md): the equations, the RK4
 * integrator with an exact rotor lag, parameter and state checks, variable access by value
 * reference, logging and FMU state handling. No FMI version is known here: every function
 * returns a Status and logs through the callback the FMI layer installed. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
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

/* ------------------------------------------------------------------ life cycle, logging */

struct SavedState {
    unsigned magic;
    int type;
    SavedState *next, *prev; /* the instance's list of live states */
    ModelData data;
};
#define STATE_MAGIC 0x51554144u      /* "QUAD": a live FMU state */
#define SERIAL_MAGIC 0x51534552u     /* serialized bytes */
#define SERIAL_VERSION 2u
/* serialized layout: magic, version, interface type, size of ModelData, then ModelData */
typedef struct { unsigned magic, version, type, size; } SerialHeader;

ModelInstance *model_new(const char *instanceName, InterfaceType type, void *env, LogCallback log,
                         AllocateCallback allocate, FreeCallback free_, int loggingOn) {
    ModelInstance *c;
    size_t len;
    if (!allocate || !free_) return NULL;
    if (!instanceName) instanceName = MODEL_IDENTIFIER;
    c = (ModelInstance *)allocate(1, sizeof(ModelInstance));
    if (!c) return NULL;
    len = strlen(instanceName) + 1;
    c->instanceName = (char *)allocate(len, 1);
    if (!c->instanceName) { free_(c); return NULL; }
    memcpy(c->instanceName, instanceName, len);
    c->type = type;
    c->env = env;
    c->log = log;
    c->allocate = allocate;
    c->free = free_;
    c->logWarnings = 1;
    c->logErrors = 1;
    c->logCalls = loggingOn ? 1 : 0;
    c->states = NULL;
    model_set_defaults(&c->data);
    c->data.state = StateInstantiated;
    return c;
}

void model_delete(ModelInstance *c) {
    FreeCallback free_;
    if (!c) return;
    free_ = c->free;
    /* the importer may never free its states: they go with the instance */
    while (c->states) {
        SavedState *s = c->states;
        c->states = s->next;
        s->magic = 0;
        free_(s);
    }
    free_(c->instanceName);
    free_(c);
}

void model_reset(ModelInstance *c) {
    model_set_defaults(&c->data);
    c->data.state = StateInstantiated;
}

const char *model_state_name(int s) {
    switch (s) {
    case StateInstantiated: return "Instantiated";
    case StateInitializationMode: return "InitializationMode";
    case StateStepMode: return "StepMode";
    case StateEventMode: return "EventMode";
    case StateContinuousTimeMode: return "ContinuousTimeMode";
    case StateTerminated: return "Terminated";
    default: return "Error";
    }
}

const char *model_num(ModelInstance *c, double v) {
    char *b = c->num[c->inum];
    int digits;
    c->inum = (c->inum + 1) % 8;
    for (digits = 15; digits <= 17; digits++) {
        snprintf(b, sizeof(c->num[0]), "%.*g", digits, v);
        if (strtod(b, NULL) == v) break;
    }
    return b;
}

static void vlog(ModelInstance *c, Status status, const char *category, const char *fmt, va_list ap) {
    char buf[512];
    int on = status >= StatusError ? c->logErrors : (status == StatusWarning ? c->logWarnings : c->logCalls);
    if (!on || !c->log) return;
    vsnprintf(buf, sizeof(buf), fmt, ap);
    c->log(c->env, c->instanceName, status, category, buf);
}

void model_log(ModelInstance *c, Status status, const char *category, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(c, status, category, fmt, ap);
    va_end(ap);
}

Status model_error(ModelInstance *c, const char *fmt, ...) {
    va_list ap;
    c->data.state = StateError;
    va_start(ap, fmt);
    vlog(c, StatusError, "logStatusError", fmt, ap);
    va_end(ap);
    return StatusError;
}

Status model_set_debug_logging(ModelInstance *c, const char *f, int on, size_t n, const char *const categories[]) {
    size_t i;
    if (n == 0) {
        c->logWarnings = c->logErrors = c->logCalls = on ? 1 : 0;
        return StatusOK;
    }
    if (!categories) return model_error(c, "%s: argument categories is NULL", f);
    for (i = 0; i < n; i++) {
        if (categories[i] && !strcmp(categories[i], "logStatusWarning")) c->logWarnings = on;
        else if (categories[i] && !strcmp(categories[i], "logStatusError")) c->logErrors = on;
        else if (categories[i] && !strcmp(categories[i], "logCalls")) c->logCalls = on;
        else {
            /* not a state change: the instance stays usable */
            model_log(c, StatusError, "logStatusError", "%s: unknown category '%s' (known: logStatusWarning, "
                      "logStatusError, logCalls)", f, categories[i] ? categories[i] : "(null)");
            return StatusError;
        }
    }
    return StatusOK;
}

/* ------------------------------------------------------------------ parameters and state */

static double *parameter_slot(Parameters *p, unsigned int vr);

/* Start values of the variable table; the rotors start at the hover speed of the parameters. */
void model_set_defaults(ModelData *d) {
    int i;
    memset(d, 0, sizeof(*d));
    for (i = 0; i < N_PARAMETERS; i++) *parameter_slot(&d->p, parameter_info[i].vr) = parameter_info[i].start;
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

static double *parameter_slot(Parameters *p, unsigned int vr) {
    switch (vr) {
#define X(name) case vr_##name: return &p->name;
    FOR_EACH_PARAMETER(X)
#undef X
    default: return NULL;
    }
}

static double clamp(double v, double lo, double hi) {
    return v < lo ? lo : (v > hi ? hi : v);
}

/* NULL when the parameters are physical, else a message (in buf) naming the offending one. */
static const char *check_parameters(ModelInstance *c, const Parameters *p, char *buf, size_t len) {
    int i;
    for (i = 0; i < N_PARAMETERS; i++) {
        const ParameterInfo *info = &parameter_info[i];
        double v = *parameter_slot((Parameters *)p, info->vr);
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

/* NULL when the state is finite and away from the Euler-angle singularity. */
static const char *check_state(ModelInstance *c, const double *x, char *buf, size_t len) {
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
        omega[i] = clamp(omega[i], 0.0, d->p.omega_max);
    }
}

/* ------------------------------------------------------------------ variable access */

Status model_get_reals(ModelInstance *c, const char *f, const unsigned int vr[], size_t n, double value[]) {
    ModelData *d = &c->data;
    size_t i;
    if (n == 0) return StatusOK;
    if (!vr) return model_error(c, "%s: argument vr is NULL", f);
    if (!value) return model_error(c, "%s: argument value is NULL", f);
    for (i = 0; i < n; i++) {
        unsigned int r = vr[i];
        double dx[NX], omega[NU];
        double *slot = parameter_slot(&d->p, r);
        if (r == vr_time) value[i] = d->time;
        else if (r >= VR_STATE_FIRST && r <= VR_STATE_LAST) value[i] = d->x[r - VR_STATE_FIRST];
        else if (r >= VR_ACCELERATION_FIRST && r <= VR_ACCELERATION_LAST) {
            model_effective_rotor(d, d->omega_act, omega);
            model_derivatives(d, d->x, omega, dx);
            value[i] = dx[2 * (r - VR_ACCELERATION_FIRST) + 1];
        } else if (r >= VR_ROTOR_FIRST && r <= VR_ROTOR_LAST) value[i] = d->omega_cmd[r - VR_ROTOR_FIRST];
        else if (r >= VR_FORCE_FIRST && r <= VR_FORCE_LAST) value[i] = d->F_ext[r - VR_FORCE_FIRST];
        else if (r >= VR_TORQUE_FIRST && r <= VR_TORQUE_LAST) value[i] = d->tau_ext[r - VR_TORQUE_FIRST];
        else if (r >= VR_ROTOR_ACTUAL_FIRST && r <= VR_ROTOR_ACTUAL_LAST) {
            model_effective_rotor(d, d->omega_act, omega);
            value[i] = omega[r - VR_ROTOR_ACTUAL_FIRST];
        } else if (r == vr_omega_hover) {
            value[i] = model_omega_hover(&d->p);
            if (!isfinite(value[i]))
                return model_error(c, "%s: omega_hover = sqrt(m g / (4 b)) is not finite for m = %s, g = %s, "
                                   "b = %s (allowed: m, g, b finite and > 0)", f, model_num(c, d->p.m),
                                   model_num(c, d->p.g), model_num(c, d->p.b));
        } else if (slot) value[i] = *slot;
        else return model_error(c, "%s: unknown value reference %u (valid: 0..%d)", f, r, N_VARIABLES - 1);
    }
    return StatusOK;
}

/* Log a rotor command that starts (or changes) saturating: the plant clips it to [0, omega_max]. */
static Status log_saturation(ModelInstance *c) {
    ModelData *d = &c->data;
    Status status = StatusOK;
    int i;
    for (i = 0; i < NU; i++) {
        double w = d->omega_cmd[i];
        int sat = w < 0.0 ? -1 : (w > d->p.omega_max ? 1 : 0);
        if (sat && sat != d->saturated[i]) {
            model_log(c, StatusWarning, "logStatusWarning", "t = %s: omega%d = %s rad/s is outside [0, omega_max = %s]; "
                      "the rotor saturates", model_num(c, d->time), i + 1, model_num(c, w), model_num(c, d->p.omega_max));
            status = StatusWarning;
        }
        d->saturated[i] = sat;
    }
    return status;
}

Status model_set_reals(ModelInstance *c, const char *f, const unsigned int vr[], size_t n, const double value[]) {
    ModelData *d = &c->data;
    size_t i;
    int before_init_end, rotors = 0;
    if (n == 0) return StatusOK;
    if (!vr) return model_error(c, "%s: argument vr is NULL", f);
    if (!value) return model_error(c, "%s: argument value is NULL", f);
    before_init_end = d->state & (StateInstantiated | StateInitializationMode);
    /* check everything first, so that a refused call changes nothing */
    for (i = 0; i < n; i++) {
        VariableKind k = vr[i] < N_VARIABLES ? (VariableKind)variable_kinds[vr[i]] : kind_unknown;
        if (k == kind_unknown)
            return model_error(c, "%s: unknown value reference %u (valid: 0..%d)", f, vr[i], N_VARIABLES - 1);
        if (k == kind_independent || k == kind_calculated || k == kind_calculated_parameter)
            return model_error(c, "%s: %s (vr %u) is computed by the FMU and cannot be set", f,
                               variable_names[vr[i]], vr[i]);
        if ((k == kind_parameter || k == kind_state) && !before_init_end)
            return model_error(c, "%s: %s (vr %u) is %s and can only be set before the end of initialisation "
                               "(state now %s)", f, variable_names[vr[i]], vr[i],
                               k == kind_parameter ? "a fixed parameter" : "an initial state",
                               model_state_name(d->state));
        if (!isfinite(value[i]))
            return model_error(c, "%s: %s = %s is not finite", f, variable_names[vr[i]], model_num(c, value[i]));
    }
    for (i = 0; i < n; i++) {
        unsigned int r = vr[i];
        double *slot = parameter_slot(&d->p, r);
        if (r >= VR_STATE_FIRST && r <= VR_STATE_LAST) d->x[r - VR_STATE_FIRST] = value[i];
        else if (r >= VR_ROTOR_FIRST && r <= VR_ROTOR_LAST) { d->omega_cmd[r - VR_ROTOR_FIRST] = value[i]; rotors = 1; }
        else if (r >= VR_FORCE_FIRST && r <= VR_FORCE_LAST) d->F_ext[r - VR_FORCE_FIRST] = value[i];
        else if (r >= VR_TORQUE_FIRST && r <= VR_TORQUE_LAST) d->tau_ext[r - VR_TORQUE_FIRST] = value[i];
        else if (slot) *slot = value[i];
    }
    /* saturation is reported when the command arrives, in co-simulation and model exchange;
     * the call then returns Warning (the values are taken) */
    return rotors ? log_saturation(c) : StatusOK;
}

/* ------------------------------------------------------------------ initialisation */

Status model_setup(ModelInstance *c, const char *f, double startTime, int stopTimeDefined, double stopTime) {
    if (!isfinite(startTime))
        return model_error(c, "%s: startTime = %s must be finite", f, model_num(c, startTime));
    if (stopTimeDefined && !(stopTime >= startTime))
        return model_error(c, "%s: stopTime = %s must be >= startTime = %s", f, model_num(c, stopTime),
                           model_num(c, startTime));
    c->data.time = startTime;
    return StatusOK;
}

Status model_exit_initialization(ModelInstance *c, const char *f) {
    ModelData *d = &c->data;
    char buf[320];
    const char *msg;
    int i;
    msg = check_parameters(c, &d->p, buf, sizeof(buf));
    if (msg) return model_error(c, "%s: %s", f, msg);
    msg = check_state(c, d->x, buf, sizeof(buf));
    if (msg) return model_error(c, "%s: initial %s", f, msg);
    if (c->type == ModelExchange && d->p.tau_rotor > 0.0)
        return model_error(c, "%s: tau_rotor = %s > 0 is supported in co-simulation only (model exchange "
                           "exposes the 12 rigid-body states; use tau_rotor = 0)", f, model_num(c, d->p.tau_rotor));
    /* rotors start at the (saturated) commanded speed */
    for (i = 0; i < NU; i++) d->omega_act[i] = clamp(d->omega_cmd[i], 0.0, d->p.omega_max);
    d->state = c->type == CoSimulation ? StateStepMode : StateEventMode;
    return StatusOK;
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
        if ((msg = check_state(c, x, buf, len)) != NULL) return msg;
    }
    return NULL;
}

/* Sub-step counts for [0, h]: n1 steps over the rotor transient [0, h1], where a lag shorter
 * than max_step is resolved with sub-steps of tau_rotor / 4 (after 40 tau_rotor it has decayed
 * below double precision), then n2 equal steps no longer than max_step. The communication
 * point is hit exactly. Returns the total as a double, checked before any conversion. */
static double substeps(const ModelData *d, double h, double *h1, double *n1, double *n2) {
    double dt1 = d->p.max_step;
    int i, transient = 0;
    *h1 = 0.0;
    if (d->p.tau_rotor > 0.0 && d->p.tau_rotor < 4.0 * d->p.max_step) {
        for (i = 0; i < NU; i++)
            if (d->omega_act[i] != clamp(d->omega_cmd[i], 0.0, d->p.omega_max)) transient = 1;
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

Status model_do_step(ModelInstance *c, const char *f, double t, double h) {
    ModelData *d = &c->data;
    char buf[320];
    const char *msg = NULL;
    double x[NX], w0[NU], wc[NU], h1, n1, n2, n;
    int lag = d->p.tau_rotor > 0.0, i;
    if (!(h > 0.0) || !isfinite(h))
        return model_error(c, "%s: communicationStepSize = %s must be finite and > 0", f, model_num(c, h));
    if (!isfinite(t) || fabs(t - d->time) > 1e-9 * (1.0 + fabs(d->time)))
        return model_error(c, "%s: currentCommunicationPoint = %s does not match the FMU's time %s", f,
                           model_num(c, t), model_num(c, d->time));
    /* bounded work per call: the count is checked as a double, before any conversion */
    n = substeps(d, h, &h1, &n1, &n2);
    if (!(n <= MAX_SUBSTEPS))
        return model_error(c, "%s: communicationStepSize = %s needs %s RK4 sub-steps of at most max_step = %s s; "
                           "at most %s are allowed (use a shorter communication step or a longer max_step)", f,
                           model_num(c, h), model_num(c, n), model_num(c, d->p.max_step),
                           model_num(c, MAX_SUBSTEPS));
    memcpy(x, d->x, sizeof(x));
    for (i = 0; i < NU; i++) {
        wc[i] = clamp(d->omega_cmd[i], 0.0, d->p.omega_max);
        w0[i] = lag ? d->omega_act[i] : wc[i];
    }
    if (n1 > 0.0) msg = rk4(c, x, w0, wc, lag, h1, (long)n1, buf, sizeof(buf));
    if (!msg && n2 > 0.0) msg = rk4(c, x, w0, wc, lag, h - h1, (long)n2, buf, sizeof(buf));
    memcpy(d->x, x, sizeof(x));
    if (lag) memcpy(d->omega_act, w0, sizeof(w0));
    if (msg) return model_error(c, "%s from t = %s: %s", f, model_num(c, t), msg);
    d->time = t + h;
    return StatusOK;
}

/* ------------------------------------------------------------------ model exchange */

static Status check_nx(ModelInstance *c, const char *f, const void *p, size_t n) {
    if (!p) return model_error(c, "%s: the array argument is NULL", f);
    if (n != NX) return model_error(c, "%s: nx = %lu, this FMU has %d states", f, (unsigned long)n, NX);
    return StatusOK;
}

Status model_set_time(ModelInstance *c, const char *f, double time) {
    if (!isfinite(time)) return model_error(c, "%s: time = %s is not finite", f, model_num(c, time));
    c->data.time = time;
    return StatusOK;
}

Status model_get_derivatives(ModelInstance *c, const char *f, double dx[], size_t n) {
    double omega[NU];
    char buf[320];
    const char *msg;
    if (check_nx(c, f, dx, n) != StatusOK) return StatusError;
    msg = check_state(c, c->data.x, buf, sizeof(buf));
    if (msg) return model_error(c, "%s at t = %s: %s", f, model_num(c, c->data.time), msg);
    model_effective_rotor(&c->data, c->data.omega_act, omega);
    model_derivatives(&c->data, c->data.x, omega, dx);
    return StatusOK;
}

Status model_get_states(ModelInstance *c, const char *f, double x[], size_t n) {
    if (check_nx(c, f, x, n) != StatusOK) return StatusError;
    memcpy(x, c->data.x, sizeof(c->data.x));
    return StatusOK;
}

Status model_set_states(ModelInstance *c, const char *f, const double x[], size_t n) {
    size_t i;
    if (check_nx(c, f, x, n) != StatusOK) return StatusError;
    for (i = 0; i < NX; i++)
        if (!isfinite(x[i]))
            return model_error(c, "%s: %s = %s is not finite", f, variable_names[VR_STATE_FIRST + i], model_num(c, x[i]));
    memcpy(c->data.x, x, sizeof(c->data.x));
    return StatusOK;
}

Status model_get_nominals(ModelInstance *c, const char *f, double x[], size_t n) {
    size_t i;
    if (check_nx(c, f, x, n) != StatusOK) return StatusError;
    for (i = 0; i < NX; i++) x[i] = 1.0;
    return StatusOK;
}

Status model_completed_integrator_step(ModelInstance *c, const char *f) {
    char buf[320];
    const char *msg = check_state(c, c->data.x, buf, sizeof(buf));
    if (msg) return model_error(c, "%s at t = %s: %s", f, model_num(c, c->data.time), msg);
    return StatusOK;
}

/* ------------------------------------------------------------------ FMU state */

static int valid_model_state(int s) {
    return s == StateInstantiated || s == StateInitializationMode || s == StateStepMode || s == StateEventMode ||
           s == StateContinuousTimeMode || s == StateTerminated || s == StateError;
}

/* A restored state is checked as the setters and the end of initialisation check values:
 * crafted or corrupted bytes are refused, never flown. */
static const char *check_saved(ModelInstance *c, const ModelData *d, int type, char *buf, size_t len) {
    const char *msg;
    int i;
    if (type != (int)c->type) {
        snprintf(buf, len, "the state was saved by a %s instance; this one is %s",
                 type == ModelExchange ? "model-exchange" : (type == CoSimulation ? "co-simulation" : "unknown"),
                 c->type == ModelExchange ? "model exchange" : "co-simulation");
        return buf;
    }
    if (!valid_model_state(d->state) ||
        (type == CoSimulation && (d->state & (StateEventMode | StateContinuousTimeMode))) ||
        (type == ModelExchange && (d->state & StateStepMode))) {
        snprintf(buf, len, "the saved instance state %d is not a state of this interface", d->state);
        return buf;
    }
    if (!isfinite(d->time)) {
        snprintf(buf, len, "saved time = %s is not finite", model_num(c, d->time));
        return buf;
    }
    for (i = 0; i < NU; i++) {
        if (!isfinite(d->omega_cmd[i]) || !isfinite(d->omega_act[i])) {
            snprintf(buf, len, "saved rotor %d speed (command %s, actual %s) is not finite", i + 1,
                     model_num(c, d->omega_cmd[i]), model_num(c, d->omega_act[i]));
            return buf;
        }
        if (d->saturated[i] < -1 || d->saturated[i] > 1) {
            snprintf(buf, len, "saved saturation flag of rotor %d = %d is not -1, 0 or 1", i + 1, d->saturated[i]);
            return buf;
        }
    }
    for (i = 0; i < 3; i++) {
        if (!isfinite(d->F_ext[i]) || !isfinite(d->tau_ext[i])) {
            snprintf(buf, len, "saved disturbance %d (force %s, torque %s) is not finite", i + 1,
                     model_num(c, d->F_ext[i]), model_num(c, d->tau_ext[i]));
            return buf;
        }
    }
    if (d->state & (StateInstantiated | StateInitializationMode)) {
        /* before the end of initialisation the setters only ask for finite values */
        const double *p = (const double *)&d->p;
        for (i = 0; i < (int)(sizeof(Parameters) / sizeof(double)); i++)
            if (!isfinite(p[i])) { snprintf(buf, len, "a saved parameter is not finite"); return buf; }
        for (i = 0; i < NX; i++)
            if (!isfinite(d->x[i])) { snprintf(buf, len, "saved state %s is not finite", variable_names[VR_STATE_FIRST + i]); return buf; }
        return NULL;
    }
    if ((msg = check_parameters(c, &d->p, buf, len)) != NULL) return msg;
    if (d->state != StateError && (msg = check_state(c, d->x, buf, len)) != NULL) return msg;
    for (i = 0; i < NU; i++) {
        if (d->omega_act[i] < 0.0 || d->omega_act[i] > d->p.omega_max) {
            snprintf(buf, len, "saved rotor %d speed %s is outside [0, omega_max = %s]", i + 1,
                     model_num(c, d->omega_act[i]), model_num(c, d->p.omega_max));
            return buf;
        }
    }
    return NULL;
}

static SavedState *live_state(const void *state) {
    SavedState *s = (SavedState *)state;
    return s && s->magic == STATE_MAGIC ? s : NULL;
}

static SavedState *new_state(ModelInstance *c) {
    SavedState *s = (SavedState *)c->allocate(1, sizeof(SavedState));
    if (!s) return NULL;
    s->magic = STATE_MAGIC;
    s->type = (int)c->type;
    s->prev = NULL;
    s->next = c->states;
    if (c->states) c->states->prev = s;
    c->states = s;
    return s;
}

Status model_get_fmu_state(ModelInstance *c, const char *f, void **state) {
    SavedState *s;
    if (!state) return model_error(c, "%s: argument FMUstate is NULL", f);
    if (*state) {
        s = live_state(*state);
        if (!s) return model_error(c, "%s: *FMUstate is not a state of this FMU (pass NULL for a new one)", f);
    } else {
        s = new_state(c);
        if (!s) return model_error(c, "%s: out of memory", f);
    }
    s->type = (int)c->type;
    s->data = c->data;
    *state = s;
    return StatusOK;
}

Status model_set_fmu_state(ModelInstance *c, const char *f, const void *state) {
    char buf[320];
    const char *msg;
    SavedState *s = live_state(state);
    if (!state) return model_error(c, "%s: argument FMUstate is NULL", f);
    if (!s) return model_error(c, "%s: not a state of this FMU", f);
    msg = check_saved(c, &s->data, s->type, buf, sizeof(buf));
    if (msg) return model_error(c, "%s: refused: %s", f, msg);
    c->data = s->data;
    return StatusOK;
}

Status model_free_fmu_state(ModelInstance *c, const char *f, void **state) {
    SavedState *s;
    if (!state || !*state) return StatusOK;
    s = live_state(*state);
    if (!s) return model_error(c, "%s: not a state of this FMU", f);
    if (s->prev) s->prev->next = s->next;
    else if (c->states == s) c->states = s->next;
    if (s->next) s->next->prev = s->prev;
    s->magic = 0;
    c->free(s);
    *state = NULL;
    return StatusOK;
}

size_t model_serialized_size(void) {
    return sizeof(SerialHeader) + sizeof(ModelData);
}

Status model_serialize(ModelInstance *c, const char *f, const void *state, unsigned char *buf, size_t size) {
    SerialHeader h;
    const SavedState *s = live_state(state);
    if (!s) return model_error(c, "%s: FMUstate is not a state of this FMU", f);
    if (!buf) return model_error(c, "%s: argument serializedState is NULL", f);
    if (size < model_serialized_size())
        return model_error(c, "%s: buffer of %lu bytes is too small (need %lu)", f, (unsigned long)size,
                           (unsigned long)model_serialized_size());
    h.magic = SERIAL_MAGIC;
    h.version = SERIAL_VERSION;
    h.type = (unsigned)s->type;
    h.size = (unsigned)sizeof(ModelData);
    memcpy(buf, &h, sizeof(h));
    memcpy(buf + sizeof(h), &s->data, sizeof(ModelData));
    return StatusOK;
}

Status model_deserialize(ModelInstance *c, const char *f, const unsigned char *buf, size_t size, void **state) {
    SerialHeader h;
    ModelData d;
    SavedState *s;
    char msgbuf[320];
    const char *msg;
    if (!buf) return model_error(c, "%s: argument serializedState is NULL", f);
    if (!state) return model_error(c, "%s: argument FMUstate is NULL", f);
    if (size != model_serialized_size())
        return model_error(c, "%s: %lu bytes given, a state of this FMU has %lu", f, (unsigned long)size,
                           (unsigned long)model_serialized_size());
    memcpy(&h, buf, sizeof(h));
    if (h.magic != SERIAL_MAGIC || h.version != SERIAL_VERSION || h.size != sizeof(ModelData))
        return model_error(c, "%s: the bytes are not a state of this FMU (version %u)", f, SERIAL_VERSION);
    memcpy(&d, buf + sizeof(h), sizeof(d));
    msg = check_saved(c, &d, (int)h.type, msgbuf, sizeof(msgbuf));
    if (msg) return model_error(c, "%s: refused: %s", f, msg);
    if (*state) {
        s = live_state(*state);
        if (!s) return model_error(c, "%s: *FMUstate is not a state of this FMU (pass NULL for a new one)", f);
    } else {
        s = new_state(c);
        if (!s) return model_error(c, "%s: out of memory", f);
    }
    s->type = (int)h.type;
    s->data = d;
    *state = s;
    return StatusOK;
}

/* ------------------------------------------------------------------ directional derivatives */

/* Forward-mode dual numbers: v + d eps with eps^2 = 0, so f(v + d eps) = f(v) + f'(v) d eps. */
typedef struct { double v, d; } Dual;
static Dual D(double v) { Dual r; r.v = v; r.d = 0.0; return r; }
static Dual dadd(Dual a, Dual b) { Dual r; r.v = a.v + b.v; r.d = a.d + b.d; return r; }
static Dual dsub(Dual a, Dual b) { Dual r; r.v = a.v - b.v; r.d = a.d - b.d; return r; }
static Dual dmul(Dual a, Dual b) { Dual r; r.v = a.v * b.v; r.d = a.d * b.v + a.v * b.d; return r; }
static Dual ddiv(Dual a, Dual b) { Dual r; r.v = a.v / b.v; r.d = (a.d * b.v - a.v * b.d) / (b.v * b.v); return r; }
static Dual dscale(double k, Dual a) { Dual r; r.v = k * a.v; r.d = k * a.d; return r; }
static Dual dneg(Dual a) { Dual r; r.v = -a.v; r.d = -a.d; return r; }
static Dual dsin(Dual a) { Dual r; r.v = sin(a.v); r.d = cos(a.v) * a.d; return r; }
static Dual dcos(Dual a) { Dual r; r.v = cos(a.v); r.d = -sin(a.v) * a.d; return r; }

/* model_derivatives, statement for statement, on dual numbers (a test checks that the values
 * are bit-identical to model_derivatives and the derivatives match central differences). */
static void derivatives_dual(const ModelData *d, const Dual *x, const Dual *omega, const Dual *F_ext,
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

Status model_directional_derivative(ModelInstance *c, const char *f, const unsigned int unknowns[], size_t nu,
                                    const unsigned int knowns[], size_t nk, const double seed[], double out[]) {
    ModelData *d = &c->data;
    Dual x[NX], w[NU], F[3], tq[3], dx[NX];
    double dw_cmd[NU];
    size_t i;
    int j, lag = d->p.tau_rotor > 0.0;
    if ((nu && (!unknowns || !out)) || (nk && (!knowns || !seed)))
        return model_error(c, "%s: an array argument is NULL", f);
    for (j = 0; j < NX; j++) x[j] = D(d->x[j]);
    for (j = 0; j < 3; j++) { F[j] = D(d->F_ext[j]); tq[j] = D(d->tau_ext[j]); }
    for (j = 0; j < NU; j++) dw_cmd[j] = 0.0;
    for (i = 0; i < nk; i++) {
        unsigned int r = knowns[i];
        if (!isfinite(seed[i])) return model_error(c, "%s: seed %lu = %s is not finite", f, (unsigned long)i, model_num(c, seed[i]));
        if (r >= VR_STATE_FIRST && r <= VR_STATE_LAST) x[r - VR_STATE_FIRST].d += seed[i];
        else if (r >= VR_ROTOR_FIRST && r <= VR_ROTOR_LAST) dw_cmd[r - VR_ROTOR_FIRST] += seed[i];
        else if (r >= VR_FORCE_FIRST && r <= VR_FORCE_LAST) F[r - VR_FORCE_FIRST].d += seed[i];
        else if (r >= VR_TORQUE_FIRST && r <= VR_TORQUE_LAST) tq[r - VR_TORQUE_FIRST].d += seed[i];
        else return model_error(c, "%s: known %u (%s) is not a state or an input", f, r,
                                r < N_VARIABLES ? variable_names[r] : "unknown value reference");
    }
    /* the rotor speed acting on the body: the saturated command (its slope is 1 inside
     * [0, omega_max], 0 outside), or with a rotor lag the rotor state, which no input moves */
    for (j = 0; j < NU; j++) {
        double cmd = d->omega_cmd[j];
        w[j].v = lag ? clamp(d->omega_act[j], 0.0, d->p.omega_max) : clamp(cmd, 0.0, d->p.omega_max);
        w[j].d = !lag && cmd >= 0.0 && cmd <= d->p.omega_max ? dw_cmd[j] : 0.0;
    }
    derivatives_dual(d, x, w, F, tq, dx);
    for (i = 0; i < nu; i++) {
        unsigned int r = unknowns[i];
        if (r >= VR_STATE_FIRST && r <= VR_STATE_LAST) out[i] = x[r - VR_STATE_FIRST].d;
        else if (r >= VR_ACCELERATION_FIRST && r <= VR_ACCELERATION_LAST) out[i] = dx[2 * (r - VR_ACCELERATION_FIRST) + 1].d;
        else if (r >= VR_ROTOR_ACTUAL_FIRST && r <= VR_ROTOR_ACTUAL_LAST) out[i] = w[r - VR_ROTOR_ACTUAL_FIRST].d;
        else return model_error(c, "%s: unknown %u (%s) is not a state, derivative or output", f, r,
                                r < N_VARIABLES ? variable_names[r] : "unknown value reference");
    }
    return StatusOK;
}
