"""solver = "native" (ctrl_src/qp.c in process, issue 13): every closed-loop QP of the paper run
(full and parametrized, and the offset-free MPC behind the Kalman filter) against DAQP solved
tightly, the closed loop, refusals and failures as with DAQP, and the library's build."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from kkt import kkt_certificate

from controller import MPC
from controller.native import NativeUnavailable, ensure_library, library_path
from controller.offset_free import input_target
from controller.solvers.base import BIG
from cosim.bench import with_estimator
from cosim.build import build_controller
from cosim.fmu import Plant
from cosim.master import MasterAlgorithm

TIGHT = {"primal_tol": 1e-12, "dual_tol": 1e-12}  # DAQP as the reference (its default stops at 1e-9)


def _twins(mpc: MPC, u_target=None) -> tuple[MPC, MPC]:
    """The same MPC on the native back-end and on DAQP solved tightly."""
    cfg = mpc.config
    return (
        MPC(mpc.lin, dataclasses.replace(cfg, solver="native", solver_options={}), u_target=u_target),
        MPC(mpc.lin, dataclasses.replace(cfg, solver="daqp", solver_options=TIGHT), u_target=u_target),
    )


def _qp_vectors(mpc: MPC, qp, xi, y_ref, u_prev):
    """f and the bounds of [z; A z] of `qp` at (xi, y_ref, u_prev): eqs. 9 and 17."""
    n_x = qp.G.shape[1] - mpc.m
    dx = np.asarray(xi, float) - np.r_[mpc.lin.x_eq, np.zeros(n_x - mpc.lin.x_eq.size)]
    f = qp.Fd @ np.concatenate([dx, np.tile(y_ref, mpc.N)]) + qp.f_c
    g = qp.G @ np.concatenate([dx, np.asarray(u_prev, float) - mpc.lin.u_eq])
    LO = np.clip(np.concatenate([qp.z_lb, qp.c_lo + g]), -BIG, BIG)
    HI = np.clip(np.concatenate([qp.z_ub, qp.c_hi + g]), -BIG, BIG)
    return f, LO, HI


def _replay(native: MPC, tight: MPC, calls) -> tuple[int, int]:
    """Both MPCs through the same steps (warm-started in sequence, as in the loop). Per QP the
    solutions agree within 1e-8, or DAQP's point violates a row and native's is certified optimal
    by the KKT conditions on its active set (to 1e-10 relative). Returns (agreeing, certified)."""
    agree = certified = 0
    for xi, y, up in calls:
        native.step(xi, y, u_prev=up)
        tight.step(xi, y, u_prev=up)
        assert native.last.ok and tight.last.ok and native.last.status == "optimal"
        zn, zt = native._z, tight._z
        if np.max(np.abs(zn - zt)) <= 1e-8:
            agree += 1
            continue
        unreduced = native._guard is not None and native._guard.dot(native._w).min() < 0.0
        qp, solver = (native._qp_all, native._solver_all) if unreduced else (native.qp, native.solver)
        f, LO, HI = _qp_vectors(native, qp, xi, y, up)
        rows, sides = solver.active_set()
        zx, viol, signs = kkt_certificate(qp, f, LO, HI, rows, sides.astype(float))
        A = np.vstack([np.eye(qp.H.shape[0]), qp.A])
        assert viol <= 1e-12 and signs and np.max(np.abs(zn - zx)) <= 1e-10 * max(1.0, np.max(np.abs(zx)))
        assert np.max(np.maximum(LO - A @ zt, A @ zt - HI)) > 1e-12  # DAQP's point is the infeasible one
        assert np.max(np.abs(zn - zt)) <= 1e-5  # DAQP's own error on these ill-conditioned QPs
        certified += 1
    return agree, certified


def _recorded_loop(sc, kind: str, fmu_path):
    """The closed loop of `sc` with DAQP (as the CLI flies it) and what was passed to MPC.step at
    each step (the loop controller's yaw frame, target and virtual input applied)."""
    setup = build_controller(sc, kind, fmu_path)
    mpc = setup.mpc
    calls, step = [], mpc.step

    def recording(xi, y_ref, u_prev=None):
        up = mpc.previous_command if u_prev is None else np.array(u_prev, float)
        calls.append((np.array(xi, float), np.array(y_ref, float), up))
        return step(xi, y_ref, u_prev)

    mpc.step = recording
    with Plant(fmu_path, parameters=sc.plant, initial_state=sc.initial_state) as plant:
        res = MasterAlgorithm(plant, setup.controller, sc, name=kind, estimator=setup.estimator).run()
    assert res.completed and len(calls) == len(res) == 1200
    return setup, calls


@pytest.mark.parametrize("kalman", [False, True], ids=["paper", "paper+kalman"])
@pytest.mark.parametrize("kind", ["parametrized", "full"])
def test_every_closed_loop_qp_agrees_with_tight_daqp(kind, kalman, paper, fmu_path):
    """All 1,200 QPs of the paper run, and of the paper with [estimator] kind = "kalman" (the
    offset-free MPC, its input-bound rows moving with the target), through MPC.step."""
    sc = with_estimator(paper) if kalman else paper
    setup, calls = _recorded_loop(sc, kind, fmu_path)
    target = input_target(setup.mpc.lin) if sc.offset_free else None
    agree, certified = _replay(*_twins(setup.mpc, target), calls)
    print(f"{sc.name} {kind}: {agree} QPs within 1e-8 of DAQP, {certified} certified where DAQP's point is infeasible")
    assert agree + certified == len(calls) and agree >= 0.8 * len(calls)


def test_closed_loop_equals_the_daqp_loop(paper, fmu_path):
    """The paper run flown with native gives DAQP's (tight) commands to 1e-6 rad/s at every step,
    and the angle limit holds."""
    setup = build_controller(paper, "parametrized", fmu_path)
    runs = []
    for mpc in _twins(setup.mpc):
        with Plant(fmu_path, parameters=paper.plant, initial_state=paper.initial_state) as plant:
            runs.append(MasterAlgorithm(plant, mpc, paper, name="parametrized").run())
    native, daqp = runs
    assert native.completed and len(native) == len(daqp) == 1200 and native.solver == "native"
    assert np.max(np.abs(native.u - daqp.u)) <= 1e-6
    assert np.degrees(np.max(np.abs(native.x[:, [6, 8]]))) <= 5.001


def test_refusals_preview_infeasible_and_generic_solve(paper, fmu_path):
    """NaN inputs are refused as with DAQP; a reference preview (f_extra) and a soft step agree
    with DAQP; an infeasible QP falls back to the shifted plan and the next QP recovers; the
    generic solve(f, lo, hi) gives the hot path's solution."""
    mpc = build_controller(paper, "parametrized", fmu_path).mpc
    nat, ref = _twins(mpc)
    x_eq, r = mpc.lin.x_eq, np.array([1.0, 0.0, 10.0, 0.0])
    for m in (nat, ref):
        with pytest.raises(ValueError, match=r"xi\[3\]"):
            m.step(np.r_[x_eq[:3], np.nan, x_eq[4:]], r)
        with pytest.raises(ValueError, match="y_ref"):
            m.step(x_eq, [0, np.inf, 10, 0])
        with pytest.raises(ValueError, match="u_prev"):
            m.step(x_eq, r, u_prev=[200, 200, np.nan, 200])
    preview = np.tile(r, (mpc.N, 1))
    preview[20:, 0] = 3.0  # the x reference moves inside the horizon
    tilted = x_eq.copy()
    tilted[6], tilted[7] = np.radians(8.0), 1.0  # beyond the limit: the slack carries the rows
    for xi, y in ((x_eq, preview), (tilted, r)):
        un, ud = nat.step(xi, y, u_prev=mpc.lin.u_eq), ref.step(xi, y, u_prev=mpc.lin.u_eq)
        assert nat.last.ok and np.max(np.abs(un - ud)) <= 1e-6
        assert nat.last.slack == pytest.approx(ref.last.slack, abs=1e-9)
        assert nat.last.objective == pytest.approx(ref.last.objective, rel=1e-8)
    assert nat.last.slack > 1e-3
    plan = nat.plan.copy()
    u = nat.step(x_eq, [0.0, 0.0, 10.0, 0.0], u_prev=np.full(4, 400.0))  # 400 -> u_max = 250: no rate can
    ref.step(x_eq, [0.0, 0.0, 10.0, 0.0], u_prev=np.full(4, 400.0))
    assert not nat.last.ok and nat.last.fallback and nat.last.status == "infeasible" == ref.last.status
    np.testing.assert_allclose(u, np.clip(mpc.lin.u_eq + plan[4:8], mpc.u_min, mpc.u_max))
    u = nat.step(x_eq, r, u_prev=mpc.lin.u_eq)  # and it recovers on the next feasible QP
    assert nat.last.ok and np.max(np.abs(u - ref.step(x_eq, r, u_prev=mpc.lin.u_eq))) <= 1e-6
    f, LO, HI = _qp_vectors(nat, nat.qp, x_eq, r, mpc.lin.u_eq)
    nz = nat.n_variables
    res = nat.solver.solve(f, LO[nz:], HI[nz:])
    assert res.ok and np.max(np.abs(res.z - nat._z)) <= 1e-9
    np.testing.assert_allclose(nat.step(x_eq, r, u_prev=mpc.lin.u_eq), u, atol=1e-9)  # back on the hot path


def test_target_outside_the_reduced_range_solves_the_unreduced_qp(paper, fmu_path):
    """The offset-free parametrized MPC: the native step checks the reduction's guard in C and,
    for a target beyond the rotor range it assumed, MPC.step solves the unreduced QP (natively
    too), as DAQP does."""
    mpc = build_controller(with_estimator(paper), "parametrized", fmu_path).mpc
    nat, ref = _twins(mpc, input_target(mpc.lin))
    x = mpc.lin.x_eq.copy()
    x[14] = -6.0  # d_z_dd = -6 m/s^2: the target leaves the reduced range
    un, ud = nat.step(x, [0, 0, 10, 0], u_prev=mpc.lin.u_eq), ref.step(x, [0, 0, 10, 0], u_prev=mpc.lin.u_eq)
    assert nat._solver_all is not None and nat._solver_all.name == "native" and ref._solver_all is not None
    assert nat.last.ok == ref.last.ok and np.max(np.abs(un - ud)) <= 1e-6
    assert nat.solver.command_w(nat._w) is None  # the reduced QP refuses this w
    x[14] = 0.0
    un, ud = nat.step(x, [0, 0, 10, 0], u_prev=mpc.lin.u_eq), ref.step(x, [0, 0, 10, 0], u_prev=mpc.lin.u_eq)
    assert nat.last.ok and nat.solver.command_w(nat._w) is not None and np.max(np.abs(un - ud)) <= 1e-6


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the no-compiler fallbacks say so
def test_unknown_options_and_missing_compiler(tmp_path, monkeypatch, paper, fmu_path):
    """solver_options are checked by name and range; without a compiler the error names solver =
    "native" and what to install, and `quadmpc run --solver native` says it in one line (exit 2)."""
    from controller import MPCConfig
    from controller.solvers import make_solver
    from cosim import cli

    with pytest.raises(ValueError, match="unknown native setting"):
        make_solver("native", primal_tol=1e-9)
    with pytest.raises(ValueError, match="max_iter"):
        make_solver("native", max_iter=0)
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, no gcc
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(NativeUnavailable, match=r'solver = "native" needs a C compiler.*install gcc'):
        ensure_library()
    lin = build_controller(paper, "parametrized", fmu_path, "daqp").lin
    with pytest.raises(NativeUnavailable):
        MPC(lin, MPCConfig(solver="native"))
    code = cli.main(
        [
            "run",
            "paper",
            "--solver",
            "native",
            "--fmu",
            str(fmu_path),
            "--out",
            str(tmp_path / "o"),
            "--no-figures",
            "--quiet",
        ]
    )
    assert code == 2 and not (tmp_path / "o" / "summary.json").exists()


def test_parallel_first_builds_end_with_one_library(tmp_path):
    """Three processes building the library into one empty cache at once: all load the same file."""
    env = {**os.environ, "QUADMPC_CACHE": str(tmp_path)}
    code = "from controller.native import load, library_path; load(); print(library_path())"
    procs = [
        subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True) for _ in range(3)
    ]
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs) and len(set(outs)) == 1
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".so"] == [os.path.basename(outs[0])]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]
    assert library_path().name == os.path.basename(outs[0])  # keyed by the same sources' hash


