"""The documentation site (docs/, mkdocs.yml): the generated reference names every CLI option of
every command and every scenario and sweep key, the sweep key table is what the sweep parser
enforces, the result files' fields are the ones a run writes, the generator is deterministic,
every page in the navigation exists, the block markers mean what docs/about.md says, and the
site builds with every warning an error (blocks not run here: the docs build runs them)."""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"quadmpc_docs_{name}", DOCS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it loads
    spec.loader.exec_module(mod)
    return mod


gen = _load("gen_reference")
hooks = _load("hooks")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, str]:
    out = tmp_path_factory.mktemp("docs")
    return {p.name: p.read_text() for p in gen.write_all(out)}


def _commands(parser: argparse.ArgumentParser, prefix: str = "quadmpc"):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield f"{prefix} {name}", sub
                yield from _commands(sub, f"{prefix} {name}")


def test_every_command_and_option_is_in_the_cli_reference(reference):
    from cosim.cli import build_parser

    text = reference["cli.md"]
    n = 0
    for name, sub in _commands(build_parser()):
        assert f"`{name}`" in text, f"{name} is not in docs/reference/cli.md"
        section = text.split(f"`{name}`\n", 1)[1]
        for a in sub._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            for shown in a.option_strings or [a.dest]:
                assert f"`{shown}`" in section, f"{name} {shown} is not in docs/reference/cli.md"
                n += 1
    assert n > 60


def test_every_scenario_key_is_in_the_scenario_reference(reference):
    from cosim.scenario.schema import KEYS

    text = reference["scenario.md"]
    missing = [k.path for k in KEYS if f"`{k.path.replace('disturbance.', 'disturbance[i].')}`" not in text]
    assert not missing and len(KEYS) > 100


def test_sweep_reference_names_the_keys_the_parser_accepts(reference):
    from cosim.sweep import file

    for section, accepted in (("sweep", file._SWEEP_KEYS), ("axis", file._AXIS_KEYS)):
        documented = {k.name for k in file.SWEEP_SCHEMA if k.section == section}
        assert documented == set(accepted), f"[{section}]: the table and the parser differ"
    for k in file.SWEEP_SCHEMA:
        assert f"`{k.path}`" in reference["sweep.md"]


def _sweep(sweep: dict | None = None, axis: dict | None = None) -> dict:
    doc = {"sweep": {"scenario": "paper", **(sweep or {})}, "axis": [{"key": "plant.m", "values": [0.486]}]}
    if axis is not None:
        doc["axis"] = [{"key": "plant.m", **axis}]
    return doc


@pytest.mark.parametrize(
    "path, inside, outside",
    [
        ("sweep.seed", [0, 7], [-1]),
        ("sweep.timeout", [1e-3, 1e6], [0.0, -1.0, 1.000001e6, 1e308]),
        ("axis.num", [1], [0, 100001]),
    ],
)
def test_sweep_reference_ranges_are_the_parsers(path, inside, outside):
    """What the table's range admits parses, and what it excludes is refused naming the key."""
    from cosim.sweep import file

    key = next(k for k in file.SWEEP_SCHEMA if k.path == path)
    for v in inside:
        assert key.low <= v <= key.high
    section, name = path.split(".")

    def doc(v):
        if section == "sweep":
            return _sweep({name: v})
        return _sweep(axis={"start": 0.4, "stop": 0.5, name: v})

    for v in inside:
        file.parse_sweep(doc(v), "s.toml")
    for v in outside:
        assert not (key.low < v < key.high) or v == key.low and key.low_open
        with pytest.raises(file.SweepError, match=name):
            file.parse_sweep(doc(v), "s.toml")


def test_sweep_reference_choices_are_the_parsers():
    from cosim.sweep import file

    for k in file.SWEEP_SCHEMA:
        if not k.choices or k.type == "array":
            continue
        section, name = k.path.split(".")
        for c in k.choices:
            if section == "sweep":
                file.parse_sweep(_sweep({name: c}), "s.toml")
            else:
                file.parse_sweep(_sweep(axis={name: c, "low": 0.4, "high": 0.5, "num": 2}), "s.toml")
        with pytest.raises(file.SweepError, match=name):
            bad = (
                _sweep({name: "nope"})
                if section == "sweep"
                else _sweep(axis={name: "nope", "low": 0.4, "high": 0.5, "num": 2})
            )
            file.parse_sweep(bad, "s.toml")


