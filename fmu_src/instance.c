/* The plant instance, independent of the FMI version: life cycle, logging, variable access by
 * value reference, the initialisation and doStep calls, model exchange, FMU states and the
 * directional derivative by value reference. Every function returns a Status and logs through
 * the callback the FMI layer installed; the physics is in model.c. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "model.h"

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
        double *slot = model_parameter_slot(&d->p, r);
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
        double *slot = model_parameter_slot(&d->p, r);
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
    msg = model_check_parameters(c, &d->p, buf, sizeof(buf));
    if (msg) return model_error(c, "%s: %s", f, msg);
    msg = model_check_state(c, d->x, buf, sizeof(buf));
    if (msg) return model_error(c, "%s: initial %s", f, msg);
    if (c->type == ModelExchange && d->p.tau_rotor > 0.0)
        return model_error(c, "%s: tau_rotor = %s > 0 is supported in co-simulation only (model exchange "
                           "exposes the 12 rigid-body states; use tau_rotor = 0)", f, model_num(c, d->p.tau_rotor));
    /* rotors start at the (saturated) commanded speed */
    for (i = 0; i < NU; i++) d->omega_act[i] = model_clamp(d->omega_cmd[i], 0.0, d->p.omega_max);
    d->state = c->type == CoSimulation ? StateStepMode : StateEventMode;
    return StatusOK;
}

Status model_do_step(ModelInstance *c, const char *f, double t, double h) {
    ModelData *d = &c->data;
    char buf[320];
    const char *msg;
    double n;
    if (!(h > 0.0) || !isfinite(h))
        return model_error(c, "%s: communicationStepSize = %s must be finite and > 0", f, model_num(c, h));
    if (!isfinite(t) || fabs(t - d->time) > 1e-9 * (1.0 + fabs(d->time)))
        return model_error(c, "%s: currentCommunicationPoint = %s does not match the FMU's time %s", f,
                           model_num(c, t), model_num(c, d->time));
    /* bounded work per call: the count is checked as a double, before any conversion */
    n = model_substeps(d, h);
    if (!(n <= MAX_SUBSTEPS))
        return model_error(c, "%s: communicationStepSize = %s needs %s RK4 sub-steps of at most max_step = %s s; "
                           "at most %s are allowed (use a shorter communication step or a longer max_step)", f,
                           model_num(c, h), model_num(c, n), model_num(c, d->p.max_step),
                           model_num(c, MAX_SUBSTEPS));
    msg = model_integrate(c, h, buf, sizeof(buf));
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
    msg = model_check_state(c, c->data.x, buf, sizeof(buf));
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
    const char *msg = model_check_state(c, c->data.x, buf, sizeof(buf));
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
    if ((msg = model_check_parameters(c, &d->p, buf, len)) != NULL) return msg;
    if (d->state != StateError && (msg = model_check_state(c, d->x, buf, len)) != NULL) return msg;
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

/* A state that cannot be restored is refused with StatusError and a logged message, and the
 * instance keeps the state it had: the importer can go on, or restore another state. */
static Status refuse(ModelInstance *c, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    model_log(c, StatusError, "logStatusError", "%s (the instance keeps its state)", buf);
    return StatusError;
}

Status model_set_fmu_state(ModelInstance *c, const char *f, const void *state) {
    char buf[320];
    const char *msg;
    SavedState *s = live_state(state);
    if (!state) return refuse(c, "%s: argument FMUstate is NULL", f);
    if (!s) return refuse(c, "%s: not a state of this FMU", f);
    msg = check_saved(c, &s->data, s->type, buf, sizeof(buf));
    if (msg) return refuse(c, "%s: refused: %s", f, msg);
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
    if (!buf) return refuse(c, "%s: argument serializedState is NULL", f);
    if (!state) return refuse(c, "%s: argument FMUstate is NULL", f);
    if (size != model_serialized_size())
        return refuse(c, "%s: %lu bytes given, a state of this FMU has %lu", f, (unsigned long)size,
                           (unsigned long)model_serialized_size());
    memcpy(&h, buf, sizeof(h));
    if (h.magic != SERIAL_MAGIC || h.version != SERIAL_VERSION || h.size != sizeof(ModelData))
        return refuse(c, "%s: the bytes are not a state of this FMU (version %u)", f, SERIAL_VERSION);
    memcpy(&d, buf + sizeof(h), sizeof(d));
    msg = check_saved(c, &d, (int)h.type, msgbuf, sizeof(msgbuf));
    if (msg) return refuse(c, "%s: refused: %s", f, msg);
    if (*state) {
        s = live_state(*state);
        if (!s) return refuse(c, "%s: *FMUstate is not a state of this FMU (pass NULL for a new one)", f);
    } else {
        s = new_state(c);
        if (!s) return model_error(c, "%s: out of memory", f);
    }
    s->type = (int)h.type;
    s->data = d;
    *state = s;
    return StatusOK;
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
    for (j = 0; j < NX; j++) x[j] = model_constant(d->x[j]);
    for (j = 0; j < 3; j++) { F[j] = model_constant(d->F_ext[j]); tq[j] = model_constant(d->tau_ext[j]); }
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
        w[j].v = lag ? model_clamp(d->omega_act[j], 0.0, d->p.omega_max) : model_clamp(cmd, 0.0, d->p.omega_max);
        w[j].d = !lag && cmd >= 0.0 && cmd <= d->p.omega_max ? dw_cmd[j] : 0.0;
    }
    model_derivatives_dual(d, x, w, F, tq, dx);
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
