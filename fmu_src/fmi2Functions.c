/* FMI 2.0 API of the quadrotor plant: instance life cycle, call-sequence checks,
 * logging, doStep, model-exchange access and FMU state handling. The equations are
 * in model.c. Every refused call returns fmi2Error with a logged message. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>
#include "model.h"

#define MASK_ANY (modelInstantiated | modelInitializationMode | modelStepComplete | \
                  modelEventMode | modelContinuousTimeMode | modelTerminated | modelError)
#define MASK_GET (modelInitializationMode | modelStepComplete | modelEventMode | \
                  modelContinuousTimeMode | modelTerminated | modelError)
#define MASK_SET (modelInstantiated | modelInitializationMode | modelStepComplete | \
                  modelEventMode | modelContinuousTimeMode)
#define MASK_FMUSTATE (MASK_ANY)

static const char *state_name(ModelState s) {
    switch (s) {
    case modelInstantiated: return "Instantiated";
    case modelInitializationMode: return "InitializationMode";
    case modelStepComplete: return "StepComplete";
    case modelEventMode: return "EventMode";
    case modelContinuousTimeMode: return "ContinuousTimeMode";
    case modelTerminated: return "Terminated";
    default: return "Error";
    }
}

static void logmsg(ModelInstance *c, fmi2Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    int on = status == fmi2Error ? c->logErrors : (status == fmi2Warning ? c->logWarnings : c->logCalls);
    if (!on || !c->functions || !c->functions->logger) return;
    char *q;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    /* the message goes out as the format string itself (importers differ in whether they
     * format the variadic arguments), so it must not contain conversion characters */
    for (q = buf; *q; q++)
        if (*q == '%') *q = '#';
    c->functions->logger(c->functions->componentEnvironment, c->instanceName, status, category, buf);
}

/* Refuse with fmi2Error (and enter the error state) and a message naming the call. */
static fmi2Status fail(ModelInstance *c, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    c->data.state = modelError;
    logmsg(c, fmi2Error, "logStatusError", "%s", buf);
    return fmi2Error;
}

/* The call sequence check of every function: NULL instance, or a call in a wrong state. */
static int invalid(ModelInstance *c, const char *f, int mask) {
    if (!c) return 1;
    if (!(c->data.state & mask)) {
        fail(c, "%s: not allowed in state %s", f, state_name(c->data.state));
        return 1;
    }
    return 0;
}

#define CHECK(f, mask) do { if (invalid(c, f, mask)) return fmi2Error; } while (0)
#define NULLPTR(f, p) do { if ((p) == NULL) return fail(c, "%s: argument %s is NULL", f, #p); } while (0)

/* ---- common functions ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    ModelInstance *c = (ModelInstance *)comp;
    size_t i;
    CHECK("fmi2SetDebugLogging", MASK_ANY);
    if (n == 0) {
        c->logWarnings = c->logErrors = c->logCalls = loggingOn ? 1 : 0;
        return fmi2OK;
    }
    NULLPTR("fmi2SetDebugLogging", categories);
    for (i = 0; i < n; i++) {
        if (categories[i] && !strcmp(categories[i], "logStatusWarning")) c->logWarnings = loggingOn;
        else if (categories[i] && !strcmp(categories[i], "logStatusError")) c->logErrors = loggingOn;
        else if (categories[i] && !strcmp(categories[i], "logCalls")) c->logCalls = loggingOn;
        else {
            logmsg(c, fmi2Error, "logStatusError", "fmi2SetDebugLogging: unknown category '%s' "
                   "(known: logStatusWarning, logStatusError, logCalls)", categories[i] ? categories[i] : "(null)");
            return fmi2Error;
        }
    }
    return fmi2OK;
}

/* Log before an instance exists (fmi2Instantiate refusing). */
static void log_early(const fmi2CallbackFunctions *f, fmi2String name, const char *fmt, ...) {
    char buf[512];
    char *q;
    va_list ap;
    if (!f->logger) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    for (q = buf; *q; q++)
        if (*q == '%') *q = '#';
    f->logger(f->componentEnvironment, name, fmi2Error, "logStatusError", buf);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    ModelInstance *c;
    size_t len;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (!instanceName) instanceName = "Quadrotor";
    if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        log_early(functions, instanceName, "fmi2Instantiate: GUID '%s' does not match this FMU's %s",
                  fmuGUID ? fmuGUID : "(null)", INSTANTIATION_TOKEN);
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && fmuType != fmi2ModelExchange) {
        log_early(functions, instanceName, "fmi2Instantiate: unknown fmuType %d", (int)fmuType);
        return NULL;
    }
    c = (ModelInstance *)functions->allocateMemory(1, sizeof(ModelInstance));
    if (!c) return NULL;
    len = strlen(instanceName) + 1;
    c->instanceName = (fmi2String)functions->allocateMemory(len, 1);
    if (!c->instanceName) { functions->freeMemory(c); return NULL; }
    memcpy((char *)c->instanceName, instanceName, len);
    c->functions = functions;
    c->type = fmuType;
    c->logWarnings = 1;
    c->logErrors = 1;
    c->logCalls = loggingOn ? 1 : 0;
    model_set_defaults(&c->data);
    c->data.state = modelInstantiated;
    logmsg(c, fmi2OK, "logCalls", "fmi2Instantiate(%s)", fmuType == fmi2CoSimulation ? "CoSimulation" : "ModelExchange");
    return c;
}

