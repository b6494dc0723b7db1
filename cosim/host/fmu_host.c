/* A minimal FMI 2.0 co-simulation importer: dlopen the plant, instantiate, initialise,
 * step 1 s at 50 ms, free. Shows the FMU runs outside Python.
 *
 *   fmu_host LIB.so GUID [REPEATS] [--time]
 *   fmu_host LIB.so GUID misuse      the hostile-importer cases (run it under valgrind)
 *
 * Each repeat also provokes one refused call (doStep before initialisation) and frees the
 * instance afterwards, so that a leak checker sees the error path too. With --time it
 * prints the plant's cost per 50 ms doStep (1 ms RK4 sub-steps). Exit status 0 = all fine. */
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "fmi2Functions.h"
#include "variables.h" /* the value references, from the FMU's sources/ */

static int n_errors_logged = 0, n_warnings_logged = 0, verbose = 0;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    (void)env; (void)name; (void)category;
    if (status >= fmi2Error) n_errors_logged++;
    if (status == fmi2Warning) n_warnings_logged++;
    if (verbose) fprintf(stderr, "  [%d] %s\n", (int)status, message);
}

#define LOAD(name) name##TYPE *name = (name##TYPE *)dlsym(lib, #name); \
    if (!name) { fprintf(stderr, "missing symbol %s\n", #name); return 2; }

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* ---- misuse: each case must be refused with fmi2Error (or warned), never hang, crash or leak ---- */

#define EXPECT(cond, what) do { if (!(cond)) { fprintf(stderr, "FAIL %s: %s\n", name, what); failed++; } } while (0)

typedef struct {
    fmi2InstantiateTYPE *instantiate; fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup; fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init; fmi2DoStepTYPE *do_step;
    fmi2SetRealTYPE *set_real; fmi2GetRealTYPE *get_real;
    fmi2GetFMUstateTYPE *get_state; fmi2SetFMUstateTYPE *set_state; fmi2FreeFMUstateTYPE *free_state;
    fmi2SerializedFMUstateSizeTYPE *ser_size; fmi2SerializeFMUstateTYPE *serialize;
    fmi2DeSerializeFMUstateTYPE *deserialize;
    fmi2CallbackFunctions cb;
    const char *guid;
} Api;

static fmi2Component fresh(Api *a, fmi2Type type, const char *pname, double pvalue, int init, fmi2Status *init_status) {
    fmi2Component c = a->instantiate("misuse", type, a->guid, "", &a->cb, fmi2False, fmi2False);
    fmi2ValueReference vr;
    fmi2Status s = fmi2OK;
    if (!c) return NULL;
    a->setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0);
    if (pname) {
        vr = !strcmp(pname, "max_step") ? vr_max_step : !strcmp(pname, "tau_rotor") ? vr_tau_rotor
           : !strcmp(pname, "g") ? vr_g : vr_m;
        a->set_real(c, &vr, 1, &pvalue);
    }
    if (init) {
        a->enter_init(c);
        s = a->exit_init(c);
    }
    if (init_status) *init_status = s;
    return c;
}

static int run_misuse(void *lib, const char *guid) {
    Api a;
    int failed = 0, k;
    const char *name;
    fmi2Component c, me;
    fmi2Status st;
    fmi2FMUstate state = NULL, states[100];
    fmi2ValueReference vr_u[4] = {vr_omega1, vr_omega2, vr_omega3, vr_omega4}, vr_w = vr_omega1_actual;
    fmi2ValueReference vr_h = vr_omega_hover;
    double u[4] = {210.0, 210.0, 210.0, 210.0}, w = 0.0, x = 0.0;
    size_t size = 0, i;
    fmi2Byte *bytes;
    memset(&a, 0, sizeof(a));
#define SYM(field, fname) a.field = (fname##TYPE *)dlsym(lib, #fname); if (!a.field) { fprintf(stderr, "missing %s\n", #fname); return 1; }
    SYM(instantiate, fmi2Instantiate) SYM(free_instance, fmi2FreeInstance) SYM(setup, fmi2SetupExperiment)
    SYM(enter_init, fmi2EnterInitializationMode) SYM(exit_init, fmi2ExitInitializationMode) SYM(do_step, fmi2DoStep)
    SYM(set_real, fmi2SetReal) SYM(get_real, fmi2GetReal) SYM(get_state, fmi2GetFMUstate)
    SYM(set_state, fmi2SetFMUstate) SYM(free_state, fmi2FreeFMUstate) SYM(ser_size, fmi2SerializedFMUstateSize)
    SYM(serialize, fmi2SerializeFMUstate) SYM(deserialize, fmi2DeSerializeFMUstate)
#undef SYM
    a.cb.logger = logger;
    a.cb.allocateMemory = calloc;
    a.cb.freeMemory = free;
    a.guid = guid;
    verbose = getenv("FMU_HOST_VERBOSE") != NULL;

    name = "max_step tiny";
    c = fresh(&a, fmi2CoSimulation, "max_step", 1e-12, 1, &st);
    EXPECT(c && st == fmi2OK && a.do_step(c, 0.0, 0.05, fmi2True) == fmi2Error, "doStep(0.05) not refused");
    a.free_instance(c);

    name = "max_step 1e-300";
    c = fresh(&a, fmi2CoSimulation, "max_step", 1e-300, 1, &st);
    EXPECT(c && st == fmi2OK && a.do_step(c, 0.0, 0.05, fmi2True) == fmi2Error, "doStep(0.05) not refused");
    a.free_instance(c);

    name = "huge step";
    c = fresh(&a, fmi2CoSimulation, NULL, 0.0, 1, &st);
    EXPECT(c && st == fmi2OK && a.do_step(c, 0.0, 1e6, fmi2True) == fmi2Error, "doStep(1e6) not refused");
    a.free_instance(c);

    name = "stiff rotor lag";
    c = fresh(&a, fmi2CoSimulation, "tau_rotor", 1e-4, 1, &st);
    EXPECT(c && st == fmi2OK && a.set_real(c, vr_u, 4, u) == fmi2OK, "setup");
    EXPECT(a.do_step(c, 0.0, 0.05, fmi2True) == fmi2OK && a.do_step(c, 0.05, 0.05, fmi2True) == fmi2OK, "doStep");
    EXPECT(a.get_real(c, &vr_w, 1, &w) == fmi2OK && fabs(w - 210.0) < 1e-9, "omega1_actual is not the command");
    a.free_instance(c);

    name = "negative gravity";
    c = fresh(&a, fmi2CoSimulation, "g", -9.81, 0, NULL);
    EXPECT(c && a.get_real(c, &vr_h, 1, &x) == fmi2Error, "omega_hover readable");
    a.free_instance(c);
    c = fresh(&a, fmi2CoSimulation, "g", -9.81, 1, &st);
    EXPECT(c && st == fmi2Error, "initialisation accepted");
    a.free_instance(c);

    name = "saturation warning";
    c = fresh(&a, fmi2CoSimulation, NULL, 0.0, 1, &st);
    k = n_warnings_logged;
    u[0] = 300.0;
    EXPECT(a.set_real(c, vr_u, 4, u) == fmi2Warning && n_warnings_logged == k + 1, "no warning status");
    EXPECT(a.do_step(c, 0.0, 0.05, fmi2True) == fmi2OK, "doStep");
    a.free_instance(c);

    name = "crafted state m = -1";
    c = fresh(&a, fmi2CoSimulation, NULL, 0.0, 1, &st);
    EXPECT(a.get_state(c, &state) == fmi2OK && a.ser_size(c, state, &size) == fmi2OK, "get state");
    bytes = (fmi2Byte *)calloc(size, 1);
    EXPECT(a.serialize(c, state, bytes, size) == fmi2OK, "serialize");
    {
        fmi2ValueReference vr_mass = vr_m;
        double m = 0.0;
        EXPECT(a.get_real(c, &vr_mass, 1, &m) == fmi2OK, "get m");
        for (i = 0; i + sizeof(double) <= size; i++) {
            double v;
            memcpy(&v, bytes + i, sizeof(v));
            if (v == m) { v = -1.0; memcpy(bytes + i, &v, sizeof(v)); break; }
        }
    }
    EXPECT(i + sizeof(double) <= size, "m not found in the bytes");
    EXPECT(a.deserialize(c, bytes, size, &state) == fmi2Error, "crafted state restored");
    free(bytes);
    a.free_state(c, &state);
    a.free_instance(c);

    name = "model-exchange state into co-simulation";
    me = fresh(&a, fmi2ModelExchange, NULL, 0.0, 1, &st);
    c = fresh(&a, fmi2CoSimulation, NULL, 0.0, 1, &st);
    state = NULL;
    EXPECT(me && a.get_state(me, &state) == fmi2OK && a.ser_size(me, state, &size) == fmi2OK, "get ME state");
    bytes = (fmi2Byte *)calloc(size, 1);
    EXPECT(a.serialize(me, state, bytes, size) == fmi2OK, "serialize");
    EXPECT(a.set_state(c, state) == fmi2Error, "ME state set into CS");
    a.free_state(me, &state);
    state = NULL;
    EXPECT(a.deserialize(c, bytes, size, &state) == fmi2Error && state == NULL, "ME bytes restored into CS");
    EXPECT(a.do_step(c, 0.0, 0.05, fmi2True) == fmi2OK, "instance unusable after a refused state");
    free(bytes);
    a.free_instance(me);
    a.free_instance(c);

    name = "states never freed";
    c = fresh(&a, fmi2CoSimulation, NULL, 0.0, 1, &st);
    for (k = 0; k < 100; k++) {
        states[k] = NULL;
        EXPECT(a.get_state(c, &states[k]) == fmi2OK, "get state");
    }
    a.free_instance(c); /* the FMU frees the 100 states (valgrind: 0 bytes lost) */

    printf("misuse: %d failed\n", failed);
    return failed;
}

int main(int argc, char **argv) {
    void *lib;
    int repeats = 1, timing = 0, r, k;
    const char *guid;
    fmi2CallbackFunctions cb;
    double t0 = 0, elapsed = 0;
    long steps = 0;
    if (argc < 3) { fprintf(stderr, "usage: fmu_host LIB.so GUID [REPEATS] [--time]\n"); return 2; }
    guid = argv[2];
    if (argc > 3) repeats = atoi(argv[3]);
    if (argc > 4 && !strcmp(argv[4], "--time")) timing = 1;
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 2; }
    if (argc > 3 && !strcmp(argv[3], "misuse")) {
        int failed = run_misuse(lib, guid);
        dlclose(lib);
        return failed ? 1 : 0;
    }
    {
        LOAD(fmi2Instantiate) LOAD(fmi2FreeInstance) LOAD(fmi2SetupExperiment)
        LOAD(fmi2EnterInitializationMode) LOAD(fmi2ExitInitializationMode) LOAD(fmi2DoStep)
        LOAD(fmi2SetReal) LOAD(fmi2GetReal) LOAD(fmi2Terminate)
        memset(&cb, 0, sizeof(cb));
        cb.logger = logger;
        cb.allocateMemory = calloc;
        cb.freeMemory = free;
        for (r = 0; r < repeats; r++) {
            const fmi2ValueReference vr_u[4] = {vr_omega1, vr_omega2, vr_omega3, vr_omega4}, vr_zz = vr_z;
            double u[4] = {200.0, 199.5, 200.0, 200.5}, z = 0.0, t = 0.0;
            fmi2Component c = fmi2Instantiate("host", fmi2CoSimulation, guid, "", &cb, fmi2False, fmi2False);
            fmi2Component bad;
            if (!c) { fprintf(stderr, "fmi2Instantiate failed\n"); return 1; }
            if (fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK ||
                fmi2EnterInitializationMode(c) != fmi2OK || fmi2ExitInitializationMode(c) != fmi2OK) {
                fprintf(stderr, "initialisation failed\n");
                return 1;
            }
            if (fmi2SetReal(c, vr_u, 4, u) != fmi2OK) { fprintf(stderr, "fmi2SetReal failed\n"); return 1; }
            if (timing) t0 = now();
            for (k = 0; k < 20; k++) {
                if (fmi2DoStep(c, t, 0.05, fmi2True) != fmi2OK) { fprintf(stderr, "fmi2DoStep failed\n"); return 1; }
                t += 0.05;
            }
            if (timing) { elapsed += now() - t0; steps += 20; }
            if (fmi2GetReal(c, &vr_zz, 1, &z) != fmi2OK || !(z > 9.0 && z < 11.0)) {
                fprintf(stderr, "unexpected z = %g\n", z);
                return 1;
            }
            fmi2Terminate(c);
            fmi2FreeInstance(c);
            /* the error path: a refused call, then a clean free */
            bad = fmi2Instantiate("bad", fmi2CoSimulation, guid, "", &cb, fmi2False, fmi2False);
            if (!bad) return 1;
            if (fmi2DoStep(bad, 0.0, 0.05, fmi2True) != fmi2Error) { fprintf(stderr, "doStep before init accepted\n"); return 1; }
            fmi2FreeInstance(bad);
        }
        if (n_errors_logged != repeats) {
            fprintf(stderr, "expected %d logged errors, got %d\n", repeats, n_errors_logged);
            return 1;
        }
        if (timing)
            printf("plant cost per 50 ms doStep: %.3f us (%.1f ns per 1 ms RK4 sub-step)\n",
                   1e6 * elapsed / steps, 1e9 * elapsed / (steps * 50.0));
        printf("ok: %d repeats\n", repeats);
    }
    dlclose(lib);
    return 0;
}
