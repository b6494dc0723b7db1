"""The sweep's plan beside its table: OUT/sweep.json (the points, the FMU and its hash), and the
check that every row of one table comes from one plant."""

from __future__ import annotations

import json
from pathlib import Path

from cosim.sweep.file import Sweep


def fmu_digest(fmu_path: str | Path) -> str:
    """SHA-256 of the FMU's contents (each member's name and bytes, not the zip's timestamps, so
    a rebuild of the same sources matches): rows of one table must come from one plant."""
    import hashlib
    import zipfile

    h = hashlib.sha256()
    try:
        with zipfile.ZipFile(fmu_path) as z:
            for name in sorted(z.namelist()):
                h.update(name.encode() + b"\0" + z.read(name))
    except zipfile.BadZipFile:
        h.update(Path(fmu_path).read_bytes())
    return h.hexdigest()


def check_same_plant(out: Path, fmu_path: Path) -> None:
    """Refuse to add rows to OUT/sweep.csv flown on another FMU than its existing rows (the
    point ids hash the settings, not the plant): ValueError naming both."""
    plan, table = out / "sweep.json", out / "sweep.csv"
    if not (plan.is_file() and table.is_file() and table.stat().st_size):
        return
    try:
        before = json.loads(plan.read_text()).get("fmu_sha256")
    except (OSError, ValueError):
        return
    if before and before != fmu_digest(fmu_path):
        raise ValueError(
            f"{table} holds rows flown on another FMU (sha256 {before[:12]}, now "
            f"{fmu_digest(fmu_path)[:12]} from {fmu_path}): choose another --out to fly this one"
        )


def write_plan(sweep: Sweep, out: Path, fmu_path: Path) -> Path:
    """OUT/sweep.json: the sweep file, its axes, every point's id and settings, the FMU (and its
    hash) and the versions it ran with."""
    from cosim.results import versions

    out.mkdir(parents=True, exist_ok=True)
    plan = {
        "name": sweep.name,
        "description": sweep.description,
        "source": sweep.source,
        "fmu": str(fmu_path),
        "fmu_sha256": fmu_digest(fmu_path),
        "versions": versions("daqp"),
        "maps": list(sweep.maps),
        "axes": [{"key": a.key, "values": list(a.values), "group": a.group} for a in sweep.axes],
        "points": [
            {"index": p.index, "id": p.id, "controller": p.controller, "settings": p.settings} for p in sweep.points
        ],
    }
    path = out / "sweep.json"
    path.write_text(json.dumps(plan, indent=1))
    return path
