/* FMI 3.0 API of the quadrotor plant: a thin layer over the version-neutral core (model.h),
 * co-simulation and model exchange. Here: the FMI 3.0 types and callbacks, the call-sequence
 * check of every function and the mapping onto the core. All 75 functions are exported; what
 * this FMU does not have (clocks, scheduled execution, configuration mode, adjoints, event mode
 * in co-simulation) is refused with fmi3Error and a logged message. */
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#include "model.h"

#define MASK_ANY (StateInstantiated | StateInitializationMode | StateStepMode | StateEventMode | \
                  StateContinuousTimeMode | StateTerminated | StateError)
#define MASK_GET MASK_ANY
#define MASK_SET (StateInstantiated | StateInitializationMode | StateStepMode | StateEventMode | \
                  StateContinuousTimeMode)
#define MASK_INITIALISED (StateInitializationMode | StateStepMode | StateEventMode | StateContinuousTimeMode | \
                          StateTerminated | StateError)

typedef struct { fmi3InstanceEnvironment env; fmi3LogMessageCallback log; } Callbacks;

static void fmi3_log(void *env, const char *name, Status status, const char *category, const char *message) {
    const Callbacks *cb = (const Callbacks *)env;
    (void)name;
    if (cb && cb->log) cb->log(cb->env, (fmi3Status)status, category, message);
}

static void *alloc(size_t n, size_t size) { return calloc(n, size); }

static int invalid(ModelInstance *c, const char *f, int mask) {
    if (!c) return 1;
    if (!(c->data.state & mask)) {
        model_error(c, "%s: not allowed in state %s", f, model_state_name(c->data.state));
        return 1;
    }
    return 0;
}

#define BEGIN(f, mask) \
    ModelInstance *c = (ModelInstance *)instance; \
    static const char fn[] = f; \
    if (invalid(c, fn, mask)) return fmi3Error
#define RET(status) return (fmi3Status)(status)
#define REFUSE(f, why) do { BEGIN(f, MASK_ANY); RET(model_error(c, "%s: %s", fn, why)); } while (0)

static fmi3Instance instantiate(fmi3String instanceName, InterfaceType type, fmi3String token,
                                fmi3Boolean loggingOn, fmi3InstanceEnvironment env, fmi3LogMessageCallback log) {
    Callbacks *cb;
    ModelInstance *c;
    if (!instanceName) instanceName = MODEL_IDENTIFIER;
    if (!token || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        Callbacks tmp;
        tmp.env = env;
        tmp.log = log;
        fmi3_log(&tmp, instanceName, StatusError, "logStatusError",
                 "fmi3Instantiate: instantiationToken does not match this FMU's " INSTANTIATION_TOKEN);
        return NULL;
    }
    cb = (Callbacks *)calloc(1, sizeof(Callbacks));
    if (!cb) return NULL;
    cb->env = env;
    cb->log = log;
    c = model_new(instanceName, type, cb, fmi3_log, alloc, free, loggingOn);
    if (!c) { free(cb); return NULL; }
    return c;
}

