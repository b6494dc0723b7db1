/* FMI 3.0 co-simulation layer of the FMUs built from ctrl_src/: the FMI 3.0 types and callbacks
 * mapped onto the version-neutral instance (instance.h). All 75 functions are exported (importers
 * such as fmpy resolve every one); what these FMUs do not have (model exchange, scheduled
 * execution, event mode, clocks, configuration mode, FMU states, derivatives) is refused with
 * fmi3Error and a logged message, the instance unchanged. */
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#include "instance.h"

typedef struct { fmi3InstanceEnvironment env; fmi3LogMessageCallback log; } Callbacks;

static void log_fmi3(const void *env, const char *name, int st, const char *cat, const char *msg) {
    const Callbacks *cb = (const Callbacks *)env;
    (void)name;
    if (cb && cb->log) cb->log(cb->env, (fmi3Status)st, cat, msg);
}

static void *alloc3(const void *env, size_t n) { (void)env; return calloc(1, n); }
static void release3(const void *env, void *p) { (void)env; free(p); }

#define BEGIN(f, mask) \
    Instance *c = (Instance *)instance; \
    static const char fn[] = f; \
    if (!inst_allowed(c, fn, mask)) return fmi3Error
#define RET(x) return (fmi3Status)(x)
#define REFUSE(f, why) do { BEGIN(f, ST_ANY); RET(inst_refuse(c, "%s: %s; the instance is unchanged", fn, why)); } while (0)

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t n, const fmi3String categories[]) {
    BEGIN("fmi3SetDebugLogging", ST_ANY);
    RET(inst_set_debug_logging(c, fn, loggingOn ? 1 : 0, n, categories));
}

