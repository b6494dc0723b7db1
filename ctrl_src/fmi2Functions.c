/* FMI 2.0 co-simulation layer of the controller FMU: instance life cycle, call-sequence checks,
 * get/set with input checks, logging and doStep. The MPC itself is in controller.c; the
 * variables' value references are the generated enum of ctrl_config.h. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>
#include "fmi2Functions.h"
#include "controller.h"

#if defined(__GNUC__) && !defined(_WIN32)
#define EXPORT __attribute__((visibility("default")))
#else
#define EXPORT
#endif

typedef enum {
    stInstantiated = 1 << 0, stInitializationMode = 1 << 1, stStepComplete = 1 << 2,
    stTerminated = 1 << 3, stError = 1 << 4
} State;

#define ANY (stInstantiated | stInitializationMode | stStepComplete | stTerminated | stError)
#define GET (stInitializationMode | stStepComplete | stTerminated | stError)
#define SET_INPUT (stInstantiated | stInitializationMode | stStepComplete)
#define SET_FIXED (stInstantiated | stInitializationMode)

typedef struct {
    const fmi2CallbackFunctions *functions;
    char *name;
    State state;
    int log_errors, log_warnings, log_calls;
    double start_time, time, next_sample;
    long sample;                       /* index of the next controller sample */
    double inputs[CTRL_NY + CTRL_NREF];
    fmi2Boolean use_reference_table, predict_one_sample;
    Controller ctrl;
} Instance;

static const char *state_name(State s) {
    switch (s) {
    case stInstantiated: return "Instantiated";
    case stInitializationMode: return "InitializationMode";
    case stStepComplete: return "StepComplete";
    case stTerminated: return "Terminated";
    default: return "Error";
    }
}

static void vlog(const fmi2CallbackFunctions *f, const char *name, fmi2Status st, const char *cat,
                 const char *fmt, va_list ap) {
    char buf[512], *q;
    if (!f || !f->logger) return;
    vsnprintf(buf, sizeof(buf), fmt, ap);
    for (q = buf; *q; q++)   /* sent as the format string itself: no conversions left in it */
        if (*q == '%') *q = '#';
    f->logger(f->componentEnvironment, name, st, cat, buf);
}

static void logmsg(Instance *c, fmi2Status st, const char *cat, const char *fmt, ...) {
    va_list ap;
    int on = st >= fmi2Error ? c->log_errors : (st == fmi2Warning ? c->log_warnings : c->log_calls);
    if (!on) return;
    va_start(ap, fmt);
    vlog(c->functions, c->name, st, cat, fmt, ap);
    va_end(ap);
}

static fmi2Status fail(Instance *c, const char *fmt, ...) {
    va_list ap;
    c->state = stError;
    if (!c->log_errors) return fmi2Error;
    va_start(ap, fmt);
    vlog(c->functions, c->name, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
    return fmi2Error;
}

static int invalid(Instance *c, const char *f, int mask) {
    if (!c) return 1;
    if (!(c->state & mask)) {
        fail(c, "%s: not allowed in state %s", f, state_name(c->state));
        return 1;
    }
    return 0;
}

#define CHECK(f, mask) do { if (invalid(c, f, mask)) return fmi2Error; } while (0)
#define NULLARG(f, p) do { if ((p) == NULL) return fail(c, "%s: argument %s is NULL", f, #p); } while (0)

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    CHECK("fmi2SetDebugLogging", ANY);
    if (n == 0) { c->log_errors = c->log_warnings = c->log_calls = on ? 1 : 0; return fmi2OK; }
    NULLARG("fmi2SetDebugLogging", cats);
    for (i = 0; i < n; i++) {
        if (cats[i] && !strcmp(cats[i], "logStatusError")) c->log_errors = on;
        else if (cats[i] && !strcmp(cats[i], "logStatusWarning")) c->log_warnings = on;
        else if (cats[i] && !strcmp(cats[i], "logCalls")) c->log_calls = on;
        else return fail(c, "fmi2SetDebugLogging: unknown category '%s' (known: logStatusWarning, "
                         "logStatusError, logCalls)", cats[i] ? cats[i] : "(null)");
    }
    return fmi2OK;
}

