/* Value references, names and kinds of the plant's variables. */
#ifndef QUADROTOR_VARIABLES_H
#define QUADROTOR_VARIABLES_H

#define MODEL_IDENTIFIER "Quadrotor"
#define INSTANTIATION_TOKEN "{8f10679a-cefb-541f-9a5d-0a0d0c0f0001}"

typedef enum {
    vr_time = 0,
    vr_x = 1, vr_x_dot, vr_y, vr_y_dot, vr_z, vr_z_dot,
    vr_phi, vr_phi_dot, vr_theta, vr_theta_dot, vr_psi, vr_psi_dot,
    vr_x_ddot = 13, vr_y_ddot, vr_z_ddot, vr_phi_ddot, vr_theta_ddot, vr_psi_ddot,
    vr_omega1 = 19, vr_omega2, vr_omega3, vr_omega4,
    vr_F_ext_x = 23, vr_F_ext_y, vr_F_ext_z, vr_tau_ext_phi, vr_tau_ext_theta, vr_tau_ext_psi,
    vr_omega1_actual = 29, vr_omega2_actual, vr_omega3_actual, vr_omega4_actual,
    vr_m = 33, vr_l, vr_b, vr_d, vr_Ixx, vr_Iyy, vr_Izz, vr_Jr, vr_g,
    vr_A_x, vr_A_y, vr_A_z, vr_omega_max, vr_tau_rotor, vr_max_step,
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

#endif
