"""One variable table (fmu_src/variables.py): every generated file is what a fresh generation
gives, and no fact of the table is copied by hand into the sources again."""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

from fmu_src import generate
from fmu_src import variables as V

ROOT = Path(__file__).resolve().parents[1]
TABLE = {ROOT / "fmu_src" / "variables.py", ROOT / "fmu_src" / "generate.py"}


def _hand_written_sources():
    for d, pattern in (("fmu_src", "*.[ch]"), ("controller", "**/*.py"), ("cosim", "**/*.py"), ("cosim", "**/*.c")):
        for p in sorted((ROOT / d).glob(pattern)):
            if p not in TABLE:
                yield p


def _spellings(x: float) -> set[str]:
    """The ways a number gets written by hand: 2.9842e-05, 2.9842e-5, 0.000029842, ..."""
    out = {repr(x), f"{x:g}", f"{x:.6g}"}
    out |= {s.replace("e-0", "e-") for s in out}
    m = re.match(r"(\d)\.(\d+)e-(\d+)", repr(x))
    if m:  # 3.232e-07 also written 3.2320e-7
        out.add(f"{m.group(1)}.{m.group(2)}0e-{int(m.group(3))}")
    return out


def _copies(text: str) -> list[str]:
    """Facts of the table found written out in `text`."""
    distinctive = [p.start for p in V.PARAMETERS if p.start not in (0.0, 0.25, 250.0, 9.81, 1e-3)]
    numbers = {s for x in distinctive for s in _spellings(x)}
    patterns = [rf"(?<![\w.]){re.escape(n)}(?!\w)" for n in numbers]
    patterns += [re.escape(f"{V.HOVER:.5g}") + r"\d*", re.escape(V.INSTANTIATION_TOKEN.strip("{}"))]
    # two names of one group next to each other in quotes: a hand-written list of the table's names
    patterns += [rf'"{a.name}"\s*,\s*"{b.name}"' for a, b in zip(V.VARIABLES, V.VARIABLES[1:]) if a.group == b.group]
    return [m.group(0) for p in patterns for m in re.finditer(p, text)]


def test_no_fact_of_the_table_is_copied_by_hand():
    found = [f"{p.relative_to(ROOT)}: {c}" for p in _hand_written_sources() for c in _copies(p.read_text())]
    assert not found, "copied by hand from fmu_src/variables.py:\n" + "\n".join(found)


def test_the_check_finds_a_copy():
    """The grep above is able to fail: it sees the hover literal, a parameter and a state list."""
    text = f'omega = {V.HOVER!r}\nb = 2.9842e-5\nSTATES = ("x", "x_dot", "y")\n'
    assert len(_copies(text)) == 4, _copies(text)


@pytest.mark.parametrize("fmi_version", [2])
def test_generated_files_in_the_fmu_are_a_fresh_generation(fmu_path, fmi_version):
    with zipfile.ZipFile(fmu_path) as z:
        for rel, text in generate.generated_files(fmi_version).items():
            assert z.read(rel).decode() == text, rel
            assert generate.HEADER in text


def test_model_description_follows_the_table(fmu_path):
    md = read_model_description(str(fmu_path))
    by_name = {v.name: v for v in md.modelVariables}
    assert "time" not in by_name  # FMI 2.0: no explicit independent variable
    for v in V.VARIABLES[1:]:
        x = by_name[v.name]
        assert x.valueReference == V.VR[v.name] and x.unit == v.unit and x.description == v.description
        if v.start is not None:
            assert float(x.start) == v.start
    assert float(by_name["omega1"].start) == V.omega_hover(0.486, 9.81, 2.9842e-5)  # computed, not written
    assert float(md.defaultExperiment.tolerance) == 1e-6
    states = [v.name for v in md.modelVariables if v.causality == "output" and v.initial == "exact"]
    assert tuple(states) == V.STATE_NAMES


def test_python_reads_names_and_units_from_the_table():
    from controller.model import N_STATES, STATE_NAMES
    from cosim import fmu, results

    assert STATE_NAMES is V.STATE_NAMES and fmu.STATE_NAMES is V.STATE_NAMES and N_STATES == 12
    assert results.STATE_COLUMNS[4] == "z [m]" and results.STATE_COLUMNS[7] == "phi_dot [rad/s]"


def test_a_non_contiguous_group_is_refused(monkeypatch):
    swapped = list(V.VARIABLES)
    swapped[1], swapped[13] = swapped[13], swapped[1]
    monkeypatch.setattr(V, "VARIABLES", tuple(swapped))
    with pytest.raises(ValueError, match="not contiguous"):
        generate.c_header()