def test_a_corrupt_cached_library_is_built_again(tmp_path, monkeypatch, capsys, fmu_path):
    """A truncated libquadmpc_*.so in the cache (the loader refuses it) is removed and built again
    instead of failing every run; `--solver native` without a compiler is refused before any work
    (one line, exit 2), and `--solver auto` then flies on daqp and says so once."""
    from controller import loop_native
    from cosim import cli

    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(loop_native, "_lib", None)  # loaded afresh from this cache
    path = library_path("loop", loop_native.SOURCES, loop_native.HEADERS)
    path.parent.mkdir()
    path.write_bytes(b"\x7fELF" + bytes(60))  # what a cut-off copy leaves
    assert loop_native.library().kf_update is not None
    assert path.stat().st_size > 1000  # the library, built anew
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, no gcc
    monkeypatch.delenv("CC", raising=False)
    args = ["run", "paper", "--controller", "parametrized", "--fmu", str(fmu_path), "--no-figures", "--quiet"]
    code = cli.main([*args, "--solver", "native", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and 'solver = "native" needs a C compiler' in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "summary.json").exists()
    from controller import native

    monkeypatch.setattr(native, "_said", set())
    with pytest.warns(RuntimeWarning, match='solver = "auto": the parametrized MPC runs on daqp'):
        assert cli.main([*args, "--solver", "auto", "--out", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["controllers"]["parametrized"]["solver"] == "daqp"


def test_an_empty_cache_setting_means_the_default_cache(tmp_path, monkeypatch):
    """QUADMPC_CACHE="" is read as unset (as XDG_CACHE_HOME is): the default ~/.cache/quadmpc, not
    the working directory; the library is loaded by its path there, not by its bare name."""
    from controller import loop_native

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("QUADMPC_CACHE", "")
    monkeypatch.setattr(loop_native, "_lib", None)
    assert loop_native.library().kf_update is not None
    default = tmp_path / "home" / ".cache" / "quadmpc"
    assert [p.name for p in default.glob("libquadmpc_loop-*.so")] == [
        library_path("loop", loop_native.SOURCES, loop_native.HEADERS).name
    ]
    assert not list(tmp_path.glob("libquadmpc_*"))