void fmi2FreeInstance(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    const fmi2CallbackFunctions *f;
    if (!c) return;
    f = c->functions;
    f->freeMemory((void *)c->instanceName);
    f->freeMemory(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)toleranceDefined;
    (void)tolerance;
    CHECK("fmi2SetupExperiment", modelInstantiated);
    if (!isfinite(startTime))
        return fail(c, "fmi2SetupExperiment: startTime = %g must be finite", startTime);
    if (stopTimeDefined && !(stopTime >= startTime))
        return fail(c, "fmi2SetupExperiment: stopTime = %g must be >= startTime = %g", stopTime, startTime);
    c->data.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2EnterInitializationMode", modelInstantiated);
    c->data.state = modelInitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    char buf[256];
    const char *msg;
    int i;
    CHECK("fmi2ExitInitializationMode", modelInitializationMode);
    msg = model_check_parameters(&c->data.p, buf, sizeof(buf));
    if (msg) return fail(c, "fmi2ExitInitializationMode: %s", msg);
    msg = model_check_state(c->data.x, buf, sizeof(buf));
    if (msg) return fail(c, "fmi2ExitInitializationMode: initial %s", msg);
    if (c->type == fmi2ModelExchange && c->data.p.tau_rotor > 0.0)
        return fail(c, "fmi2ExitInitializationMode: tau_rotor = %g > 0 is supported in co-simulation only "
                    "(model exchange exposes the 12 rigid-body states; use tau_rotor = 0)", c->data.p.tau_rotor);
    /* rotors start at the commanded speed */
    for (i = 0; i < NU; i++) {
        double w = c->data.omega_cmd[i];
        c->data.omega_act[i] = w < 0.0 ? 0.0 : (w > c->data.p.omega_max ? c->data.p.omega_max : w);
    }
    c->data.state = c->type == fmi2CoSimulation ? modelStepComplete : modelEventMode;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2Terminate", modelStepComplete | modelEventMode | modelContinuousTimeMode);
    c->data.state = modelTerminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2Reset", MASK_ANY);
    model_set_defaults(&c->data);
    c->data.state = modelInstantiated;
    return fmi2OK;
}

