/* A minimal FMI 2.0 importer for the controller FMU: dlopen, instantiate, initialise, feed
 * recorded inputs (one row of NIN doubles per sample: the 12 states then the 4 references) and
 * collect the 4 commands, timing each doStep. No Python involved.
 *
 *   ctrl_host LIB.so GUID INPUTS.bin NIN OUTPUTS.bin [REPEATS]
 *
 * Writes the commands (4 doubles per sample) to OUTPUTS.bin and prints the doStep time
 * (median and max over all samples and repeats). Each repeat also provokes the refused calls
 * (doStep before initialisation, a NaN input) and frees every instance, so that a leak checker
 * sees the error paths too. Exit status 0 = all fine. */
#include <dlfcn.h>
#include <math.h>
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

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    void *lib;
    int nin, repeats = 1, r, i, status = 0;
    long n, k;
    double *in = NULL, *out = NULL, *times = NULL, *first = NULL, t, mean = 0.0;
    FILE *f;
    fmi2CallbackFunctions cb;
    fmi2ValueReference vr_in[64], vr_out[4] = {0, 0, 0, 0};
    if (argc < 6) { fprintf(stderr, "usage: ctrl_host LIB.so GUID INPUTS.bin NIN OUTPUTS.bin [REPEATS]\n"); return 2; }
    nin = atoi(argv[4]);
    if (nin < 1 || nin > 64) { fprintf(stderr, "NIN = %d: allowed 1..64\n", nin); return 2; }
    if (argc > 6) repeats = atoi(argv[6]);
    f = fopen(argv[3], "rb");
    if (!f) { fprintf(stderr, "cannot open %s\n", argv[3]); return 2; }
    fseek(f, 0, SEEK_END);
    n = ftell(f) / (long)(sizeof(double) * nin);
    fseek(f, 0, SEEK_SET);
    in = malloc(sizeof(double) * nin * (n > 0 ? n : 1));
    out = malloc(sizeof(double) * 4 * (n > 0 ? n : 1));
    times = malloc(sizeof(double) * (n > 0 ? n : 1) * repeats);
    first = times;
    if (!in || !out || !times || n < 1 || fread(in, sizeof(double) * nin, (size_t)n, f) != (size_t)n) {
        fprintf(stderr, "cannot read %s\n", argv[3]);
        fclose(f);
        free(in); free(out); free(times);
        return 2;
    }
    fclose(f);
    for (i = 0; i < nin; i++) vr_in[i] = (fmi2ValueReference)i;   /* inputs come first */
    for (i = 0; i < 4; i++) vr_out[i] = (fmi2ValueReference)(nin + i);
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
        for (r = 0; r < repeats && !status; r++) {
            fmi2Component c = fmi2Instantiate("host", fmi2CoSimulation, argv[2], "", &cb, fmi2False, fmi2False);
            fmi2Component bad;
            double nan_value = NAN;
            if (!c) { fprintf(stderr, "fmi2Instantiate failed\n"); status = 1; break; }
            if (fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK ||
                fmi2EnterInitializationMode(c) != fmi2OK || fmi2ExitInitializationMode(c) != fmi2OK) {
                fprintf(stderr, "initialisation failed\n");
                status = 1;
            }
            t = 0.0;
            for (k = 0; k < n && !status; k++) {
                double t0, h = 0.0;
                if (fmi2SetReal(c, vr_in, (size_t)nin, in + k * nin) != fmi2OK) { status = 1; break; }
                t0 = now();
                if (fmi2DoStep(c, t, 0.05, fmi2True) != fmi2OK) { fprintf(stderr, "doStep failed\n"); status = 1; break; }
                h = now() - t0;
                times[r * n + k] = h;
                if (fmi2GetReal(c, vr_out, 4, out + 4 * k) != fmi2OK) { status = 1; break; }
                t += 0.05;
            }
            fmi2Terminate(c);
            fmi2FreeInstance(c);
            /* the error paths: doStep before initialisation, then a NaN input; clean frees */
            bad = fmi2Instantiate("bad", fmi2CoSimulation, argv[2], "", &cb, fmi2False, fmi2False);
            if (!bad) { status = 1; break; }
            if (fmi2DoStep(bad, 0.0, 0.05, fmi2True) != fmi2Error) { fprintf(stderr, "doStep before init accepted\n"); status = 1; }
            fmi2FreeInstance(bad);
            bad = fmi2Instantiate("bad", fmi2CoSimulation, argv[2], "", &cb, fmi2False, fmi2False);
            if (!bad) { status = 1; break; }
            if (fmi2SetReal(bad, vr_in, 1, &nan_value) != fmi2Error) { fprintf(stderr, "NaN input accepted\n"); status = 1; }
            fmi2FreeInstance(bad);
        }
        if (!status && n_errors_logged != 2 * repeats) {
            fprintf(stderr, "expected %d logged errors, got %d\n", 2 * repeats, n_errors_logged);
            status = 1;
        }
    }
    if (!status) {
        f = fopen(argv[5], "wb");
        if (!f || fwrite(out, sizeof(double) * 4, (size_t)n, f) != (size_t)n) status = 1;
        if (f) fclose(f);
        double t_first = first[0];
        for (k = 0; k < n * repeats; k++) mean += times[k] / (double)(n * repeats);
        qsort(times, (size_t)(n * repeats), sizeof(double), cmp);
        printf("controller doStep: median %.3f us, p99 %.3f us, max %.3f us, mean %.3f us, first %.3f us "
               "over %ld samples\n", 1e6 * times[n * repeats / 2], 1e6 * times[(n * repeats * 99) / 100],
               1e6 * times[n * repeats - 1], 1e6 * mean, 1e6 * t_first, n * repeats);
    }
    free(in); free(out); free(times);
    dlclose(lib);
    return status;
}
