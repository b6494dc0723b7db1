/* FMI 2.0 API of the quadrotor plant: a thin layer over the version-neutral core (model.h).
 * Here: the FMI 2.0 types and callbacks, the call-sequence check of every function, and the
 * mapping of each call onto the core. Every refused call returns fmi2Error with a logged message. */
#include <stdio.h>
#include <string.h>
#include "fmi2Functions.h"
#include "model.h"

#define MASK_ANY (StateInstantiated | StateInitializationMode | StateStepMode | StateEventMode | \
                  StateContinuousTimeMode | StateTerminated | StateError)
#define MASK_GET (StateInstantiated | StateInitializationMode | StateStepMode | StateEventMode | \
                  StateContinuousTimeMode | StateTerminated | StateError)
#define MASK_SET (StateInstantiated | StateInitializationMode | StateStepMode | StateEventMode | \
                  StateContinuousTimeMode)

/* The FMI 2.0 logger takes a format string: the message goes out as the format itself
 * (importers differ in whether they format the arguments), so '%' is replaced. */
static void fmi2_log(void *env, const char *name, Status status, const char *category, const char *message) {
    const fmi2CallbackFunctions *f = (const fmi2CallbackFunctions *)env;
    char buf[512];
    char *q;
    if (!f || !f->logger) return;
    snprintf(buf, sizeof(buf), "%s", message);
    for (q = buf; *q; q++)
        if (*q == '%') *q = '#';
    f->logger(f->componentEnvironment, name, (fmi2Status)status, category, buf);
}

/* The call-sequence check of every function: NULL instance, or a call in a wrong state. */
static int invalid(ModelInstance *c, const char *f, int mask) {
    if (!c) return 1;
    if (!(c->data.state & mask)) {
        model_error(c, "%s: not allowed in state %s", f, model_state_name(c->data.state));
        return 1;
    }
    return 0;
}

#define BEGIN(f, mask) \
    ModelInstance *c = (ModelInstance *)comp; \
    static const char fn[] = f; \
    if (invalid(c, fn, mask)) return fmi2Error
#define RET(status) return (fmi2Status)(status)

