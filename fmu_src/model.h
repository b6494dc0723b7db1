/* Quadrotor plant core: parameters, state, the instance and everything the FMI layers share.
 * No FMI header and no FMI version here: fmi2Functions.c and fmi3Functions.c map their API
 * onto these types and functions. The physics lives in model.c, the instance in instance.c. */
#ifndef QUADROTOR_MODEL_H
#define QUADROTOR_MODEL_H

#include <stddef.h>

/* Only the FMI API is exported, whichever build system compiles the sources. */
#if defined(__GNUC__) && !defined(_WIN32)
#pragma GCC visibility push(hidden)
#endif

#include "variables.h" /* value references, names, kinds, defaults: generated from one table */

#define NX 12 /* rigid-body states, in the paper's order */
#define NU 4  /* rotor speeds */
/* A doStep needing more RK4 sub-steps than this is refused (max_step tiny or h huge). */
#define MAX_SUBSTEPS 1000000.0

/* Status of every call, in the order (and with the values) both FMI versions use. */
typedef enum { StatusOK = 0, StatusWarning, StatusDiscard, StatusError, StatusFatal } Status;

typedef enum { ModelExchange = 0, CoSimulation = 1 } InterfaceType;

typedef enum {
    StateInstantiated = 1 << 0,
    StateInitializationMode = 1 << 1,
    StateStepMode = 1 << 2,           /* CS after initialisation (FMI 2.0: "step complete") */
    StateEventMode = 1 << 3,          /* ME */
    StateContinuousTimeMode = 1 << 4, /* ME */
    StateTerminated = 1 << 5,
    StateError = 1 << 6
} ModelState;

/* one double per parameter of the table, named as there */
typedef struct {
#define X(name) double name;
    FOR_EACH_PARAMETER(X)
#undef X
} Parameters;

/* Everything that a saved FMU state must hold, and nothing that points outside it. */
typedef struct {
    double time;
    double x[NX];
    double omega_cmd[NU];
    double omega_act[NU];   /* rotor state when tau_rotor > 0 */
    double F_ext[3];
    double tau_ext[3];
    Parameters p;
    int saturated[NU];      /* last reported saturation of each rotor (-1, 0, 1), to log changes */
    int state;              /* a ModelState */
} ModelData;

/* How the FMI layer receives messages, and allocates and frees memory. */
typedef void (*LogCallback)(void *env, const char *instanceName, Status status, const char *category,
                            const char *message);
typedef void *(*AllocateCallback)(size_t n, size_t size);
typedef void (*FreeCallback)(void *p);

typedef struct SavedState SavedState;

typedef struct {
    ModelData data;
    InterfaceType type;
    char *instanceName; /* owned copy */
    void *env;
    LogCallback log;
    AllocateCallback allocate;
    FreeCallback free;
    int logWarnings, logErrors, logCalls;
    SavedState *states;     /* FMU states not yet freed by the importer: freed with the instance */
    char num[8][32];        /* ring of formatted numbers for the messages */
    int inum;
} ModelInstance;

/* ---- life cycle and logging ---- */
ModelInstance *model_new(const char *instanceName, InterfaceType type, void *env, LogCallback log,
                         AllocateCallback allocate, FreeCallback free, int loggingOn);
void model_delete(ModelInstance *c);
void model_reset(ModelInstance *c);
const char *model_state_name(int state);
/* Shortest decimal text of v that reads back as v (15 to 17 digits). */
const char *model_num(ModelInstance *c, double v);
void model_log(ModelInstance *c, Status status, const char *category, const char *fmt, ...);
/* Log an error, enter the error state and return StatusError. */
Status model_error(ModelInstance *c, const char *fmt, ...);
Status model_set_debug_logging(ModelInstance *c, const char *f, int on, size_t n, const char *const categories[]);

/* ---- the call sequence the FMI versions share ---- */
Status model_setup(ModelInstance *c, const char *f, double startTime, int stopTimeDefined, double stopTime);
Status model_exit_initialization(ModelInstance *c, const char *f);
Status model_get_reals(ModelInstance *c, const char *f, const unsigned int vr[], size_t n, double value[]);
/* Returns StatusWarning (with a logged warning) when a rotor command starts to saturate. */
Status model_set_reals(ModelInstance *c, const char *f, const unsigned int vr[], size_t n, const double value[]);
Status model_do_step(ModelInstance *c, const char *f, double t, double h);

/* ---- model exchange ---- */
Status model_set_time(ModelInstance *c, const char *f, double time);
Status model_get_derivatives(ModelInstance *c, const char *f, double dx[], size_t n);
Status model_get_states(ModelInstance *c, const char *f, double x[], size_t n);
Status model_set_states(ModelInstance *c, const char *f, const double x[], size_t n);
Status model_get_nominals(ModelInstance *c, const char *f, double x[], size_t n);
Status model_completed_integrator_step(ModelInstance *c, const char *f);

/* ---- FMU state: opaque to the FMI layers ---- */
Status model_get_fmu_state(ModelInstance *c, const char *f, void **state);
Status model_set_fmu_state(ModelInstance *c, const char *f, const void *state);
Status model_free_fmu_state(ModelInstance *c, const char *f, void **state);
size_t model_serialized_size(void);
Status model_serialize(ModelInstance *c, const char *f, const void *state, unsigned char *buf, size_t size);
Status model_deserialize(ModelInstance *c, const char *f, const unsigned char *buf, size_t size, void **state);

/* ---- the physics (model.c) ---- */
static inline double model_clamp(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }
void model_set_defaults(ModelData *d);
double model_omega_hover(const Parameters *p);
double *model_parameter_slot(Parameters *p, unsigned int vr);
/* NULL when the parameters are physical, else a message (in buf) naming the offending one. */
const char *model_check_parameters(ModelInstance *c, const Parameters *p, char *buf, size_t len);
/* NULL when the state is finite and away from the Euler-angle singularity, else a message. */
const char *model_check_state(ModelInstance *c, const double *x, char *buf, size_t len);
/* RK4 sub-steps a doStep of length h needs (a double: checked before any conversion). */
double model_substeps(const ModelData *d, double h);
/* Advance the instance's state by h; NULL, or a message where the state left the valid region. */
const char *model_integrate(ModelInstance *c, double h, char *buf, size_t len);
/* Forward-mode dual numbers: v + d eps with eps^2 = 0, so f(v + d eps) = f(v) + f'(v) d eps. */
typedef struct { double v, d; } Dual;
static inline Dual model_constant(double v) { Dual r; r.v = v; r.d = 0.0; return r; }
/* model_derivatives, statement for statement, on dual numbers. */
void model_derivatives_dual(const ModelData *d, const Dual *x, const Dual *omega, const Dual *F_ext,
                            const Dual *tau_ext, Dual *dx);
/* Saturated rotor speeds acting on the body: the command, or the lagged rotor state. */
void model_effective_rotor(const ModelData *d, const double *omega_act, double *omega);
/* Rigid-body derivative f(xi, omega) with the disturbances of d, paper eq. (1). */
void model_derivatives(const ModelData *d, const double *x, const double *omega, double *dx);

/* ---- directional derivatives (forward mode, exact) ----
 * d(unknowns) = J d(knowns): unknowns are states, state derivatives (accelerations) or the
 * rotor outputs; knowns are states or inputs. */
Status model_directional_derivative(ModelInstance *c, const char *f, const unsigned int unknowns[], size_t nu,
                                    const unsigned int knowns[], size_t nk, const double seed[], double out[]);

#if defined(__GNUC__) && !defined(_WIN32)
#pragma GCC visibility pop
#endif

#endif