static void log_early(const fmi2CallbackFunctions *f, const char *name, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(f, name, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

static void defaults(Instance *c) {
    char msg[8];
    int i;
    for (i = 0; i < CTRL_NY + CTRL_NREF; i++) c->inputs[i] = ctrl_input_start[i];
    c->use_reference_table = CTRL_USE_REFERENCE_TABLE;
    c->predict_one_sample = CTRL_PREDICT_ONE_SAMPLE;
    c->start_time = c->time = c->next_sample = 0.0;
    c->sample = 0;
    ctrl_reset(&c->ctrl);
    ctrl_set_angle_limit(&c->ctrl, CTRL_ANGLE_LIMIT_DEG, msg, (int)sizeof(msg));
}

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn) {
    Instance *c;
    size_t len;
    (void)location;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (!name) name = CTRL_MODEL_IDENTIFIER;
    if (!guid || strcmp(guid, CTRL_GUID) != 0) {
        log_early(functions, name, "fmi2Instantiate: GUID '%s' does not match this FMU's %s",
                  guid ? guid : "(null)", CTRL_GUID);
        return NULL;
    }
    if (type != fmi2CoSimulation) {
        log_early(functions, name, "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    c = (Instance *)functions->allocateMemory(1, sizeof(Instance));   /* the only allocation */
    if (!c) return NULL;
    len = strlen(name) + 1;
    c->name = (char *)functions->allocateMemory(len, 1);
    if (!c->name) { functions->freeMemory(c); return NULL; }
    memcpy(c->name, name, len);
    c->functions = functions;
    c->log_errors = c->log_warnings = 1;
    c->log_calls = loggingOn ? 1 : 0;
    defaults(c);
    c->state = stInstantiated;
    return c;
}

EXPORT void fmi2FreeInstance(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    const fmi2CallbackFunctions *f;
    if (!c) return;
    f = c->functions;
    f->freeMemory(c->name);
    f->freeMemory(c);
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
                                      fmi2Boolean stopDefined, fmi2Real stop) {
    Instance *c = (Instance *)comp;
    (void)tolDefined;
    (void)tol;
    CHECK("fmi2SetupExperiment", stInstantiated);
    if (!isfinite(start)) return fail(c, "fmi2SetupExperiment: startTime = %g must be finite", start);
    if (stopDefined && !(stop >= start))
        return fail(c, "fmi2SetupExperiment: stopTime = %g must be >= startTime = %g", stop, start);
    c->start_time = c->time = c->next_sample = start;
    return fmi2OK;
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2EnterInitializationMode", stInstantiated);
    c->state = stInitializationMode;
    return fmi2OK;
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2ExitInitializationMode", stInitializationMode);
    c->state = stStepComplete;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Terminate(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2Terminate", stStepComplete | stError);
    c->state = stTerminated;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Reset(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2Reset", ANY);
    defaults(c);
    c->state = stInstantiated;
    return fmi2OK;
}

/* ---- get / set ---- */

static fmi2Status get_real(Instance *c, fmi2ValueReference vr, fmi2Real *v) {
    if (vr < CTRL_NY + CTRL_NREF) { *v = c->inputs[vr]; return fmi2OK; }
    if (vr >= vr_omega1 && vr < vr_omega1 + CTRL_NU) { *v = c->ctrl.omega[vr - vr_omega1]; return fmi2OK; }
    switch (vr) {
    case vr_slack: *v = c->ctrl.slack; return fmi2OK;
    case vr_angle_limit_deg: *v = c->ctrl.angle_limit_deg; return fmi2OK;
    default:
        if (vr >= CTRL_FIRST_CONSTANT && vr < CTRL_FIRST_CONSTANT + CTRL_N_CONSTANTS) {
            *v = ctrl_constants[vr - CTRL_FIRST_CONSTANT];
            return fmi2OK;
        }
        return fail(c, "fmi2GetReal: unknown value reference %u", (unsigned)vr);
    }
}

EXPORT fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    CHECK("fmi2GetReal", GET);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2GetReal", vr);
    NULLARG("fmi2GetReal", value);
    for (i = 0; i < n; i++)
        if (get_real(c, vr[i], &value[i]) != fmi2OK) return fmi2Error;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    char msg[200];
    CHECK("fmi2SetReal", SET_INPUT);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2SetReal", vr);
    NULLARG("fmi2SetReal", value);
    for (i = 0; i < n; i++) {
        fmi2ValueReference r = vr[i];
        double v = value[i];
        if (r < CTRL_NY + CTRL_NREF) {
            if (!isfinite(v))
                return fail(c, "fmi2SetReal: input %s = %g is not finite", ctrl_input_names[r], v);
            c->inputs[r] = v;
        } else if (r == vr_angle_limit_deg) {
            if (!isfinite(v) || ctrl_set_angle_limit(&c->ctrl, v, msg, (int)sizeof(msg)) != 0)
                return fail(c, "fmi2SetReal: %s", isfinite(v) ? msg : "angle_limit_deg is not finite");
        } else {
            return fail(c, "fmi2SetReal: value reference %u is not an input or tunable parameter", (unsigned)r);
        }
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    CHECK("fmi2GetInteger", GET);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2GetInteger", vr);
    NULLARG("fmi2GetInteger", value);
    for (i = 0; i < n; i++) {
        if (vr[i] == vr_status) value[i] = c->ctrl.status;
        else if (vr[i] == vr_iterations) value[i] = c->ctrl.iterations;
        else if (vr[i] == vr_horizon) value[i] = CTRL_N;
        else return fail(c, "fmi2GetInteger: unknown value reference %u", (unsigned)vr[i]);
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    Instance *c = (Instance *)comp;
    (void)value;
    CHECK("fmi2SetInteger", SET_INPUT);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2SetInteger", vr);
    return fail(c, "fmi2SetInteger: value reference %u is not settable (outputs and constants only)",
                (unsigned)vr[0]);
}

EXPORT fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    CHECK("fmi2GetBoolean", GET);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2GetBoolean", vr);
    NULLARG("fmi2GetBoolean", value);
    for (i = 0; i < n; i++) {
        if (vr[i] == vr_use_reference_table) value[i] = c->use_reference_table;
        else if (vr[i] == vr_predict_one_sample) value[i] = c->predict_one_sample;
        else return fail(c, "fmi2GetBoolean: unknown value reference %u", (unsigned)vr[i]);
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    Instance *c = (Instance *)comp;
    size_t i;
    CHECK("fmi2SetBoolean", SET_FIXED);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2SetBoolean", vr);
    NULLARG("fmi2SetBoolean", value);
    for (i = 0; i < n; i++) {
        if (vr[i] == vr_use_reference_table) c->use_reference_table = value[i] ? fmi2True : fmi2False;
        else if (vr[i] == vr_predict_one_sample) c->predict_one_sample = value[i] ? fmi2True : fmi2False;
        else return fail(c, "fmi2SetBoolean: unknown value reference %u", (unsigned)vr[i]);
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    Instance *c = (Instance *)comp;
    (void)value;
    CHECK("fmi2GetString", GET);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2GetString", vr);
    return fail(c, "fmi2GetString: this FMU has no string variables (value reference %u)", (unsigned)vr[0]);
}

EXPORT fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    Instance *c = (Instance *)comp;
    (void)value;
    CHECK("fmi2SetString", SET_INPUT);
    if (n == 0) return fmi2OK;
    NULLARG("fmi2SetString", vr);
    return fail(c, "fmi2SetString: this FMU has no string variables (value reference %u)", (unsigned)vr[0]);
}

/* ---- unsupported optional features: refused with a message ---- */

#define UNSUPPORTED(fname, mask) \
    Instance *c = (Instance *)comp; \
    CHECK(fname, mask); \
    return fail(c, "%s: not supported by this FMU (see its capability flags)", fname)

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *s) { (void)s; UNSUPPORTED("fmi2GetFMUstate", ANY); }
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate s) { (void)s; UNSUPPORTED("fmi2SetFMUstate", ANY); }
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *s) { (void)s; UNSUPPORTED("fmi2FreeFMUstate", ANY); }
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate s, size_t *n) {
    (void)s; (void)n; UNSUPPORTED("fmi2SerializedFMUstateSize", ANY);
}
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s; (void)b; (void)n; UNSUPPORTED("fmi2SerializeFMUstate", ANY);
}
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)s; (void)b; (void)n; UNSUPPORTED("fmi2DeSerializeFMUstate", ANY);
}
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference u[], size_t nu,
                                               const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                               fmi2Real dz[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; UNSUPPORTED("fmi2GetDirectionalDerivative", ANY);
}
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                                              const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value; UNSUPPORTED("fmi2SetRealInputDerivatives", ANY);
}
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                                               const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value; UNSUPPORTED("fmi2GetRealOutputDerivatives", ANY);
}

