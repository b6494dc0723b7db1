/* A minimal FMI 2.0 co-simulation importer: dlopen the plant, instantiate, initialise,
 * step 1 s at 50 ms, free. Shows the FMU runs outside Python.
 *
 *   fmu_host LIB.so GUID [REPEATS] [--time]
 *
 * Each repeat also provokes one refused call (doStep before initialisation) and frees the
 * instance afterwards, so that a leak checker sees the error path too. With --time it
 * prints the plant's cost per 50 ms doStep (1 ms RK4 sub-steps). Exit status 0 = all fine. */
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "fmi2Functions.h"

static int n_errors_logged = 0;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    (void)env; (void)name; (void)category; (void)message;
    if (status >= fmi2Error) n_errors_logged++;
}

#define LOAD(name) name##TYPE *name = (name##TYPE *)dlsym(lib, #name); \
    if (!name) { fprintf(stderr, "missing symbol %s\n", #name); return 2; }

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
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
    {
        LOAD(fmi2Instantiate) LOAD(fmi2FreeInstance) LOAD(fmi2SetupExperiment)
        LOAD(fmi2EnterInitializationMode) LOAD(fmi2ExitInitializationMode) LOAD(fmi2DoStep)
        LOAD(fmi2SetReal) LOAD(fmi2GetReal) LOAD(fmi2Terminate)
        memset(&cb, 0, sizeof(cb));
        cb.logger = logger;
        cb.allocateMemory = calloc;
        cb.freeMemory = free;
        for (r = 0; r < repeats; r++) {
            const fmi2ValueReference vr_u[4] = {19, 20, 21, 22}, vr_z = 5;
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
            if (fmi2GetReal(c, &vr_z, 1, &z) != fmi2OK || !(z > 9.0 && z < 11.0)) {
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