/* ---- common functions ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    BEGIN("fmi2SetDebugLogging", MASK_ANY);
    RET(model_set_debug_logging(c, fn, loggingOn, n, categories));
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    ModelInstance *c;
    char buf[256];
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (!instanceName) instanceName = MODEL_IDENTIFIER;
    if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        snprintf(buf, sizeof(buf), "fmi2Instantiate: GUID '%s' does not match this FMU's %s",
                 fmuGUID ? fmuGUID : "(null)", INSTANTIATION_TOKEN);
        fmi2_log((void *)functions, instanceName, StatusError, "logStatusError", buf);
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && fmuType != fmi2ModelExchange) {
        snprintf(buf, sizeof(buf), "fmi2Instantiate: unknown fmuType %d", (int)fmuType);
        fmi2_log((void *)functions, instanceName, StatusError, "logStatusError", buf);
        return NULL;
    }
    c = model_new(instanceName, fmuType == fmi2CoSimulation ? CoSimulation : ModelExchange, (void *)functions,
                  fmi2_log, functions->allocateMemory, functions->freeMemory, loggingOn);
    if (c) model_log(c, StatusOK, "logCalls", "fmi2Instantiate(%s)",
                     fmuType == fmi2CoSimulation ? "CoSimulation" : "ModelExchange");
    return c;
}

void fmi2FreeInstance(fmi2Component comp) {
    model_delete((ModelInstance *)comp);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment", StateInstantiated);
    (void)toleranceDefined;
    (void)tolerance;
    RET(model_setup(c, fn, startTime, stopTimeDefined, stopTime));
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    BEGIN("fmi2EnterInitializationMode", StateInstantiated);
    c->data.state = StateInitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    BEGIN("fmi2ExitInitializationMode", StateInitializationMode);
    RET(model_exit_initialization(c, fn));
}

fmi2Status fmi2Terminate(fmi2Component comp) {
    BEGIN("fmi2Terminate", StateStepMode | StateEventMode | StateContinuousTimeMode);
    c->data.state = StateTerminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp) {
    BEGIN("fmi2Reset", MASK_ANY);
    model_reset(c);
    return fmi2OK;
}

/* ---- variable access ---- */

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    BEGIN("fmi2GetReal", MASK_GET);
    RET(model_get_reals(c, fn, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    BEGIN("fmi2SetReal", MASK_SET);
    RET(model_set_reals(c, fn, vr, nvr, value));
}

static fmi2Status no_such_type(ModelInstance *c, const char *f, size_t nvr, const fmi2ValueReference vr[]) {
    if (nvr == 0) return fmi2OK;
    RET(model_error(c, "%s: unknown value reference %u (this FMU has Real variables only)", f, vr ? vr[0] : 0u));
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    BEGIN("fmi2GetInteger", MASK_GET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    BEGIN("fmi2GetBoolean", MASK_GET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    BEGIN("fmi2GetString", MASK_GET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    BEGIN("fmi2SetInteger", MASK_SET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    BEGIN("fmi2SetBoolean", MASK_SET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    BEGIN("fmi2SetString", MASK_SET);
    (void)value;
    return no_such_type(c, fn, nvr, vr);
}

/* ---- FMU state ---- */

fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate", MASK_ANY);
    RET(model_get_fmu_state(c, fn, FMUstate));
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate", MASK_ANY);
    RET(model_set_fmu_state(c, fn, FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate", MASK_ANY);
    RET(model_free_fmu_state(c, fn, FMUstate));
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize", MASK_ANY);
    (void)FMUstate;
    if (!size) RET(model_error(c, "%s: argument size is NULL", fn));
    *size = model_serialized_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    BEGIN("fmi2SerializeFMUstate", MASK_ANY);
    RET(model_serialize(c, fn, FMUstate, (unsigned char *)serializedState, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate", MASK_ANY);
    RET(model_deserialize(c, fn, (const unsigned char *)serializedState, size, FMUstate));
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    BEGIN("fmi2GetDirectionalDerivative", MASK_GET & ~StateInstantiated);
    RET(model_directional_derivative(c, fn, vUnknown_ref, nUnknown, vKnown_ref, nKnown, dvKnown, dvUnknown));
}

/* ---- model exchange ---- */

fmi2Status fmi2EnterEventMode(fmi2Component comp) {
    BEGIN("fmi2EnterEventMode", StateEventMode | StateContinuousTimeMode);
    c->data.state = StateEventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info) {
    BEGIN("fmi2NewDiscreteStates", StateEventMode);
    if (!info) RET(model_error(c, "%s: argument fmi2eventInfo is NULL", fn));
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp) {
    BEGIN("fmi2EnterContinuousTimeMode", StateEventMode);
    c->data.state = StateContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    BEGIN("fmi2CompletedIntegratorStep", StateContinuousTimeMode);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation)
        RET(model_error(c, "%s: argument enterEventMode or terminateSimulation is NULL", fn));
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    RET(model_completed_integrator_step(c, fn));
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time) {
    BEGIN("fmi2SetTime", StateEventMode | StateContinuousTimeMode);
    RET(model_set_time(c, fn, time));
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx) {
    BEGIN("fmi2SetContinuousStates", StateContinuousTimeMode);
    RET(model_set_states(c, fn, x, nx));
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real derivatives[], size_t nx) {
    BEGIN("fmi2GetDerivatives", MASK_GET & ~StateInstantiated);
    RET(model_get_derivatives(c, fn, derivatives, nx));
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real eventIndicators[], size_t ni) {
    BEGIN("fmi2GetEventIndicators", MASK_GET & ~StateInstantiated);
    (void)eventIndicators;
    if (ni != 0) RET(model_error(c, "%s: ni = %lu, this FMU has no event indicators", fn, (unsigned long)ni));
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx) {
    BEGIN("fmi2GetContinuousStates", MASK_GET & ~StateInstantiated);
    RET(model_get_states(c, fn, x, nx));
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[], size_t nx) {
    BEGIN("fmi2GetNominalsOfContinuousStates", MASK_ANY);
    RET(model_get_nominals(c, fn, x_nominal, nx));
}

/* ---- co-simulation ---- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN("fmi2SetRealInputDerivatives", MASK_ANY);
    (void)vr; (void)nvr; (void)order; (void)value;
    RET(model_error(c, "%s: not supported (canInterpolateInputs=false)", fn));
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN("fmi2GetRealOutputDerivatives", MASK_ANY);
    (void)vr; (void)nvr; (void)order; (void)value;
    RET(model_error(c, "%s: not supported (maxOutputDerivativeOrder=0)", fn));
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep", StateStepMode);
    (void)noSetFMUStatePriorToCurrentPoint;
    RET(model_do_step(c, fn, currentCommunicationPoint, communicationStepSize));
}

fmi2Status fmi2CancelStep(fmi2Component comp) {
    BEGIN("fmi2CancelStep", StateStepMode);
    RET(model_error(c, "%s: fmi2DoStep is synchronous here and cannot be cancelled", fn));
}

fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN("fmi2GetStatus", MASK_GET);
    (void)s; (void)value;
    return fmi2Discard; /* no asynchronous doStep, so no pending status */
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus", MASK_GET);
    if (!value) RET(model_error(c, "%s: argument value is NULL", fn));
    if (s == fmi2LastSuccessfulTime) { *value = c->data.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus", MASK_GET);
    (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus", MASK_GET);
    if (!value) RET(model_error(c, "%s: argument value is NULL", fn));
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value) {
    BEGIN("fmi2GetStringStatus", MASK_GET);
    (void)s; (void)value;
    return fmi2Discard;
}
