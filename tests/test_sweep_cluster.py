"""Sweeps on a real Dask cluster as a user starts one by hand: a `dask scheduler` and two `dask
worker` processes (each with its default threads) on 127.0.0.1, random free ports, every wait
bounded. The table equals the local pool's; a worker or the scheduler SIGKILLed mid-sweep loses
no finished point and records nothing false, and the rerun completes the table."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.compare import compare_sweeps
from cosim.sweep import run_many
from cosim.sweep import worker as sweepworker
from cosim.sweep.file import load_sweep

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import MASS_CTL, raw_rows, sweep_file  # noqa: E402

pytest.importorskip("distributed")
DASK = Path(sys.executable).parent / "dask"
if not DASK.is_file():
    pytest.skip("no `dask` command beside this Python", allow_module_level=True)

START_S = 120.0  # for a scheduler or a worker to come up on a loaded 2-core machine
RUN_S = 240.0  # for one sweep command (a few points of 3 s flight time)
AXES = MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.48, 0.50, 0.52]")  # 8 points


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """A scheduler and workers as separate process groups (a worker's nanny and its worker
    process die together at the end); logs in files, every wait with a deadline."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.address = None
        self.scheduler = None

    def _start(self, args: list[str], log: Path, env: dict | None = None, cwd: Path | None = None):
        f = open(log, "w")
        proc = subprocess.Popen(
            [str(DASK), *args],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env or os.environ.copy(),
            cwd=cwd or self.tmp,
            start_new_session=True,
        )
        f.close()
        self.procs.append(proc)
        self.logs.append(log)
        return proc

    def _wait_for(self, log: Path, text: str, proc) -> None:
        deadline = time.monotonic() + START_S
        while text not in log.read_text(errors="replace"):
            assert proc.poll() is None, log.read_text(errors="replace")[-2000:]
            assert time.monotonic() < deadline, f"{log.name}: no {text!r} within {START_S:g} s"
            time.sleep(0.2)

    def start_scheduler(self) -> str:
        port, dash = free_port(), free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        log = self.tmp / f"scheduler-{port}.log"
        self.scheduler = self._start(
            ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", f"127.0.0.1:{dash}"], log
        )
        self._wait_for(log, "Scheduler at:", self.scheduler)
        return self.address

    def start_workers(self, n: int, env_extra: dict | None = None) -> list:
        """n `dask worker` processes with the default threads (and a nanny each), working
        directory and temp directory of their own (to see what they leave there)."""
        started = []
        for _ in range(n):
            env = {**os.environ, "TMPDIR": str(self.tmp_dir()), **(env_extra or {})}
            log = self.tmp / f"worker-{len(self.logs)}.log"
            proc = self._start(
                ["worker", self.address, "--host", "127.0.0.1", "--death-timeout", "60"], log, env, self.work_dir()
            )
            started.append((proc, log))
        for proc, log in started:
            self._wait_for(log, "Registered to:", proc)
        return [p for p, _ in started]

    def tmp_dir(self) -> Path:
        d = self.tmp / "worker-tmp"
        d.mkdir(exist_ok=True)
        return d

    def work_dir(self) -> Path:
        d = self.tmp / "worker-cwd"
        d.mkdir(exist_ok=True)
        return d

    def kill(self, proc) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(30)

    def close(self) -> None:
        for proc in self.procs:
            self.kill(proc)


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def reference(fmu_path, tmp_path_factory):
    """The sweep's table from the local pool (--workers 2): what every cluster run must give."""
    tmp = tmp_path_factory.mktemp("reference")
    f = sweep_file(tmp, AXES)
    sw = load_sweep(f)
    st = run_many(sw.points, fmu_path, tmp / "pool", sw.axis_keys, workers=2, timeout=120.0)
    assert st.counts == {"completed": 8}
    return sw, tmp / "pool"


