/* Quadrotor plant: parameters, state, value references and the shared instance
 * struct. The equations live in model.c; the FMI call sequence in fmi2Functions.c. */
#ifndef QUADROTOR_MODEL_H
#define QUADROTOR_MODEL_H

#include <stddef.h>
#include "fmi2Functions.h"

/* Only the fmi2* API is exported, whichever build system compiles the sources. */
#if defined(__GNUC__) && !defined(_WIN32)
#pragma GCC visibility push(hidden)
#endif

#define MODEL_IDENTIFIER "Quadrotor"
#define INSTANTIATION_TOKEN "{8f10679a-cefb-541f-9a5d-0a0d0c0f0001}"

#define NX 12  /* rigid-body states, in the paper's order */
#define NU 4   /* rotor speeds */

/* Value references: one table, mirrored by modelDescription.xml (a test checks it). */
typedef enum {
    vr_time = 0,
    /* states (outputs, initial="exact": the initial state is settable) */
    vr_x = 1, vr_x_dot, vr_y, vr_y_dot, vr_z, vr_z_dot,
    vr_phi, vr_phi_dot, vr_theta, vr_theta_dot, vr_psi, vr_psi_dot, /* 12 */
    /* accelerations: derivatives of the velocity states */
    vr_x_ddot = 13, vr_y_ddot, vr_z_ddot, vr_phi_ddot, vr_theta_ddot, vr_psi_ddot, /* 18 */
    /* rotor speed commands */
    vr_omega1 = 19, vr_omega2, vr_omega3, vr_omega4, /* 22 */
    /* disturbances: force in the inertial frame, torque in the body frame */
    vr_F_ext_x = 23, vr_F_ext_y, vr_F_ext_z, vr_tau_ext_phi, vr_tau_ext_theta, vr_tau_ext_psi, /* 28 */
    /* rotor speeds acting on the body (after saturation and lag) */
    vr_omega1_actual = 29, vr_omega2_actual, vr_omega3_actual, vr_omega4_actual, /* 32 */
    /* parameters */
    vr_m = 33, vr_l, vr_b, vr_d, vr_Ixx, vr_Iyy, vr_Izz, vr_Jr, vr_g,
    vr_A_x, vr_A_y, vr_A_z, vr_omega_max, vr_tau_rotor, vr_max_step, /* 47 */
    /* calculated parameter */
    vr_omega_hover = 48,
    N_VARIABLES = 49
} ValueReference;

typedef enum {
    kind_unknown = 0,
    kind_independent,   /* time */
    kind_state,         /* settable before the end of initialisation */
    kind_calculated,    /* read only */
    kind_input,         /* settable at any time after instantiation */
    kind_parameter,     /* fixed: settable before the end of initialisation */
    kind_calculated_parameter
} VariableKind;

typedef struct {
    double m, l, b, d;
    double Ixx, Iyy, Izz, Jr, g;
    double A_x, A_y, A_z;
    double omega_max, tau_rotor, max_step;
} Parameters;

typedef enum {
    modelInstantiated = 1 << 0,
    modelInitializationMode = 1 << 1,
    modelStepComplete = 1 << 2,      /* CS: slave initialised */
    modelEventMode = 1 << 3,         /* ME */
    modelContinuousTimeMode = 1 << 4, /* ME */
    modelTerminated = 1 << 5,
    modelError = 1 << 6
} ModelState;

/* Everything that a saved FMU state must hold, and nothing that points outside it. */
typedef struct {
    double time;
    double x[NX];
    double omega_cmd[NU];
    double omega_act[NU];   /* rotor state when tau_rotor > 0 */
    double F_ext[3];
    double tau_ext[3];
    Parameters p;
    int saturated[NU];      /* last reported saturation of each rotor, to log transitions */
    ModelState state;
} ModelData;

typedef struct {
    ModelData data;
    fmi2Type type;
    fmi2String instanceName;  /* owned copy */
    const fmi2CallbackFunctions *functions;
    int logWarnings, logErrors, logCalls;
} ModelInstance;

void model_set_defaults(ModelData *d);
VariableKind model_variable_kind(fmi2ValueReference vr);
const char *model_variable_name(fmi2ValueReference vr);
/* Read a variable; the accelerations are computed from the current state and inputs. */
int model_get_real(const ModelData *d, fmi2ValueReference vr, double *value);
/* Store a value; the caller has checked kind, call sequence and finiteness. */
int model_set_real(ModelData *d, fmi2ValueReference vr, double value);
/* Returns NULL when the parameters are physical, else a message naming the offending one. */
const char *model_check_parameters(const Parameters *p, char *buf, size_t len);
/* Returns NULL when the state is finite and away from the Euler-angle singularity. */
const char *model_check_state(const double *x, char *buf, size_t len);
/* Saturated rotor speeds acting on the body: the command, or the lagged rotor state. */
void model_effective_rotor(const ModelData *d, const double *omega_act, double *omega);
/* Rigid-body derivative f(xi, omega) with the disturbances of d. */
void model_derivatives(const ModelData *d, const double *x, const double *omega, double *dx);
/* Integrate over [t, t+h] with RK4 sub-steps no longer than max_step; returns NULL, or a
 * message (in buf) when the state leaves the valid region, where the integration stops. */
const char *model_integrate(ModelData *d, double h, char *buf, size_t len);

#if defined(__GNUC__) && !defined(_WIN32)
#pragma GCC visibility pop
#endif

#endif