def test_result_reference_lists_the_fields_a_run_writes(fmu_path, tmp_path, reference):
    """summary.json's fields as a short run with the Kalman filter and both controllers writes
    them are exactly the documented ones, and every CSV column is in the reference."""
    from cosim.build import run_scenario
    from cosim.results import read_csv, write_results
    from cosim.scenario import parse_scenario

    sc = parse_scenario(
        {"scenario": {"name": "short", "duration": 0.5}, "reference": {"x": {"steps": [[0.1, 1.0]]}}}, "short.toml"
    )
    runs = [run_scenario(fmu_path, sc, kind) for kind in ("full", "parametrized")]
    summary = write_results(runs, tmp_path, fmu_path)
    assert set(summary) == set(gen.SUMMARY_FIELDS)
    for kind in ("full", "parametrized"):
        assert set(summary["controllers"][kind]) == set(gen.CONTROLLER_FIELDS), kind
    header = read_csv(tmp_path / "parametrized.csv")
    for name in header.names:
        assert f"`{name} [{header.units[name]}]`" in reference["results.md"]


def test_the_generator_is_deterministic(tmp_path, reference):
    again = {p.name: p.read_text() for p in gen.write_all(tmp_path)}
    assert again == reference
    assert set(reference) == {"scenario.md", "sweep.md", "cli.md", "fmu.md", "results.md", "tests.md"}
    assert all(t.startswith("<!-- generated by docs/gen_reference.py") for t in reference.values())


SETUP_COMMANDS = (  # the README's two set-up lines (issue 19: unchanged) and the docs build
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && quadmpc run paper",
    'python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]" && pytest',
    'pip install -e ".[docs]" && mkdocs build --strict',
)


def _slug(heading: str) -> str:
    """The anchor MkDocs (Python-Markdown's toc) gives a heading: its text without markup, ASCII,
    lower case, punctuation dropped, spaces to hyphens."""
    import re
    import unicodedata

    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "")
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    return re.sub(r"[-\s]+", "-", re.sub(r"[^\w\s-]", "", text).strip().lower())


def test_the_readme_is_short_and_its_links_resolve(reference):
    """README.md stays a way in (issue 19): at most 200 lines, the two set-up commands and the
    docs build command as they are, and every relative link to a file the repository holds (not
    a generated reference page, which GitHub does not have) and, with #anchor, to a heading of it."""
    import re

    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    for command in SETUP_COMMANDS:
        assert command in text.splitlines() or any(ln.startswith(command + " ") for ln in text.splitlines()), command
    generated = {ROOT / "docs" / "reference" / name for name in reference}
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    local = [ln for ln in links if not re.match(r"[a-z]+:", ln)]
    assert len(local) > 20
    for link in local:
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.is_file(), f"README.md links to {link}: no such file"
        assert target not in generated, f"README.md links to {link}: a generated page (not in the repository)"
        if anchor:
            heads = [ln.lstrip("#").strip() for ln in target.read_text().splitlines() if re.match(r"#{1,6} ", ln)]
            assert anchor in {_slug(h) for h in heads}, f"README.md links to {link}: no such heading"