/* ---- co-simulation ---- */

/* A controller sample falls in [t, t + h) when the next sample time is reached at t: the MPC
 * runs on the inputs set for t and its command holds until the next sample (zero-order hold). */
EXPORT fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Instance *c = (Instance *)comp;
    const double eps = 1e-9 * CTRL_TAU_S;
    (void)noSetPrior;
    CHECK("fmi2DoStep", stStepComplete);
    if (!(h > 0.0) || !isfinite(h))
        return fail(c, "fmi2DoStep: communicationStepSize = %g must be finite and > 0", h);
    if (!isfinite(t) || fabs(t - c->time) > 1e-9 * (1.0 + fabs(c->time)))
        return fail(c, "fmi2DoStep: currentCommunicationPoint = %.17g does not match the FMU's time %.17g",
                    t, c->time);
    if (h > CTRL_TAU_S + eps)
        return fail(c, "fmi2DoStep: communicationStepSize = %g exceeds the controller's sample time "
                    "tau_s = %g (fixed at export)", h, CTRL_TAU_S);
    if (t >= c->next_sample - eps) {
        /* predict_one_sample: the engine applies this sample's output from the next one on (a
           Jacobi master), so the MPC plans from the state predicted for then */
        long k = c->sample + (c->predict_one_sample ? 1 : 0);
        const double *ref = c->use_reference_table ? ctrl_reference_at(k) : c->inputs + CTRL_NY;
        double x[CTRL_NX], x_next[CTRL_NX];
        ctrl_estimate(&c->ctrl, c->inputs, x);           /* the MPC's state from the measurement */
        if (c->predict_one_sample) ctrl_predict(&c->ctrl, x, x_next);
        ctrl_loop_step(&c->ctrl, c->predict_one_sample ? x_next : x, ref);
        if (c->ctrl.status != QP_OPTIMAL)
            logmsg(c, fmi2Warning, "logStatusWarning", "t = %g: the QP was not solved (status %d); "
                   "the shifted previous plan is applied", t, c->ctrl.status);
        c->sample++;
        c->next_sample = c->start_time + c->sample * CTRL_TAU_S;
    }
    c->time = t + h;
    return fmi2OK;
}

EXPORT fmi2Status fmi2CancelStep(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2CancelStep", stStepComplete);
    return fail(c, "fmi2CancelStep: fmi2DoStep is synchronous here and cannot be cancelled");
}

EXPORT fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value) {
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetStatus", GET);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2GetRealStatus", GET);
    NULLARG("fmi2GetRealStatus", value);
    if (s == fmi2LastSuccessfulTime) { *value = c->time; return fmi2OK; }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value) {
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetIntegerStatus", GET);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value) {
    Instance *c = (Instance *)comp;
    CHECK("fmi2GetBooleanStatus", GET);
    NULLARG("fmi2GetBooleanStatus", value);
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value) {
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetStringStatus", GET);
    return fmi2Discard;
}
