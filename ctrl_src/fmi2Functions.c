/* FMI 2.0 co-simulation layer of the FMUs built from ctrl_src/: the FMI 2.0 types and callbacks
 * mapped onto the version-neutral instance (instance.h). FMU states, directional and input
 * derivatives are not offered: they are refused with fmi2Error and a logged message, and the
 * instance stays usable. */
#include <string.h>
#include "fmi2Functions.h"
#include "instance.h"

#if defined(__GNUC__) && !defined(_WIN32)
#define EXPORT __attribute__((visibility("default")))
#else
#define EXPORT
#endif

static void log_fmi2(const void *env, const char *name, int st, const char *cat, const char *msg) {
    const fmi2CallbackFunctions *f = (const fmi2CallbackFunctions *)env;
    if (f && f->logger) f->logger(f->componentEnvironment, name, (fmi2Status)st, cat, msg);
}

static void *alloc2(const void *env, size_t n) {
    return ((const fmi2CallbackFunctions *)env)->allocateMemory(1, n);
}

static void release2(const void *env, void *p) {
    ((const fmi2CallbackFunctions *)env)->freeMemory(p);
}

#define BEGIN(f, mask) \
    Instance *c = (Instance *)comp; \
    static const char fn[] = f; \
    if (!inst_allowed(c, fn, mask)) return fmi2Error
#define RET(x) return (fmi2Status)(x)

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    BEGIN("fmi2SetDebugLogging", ST_ANY);
    RET(inst_set_debug_logging(c, fn, on ? 1 : 0, n, cats));
}

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn) {
    (void)location;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (!name) name = BLOCK_MODEL_IDENTIFIER;
    if (!guid || strcmp(guid, BLOCK_GUID) != 0) {
        inst_log_early(functions, log_fmi2, name, "fmi2Instantiate: GUID '%s' does not match this FMU's %s",
                       guid ? guid : "(null)", BLOCK_GUID);
        return NULL;
    }
    if (type != fmi2CoSimulation) {
        inst_log_early(functions, log_fmi2, name, "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    return inst_new(name, functions, log_fmi2, alloc2, release2, loggingOn ? 1 : 0);
}

EXPORT void fmi2FreeInstance(fmi2Component comp) { inst_free((Instance *)comp); }

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
                                      fmi2Boolean stopDefined, fmi2Real stop) {
    BEGIN("fmi2SetupExperiment", stInstantiated);
    (void)tolDefined;
    (void)tol;
    RET(inst_setup(c, fn, start, stopDefined ? 1 : 0, stop));
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    BEGIN("fmi2EnterInitializationMode", stInstantiated);
    RET(inst_enter_initialization(c, fn));
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    BEGIN("fmi2ExitInitializationMode", stInitializationMode);
    RET(inst_exit_initialization(c, fn));
}

EXPORT fmi2Status fmi2Terminate(fmi2Component comp) {
    BEGIN("fmi2Terminate", stStepMode | stError);
    RET(inst_terminate(c, fn));
}

EXPORT fmi2Status fmi2Reset(fmi2Component comp) {
    BEGIN("fmi2Reset", ST_ANY);
    RET(inst_reset(c, fn));
}

/* ---- get / set ---- */

EXPORT fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    BEGIN("fmi2GetReal", ST_GET);
    RET(inst_get_real(c, fn, vr, n, value));
}

EXPORT fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    BEGIN("fmi2SetReal", ST_SET_INPUT);
    RET(inst_set_real(c, fn, vr, n, value));
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    BEGIN("fmi2GetInteger", ST_GET);
    RET(inst_get_integer(c, fn, vr, n, value));
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    BEGIN("fmi2SetInteger", ST_SET_INPUT);
    (void)value;
    RET(inst_set_integer(c, fn, vr, n));
}

EXPORT fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    BEGIN("fmi2GetBoolean", ST_GET);
    RET(inst_get_boolean(c, fn, vr, n, value));   /* fmi2Boolean is an int */
}

EXPORT fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    BEGIN("fmi2SetBoolean", ST_SET_INPUT);
    RET(inst_set_boolean(c, fn, vr, n, value));
}

EXPORT fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    BEGIN("fmi2GetString", ST_GET);
    (void)value;
    RET(inst_no_such_type(c, fn, vr, n, "string"));
}

EXPORT fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    BEGIN("fmi2SetString", ST_SET_INPUT);
    (void)value;
    RET(inst_no_such_type(c, fn, vr, n, "string"));
}

/* ---- optional features this FMU does not offer: refused, the instance stays usable ---- */

#define UNSUPPORTED(fname) \
    BEGIN(fname, ST_ANY); \
    RET(inst_refuse(c, "%s: not supported by this FMU (canGetAndSetFMUstate, providesDirectionalDerivative and " \
                    "canInterpolateInputs are false); the instance is unchanged", fn))

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *s) { (void)s; UNSUPPORTED("fmi2GetFMUstate"); }
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate s) { (void)s; UNSUPPORTED("fmi2SetFMUstate"); }
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *s) { (void)s; UNSUPPORTED("fmi2FreeFMUstate"); }
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate s, size_t *n) {
    (void)s; (void)n; UNSUPPORTED("fmi2SerializedFMUstateSize");
}
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s; (void)b; (void)n; UNSUPPORTED("fmi2SerializeFMUstate");
}
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)s; (void)b; (void)n; UNSUPPORTED("fmi2DeSerializeFMUstate");
}
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference u[], size_t nu,
                                               const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                               fmi2Real dz[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; UNSUPPORTED("fmi2GetDirectionalDerivative");
}
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                                              const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value; UNSUPPORTED("fmi2SetRealInputDerivatives");
}
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                                               const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value; UNSUPPORTED("fmi2GetRealOutputDerivatives");
}

/* ---- co-simulation ---- */

EXPORT fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    BEGIN("fmi2DoStep", stStepMode);
    (void)noSetPrior;
    RET(inst_do_step(c, fn, t, h));
}

EXPORT fmi2Status fmi2CancelStep(fmi2Component comp) {
    BEGIN("fmi2CancelStep", stStepMode);
    RET(inst_refuse(c, "%s: fmi2DoStep is synchronous here and cannot be cancelled", fn));
}

EXPORT fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN("fmi2GetStatus", ST_GET);
    (void)s; (void)value;
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus", ST_GET);
    if (!value) RET(inst_error(c, "%s: argument value is NULL", fn));
    if (s == fmi2LastSuccessfulTime) { *value = c->time; return fmi2OK; }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus", ST_GET);
    (void)s; (void)value;
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus", ST_GET);
    if (!value) RET(inst_error(c, "%s: argument value is NULL", fn));
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value) {
    BEGIN("fmi2GetStringStatus", ST_GET);
    (void)s; (void)value;
    return fmi2Discard;
}