def _nav_pages(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [p for item in node for p in _nav_pages(item)]
    if isinstance(node, dict):
        return [p for v in node.values() for p in _nav_pages(v)]
    return []


def test_every_page_in_the_navigation_exists(reference):
    import yaml

    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    pages = _nav_pages(config["nav"])
    assert len(pages) == len(set(pages)) > 25
    generated = {f"reference/{name}" for name in reference}
    for p in pages:
        assert (DOCS / p).is_file() or p in generated, f"mkdocs.yml nav: {p} does not exist"
    assert generated <= set(pages)
    assert config["docs_dir"] == "docs" and config["strict"] is True


def test_every_page_s_blocks_and_markers_are_well_formed():
    """Every block of every page parses (markers known, reasons given, TOML valid), and the pages
    run most of their blocks: `not run` stays the exception (`needs:` blocks run in test_docs_tools)."""
    runs = skipped = 0
    for p in sorted(DOCS.rglob("*.md")):
        rel = p.relative_to(DOCS).as_posix()
        if rel.startswith("reference/") and not rel.startswith("reference/api/"):
            continue  # generated
        blocks = hooks.extract_blocks(p.read_text(encoding="utf-8"), rel)
        hooks.published(p.read_text(encoding="utf-8"), rel)
        runs += sum(b.runs for b in blocks)
        skipped += sum(b.lang in hooks.RUN_LANGS and b.skip is not None for b in blocks)
    assert runs >= 50 and skipped < runs / 3, (runs, skipped)


PAGE = """# A page

<!-- file: a.toml -->
```toml
x = 1
```

```sh
cat a.toml
echo ran > out.txt
```
<!-- output -->

- a list item

    <!-- not run: starts a server -->
    <!-- test: server -->
    ```sh
    sleep 1000
    ```

<!-- needs: fmusim -->
```sh
fmusim --version
```

```python
print(open("out.txt").read().strip())
```
"""


def test_block_markers_mean_what_the_about_page_says(tmp_path):
    blocks = hooks.extract_blocks(PAGE, "p.md")
    assert [b.lang for b in blocks] == ["toml", "sh", "sh", "sh", "python"]
    toml, sh, server, tool, py = blocks
    assert toml.file == "a.toml" and not toml.runs
    assert sh.runs and sh.output and sh.line == 8
    assert server.skip == "starts a server" and server.name == "server" and server.code == "sleep 1000\n"
    assert tool.needs == ("fmusim",) and not tool.runs
    run = hooks.run_page("p.md", PAGE, tmp_path)
    assert run.failure is None
    assert [r.output.strip() for r in run.results] == ["", "x = 1", "ran"]


@pytest.mark.parametrize(
    "page, message",
    [
        ("<!-- not run: -->\n```sh\nls\n```\n", "needs its reason"),
        ("<!-- not ran: oops -->\n```sh\nls\n```\n", "unknown block marker"),
        ("```sh\nls\n", "not closed"),
        ("```toml\nx = = 1\n```\n", "not valid TOML"),
        ("<!-- file: ../x -->\n```toml\nx = 1\n```\n", "relative path"),
        ("<!-- not run: why -->\n```sh\nls\n```\n<!-- output -->\n", "does not run"),
    ],
)
def test_malformed_markers_fail_naming_the_page_and_line(page, message):
    with pytest.raises(hooks.BlockError, match=message) as err:
        hooks.extract_blocks(page, "bad.md")
    assert str(err.value).startswith("bad.md:")


def test_a_failing_block_fails_its_page_naming_the_line_and_the_output(tmp_path):
    page = (
        "# x\n\n```sh\necho first\n```\n\n```python\nprint('before')\nraise SystemExit(3)\n```\n\n"
        "```sh\necho never\n```\n"
    )
    run = hooks.run_page("x.md", page, tmp_path)
    assert run.failure is not None and len(run.results) == 2
    assert "x.md:7 (```python block), exit status 3" in run.failure and "before" in run.failure


def test_a_published_file_must_be_written_by_the_page(tmp_path):
    page = (
        "```sh\necho hi > a.png\n```\n<!-- publish: a.png as generated/a.png -->\n"
        "<!-- publish: b.png as generated/b.png -->\n"
    )
    run = hooks.run_page("f.md", page, tmp_path)
    assert "wrote no b.png" in run.failure


@pytest.mark.skipif(shutil.which("mkdocs") is None, reason="mkdocs is not installed (the docs extra)")
def test_the_site_builds_strictly(tmp_path):
    """mkdocs build --strict without running the blocks (the docs build in .ci/run runs them)."""
    env = {**os.environ, "QUADMPC_DOCS_EXECUTE": "0", "NO_MKDOCS_2_WARNING": "1"}
    p = subprocess.run(
        ["mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    for page in ("index.html", "tutorial.html", "reference/scenario.html", "reference/api/controller.html"):
        assert (tmp_path / "site" / page).is_file()