def sweep_cmd(f: Path, out: str | Path, address: str, fmu_path: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cosim.cli",
        "sweep",
        str(f),
        "--out",
        str(out),
        "--dask",
        address,
        "--fmu",
        str(fmu_path),
        "--no-figures",
        *extra,
    ]


def run_cli(cmd: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=RUN_S)


def same_as(reference_dir: Path, out: Path) -> None:
    """Every point of the run's table (its last row) equals the pool's, metric for metric."""
    changes, only_a, only_b = compare_sweeps(reference_dir, out, atol=0.0)
    assert changes == [] and only_a == [] and only_b == []


def wait_rows(table: Path, n: int, proc) -> None:
    deadline = time.monotonic() + RUN_S
    while not (table.is_file() and len(raw_rows(table)) >= n):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{table}: fewer than {n} rows within {RUN_S:g} s"
        time.sleep(0.1)


def wait_in_flight(address: str, n: int, proc) -> None:
    """Until the scheduler has n of the sweep's tasks running on its workers (asked by a client
    of the test's own)."""
    from distributed import Client

    deadline = time.monotonic() + RUN_S
    with Client(address, timeout="30s") as client:
        while sum(str(k).startswith("quadmpc-points-") for keys in client.processing().values() for k in keys) < n:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"fewer than {n} sweep tasks in flight within {RUN_S:g} s"
            time.sleep(0.2)


