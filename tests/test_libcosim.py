"""A second real engine: the Open Simulation Platform's libcosim (libcosimpy, the `test` extra)
loads the FMI 2.0 plant, steps it with fixed inputs and agrees with our Plant; its FMI Library
reports no error or warning on load (no explicit `time` variable, a default tolerance)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave
    from cosim.fmu import Plant
    from fmu_src.variables import INPUT_NAMES, STATE_NAMES, VR

    fmu, u = sys.argv[1], [199.0, 199.6, 200.9, 200.3]
    ex = CosimExecution.from_step_size(step_size=50_000_000)  # nanoseconds: 50 ms
    i = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=fmu, instance_name="plant"))
    for n, v in zip(INPUT_NAMES, u):
        ex.real_initial_value(slave_index=i, variable_reference=VR[n], value=v)
    obs = CosimObserver.create_last_value()
    ex.add_observer(observer=obs)
    vrs = [VR[n] for n in STATE_NAMES]
    engine = []
    for _ in range(40):
        assert ex.step()
        engine.append(obs.last_real_values(slave_index=i, variable_references=vrs))
    with Plant(fmu) as p:
        ours = []
        for k in range(40):
            p.step_to(np.array(u), 0.05 * (k + 1))
            ours.append(p.state().copy())
    engine, ours = np.array(engine), np.array(ours)
    print("RESULT " + json.dumps({"t": ex.status().current_time, "diff": float(np.max(np.abs(engine - ours))),
                      "moved": float(np.max(np.abs(ours[:, 8])))}))
""")


def test_libcosim_steps_the_plant_like_our_master(fmu_path):
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(fmu_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])
    log = (proc.stdout + proc.stderr).lower()
    assert out["t"] == 2_000_000_000 and out["moved"] > 0.01
    print(f"libcosim vs Plant over 2 s: max state difference {out['diff']:.2e}")
    assert out["diff"] <= 1e-12

    assert "successfully loaded all the interface functions" in log
    assert "[error]" not in log and "[warning]" not in log, [ln for ln in log.splitlines() if "error" in ln][:5]