/* ---- common functions ---- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t n, const fmi3String categories[]) {
    BEGIN("fmi3SetDebugLogging", MASK_ANY);
    RET(model_set_debug_logging(c, fn, loggingOn, n, categories));
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath; (void)visible;
    return instantiate(instanceName, ModelExchange, instantiationToken, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    if (eventModeUsed) {
        Callbacks tmp;
        tmp.env = instanceEnvironment;
        tmp.log = logMessage;
        fmi3_log(&tmp, instanceName, StatusError, "logStatusError",
                 "fmi3InstantiateCoSimulation: eventModeUsed = true, but this FMU has no event mode (hasEventMode=false)");
        return NULL;
    }
    return instantiate(instanceName, CoSimulation, instantiationToken, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    Callbacks tmp;
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn; (void)clockUpdate;
    (void)lockPreemption; (void)unlockPreemption;
    tmp.env = instanceEnvironment;
    tmp.log = logMessage;
    fmi3_log(&tmp, instanceName ? instanceName : MODEL_IDENTIFIER, StatusError, "logStatusError",
             "fmi3InstantiateScheduledExecution: this FMU offers co-simulation and model exchange only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    ModelInstance *c = (ModelInstance *)instance;
    void *cb;
    if (!c) return;
    cb = c->env;
    model_delete(c);
    free(cb);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Status s;
    BEGIN("fmi3EnterInitializationMode", StateInstantiated);
    (void)toleranceDefined; (void)tolerance;
    s = model_setup(c, fn, startTime, stopTimeDefined, stopTime);
    if (s == StatusOK) c->data.state = StateInitializationMode;
    RET(s);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitInitializationMode", StateInitializationMode);
    RET(model_exit_initialization(c, fn));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    BEGIN("fmi3EnterEventMode", StateEventMode | StateContinuousTimeMode);
    c->data.state = StateEventMode;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN("fmi3Terminate", StateStepMode | StateEventMode | StateContinuousTimeMode);
    c->data.state = StateTerminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN("fmi3Reset", MASK_ANY);
    model_reset(c);
    return fmi3OK;
}

/* ---- variable access: Float64 only ---- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                          size_t nValues) {
    BEGIN("fmi3GetFloat64", MASK_GET);
    if (nValues != nvr)
        RET(model_error(c, "%s: nValues = %lu, expected %lu (all variables are scalar)", fn, (unsigned long)nValues,
                        (unsigned long)nvr));
    RET(model_get_reals(c, fn, vr, nvr, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3SetFloat64", MASK_SET);
    if (nValues != nvr)
        RET(model_error(c, "%s: nValues = %lu, expected %lu (all variables are scalar)", fn, (unsigned long)nValues,
                        (unsigned long)nvr));
    RET(model_set_reals(c, fn, vr, nvr, values));
}

static fmi3Status no_such_type(ModelInstance *c, const char *f, size_t nvr, const fmi3ValueReference vr[]) {
    if (nvr == 0) return fmi3OK;
    RET(model_error(c, "%s: unknown value reference %u (this FMU has Float64 variables only)", f, vr ? vr[0] : 0u));
}

#define GETTER(name, T) \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, T values[], size_t nValues) { \
        BEGIN(#name, MASK_GET); (void)values; (void)nValues; return no_such_type(c, fn, nvr, vr); }
#define SETTER(name, T) \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const T values[], size_t nValues) { \
        BEGIN(#name, MASK_SET); (void)values; (void)nValues; return no_such_type(c, fn, nvr, vr); }
GETTER(fmi3GetFloat32, fmi3Float32) GETTER(fmi3GetInt8, fmi3Int8) GETTER(fmi3GetUInt8, fmi3UInt8)
GETTER(fmi3GetInt16, fmi3Int16) GETTER(fmi3GetUInt16, fmi3UInt16) GETTER(fmi3GetInt32, fmi3Int32)
GETTER(fmi3GetUInt32, fmi3UInt32) GETTER(fmi3GetInt64, fmi3Int64) GETTER(fmi3GetUInt64, fmi3UInt64)
GETTER(fmi3GetBoolean, fmi3Boolean) GETTER(fmi3GetString, fmi3String)
SETTER(fmi3SetFloat32, fmi3Float32) SETTER(fmi3SetInt8, fmi3Int8) SETTER(fmi3SetUInt8, fmi3UInt8)
SETTER(fmi3SetInt16, fmi3Int16) SETTER(fmi3SetUInt16, fmi3UInt16) SETTER(fmi3SetInt32, fmi3Int32)
SETTER(fmi3SetUInt32, fmi3UInt32) SETTER(fmi3SetInt64, fmi3Int64) SETTER(fmi3SetUInt64, fmi3UInt64)
SETTER(fmi3SetBoolean, fmi3Boolean) SETTER(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, size_t valueSizes[],
                         fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3GetBinary", MASK_GET);
    (void)valueSizes; (void)values; (void)nValues;
    return no_such_type(c, fn, nvr, vr);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3SetBinary", MASK_SET);
    (void)valueSizes; (void)values; (void)nValues;
    return no_such_type(c, fn, nvr, vr);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    BEGIN("fmi3GetClock", MASK_GET);
    (void)values;
    return no_such_type(c, fn, nvr, vr);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[]) {
    BEGIN("fmi3SetClock", MASK_SET);
    (void)values;
    return no_such_type(c, fn, nvr, vr);
}

/* ---- dependencies: the ModelStructure's lists of the state derivatives ---- */

