"""Building the plant FMU: the cache is safe when several processes build at once."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

from fmpy.validation import validate_fmu

from cosim import fmu as fmu_mod

ENSURE = "from cosim.fmu import ensure_fmu; print(ensure_fmu())"
# a writer that bypasses the lock: the atomic rename alone must keep the file whole
BUILD = "import sys; from cosim.fmu import build_fmu; build_fmu(sys.argv[1])"


def test_concurrent_builds_into_one_cache_all_end_with_a_valid_fmu(tmp_path):
    env = dict(os.environ, QUADMPC_CACHE=str(tmp_path / "cache"))
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", ENSURE], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(4)
    ]
    expected = tmp_path / "cache" / fmu_mod.default_fmu_path().name
    procs += [
        subprocess.Popen(
            [sys.executable, "-c", BUILD, str(expected)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    paths = {o[0].strip() for o in outs[:4]}
    assert paths == {str(expected)}
    with zipfile.ZipFile(expected) as z:
        assert z.testzip() is None
    assert validate_fmu(str(expected)) == []
    # no temporary file is left behind: only the FMU and its lock
    assert sorted(p.name for p in expected.parent.iterdir()) == sorted([expected.name, expected.name + ".lock"])