static void early(fmi3InstanceEnvironment env, fmi3LogMessageCallback log, fmi3String name, const char *msg) {
    Callbacks tmp;
    tmp.env = env;
    tmp.log = log;
    inst_log_early(&tmp, log_fmi3, name ? name : BLOCK_MODEL_IDENTIFIER, "%s", msg);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    early(instanceEnvironment, logMessage, instanceName,
          "fmi3InstantiateModelExchange: this FMU offers co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Callbacks *cb;
    Instance *c;
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    if (!instantiationToken || strcmp(instantiationToken, BLOCK_GUID) != 0) {
        early(instanceEnvironment, logMessage, instanceName,
              "fmi3InstantiateCoSimulation: instantiationToken does not match this FMU's " BLOCK_GUID);
        return NULL;
    }
    if (eventModeUsed) {
        early(instanceEnvironment, logMessage, instanceName,
              "fmi3InstantiateCoSimulation: eventModeUsed = true, but this FMU has no event mode (hasEventMode=false)");
        return NULL;
    }
    cb = (Callbacks *)calloc(1, sizeof(Callbacks));
    if (!cb) return NULL;
    cb->env = instanceEnvironment;
    cb->log = logMessage;
    c = inst_new(instanceName, cb, log_fmi3, alloc3, release3, loggingOn ? 1 : 0);
    if (!c) { free(cb); return NULL; }
    return c;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn; (void)clockUpdate;
    (void)lockPreemption; (void)unlockPreemption;
    early(instanceEnvironment, logMessage, instanceName,
          "fmi3InstantiateScheduledExecution: this FMU offers co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *c = (Instance *)instance;
    const void *cb;
    if (!c) return;
    cb = c->env;
    inst_free(c);
    free((void *)cb);   /* the callbacks, allocated by fmi3InstantiateCoSimulation */
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    int s;
    BEGIN("fmi3EnterInitializationMode", stInstantiated);
    (void)toleranceDefined; (void)tolerance;
    s = inst_setup(c, fn, startTime, stopTimeDefined ? 1 : 0, stopTime);
    if (s != ST_OK) RET(s);
    RET(inst_enter_initialization(c, fn));
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitInitializationMode", stInitializationMode);
    RET(inst_exit_initialization(c, fn));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    REFUSE("fmi3EnterEventMode", "this FMU has no event mode (hasEventMode=false)");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN("fmi3Terminate", stStepMode | stError);
    RET(inst_terminate(c, fn));
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN("fmi3Reset", ST_ANY);
    RET(inst_reset(c, fn));
}

/* ---- variable access: Float64, Int32 and Boolean ---- */

static fmi3Status count(Instance *c, const char *fn, size_t nvr, size_t nValues) {
    if (nValues == nvr) return fmi3OK;
    RET(inst_error(c, "%s: nValues = %lu, expected %lu (all variables are scalar)", fn, (unsigned long)nValues,
                   (unsigned long)nvr));
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                          size_t nValues) {
    BEGIN("fmi3GetFloat64", ST_GET);
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    RET(inst_get_real(c, fn, vr, nvr, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3SetFloat64", ST_SET_INPUT);
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    RET(inst_set_real(c, fn, vr, nvr, values));
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 values[],
                        size_t nValues) {
    size_t i;
    BEGIN("fmi3GetInt32", ST_GET);
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    if (nvr && (!vr || !values)) RET(inst_error(c, "%s: an array argument is NULL", fn));
    for (i = 0; i < nvr; i++) {
        int v = 0, s = inst_get_integer(c, fn, vr + i, 1, &v);
        if (s != ST_OK) RET(s);
        values[i] = (fmi3Int32)v;
    }
    return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 values[],
                        size_t nValues) {
    BEGIN("fmi3SetInt32", ST_SET_INPUT);
    (void)values;
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    RET(inst_set_integer(c, fn, vr, nvr));
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Boolean values[],
                          size_t nValues) {
    size_t i;
    BEGIN("fmi3GetBoolean", ST_GET);
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    if (nvr && (!vr || !values)) RET(inst_error(c, "%s: an array argument is NULL", fn));
    for (i = 0; i < nvr; i++) {
        int v = 0, s = inst_get_boolean(c, fn, vr + i, 1, &v);
        if (s != ST_OK) RET(s);
        values[i] = v ? fmi3True : fmi3False;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Boolean values[],
                          size_t nValues) {
    size_t i;
    BEGIN("fmi3SetBoolean", ST_SET_INPUT);
    if (count(c, fn, nvr, nValues) != fmi3OK) return fmi3Error;
    if (nvr && (!vr || !values)) RET(inst_error(c, "%s: an array argument is NULL", fn));
    for (i = 0; i < nvr; i++) {
        int v = values[i] ? 1 : 0, s = inst_set_boolean(c, fn, vr + i, 1, &v);
        if (s != ST_OK) RET(s);
    }
    return fmi3OK;
}

#define GETTER(name, T, what) \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, T values[], size_t nValues) { \
        BEGIN(#name, ST_GET); (void)values; (void)nValues; RET(inst_no_such_type(c, fn, vr, nvr, what)); }
#define SETTER(name, T, what) \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const T values[], size_t nValues) { \
        BEGIN(#name, ST_SET_INPUT); (void)values; (void)nValues; RET(inst_no_such_type(c, fn, vr, nvr, what)); }
GETTER(fmi3GetFloat32, fmi3Float32, "Float32") GETTER(fmi3GetInt8, fmi3Int8, "Int8")
GETTER(fmi3GetUInt8, fmi3UInt8, "UInt8") GETTER(fmi3GetInt16, fmi3Int16, "Int16")
GETTER(fmi3GetUInt16, fmi3UInt16, "UInt16") GETTER(fmi3GetUInt32, fmi3UInt32, "UInt32")
GETTER(fmi3GetInt64, fmi3Int64, "Int64") GETTER(fmi3GetUInt64, fmi3UInt64, "UInt64")
GETTER(fmi3GetString, fmi3String, "String")
SETTER(fmi3SetFloat32, fmi3Float32, "Float32") SETTER(fmi3SetInt8, fmi3Int8, "Int8")
SETTER(fmi3SetUInt8, fmi3UInt8, "UInt8") SETTER(fmi3SetInt16, fmi3Int16, "Int16")
SETTER(fmi3SetUInt16, fmi3UInt16, "UInt16") SETTER(fmi3SetUInt32, fmi3UInt32, "UInt32")
SETTER(fmi3SetInt64, fmi3Int64, "Int64") SETTER(fmi3SetUInt64, fmi3UInt64, "UInt64")
SETTER(fmi3SetString, fmi3String, "String")

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, size_t valueSizes[],
                         fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3GetBinary", ST_GET);
    (void)valueSizes; (void)values; (void)nValues;
    RET(inst_no_such_type(c, fn, vr, nvr, "Binary"));
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3SetBinary", ST_SET_INPUT);
    (void)valueSizes; (void)values; (void)nValues;
    RET(inst_no_such_type(c, fn, vr, nvr, "Binary"));
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    BEGIN("fmi3GetClock", ST_GET);
    (void)values;
    RET(inst_no_such_type(c, fn, vr, nvr, "Clock"));
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[]) {
    BEGIN("fmi3SetClock", ST_SET_INPUT);
    (void)values;
    RET(inst_no_such_type(c, fn, vr, nvr, "Clock"));
}

/* ---- what these FMUs do not offer ---- */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    REFUSE("fmi3GetNumberOfVariableDependencies", "the dependencies are declared in the model description only");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    REFUSE("fmi3GetVariableDependencies", "the dependencies are declared in the model description only");
}

#define NO_STATE "not supported (canGetAndSetFMUState=false)"
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *s) { (void)s; REFUSE("fmi3GetFMUState", NO_STATE); }
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState s) { (void)s; REFUSE("fmi3SetFMUState", NO_STATE); }
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *s) { (void)s; REFUSE("fmi3FreeFMUState", NO_STATE); }
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState s, size_t *size) {
    (void)s; (void)size; REFUSE("fmi3SerializedFMUStateSize", NO_STATE);
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState s, fmi3Byte b[], size_t size) {
    (void)s; (void)b; (void)size; REFUSE("fmi3SerializeFMUState", NO_STATE);
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte b[], size_t size, fmi3FMUState *s) {
    (void)s; (void)b; (void)size; REFUSE("fmi3DeserializeFMUState", NO_STATE);
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    REFUSE("fmi3GetDirectionalDerivative", "not provided (providesDirectionalDerivatives=false)");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    REFUSE("fmi3GetAdjointDerivative", "not provided (providesAdjointDerivatives=false)");
}

#define NO_CONFIG "this FMU has no structural parameters"
#define NO_CLOCKS "this FMU has no clocks"
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { REFUSE("fmi3EnterConfigurationMode", NO_CONFIG); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { REFUSE("fmi3ExitConfigurationMode", NO_CONFIG); }
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)intervals; (void)qualifiers; REFUSE("fmi3GetIntervalDecimal", NO_CLOCKS);
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)qualifiers; REFUSE("fmi3GetIntervalFraction", NO_CLOCKS);
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts; REFUSE("fmi3GetShiftDecimal", NO_CLOCKS);
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; REFUSE("fmi3GetShiftFraction", NO_CLOCKS);
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  const fmi3Float64 intervals[]) {
    (void)vr; (void)nvr; (void)intervals; REFUSE("fmi3SetIntervalDecimal", NO_CLOCKS);
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; REFUSE("fmi3SetIntervalFraction", NO_CLOCKS);
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               const fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts; REFUSE("fmi3SetShiftDecimal", NO_CLOCKS);
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; REFUSE("fmi3SetShiftFraction", NO_CLOCKS);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    REFUSE("fmi3EvaluateDiscreteStates", "this FMU has no event mode (hasEventMode=false)");
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    REFUSE("fmi3UpdateDiscreteStates", "this FMU has no event mode (hasEventMode=false)");
}

