"""Scenario files on disk and the packaged ones: read as UTF-8 TOML, refusing binary and
oversized files, then parsed."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import tomllib

from cosim.scenario.parse import parse_scenario
from cosim.scenario.spec import Scenario, ScenarioError

MAX_FILE_BYTES = 1 << 20  # a scenario file is a page of TOML, never megabytes
PACKAGED = "cosim.scenario.packaged"


def packaged_scenarios() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(PACKAGED).iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A packaged scenario by name ('paper') or a TOML file by path."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        res = resources.files(PACKAGED) / f"{name_or_path}.toml"
        if not res.is_file():
            raise ScenarioError(
                f"no scenario {str(name_or_path)!r}: give a .toml file or one of {', '.join(packaged_scenarios())}"
            )
        text, source = res.read_text(), f"{name_or_path}.toml"
    else:
        if not p.is_file():
            what = (
                "is a directory, not a scenario file"
                if p.is_dir()
                else "not a regular file (a scenario is a .toml file)"
                if p.exists()
                else "no such scenario file"
            )
            raise ScenarioError(f"{p}: {what}")
        text, source = _read_text(p), str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML: arrays or tables nested too deeply") from None
    return parse_scenario(data, source)


def _read_text(p: Path) -> str:
    """The file as UTF-8 text (TOML's encoding), refusing binary and oversized files."""
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(f"{p}: {size} bytes is too large for a scenario file (at most {MAX_FILE_BYTES})")
        raw = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{p}: not a TOML text file: byte {exc.start} is not UTF-8") from None
    if "\x00" in text:
        raise ScenarioError(f"{p}: not a TOML text file: it holds a NUL byte at {text.index(chr(0))}")
    return text
