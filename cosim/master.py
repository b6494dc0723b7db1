"""The fixed-step master algorithm: at each tau_s read the plant's 12 states, add the
scenario's measurement noise, update the estimator (if any), ask the controller for rotor
speeds, hold them over the step, doStep the FMU. Records everything into preallocated arrays; a
failure, a loss of control or Ctrl-C part-way keeps what was recorded and says when and why."""

from __future__ import annotations

import dataclasses
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller import MPC
from controller.ltv import LTVMPC
from cosim.fmu import Plant, PlantError
from cosim.scenario import Scenario


@dataclass
class RunResult:
    """One controller's closed loop: row k holds t_k, the references, the state at t_k, the
    command applied over [t_k, t_k + tau_s) and what the controller reported."""

    controller: str
    scenario: Scenario
    solver: str
    t: np.ndarray
    ref: np.ndarray  # (n, 4) x, y, z [m], psi [rad]
    x: np.ndarray  # (n, 12)
    u: np.ndarray  # (n, 4) [rad/s]
    step_time: np.ndarray  # controller wall time per step [s]
    solve_time: np.ndarray  # of which inside the QP solver [s]
    plant_time: np.ndarray  # FMU set + doStep + get [s]
    iterations: np.ndarray
    status: list
    slack: np.ndarray  # [rad]
    fallback: np.ndarray  # bool
    completed: bool = True
    stop_reason: str = "completed"
    stop_time: float | None = None
    wall_time: float = 0.0
    n_variables: int = 0
    config: dict = field(default_factory=dict)
    traceback: str = ""  # of an unexpected exception that stopped the run (kept for the error log)
    estimate: np.ndarray | None = None  # (n, 18) [xi_hat; d_hat] after the update at t_k, or None

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class FeedforwardRun:
    """The flatness feed-forward of a whole run; `window(k, N)` the horizon's slice at step k (views)."""

    ff: object  # controller.flatness.Feedforward

    def window(self, k: int, N: int):
        from controller.ltv import FeedforwardWindow

        f = self.ff
        return FeedforwardWindow(
            f.x[k : k + N + 1],
            f.u[k : k + N],
            None if f.dx_dd is None else f.dx_dd[k : k + N + 1],
            None if f.du_dd is None else f.du_dd[k : k + N],
        )