#define NO_ME "this FMU offers co-simulation only"
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { REFUSE("fmi3EnterContinuousTimeMode", NO_ME); }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    REFUSE("fmi3CompletedIntegratorStep", NO_ME);
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) { (void)time; REFUSE("fmi3SetTime", NO_ME); }
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t n) {
    (void)x; (void)n; REFUSE("fmi3SetContinuousStates", NO_ME);
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 dx[], size_t n) {
    (void)dx; (void)n; REFUSE("fmi3GetContinuousStateDerivatives", NO_ME);
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 z[], size_t n) {
    (void)z; (void)n; REFUSE("fmi3GetEventIndicators", NO_ME);
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; REFUSE("fmi3GetContinuousStates", NO_ME);
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t n) {
    (void)nominals; (void)n; REFUSE("fmi3GetNominalsOfContinuousStates", NO_ME);
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *n) {
    BEGIN("fmi3GetNumberOfEventIndicators", ST_ANY);
    if (!n) RET(inst_error(c, "%s: argument nEventIndicators is NULL", fn));
    *n = 0;
    return fmi3OK;
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *n) {
    BEGIN("fmi3GetNumberOfContinuousStates", ST_ANY);
    if (!n) RET(inst_error(c, "%s: argument nContinuousStates is NULL", fn));
    *n = 0;
    return fmi3OK;
}

/* ---- co-simulation ---- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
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
    int s;
    BEGIN("fmi3DoStep", stStepMode);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime)
        RET(inst_error(c, "%s: an output argument is NULL", fn));
    s = inst_do_step(c, fn, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = s >= ST_ERROR ? fmi3True : fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = c->time;
    RET(s);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    REFUSE("fmi3ActivateModelPartition", "this FMU offers no scheduled execution");
}
