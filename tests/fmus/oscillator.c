/* A small FMI 2.0 model-exchange FMU for the tests of LinearModel.from_fmu on an FMU that is not
 * the quadrotor: a damped oscillator m p'' = F - k p - c p' with the force F as its input and
 * exact directional derivatives (WRONG_JACOBIAN=1: dder(v)/dp off by 10 %, for the check). */
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

#ifndef WRONG_JACOBIAN
#define WRONG_JACOBIAN 0
#endif

enum { vr_p, vr_der_p, vr_v, vr_der_v, vr_F, vr_k, vr_c, vr_m, N_VR };

typedef struct { double r[N_VR]; double time; } Model;

static void derivatives(Model *s) {
    s->r[vr_der_p] = s->r[vr_v];
    s->r[vr_der_v] = (s->r[vr_F] - s->r[vr_k] * s->r[vr_p] - s->r[vr_c] * s->r[vr_v]) / s->r[vr_m];
}

static double partial(const Model *s, unsigned int out, unsigned int in) {
    const double m = s->r[vr_m];
    if (out == vr_der_p) return in == vr_v ? 1.0 : 0.0;
    if (out == vr_der_v) {
        if (in == vr_p) return -s->r[vr_k] / m * (WRONG_JACOBIAN ? 1.1 : 1.0);
        if (in == vr_v) return -s->r[vr_c] / m;
        if (in == vr_F) return 1.0 / m;
    }
    return 0.0;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)c; (void)on; (void)n; (void)cat; return fmi2OK;
}
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String loc,
                              const fmi2CallbackFunctions *f, fmi2Boolean vis, fmi2Boolean log) {
    Model *s;
    (void)name; (void)loc; (void)f; (void)vis; (void)log;
    if (type != fmi2ModelExchange || !guid || strcmp(guid, "{0a5c1f3e-0000-4000-8000-05c111a70001}")) return NULL;
    s = (Model *)calloc(1, sizeof(Model));
    if (!s) return NULL;
    s->r[vr_p] = 1.0;
    s->r[vr_k] = 2.0;
    s->r[vr_c] = 0.5;
    s->r[vr_m] = 1.0;
    derivatives(s);
    return s;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real t0, fmi2Boolean d, fmi2Real e) {
    (void)a; (void)b; (void)d; (void)e; ((Model *)c)->time = t0; return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { derivatives((Model *)c); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    size_t i;
    derivatives((Model *)c);
    for (i = 0; i < n; i++) { if (vr[i] >= N_VR) return fmi2Error; v[i] = ((Model *)c)->r[vr[i]]; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    size_t i;
    for (i = 0; i < n; i++) { if (vr[i] >= N_VR) return fmi2Error; ((Model *)c)->r[vr[i]] = v[i]; }
    return fmi2OK;
}
#define NONE(name, ...) fmi2Status name(__VA_ARGS__) { return fmi2Error; }
NONE(fmi2GetInteger, fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[])
NONE(fmi2GetBoolean, fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[])
NONE(fmi2GetString, fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[])
NONE(fmi2SetInteger, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[])
NONE(fmi2SetBoolean, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[])
NONE(fmi2SetString, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[])
NONE(fmi2GetFMUstate, fmi2Component c, fmi2FMUstate *s)
NONE(fmi2SetFMUstate, fmi2Component c, fmi2FMUstate s)
NONE(fmi2FreeFMUstate, fmi2Component c, fmi2FMUstate *s)
NONE(fmi2SerializedFMUstateSize, fmi2Component c, fmi2FMUstate s, size_t *n)
NONE(fmi2SerializeFMUstate, fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
NONE(fmi2DeSerializeFMUstate, fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dz[], fmi2Real du[]) {
    size_t i, j;
    for (i = 0; i < nu; i++) {
        du[i] = 0.0;
        for (j = 0; j < nz; j++) du[i] += partial((Model *)c, u[i], z[j]) * dz[j];
    }
    return fmi2OK;
}
fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e) {
    (void)c;
    memset(e, 0, sizeof(*e));
    return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean a, fmi2Boolean *e, fmi2Boolean *t) {
    (void)c; (void)a; *e = fmi2False; *t = fmi2False; return fmi2OK;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((Model *)c)->time = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) {
    if (n != 2) return fmi2Error;
    ((Model *)c)->r[vr_p] = x[0];
    ((Model *)c)->r[vr_v] = x[1];
    return fmi2OK;
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) {
    Model *s = (Model *)c;
    if (n != 2) return fmi2Error;
    derivatives(s);
    dx[0] = s->r[vr_der_p];
    dx[1] = s->r[vr_der_v];
    return fmi2OK;
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { (void)c; (void)z; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    if (n != 2) return fmi2Error;
    x[0] = ((Model *)c)->r[vr_p];
    x[1] = ((Model *)c)->r[vr_v];
    return fmi2OK;
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    size_t i;
    (void)c;
    for (i = 0; i < n; i++) x[i] = 1.0;
    return fmi2OK;
}
NONE(fmi2SetRealInputDerivatives, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[])
NONE(fmi2GetRealOutputDerivatives, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[])
NONE(fmi2DoStep, fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean b)
NONE(fmi2CancelStep, fmi2Component c)
NONE(fmi2GetStatus, fmi2Component c, const fmi2StatusKind s, fmi2Status *v)
NONE(fmi2GetRealStatus, fmi2Component c, const fmi2StatusKind s, fmi2Real *v)
NONE(fmi2GetIntegerStatus, fmi2Component c, const fmi2StatusKind s, fmi2Integer *v)
NONE(fmi2GetBooleanStatus, fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v)
NONE(fmi2GetStringStatus, fmi2Component c, const fmi2StatusKind s, fmi2String *v)