class MasterAlgorithm:
    """Co-simulate one scenario: every tau_s read the plant's states, ask the controller for
    rotor speeds, hold them over the step. Only the loop: the plant (an initialised instance,
    closed by its owner), the controller and the estimator are passed in (cosim.build makes them)."""

    def __init__(
        self,
        plant: Plant,
        controller: MPC,
        scenario: Scenario,
        name: str = "mpc",
        estimator=None,
        progress: Callable[[int, int], None] | None = None,
    ):
        """`controller.step(x, y_ref)` gets the estimate [xi_hat; d_hat] cut to its state size
        `controller.n` when there is an estimator, else the (noisy) measurement."""
        self.plant, self.mpc, self.scenario = plant, controller, scenario
        self.name, self.estimator, self.progress = name, estimator, progress

    def run(self) -> RunResult:
        sc, mpc, plant = self.scenario, self.mpc, self.plant
        n, tau = sc.n_steps, sc.tau_s
        t = sc.times()
        ref = sc.reference_array(t)
        N = mpc.N
        if sc.preview:  # the reference over the horizon: rows k+1..k+N, held at the end
            t_prev = (np.arange(n)[:, None] + np.arange(1, N + 1)[None, :]) * tau
            ref_prev = sc.reference_array(t_prev.ravel()).reshape(n, N, 4)
        feedforward = self._feedforward(t) if getattr(mpc, "prediction", "hover") == "ltv" and sc.preview else None
        dist = sc.disturbance_array(t)
        # set the FMU's disturbance inputs only when they change
        dist_changes = np.r_[np.any(dist[0] != 0), np.any(dist[1:] != dist[:-1], axis=1)]
        X, U = np.full((n, 12), np.nan), np.full((n, 4), np.nan)
        step_t, solve_t, plant_t = np.zeros(n), np.zeros(n), np.zeros(n)
        iters, slack, fb = np.zeros(n, dtype=int), np.zeros(n), np.zeros(n, dtype=bool)
        status = [""] * n
        est = self.estimator
        E = np.full((n, len(est.names)), np.nan) if est is not None else None
        n_ctl = int(mpc.n)
        noise = sc.measurement_noise(n)  # (n, 12) or None, seeded
        timed_outside = est is not None or not isinstance(mpc, (MPC, LTVMPC))
        lc = sc.loss_of_control
        limit = getattr(getattr(mpc, "config", None), "angle_limit_deg", None)
        env = np.radians(lc.attitude_deg if limit is None else lc.attitude_limit_deg(limit))
        reason, completed, tb = "completed", True, ""
        rotor_limits = self._rotor_limits()
        every = max(1, n // 100)
        wall0 = time.perf_counter()
        perf = time.perf_counter_ns
        streak = 0  # consecutive samples without a solved QP
        try:
            mpc.reset()
            for k in range(n):
                X[k] = xk = plant.state()
                lost = self._lost_control(xk, ref[k], env, lc.position_error_m, lc.yaw_rate)
                if lost:
                    completed, reason = False, f"loss of control at t = {k * tau:g} s: {lost}"
                    break
                y = xk + noise[k] if noise is not None else xk
                c0 = perf()
                if est is not None:
                    if k == 0:
                        est.reset(y)
                        xh = est.estimate
                    else:
                        xh = est.update(y, U[k - 1])
                    E[k] = xh
                    y = xh[:n_ctl]
                if feedforward is None:
                    u = mpc.step(y, ref_prev[k] if sc.preview else ref[k])
                else:
                    u = mpc.step(y, ref_prev[k], feedforward=feedforward.window(k, N))
                c1 = perf()
                info = mpc.last
                U[k] = u
                # the whole controller (estimator + wrapper + MPC.step) when there is more than MPC.step
                step_t[k] = (c1 - c0) * 1e-9 if timed_outside else info.step_time
                solve_t[k], iters[k] = info.solve_time, info.iterations
                slack[k], fb[k], status[k] = info.slack, info.fallback, info.status
                streak = streak + 1 if info.fallback else 0
                if streak >= N:  # the shifted plan is used up: the command would freeze from here on
                    m0 = k - streak + 1
                    completed, reason = (
                        False,
                        (
                            f"controller failed at t = {k * tau:g} s: no QP solved for {streak} "
                            f"samples since t = {m0 * tau:g} s (last: {info.status}); the "
                            "previous plan is used up"
                        ),
                    )
                    U[k] = np.nan  # not applied: the run keeps the rows before
                    break
                p0 = perf()
                if dist_changes[k]:
                    plant.set_disturbance(dist[k])
                plant.step_to(u, (k + 1) * tau)
                plant_t[k] = (perf() - p0) * 1e-9
                if self.progress and k % every == 0:
                    self.progress(k, n)
        except PlantError as exc:
            completed, reason = False, f"plant error: {exc}"
        except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM turned into one by the CLI (its text names it)
            completed, reason = False, f"interrupted ({str(exc) or 'Ctrl-C'})"
        except Exception as exc:  # keep what was recorded, say why it stopped, and keep the traceback
            completed, reason, tb = False, f"{type(exc).__name__}: {exc}", traceback.format_exc()
        wall = time.perf_counter() - wall0
        m = int(np.count_nonzero(~np.isnan(U[:, 0])))  # rows with a state and the command applied from it
        if self.progress and completed:
            self.progress(n, n)
        cfg = dataclasses.asdict(mpc.config)  # the parametrization becomes a dict too
        cfg["delta_min"], cfg["delta_max"], cfg["u_max"] = mpc.delta_min, mpc.delta_max, mpc.u_max
        cfg["estimator"] = sc.estimator_kind
        cfg["offset_free"], cfg["yaw_frame"] = sc.offset_free, sc.yaw_frame
        cfg["virtual_input"] = getattr(mpc, "omega_h", None) is not None  # limits above are then on nu
        cfg["rotor_limits"] = rotor_limits  # what the plant saturates the commands to
        cfg["loss_of_control"] = dataclasses.asdict(lc)
        cfg["measurement_std"] = list(sc.measurement_std) if sc.measurement_std is not None else None
        return RunResult(
            controller=self.name,
            scenario=sc,
            solver=mpc.config.solver,
            t=t[:m],
            ref=ref[:m],
            x=X[:m],
            u=U[:m],
            step_time=step_t[:m],
            solve_time=solve_t[:m],
            plant_time=plant_t[:m],
            iterations=iters[:m],
            status=status[:m],
            slack=slack[:m],
            fallback=fb[:m],
            completed=completed,
            stop_reason=reason,
            stop_time=None if completed else float(m * tau),
            wall_time=wall,
            n_variables=mpc.n_variables,
            config=cfg,
            traceback=tb,
            estimate=None if E is None else E[:m],
        )

    def _feedforward(self, t: np.ndarray):
        """The reference's flatness feed-forward at t_0 .. t_{n-1+N} (controller.flatness), for a
        prediction that uses it: from the scenario's reference derivatives where it has them, else
        from the reference held still at each point (steps, ramps and waypoints)."""
        from controller.flatness import Flatness, hover_jets

        sc, N = self.scenario, self.mpc.N
        tt = (np.arange(len(t) + N + 1)) * sc.tau_s
        derivs = getattr(sc, "reference_derivatives", None)
        jets = derivs(tt) if derivs is not None else hover_jets(sc.reference_array(tt))
        return FeedforwardRun(
            Flatness(self.mpc.model.params)(
                np.asarray(jets, float), sensitivities=getattr(self.mpc, "offset_free", False)
            )
        )

    def _rotor_limits(self) -> list[float] | None:
        """[0, omega_max] of the plant FMU (its own parameter, [plant] overrides included), or None
        for a plant that has no omega_max."""
        try:
            return [0.0, float(self.plant.get_real(["omega_max"])[0])]
        except (AttributeError, KeyError, PlantError):
            return None

    @staticmethod
    def _lost_control(
        x: np.ndarray, r: np.ndarray, envelope: float, max_err: float, max_yaw_rate: float = math.inf
    ) -> str:
        """Why the vehicle counts as lost (attitude outside the envelope, a yaw rate beyond its
        limit, position error beyond its limit, a non-finite state), or '' while it is under control."""
        if not (abs(x[6]) <= envelope and abs(x[8]) <= envelope):
            return (
                f"attitude |phi| = {np.degrees(abs(x[6])):.2f} deg, |theta| = {np.degrees(abs(x[8])):.2f} deg "
                f"outside the {np.degrees(envelope):g} deg envelope"
            )
        if not abs(x[11]) <= max_yaw_rate:
            return f"yaw rate |psi_dot| = {abs(x[11]):.2f} rad/s beyond {max_yaw_rate:g} rad/s (spinning)"
        e = math.sqrt((x[0] - r[0]) ** 2 + (x[2] - r[1]) ** 2 + (x[4] - r[2]) ** 2)
        if not e <= max_err:
            return f"position error {e:.2f} m beyond {max_err:g} m (diverging)"
        return ""