static int declared(ModelInstance *c, const char *f, fmi3ValueReference vr) {
    if (vr < N_VARIABLES && has_dependencies[vr]) return 1;
    model_error(c, "%s: value reference %u is not a state derivative (only those have declared dependencies)", f, vr);
    return 0;
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    BEGIN("fmi3GetNumberOfVariableDependencies", MASK_ANY);
    if (!nDependencies) RET(model_error(c, "%s: argument nDependencies is NULL", fn));
    if (!declared(c, fn, valueReference)) return fmi3Error;
    *nDependencies = dependency_start[valueReference + 1] - dependency_start[valueReference];
    return fmi3OK;
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    size_t i, n;
    BEGIN("fmi3GetVariableDependencies", MASK_ANY);
    if (!declared(c, fn, dependent)) return fmi3Error;
    n = dependency_start[dependent + 1] - dependency_start[dependent];
    if (nDependencies != n)
        RET(model_error(c, "%s: nDependencies = %lu, %s has %lu", fn, (unsigned long)nDependencies,
                        variable_names[dependent], (unsigned long)n));
    if (n && (!elementIndicesOfDependent || !independents || !elementIndicesOfIndependents || !dependencyKinds))
        RET(model_error(c, "%s: an array argument is NULL", fn));
    for (i = 0; i < n; i++) {
        elementIndicesOfDependent[i] = 0; /* scalars */
        independents[i] = dependency_vr[dependency_start[dependent] + i];
        elementIndicesOfIndependents[i] = 0;
        dependencyKinds[i] = fmi3Dependent; /* nonlinear in general */
    }
    return fmi3OK;
}

/* ---- FMU state ---- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3GetFMUState", MASK_ANY);
    RET(model_get_fmu_state(c, fn, FMUState));
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN("fmi3SetFMUState", MASK_ANY);
    RET(model_set_fmu_state(c, fn, FMUState));
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3FreeFMUState", MASK_ANY);
    RET(model_free_fmu_state(c, fn, FMUState));
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN("fmi3SerializedFMUStateSize", MASK_ANY);
    (void)FMUState;
    if (!size) RET(model_error(c, "%s: argument size is NULL", fn));
    *size = model_serialized_size();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    BEGIN("fmi3SerializeFMUState", MASK_ANY);
    RET(model_serialize(c, fn, FMUState, serializedState, size));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    BEGIN("fmi3DeserializeFMUState", MASK_ANY);
    RET(model_deserialize(c, fn, serializedState, size, FMUState));
}

/* ---- partial derivatives ---- */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN("fmi3GetDirectionalDerivative", MASK_INITIALISED);
    if (nSeed != nKnowns || nSensitivity != nUnknowns)
        RET(model_error(c, "%s: nSeed = %lu and nSensitivity = %lu must equal nKnowns = %lu and nUnknowns = %lu "
                        "(all variables are scalar)", fn, (unsigned long)nSeed, (unsigned long)nSensitivity,
                        (unsigned long)nKnowns, (unsigned long)nUnknowns));
    RET(model_directional_derivative(c, fn, unknowns, nUnknowns, knowns, nKnowns, seed, sensitivity));
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    REFUSE("fmi3GetAdjointDerivative", "not provided (providesAdjointDerivatives=false)");
}

