/* The FMI-version-neutral instance of an FMU built from ctrl_src/: life cycle, call-sequence
 * checks, logging, variable access and the sampling of doStep around one block (block.h). The
 * FMI 2.0 and 3.0 layers (fmi2Functions.c, fmi3Functions.c) only map their types onto it.
 *
 * Sampling: the block computes at t_k = t0 + k tau_s exactly, whatever the communication step.
 * A block with inputs computes the samples t_k in [t, t + h) of doStep(t, h) on the inputs set
 * for t (zero-order hold: one doStep over several samples computes each of them on the same
 * inputs), and its outputs at t + h are those of the last sample taken; a block without inputs
 * (the signal source) takes the samples in (t, t + h], so its outputs at t + h are its values at
 * t + h. A sample within 1e-9 tau_s of a step's end belongs to the step that starts there. */
#ifndef QUADMPC_INSTANCE_H
#define QUADMPC_INSTANCE_H

#include <stddef.h>
#include "block.h"

/* status codes: the same numbers in FMI 2.0 and 3.0 */
#define ST_OK 0
#define ST_WARNING 1
#define ST_DISCARD 2
#define ST_ERROR 3

typedef enum {
    stInstantiated = 1 << 0, stInitializationMode = 1 << 1, stStepMode = 1 << 2,
    stTerminated = 1 << 3, stError = 1 << 4
} InstState;

#define ST_ANY (stInstantiated | stInitializationMode | stStepMode | stTerminated | stError)
#define ST_GET (stInitializationMode | stStepMode | stTerminated | stError)
#define ST_SET_INPUT (stInstantiated | stInitializationMode | stStepMode)

typedef void (*InstLog)(const void *env, const char *name, int status, const char *category, const char *message);
typedef void *(*InstAlloc)(const void *env, size_t n);
typedef void (*InstRelease)(const void *env, void *p);

typedef struct {
    const void *env;                   /* the layer's callbacks */
    InstLog log;
    InstRelease release;
    char *name;
    int state;
    int log_errors, log_warnings, log_calls;
    double start_time, time;
    long sample;                       /* index of the next sample */
    Block *block;                      /* in the same allocation, after the name */
} Instance;

/* NULL when out of memory; the instance and its block are one allocation of alloc. */
Instance *inst_new(const char *name, const void *env, InstLog log, InstAlloc alloc, InstRelease release,
                   int logging_on);
void inst_free(Instance *c);
/* 1 when c is not NULL and in one of the states of mask; else 0 (logged, the instance in Error). */
int inst_allowed(Instance *c, const char *fn, int mask);
/* Log an error and put the instance into the Error state; returns ST_ERROR. */
int inst_error(Instance *c, const char *fmt, ...);
/* Log an error and leave the instance as it was (a refused optional feature); returns ST_ERROR. */
int inst_refuse(Instance *c, const char *fmt, ...);
void inst_log(Instance *c, int status, const char *category, const char *fmt, ...);
/* Log through the layer's callback before any instance exists. */
void inst_log_early(const void *env, InstLog log, const char *name, const char *fmt, ...);

int inst_set_debug_logging(Instance *c, const char *fn, int on, size_t n, const char *const cats[]);
int inst_setup(Instance *c, const char *fn, double start, int stop_defined, double stop);
int inst_enter_initialization(Instance *c, const char *fn);
int inst_exit_initialization(Instance *c, const char *fn);
int inst_terminate(Instance *c, const char *fn);
int inst_reset(Instance *c, const char *fn);
int inst_get_real(Instance *c, const char *fn, const unsigned int vr[], size_t n, double v[]);
int inst_set_real(Instance *c, const char *fn, const unsigned int vr[], size_t n, const double v[]);
int inst_get_integer(Instance *c, const char *fn, const unsigned int vr[], size_t n, int v[]);
int inst_set_integer(Instance *c, const char *fn, const unsigned int vr[], size_t n);
int inst_get_boolean(Instance *c, const char *fn, const unsigned int vr[], size_t n, int v[]);
int inst_set_boolean(Instance *c, const char *fn, const unsigned int vr[], size_t n, const int v[]);
/* A variable type this FMU does not have (strings, ...): n == 0 is fine, else an error. */
int inst_no_such_type(Instance *c, const char *fn, const unsigned int vr[], size_t n, const char *type);
int inst_do_step(Instance *c, const char *fn, double t, double h);

#endif
