/* The loop around the MPC's QP, at run-time sizes: the steady-state Kalman filter of the
 * disturbance-augmented state (controller.estimator) and the offset-free wrapper's yaw frame,
 * input target and virtual input (controller.offset_free.LoopController). The controller FMU
 * calls them with its exported data (controller.c); the Python controller calls the same
 * functions through ctypes (controller.loop_native), so both run one implementation. */
#ifndef QUADMPC_LOOP_H
#define QUADMPC_LOOP_H

typedef struct {
    int n_a, n_y, n_u;       /* estimate [xi; d], measured states, inputs */
    int n_pairs;             /* (x, y)-component pairs of the estimate turned by the measured psi */
    const int *pairs;        /* 2 n_pairs indices; a pair inside the first n_y turns the measurement too */
    int yaw_index;           /* psi in the measurement, or -1: no yaw frame */
    const double *W;         /* n_a x (n_a + n_u + n_y), row-major: [A_L, B_L, L] */
    const double *x_eq;      /* n_a: the estimate's hover values */
    const double *y_eq;      /* n_y: the measurement's */
    const double *u_eq;      /* n_u */
    double omega_h;          /* > 0: the model's input is the virtual nu = (w^2 + w_h^2) / (2 w_h) */
} KalmanData;

/* One filter step: s (n_a, deviations, inertial frame) from the measurement y (n_y, absolute) and
 * the rotor speeds applied since the last step u (n_u); x = x_eq + s. A steady-state filter in
 * predict-then-correct form (A, B, C, L) is this with W = [(I - L C) A, (I - L C) B, L]. */
void kf_update(const KalmanData *K, double *s, const double *y, const double *u, double *x);

typedef struct {
    int n, n_u, n_ref;       /* the MPC's state (12, or 18 with the disturbances), inputs, references */
    int yaw;                 /* turn state and reference into the frame of the state's psi (index 10) */
    int n_pairs;
    const int *pairs;        /* 2 n_pairs indices into the state */
    int n_d;                 /* > 0: input target u_s - u_eq = Md x[n - n_d ..], pulled inside [t_lo, t_hi] */
    const double *Md;        /* n_u x n_d, row-major */
    const double *t_lo, *t_hi;
    int scaled_from;         /* the state entries from here on scale with the target's pull-back factor */
    double omega_h;          /* > 0: the MPC works on nu; the output is w = sqrt(2 w_h nu - w_h^2) */
    double u_min, u_max;     /* the MPC's input bounds: a fallback move plus the target is clipped to them */
} LoopData;

/* Before the MPC: the state x (n) and reference r (n_ref, held) seen from the yaw frame into xr,
 * rr (the psi reference the short way from psi), and the input target du_s (n_u, zeros without). */
void loop_pre(const LoopData *L, const double *x, const double *r, double *xr, double *rr, double *du_s);
/* After the MPC's move v_mpc (n_u, in its input): v = v_mpc + du_s (clipped when the MPC fell
 * back on its previous plan) and the rotor speeds w (n_u). */
void loop_post(const LoopData *L, const double *v_mpc, const double *du_s, int fallback, double *v, double *w);

#endif
