"""The documentation's blocks that the docs build does not run because they need programs or files
outside the project (`<!-- needs: fmusim -->`, `<!-- needs: VanDerPol.fmu -->` in docs/): each
page's blocks run here in order, in one directory, with the programs found on PATH or in the
directories of $QUADMPC_TOOLS (a path list) and the needed files (names ending in .fmu) copied
from there; a page whose needs are not all found is skipped, naming them. And the Dask how-to's
scheduler, worker and sweep commands, which start servers, on 127.0.0.1."""

from __future__ import annotations

import importlib.util
import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _hooks():
    spec = importlib.util.spec_from_file_location("quadmpc_docs_hooks", DOCS / "hooks.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it loads
    spec.loader.exec_module(mod)
    return mod


hooks = _hooks()
TOOLS = tuple(p for p in os.environ.get("QUADMPC_TOOLS", "").split(os.pathsep) if p)


def _pages_with_needs() -> list[str]:
    out = []
    for p in sorted(DOCS.rglob("*.md")):
        rel = p.relative_to(DOCS).as_posix()
        if any(b.needs for b in hooks.extract_blocks(p.read_text(encoding="utf-8"), rel)):
            out.append(rel)
    return out


def _is_file(need: str) -> bool:
    return need.endswith(".fmu")


def _found(need: str) -> bool:
    if _is_file(need):
        return any((Path(d) / need).is_file() for d in TOOLS)
    return shutil.which(need, path=os.pathsep.join((*TOOLS, os.environ.get("PATH", "")))) is not None


@pytest.mark.parametrize("page", _pages_with_needs())
def test_blocks_needing_outside_programs_run(page, tmp_path):
    text = (DOCS / page).read_text(encoding="utf-8")
    blocks = hooks.extract_blocks(text, page)
    needed = sorted({n for b in blocks for n in b.needs})
    missing = [n for n in needed if not _found(n)]
    if missing:
        pytest.skip(f"{page}: {', '.join(missing)} not found on PATH or in $QUADMPC_TOOLS")
    hooks.prepare_workdir(tmp_path, text)
    for need in filter(_is_file, needed):
        shutil.copy(next(Path(d) / need for d in TOOLS if (Path(d) / need).is_file()), tmp_path / need)
    env = hooks.block_env(TOOLS)
    ran = 0
    for b in blocks:
        if b.skip is not None or (b.lang not in hooks.RUN_LANGS and b.file is None):
            continue
        r = hooks.run_block(b, tmp_path, env, timeout=300)
        assert r.returncode == 0, f"{b.where()} failed ({r.returncode}):\n{r.output[-3000:]}"
        ran += bool(b.needs)
        sys.stdout.write(f"--- {b.where()}\n{r.output[-1500:]}")
    assert ran == sum(1 for b in blocks if b.needs and b.skip is None)


def _named(page: str) -> dict:
    text = (DOCS / page).read_text(encoding="utf-8")
    return {b.name: b for b in hooks.extract_blocks(text, page) if b.name}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_howto_runs_on_a_real_scheduler_and_workers(tmp_path):
    """howto/dask.md's scheduler, worker and sweep commands, on 127.0.0.1 (its host and port
    replaced): the sweep joins the running scheduler, and its table has every point."""
    pytest.importorskip("distributed")
    import csv
    import subprocess
    import time

    blocks = _named("howto/dask.md")
    port = _free_port()

    def local(code: str) -> str:
        return code.replace("scheduler-host", "127.0.0.1").replace("8786", str(port))

    env = hooks.block_env()
    procs = []
    try:
        for name in ("dask-scheduler", "dask-worker"):
            cmd = local(blocks[name].code).strip()
            if name == "dask-scheduler":
                cmd += " --host 127.0.0.1 --no-dashboard"
            else:
                cmd += " --no-dashboard"
            procs.append(
                subprocess.Popen(
                    ["bash", "-c", f"exec {cmd}"],
                    cwd=tmp_path,
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=open(tmp_path / f"{name}.log", "w"),
                )
            )
            time.sleep(2.0 if name == "dask-scheduler" else 0.0)
        r = hooks.run_block(
            hooks.Block(
                page="howto/dask.md",
                line=blocks["dask-sweep"].line,
                lang="sh",
                code=local(blocks["dask-sweep"].code) + "\n",
            ),
            tmp_path,
            env,
            timeout=300,
        )
        logs = "".join((tmp_path / f"{n}.log").read_text()[-1500:] for n in ("dask-scheduler", "dask-worker"))
        assert r.returncode == 0, r.output[-3000:] + logs
        rows = list(csv.DictReader(open(tmp_path / "out/sweeps/mass_wind/sweep.csv")))
        assert len(rows) == 18 and all(row["status"] == "completed" for row in rows)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