/* ---- configuration mode, clocks: this FMU has neither ---- */

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    REFUSE("fmi3EnterConfigurationMode", "this FMU has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    REFUSE("fmi3ExitConfigurationMode", "this FMU has no structural parameters");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)intervals; (void)qualifiers;
    REFUSE("fmi3GetIntervalDecimal", "this FMU has no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)qualifiers;
    REFUSE("fmi3GetIntervalFraction", "this FMU has no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    REFUSE("fmi3GetShiftDecimal", "this FMU has no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    REFUSE("fmi3GetShiftFraction", "this FMU has no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  const fmi3Float64 intervals[]) {
    (void)vr; (void)nvr; (void)intervals;
    REFUSE("fmi3SetIntervalDecimal", "this FMU has no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    REFUSE("fmi3SetIntervalFraction", "this FMU has no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               const fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    REFUSE("fmi3SetShiftDecimal", "this FMU has no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    REFUSE("fmi3SetShiftFraction", "this FMU has no clocks");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    BEGIN("fmi3EvaluateDiscreteStates", StateInitializationMode | StateEventMode | StateContinuousTimeMode);
    return fmi3OK; /* no discrete states */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    BEGIN("fmi3UpdateDiscreteStates", StateEventMode);
    if (!discreteStatesNeedUpdate || !terminateSimulation || !nominalsOfContinuousStatesChanged ||
        !valuesOfContinuousStatesChanged || !nextEventTimeDefined || !nextEventTime)
        RET(model_error(c, "%s: an output argument is NULL", fn));
    *discreteStatesNeedUpdate = fmi3False;
    *terminateSimulation = fmi3False;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = fmi3False;
    *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return fmi3OK;
}

/* ---- model exchange ---- */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    BEGIN("fmi3EnterContinuousTimeMode", StateEventMode);
    c->data.state = StateContinuousTimeMode;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    BEGIN("fmi3CompletedIntegratorStep", StateContinuousTimeMode);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation)
        RET(model_error(c, "%s: argument enterEventMode or terminateSimulation is NULL", fn));
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    RET(model_completed_integrator_step(c, fn));
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    BEGIN("fmi3SetTime", StateEventMode | StateContinuousTimeMode);
    RET(model_set_time(c, fn, time));
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t n) {
    BEGIN("fmi3SetContinuousStates", StateEventMode | StateContinuousTimeMode);
    RET(model_set_states(c, fn, continuousStates, n));
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t n) {
    BEGIN("fmi3GetContinuousStateDerivatives", MASK_INITIALISED);
    RET(model_get_derivatives(c, fn, derivatives, n));
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t n) {
    BEGIN("fmi3GetEventIndicators", MASK_INITIALISED);
    (void)eventIndicators;
    if (n != 0) RET(model_error(c, "%s: nEventIndicators = %lu, this FMU has none", fn, (unsigned long)n));
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t n) {
    BEGIN("fmi3GetContinuousStates", MASK_INITIALISED);
    RET(model_get_states(c, fn, continuousStates, n));
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t n) {
    BEGIN("fmi3GetNominalsOfContinuousStates", MASK_ANY);
    RET(model_get_nominals(c, fn, nominals, n));
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *n) {
    BEGIN("fmi3GetNumberOfEventIndicators", MASK_ANY);
    if (!n) RET(model_error(c, "%s: argument nEventIndicators is NULL", fn));
    *n = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *n) {
    BEGIN("fmi3GetNumberOfContinuousStates", MASK_ANY);
    if (!n) RET(model_error(c, "%s: argument nContinuousStates is NULL", fn));
    *n = NX;
    return fmi3OK;
}

/* ---- co-simulation ---- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    /* only reachable from the event mode of co-simulation, which this FMU does not have */
    REFUSE("fmi3EnterStepMode", "co-simulation runs in step mode from fmi3ExitInitializationMode on (no event mode)");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                    const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)vr; (void)nvr; (void)orders; (void)values; (void)nValues;
    REFUSE("fmi3GetOutputDerivatives", "not provided (maxOutputDerivativeOrder=0)");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Status s;
    BEGIN("fmi3DoStep", StateStepMode);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime)
        RET(model_error(c, "%s: an output argument is NULL", fn));
    s = model_do_step(c, fn, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = s >= StatusError ? fmi3True : fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = c->data.time;
    RET(s);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    REFUSE("fmi3ActivateModelPartition", "this FMU offers no scheduled execution");
}