def test_two_default_workers_give_the_pool_table(cluster, reference, fmu_path, tmp_path):
    """Two `dask worker`s with their default threads (each thread its own plant and
    controllers) give the pool's table to the last digit; a relative --out with --keep-runs
    writes the runs under OUT, not the workers' working directory; the dashboard's address is
    printed; the workers' temp directory keeps no FMU copy once the sweep is over."""
    sw, ref = reference
    address = cluster.start_scheduler()
    cluster.start_workers(2)
    f = sweep_file(tmp_path, AXES)
    res = run_cli(sweep_cmd(f, "rel/out", address, fmu_path, "--keep-runs"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr
    assert "dashboard http://127.0.0.1:" in res.stderr and f"Dask scheduler {address}" in res.stderr
    out = tmp_path / "rel" / "out"
    same_as(ref, out)
    workers = {r["worker"] for r in raw_rows(out / "sweep.csv")}
    assert len({w.rsplit(":", 1)[1] for w in workers}) == 2  # both worker processes flew points
    for p in sw.points:
        assert (out / "runs" / p.id / f"{p.controller}.csv").is_file()
    assert not (cluster.work_dir() / "rel").exists()
    left = [p.name for p in cluster.tmp_dir().iterdir() if p.name.startswith("quadmpc-") or p.suffix == ".fmu"]
    assert left == []  # no FMU copy, no plant's extraction folder: the workers are still running


def test_a_killed_worker_costs_only_its_points_and_the_rerun_completes(cluster, reference, fmu_path, tmp_path):
    """A worker SIGKILLed 0.2 s into a point (with --timeout 4, as a user would sweep): that
    point is `crashed`, never `timeout`; no finished row is lost; the rerun flies the crashed
    ones again (its nanny has started a fresh worker) and the table equals the pool's."""
    sw, ref = reference
    victim = sw.points[3].id
    once = tmp_path / "once"
    once.mkdir()
    address = cluster.start_scheduler()
    cluster.start_workers(2, {sweepworker.KILL_ENV: victim, sweepworker.ONCE_ENV: str(once)})
    f = sweep_file(tmp_path, AXES)
    cmd = sweep_cmd(f, tmp_path / "o", address, fmu_path, "--timeout", "4")
    res = run_cli(cmd, cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr
    rows = raw_rows(tmp_path / "o" / "sweep.csv")
    assert sorted(r["id"] for r in rows) == sorted(p.id for p in sw.points)  # each point once
    status = {r["id"]: r for r in rows}
    assert status[victim]["status"] == "crashed" and "was lost" in status[victim]["stop_reason"]
    crashed = [r for r in rows if r["status"] != "completed"]
    assert {r["status"] for r in crashed} == {"crashed"} and len(crashed) <= 2  # at most the victim's two threads
    res = run_cli(cmd, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"skipped {8 - len(crashed)} of 8 points" in res.stdout
    same_as(ref, tmp_path / "o")


def test_a_lost_scheduler_ends_the_sweep_and_a_new_cluster_completes_it(cluster, reference, fmu_path, tmp_path):
    """A scheduler without workers: the sweep says it waits, and gives up after --dask-wait.
    With workers, SIGTERM mid-sweep exits 143 with the resume command; SIGKILL of the scheduler
    mid-sweep ends the resumed sweep at once with a clear line and the resume command (before:
    an internal error, or a hang of over 10 minutes), recording nothing for the points in flight;
    a new scheduler and workers complete the table, equal to the pool's."""
    sw, ref = reference
    f = sweep_file(tmp_path, AXES)
    out = tmp_path / "o"
    address = cluster.start_scheduler()
    res = run_cli(sweep_cmd(f, out, address, fmu_path, "--dask-wait", "1"), cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    assert f"waiting up to 1 s for a Dask worker to join {address}" in res.stderr
    assert "no Dask worker joined" in res.stderr and "resume with: quadmpc sweep" in res.stderr
    assert "internal error" not in res.stderr
    fake = tmp_path / "no-quadmpc"  # a worker host without quadmpc: its `cosim` cannot be imported
    (fake / "cosim").mkdir(parents=True)
    (fake / "cosim" / "__init__.py").write_text("raise ImportError('no quadmpc on this host')\n")
    broken = cluster.start_workers(1, {"PYTHONPATH": str(fake)})
    res = run_cli(sweep_cmd(f, out, address, fmu_path), cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "a Dask worker cannot run the sweep" in res.stderr and "no quadmpc on this host" in res.stderr
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr
    cluster.kill(broken[0])

    hung = [sw.points[5].id, sw.points[6].id]  # hold the sweep there (a hang in flight, cut after 60 s)
    old = cluster.start_workers(2, {sweepworker.HANG_ENV: ",".join(hung)})
    cmd = sweep_cmd(f, out, address, fmu_path, "--timeout", "60")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_rows(out / "sweep.csv", 2, proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=RUN_S)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert "resume with: quadmpc sweep" in err and "internal error" not in err and "Traceback" not in err

    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_in_flight(address, 2, proc)
        cluster.kill(cluster.scheduler)
        killed = time.monotonic()
        _, err = proc.communicate(timeout=RUN_S)
        ended = time.monotonic() - killed
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert f"lost the connection to the Dask scheduler {address}" in err, err
    assert "resume with: quadmpc sweep" in err and "internal error" not in err and "Traceback" not in err
    rows = raw_rows(out / "sweep.csv")
    assert {r["status"] for r in rows} == {"completed"} and not set(hung) & {r["id"] for r in rows}
    assert len({r["id"] for r in rows}) == len(rows)
    print(f"the sweep ended {ended:.1f} s after the scheduler's SIGKILL")

    for p in old:
        cluster.kill(p)
    address = cluster.start_scheduler()
    cluster.start_workers(2)
    res = run_cli(sweep_cmd(f, out, address, fmu_path), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    same_as(ref, out)


def test_an_installed_quadmpc_has_every_package_a_worker_imports():
    """A worker host installs quadmpc (not necessarily editable): the package list of
    pyproject.toml names every package of the source tree (before: cosim.sweep, cosim.cli and
    three more were missing, so a worker could not unpickle a sweep's task)."""
    import tomllib

    root = Path(__file__).parent.parent
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {
        str(p.parent.relative_to(root)).replace(os.sep, ".")
        for top in ("controller", "cosim", "fmu_src", "ctrl_src")
        for p in (root / top).rglob("__init__.py")
    }
    assert tree <= listed, sorted(tree - listed)