/* ---- variable access ---- */

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    size_t i;
    CHECK("fmi2GetReal", MASK_GET | modelInstantiated);
    if (nvr == 0) return fmi2OK;
    NULLPTR("fmi2GetReal", vr);
    NULLPTR("fmi2GetReal", value);
    for (i = 0; i < nvr; i++) {
        if (!model_get_real(&c->data, vr[i], &value[i]))
            return fail(c, "fmi2GetReal: unknown value reference %u (valid: 0..%d)", vr[i], N_VARIABLES - 1);
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    size_t i;
    int before_init_end;
    CHECK("fmi2SetReal", MASK_SET);
    if (nvr == 0) return fmi2OK;
    NULLPTR("fmi2SetReal", vr);
    NULLPTR("fmi2SetReal", value);
    before_init_end = c->data.state & (modelInstantiated | modelInitializationMode);
    /* check everything first, so that a refused call changes nothing */
    for (i = 0; i < nvr; i++) {
        VariableKind k = model_variable_kind(vr[i]);
        if (k == kind_unknown)
            return fail(c, "fmi2SetReal: unknown value reference %u (valid: 0..%d)", vr[i], N_VARIABLES - 1);
        if (k == kind_independent || k == kind_calculated || k == kind_calculated_parameter)
            return fail(c, "fmi2SetReal: %s (vr %u) is computed by the FMU and cannot be set",
                        model_variable_name(vr[i]), vr[i]);
        if ((k == kind_parameter || k == kind_state) && !before_init_end)
            return fail(c, "fmi2SetReal: %s (vr %u) is %s and can only be set before "
                        "fmi2ExitInitializationMode (state now %s)", model_variable_name(vr[i]), vr[i],
                        k == kind_parameter ? "a fixed parameter" : "an initial state",
                        state_name(c->data.state));
        if (!isfinite(value[i]))
            return fail(c, "fmi2SetReal: %s = %g is not finite", model_variable_name(vr[i]), value[i]);
    }
    for (i = 0; i < nvr; i++) model_set_real(&c->data, vr[i], value[i]);
    return fmi2OK;
}

static fmi2Status no_such_type(ModelInstance *c, const char *f, size_t nvr, const fmi2ValueReference vr[]) {
    if (nvr == 0) return fmi2OK;
    return fail(c, "%s: unknown value reference %u (this FMU has Real variables only)", f, vr ? vr[0] : 0u);
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2GetInteger", MASK_GET | modelInstantiated);
    return no_such_type(c, "fmi2GetInteger", nvr, vr);
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2GetBoolean", MASK_GET | modelInstantiated);
    return no_such_type(c, "fmi2GetBoolean", nvr, vr);
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2GetString", MASK_GET | modelInstantiated);
    return no_such_type(c, "fmi2GetString", nvr, vr);
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2SetInteger", MASK_SET);
    return no_such_type(c, "fmi2SetInteger", nvr, vr);
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2SetBoolean", MASK_SET);
    return no_such_type(c, "fmi2SetBoolean", nvr, vr);
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)value;
    CHECK("fmi2SetString", MASK_SET);
    return no_such_type(c, "fmi2SetString", nvr, vr);
}

/* ---- FMU state ---- */

#define STATE_MAGIC 0x51554144u /* "QUAD" */
typedef struct { unsigned magic; unsigned size; ModelData data; } SavedState;

fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate) {
    ModelInstance *c = (ModelInstance *)comp;
    SavedState *s;
    CHECK("fmi2GetFMUstate", MASK_FMUSTATE);
    NULLPTR("fmi2GetFMUstate", FMUstate);
    s = (SavedState *)*FMUstate;
    if (!s) {
        s = (SavedState *)c->functions->allocateMemory(1, sizeof(SavedState));
        if (!s) return fail(c, "fmi2GetFMUstate: out of memory");
    }
    s->magic = STATE_MAGIC;
    s->size = (unsigned)sizeof(SavedState);
    s->data = c->data;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate FMUstate) {
    ModelInstance *c = (ModelInstance *)comp;
    const SavedState *s = (const SavedState *)FMUstate;
    CHECK("fmi2SetFMUstate", MASK_FMUSTATE);
    NULLPTR("fmi2SetFMUstate", FMUstate);
    if (s->magic != STATE_MAGIC || s->size != sizeof(SavedState))
        return fail(c, "fmi2SetFMUstate: not a state of this FMU");
    c->data = s->data;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2FreeFMUstate", MASK_FMUSTATE);
    if (FMUstate && *FMUstate) {
        c->functions->freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate FMUstate, size_t *size) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)FMUstate;
    CHECK("fmi2SerializedFMUstateSize", MASK_FMUSTATE);
    NULLPTR("fmi2SerializedFMUstateSize", size);
    *size = sizeof(SavedState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2SerializeFMUstate", MASK_FMUSTATE);
    NULLPTR("fmi2SerializeFMUstate", FMUstate);
    NULLPTR("fmi2SerializeFMUstate", serializedState);
    if (size < sizeof(SavedState))
        return fail(c, "fmi2SerializeFMUstate: buffer of %lu bytes is too small (need %lu)",
                    (unsigned long)size, (unsigned long)sizeof(SavedState));
    memcpy(serializedState, FMUstate, sizeof(SavedState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *FMUstate) {
    ModelInstance *c = (ModelInstance *)comp;
    SavedState tmp;
    CHECK("fmi2DeSerializeFMUstate", MASK_FMUSTATE);
    NULLPTR("fmi2DeSerializeFMUstate", serializedState);
    NULLPTR("fmi2DeSerializeFMUstate", FMUstate);
    if (size != sizeof(SavedState))
        return fail(c, "fmi2DeSerializeFMUstate: %lu bytes given, a state of this FMU has %lu",
                    (unsigned long)size, (unsigned long)sizeof(SavedState));
    memcpy(&tmp, serializedState, sizeof(SavedState));
    if (tmp.magic != STATE_MAGIC || tmp.size != sizeof(SavedState))
        return fail(c, "fmi2DeSerializeFMUstate: the bytes are not a state of this FMU");
    if (!*FMUstate) {
        *FMUstate = c->functions->allocateMemory(1, sizeof(SavedState));
        if (!*FMUstate) return fail(c, "fmi2DeSerializeFMUstate: out of memory");
    }
    memcpy(*FMUstate, &tmp, sizeof(SavedState));
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    CHECK("fmi2GetDirectionalDerivative", MASK_ANY);
    return fail(c, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
}

/* ---- model exchange ---- */

fmi2Status fmi2EnterEventMode(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2EnterEventMode", modelEventMode | modelContinuousTimeMode);
    c->data.state = modelEventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2NewDiscreteStates", modelEventMode);
    NULLPTR("fmi2NewDiscreteStates", info);
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2EnterContinuousTimeMode", modelEventMode);
    c->data.state = modelContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    ModelInstance *c = (ModelInstance *)comp;
    char buf[256];
    const char *msg;
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi2CompletedIntegratorStep", modelContinuousTimeMode);
    NULLPTR("fmi2CompletedIntegratorStep", enterEventMode);
    NULLPTR("fmi2CompletedIntegratorStep", terminateSimulation);
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    msg = model_check_state(c->data.x, buf, sizeof(buf));
    if (msg) return fail(c, "fmi2CompletedIntegratorStep at t = %g: %s", c->data.time, msg);
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2SetTime", modelEventMode | modelContinuousTimeMode);
    if (!isfinite(time)) return fail(c, "fmi2SetTime: time = %g is not finite", time);
    c->data.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx) {
    ModelInstance *c = (ModelInstance *)comp;
    size_t i;
    CHECK("fmi2SetContinuousStates", modelContinuousTimeMode);
    NULLPTR("fmi2SetContinuousStates", x);
    if (nx != NX) return fail(c, "fmi2SetContinuousStates: nx = %lu, this FMU has %d states", (unsigned long)nx, NX);
    for (i = 0; i < NX; i++)
        if (!isfinite(x[i]))
            return fail(c, "fmi2SetContinuousStates: %s = %g is not finite", model_variable_name(vr_x + (unsigned)i), x[i]);
    memcpy(c->data.x, x, sizeof(c->data.x));
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real derivatives[], size_t nx) {
    ModelInstance *c = (ModelInstance *)comp;
    double omega[NU];
    char buf[256];
    const char *msg;
    CHECK("fmi2GetDerivatives", MASK_GET);
    NULLPTR("fmi2GetDerivatives", derivatives);
    if (nx != NX) return fail(c, "fmi2GetDerivatives: nx = %lu, this FMU has %d states", (unsigned long)nx, NX);
    msg = model_check_state(c->data.x, buf, sizeof(buf));
    if (msg) return fail(c, "fmi2GetDerivatives at t = %g: %s", c->data.time, msg);
    model_effective_rotor(&c->data, c->data.omega_act, omega);
    model_derivatives(&c->data, c->data.x, omega, derivatives);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real eventIndicators[], size_t ni) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)eventIndicators;
    CHECK("fmi2GetEventIndicators", MASK_GET);
    if (ni != 0) return fail(c, "fmi2GetEventIndicators: ni = %lu, this FMU has no event indicators", (unsigned long)ni);
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2GetContinuousStates", MASK_GET);
    NULLPTR("fmi2GetContinuousStates", x);
    if (nx != NX) return fail(c, "fmi2GetContinuousStates: nx = %lu, this FMU has %d states", (unsigned long)nx, NX);
    memcpy(x, c->data.x, sizeof(c->data.x));
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[], size_t nx) {
    ModelInstance *c = (ModelInstance *)comp;
    size_t i;
    CHECK("fmi2GetNominalsOfContinuousStates", MASK_ANY);
    NULLPTR("fmi2GetNominalsOfContinuousStates", x_nominal);
    if (nx != NX) return fail(c, "fmi2GetNominalsOfContinuousStates: nx = %lu, this FMU has %d states", (unsigned long)nx, NX);
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;
    return fmi2OK;
}

/* ---- co-simulation ---- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)vr; (void)nvr; (void)order; (void)value;
    CHECK("fmi2SetRealInputDerivatives", MASK_ANY);
    return fail(c, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)vr; (void)nvr; (void)order; (void)value;
    CHECK("fmi2GetRealOutputDerivatives", MASK_ANY);
    return fail(c, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
}

static void log_saturation(ModelInstance *c) {
    int i;
    for (i = 0; i < NU; i++) {
        double w = c->data.omega_cmd[i];
        int sat = w < 0.0 ? -1 : (w > c->data.p.omega_max ? 1 : 0);
        if (sat && sat != c->data.saturated[i])
            logmsg(c, fmi2Warning, "logStatusWarning",
                   "t = %g: omega%d = %g rad/s is outside [0, omega_max = %g]; the rotor saturates", c->data.time,
                   i + 1, w, c->data.p.omega_max);
        c->data.saturated[i] = sat;
    }
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    ModelInstance *c = (ModelInstance *)comp;
    char buf[256];
    const char *msg;
    double t = currentCommunicationPoint, h = communicationStepSize;
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi2DoStep", modelStepComplete);
    if (!(h > 0.0) || !isfinite(h))
        return fail(c, "fmi2DoStep: communicationStepSize = %g must be finite and > 0", h);
    if (!isfinite(t) || fabs(t - c->data.time) > 1e-9 * (1.0 + fabs(c->data.time)))
        return fail(c, "fmi2DoStep: currentCommunicationPoint = %.17g does not match the FMU's time %.17g", t,
                    c->data.time);
    log_saturation(c);
    msg = model_integrate(&c->data, h, buf, sizeof(buf));
    if (msg) return fail(c, "fmi2DoStep from t = %g: %s", t, msg);
    c->data.time = t + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component comp) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2CancelStep", modelStepComplete);
    return fail(c, "fmi2CancelStep: fmi2DoStep is synchronous here and cannot be cancelled");
}

fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetStatus", MASK_GET);
    return fmi2Discard; /* no asynchronous doStep, so no pending status */
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2GetRealStatus", MASK_GET);
    NULLPTR("fmi2GetRealStatus", value);
    if (s == fmi2LastSuccessfulTime) { *value = c->data.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetIntegerStatus", MASK_GET);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value) {
    ModelInstance *c = (ModelInstance *)comp;
    CHECK("fmi2GetBooleanStatus", MASK_GET);
    NULLPTR("fmi2GetBooleanStatus", value);
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value) {
    ModelInstance *c = (ModelInstance *)comp;
    (void)s; (void)value;
    CHECK("fmi2GetStringStatus", MASK_GET);
    return fmi2Discard;
}
