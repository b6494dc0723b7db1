/* A minimal FMI 3.0 importer: dlopen the plant, fly 1 s of co-simulation at 50 ms, then the
 * hostile-importer cases; each repeat instantiates and frees, so a leak checker sees every path.
 *
 *   fmu_host3 LIB.so TOKEN [REPEATS]
 *
 * Exit status 0 = all fine. Value references come from the FMU's sources/variables.h. */
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#include "variables.h"

static int n_errors = 0, n_warnings = 0, failed = 0;
static const char *name = "";

static void logger(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    (void)env; (void)category;
    if (status >= fmi3Error) n_errors++;
    if (status == fmi3Warning) n_warnings++;
    if (getenv("FMU_HOST_VERBOSE")) fprintf(stderr, "  [%d] %s\n", (int)status, message);
}

#define EXPECT(cond, what) do { if (!(cond)) { fprintf(stderr, "FAIL %s: %s\n", name, what); failed++; } } while (0)
#define SYM(T, f) T *f = (T *)dlsym(lib, #f); if (!f) { fprintf(stderr, "missing %s\n", #f); return 2; }

int main(int argc, char **argv) {
    void *lib;
    int repeats = 1, r, k;
    const char *token;
    if (argc < 3) { fprintf(stderr, "usage: fmu_host3 LIB.so TOKEN [REPEATS]\n"); return 2; }
    token = argv[2];
    if (argc > 3) repeats = atoi(argv[3]);
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 2; }
    {
        SYM(fmi3InstantiateCoSimulationTYPE, fmi3InstantiateCoSimulation)
        SYM(fmi3InstantiateModelExchangeTYPE, fmi3InstantiateModelExchange)
        SYM(fmi3FreeInstanceTYPE, fmi3FreeInstance)
        SYM(fmi3EnterInitializationModeTYPE, fmi3EnterInitializationMode)
        SYM(fmi3ExitInitializationModeTYPE, fmi3ExitInitializationMode)
        SYM(fmi3DoStepTYPE, fmi3DoStep)
        SYM(fmi3SetFloat64TYPE, fmi3SetFloat64)
        SYM(fmi3GetFloat64TYPE, fmi3GetFloat64)
        SYM(fmi3GetFMUStateTYPE, fmi3GetFMUState)
        SYM(fmi3SetFMUStateTYPE, fmi3SetFMUState)
        SYM(fmi3FreeFMUStateTYPE, fmi3FreeFMUState)
        SYM(fmi3SerializedFMUStateSizeTYPE, fmi3SerializedFMUStateSize)
        SYM(fmi3SerializeFMUStateTYPE, fmi3SerializeFMUState)
        SYM(fmi3DeserializeFMUStateTYPE, fmi3DeserializeFMUState)
        SYM(fmi3GetDirectionalDerivativeTYPE, fmi3GetDirectionalDerivative)
        for (r = 0; r < repeats; r++) {
            const fmi3ValueReference vr_u[4] = {vr_omega1, vr_omega2, vr_omega3, vr_omega4};
            fmi3ValueReference vr1;
            fmi3Boolean ev, term, early;
            fmi3Float64 last, u[4] = {200.0, 199.5, 200.0, 200.5}, z = 0.0, t = 0.0, v;
            fmi3FMUState st = NULL, states[20];
            size_t size = 0, i;
            fmi3Byte *bytes;
            fmi3Instance c, me;

            name = "fly 1 s";
            c = fmi3InstantiateCoSimulation("host", token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                                            NULL, logger, NULL);
            if (!c) { fprintf(stderr, "fmi3InstantiateCoSimulation failed\n"); return 1; }
            EXPECT(fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0) == fmi3OK, "enter init");
            EXPECT(fmi3ExitInitializationMode(c) == fmi3OK, "exit init");
            EXPECT(fmi3SetFloat64(c, vr_u, 4, u, 4) == fmi3OK, "set");
            for (k = 0; k < 20; k++, t += 0.05)
                EXPECT(fmi3DoStep(c, t, 0.05, fmi3True, &ev, &term, &early, &last) == fmi3OK, "doStep");
            vr1 = vr_z;
            EXPECT(fmi3GetFloat64(c, &vr1, 1, &z, 1) == fmi3OK && z > 9.0 && z < 11.0, "z");

            name = "huge step";
            EXPECT(fmi3DoStep(c, t, 1e6, fmi3True, &ev, &term, &early, &last) == fmi3Error && term, "not refused");
            fmi3FreeInstance(c);

            name = "max_step tiny";
            c = fmi3InstantiateCoSimulation("host", token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                                            NULL, logger, NULL);
            vr1 = vr_max_step; v = 1e-300;
            EXPECT(fmi3SetFloat64(c, &vr1, 1, &v, 1) == fmi3OK, "set");
            fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0);
            EXPECT(fmi3ExitInitializationMode(c) == fmi3OK, "exit init");
            EXPECT(fmi3DoStep(c, 0.0, 0.05, fmi3True, &ev, &term, &early, &last) == fmi3Error, "not refused");
            fmi3FreeInstance(c);

            name = "negative gravity";
            c = fmi3InstantiateCoSimulation("host", token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                                            NULL, logger, NULL);
            vr1 = vr_g; v = -9.81;
            EXPECT(fmi3SetFloat64(c, &vr1, 1, &v, 1) == fmi3OK, "set");
            fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0);
            EXPECT(fmi3ExitInitializationMode(c) == fmi3Error, "accepted");
            fmi3FreeInstance(c);

            name = "model-exchange state into co-simulation; crafted mass";
            me = fmi3InstantiateModelExchange("me", token, "", fmi3False, fmi3False, NULL, logger);
            c = fmi3InstantiateCoSimulation("cs", token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                                            NULL, logger, NULL);
            fmi3EnterInitializationMode(me, fmi3False, 0.0, 0.0, fmi3False, 0.0);
            fmi3ExitInitializationMode(me);
            fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0);
            fmi3ExitInitializationMode(c);
            {   /* the directional derivative of z_ddot along omega1 is 2 b omega1 / m > 0 */
                fmi3ValueReference unk = vr_z_ddot, kn = vr_omega1;
                fmi3Float64 seed = 1.0, dz = 0.0;
                EXPECT(fmi3GetDirectionalDerivative(me, &unk, 1, &kn, 1, &seed, 1, &dz, 1) == fmi3OK && dz > 0.0,
                       "directional derivative");
            }
            EXPECT(fmi3GetFMUState(me, &st) == fmi3OK && fmi3SerializedFMUStateSize(me, st, &size) == fmi3OK, "get");
            bytes = (fmi3Byte *)calloc(size, 1);
            EXPECT(fmi3SerializeFMUState(me, st, bytes, size) == fmi3OK, "serialize");
            EXPECT(fmi3SetFMUState(c, st) == fmi3Error, "ME state set into CS");
            fmi3FreeFMUState(me, &st);
            st = NULL;
            EXPECT(fmi3DeserializeFMUState(c, bytes, size, &st) == fmi3Error && st == NULL, "ME bytes into CS");
            EXPECT(fmi3DoStep(c, 0.0, 0.05, fmi3True, &ev, &term, &early, &last) == fmi3OK,
                   "instance unusable after a refused state");
            free(bytes);
            fmi3FreeInstance(c);
            c = fmi3InstantiateCoSimulation("cs", token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                                            NULL, logger, NULL);
            fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0);
            fmi3ExitInitializationMode(c);
            EXPECT(fmi3GetFMUState(c, &st) == fmi3OK && fmi3SerializedFMUStateSize(c, st, &size) == fmi3OK, "get");
            bytes = (fmi3Byte *)calloc(size, 1);
            fmi3SerializeFMUState(c, st, bytes, size);
            vr1 = vr_m;
            fmi3GetFloat64(c, &vr1, 1, &v, 1);
            for (i = 0; i + sizeof(double) <= size; i++) {
                double x;
                memcpy(&x, bytes + i, sizeof(x));
                if (x == v) { x = -1.0; memcpy(bytes + i, &x, sizeof(x)); break; }
            }
            EXPECT(fmi3DeserializeFMUState(c, bytes, size, &st) == fmi3Error, "crafted m = -1 restored");
            free(bytes);
            fmi3FreeInstance(me);

            name = "states never freed";
            for (k = 0; k < 20; k++) {
                states[k] = NULL;
                EXPECT(fmi3GetFMUState(c, &states[k]) == fmi3OK, "get state");
            }
            fmi3FreeInstance(c); /* frees the 20 states and st */
        }
        if (n_errors != 6 * repeats) {
            fprintf(stderr, "expected %d logged errors, got %d\n", 6 * repeats, n_errors);
            failed++;
        }
    }
    dlclose(lib);
    printf("fmi3 host: %d repeats, %d failed\n", repeats, failed);
    return failed ? 1 : 0;
}
