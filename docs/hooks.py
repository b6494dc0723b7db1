"""MkDocs hooks of the documentation site: write the generated reference pages before the
build, and run every ```sh / ```python block of every page so that no command can rot.

Blocks run page by page, in page order, in a fresh temporary working directory per page (later
blocks see the files earlier ones wrote), with the environment of the build (QUADMPC_CACHE
kept, the interpreter's bin directory first on PATH, matplotlib on Agg) and a timeout. A failing
block fails the build naming the page, the block's line and its output. Markers are HTML
comments on the lines just before a block's opening fence:

    <!-- not run: REASON -->   shown, never run by the build (the reason is required)
    <!-- needs: TOOL ... -->   needs programs (fmusim, OMSimulator, ...) or files (VanDerPol.fmu)
                               from outside the project: not run by the build;
                               tests/test_docs_tools.py runs it where they are found
    <!-- file: NAME -->        the block (any language, e.g. toml) is written to NAME in the page's
                               working directory before the blocks after it run
    <!-- test: NAME -->        a name by which a test finds the block (tests/test_docs_tools.py)
    <!-- timeout: SECONDS -->  this block's timeout (default QUADMPC_DOCS_TIMEOUT or 180 s)

and after a run block's closing fence ``<!-- output -->`` is replaced by what it printed. A line
``<!-- publish: PATH as SITE_PATH -->`` anywhere on a page copies the file PATH that the page's
blocks wrote (e.g. out/step/fig2a_xy.png) into the site as SITE_PATH (relative to docs/, e.g.
generated/tutorial/step_xy.png), so the page's figures are the output of its own commands. Other
```toml blocks must be valid TOML. QUADMPC_DOCS_EXECUTE=0 skips running (for `mkdocs serve`
previews); QUADMPC_DOCS_JOBS (default 2) pages run side by side."""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
RUN_LANGS = {"sh": "sh", "bash": "sh", "python": "python"}
MARKERS = ("not run", "needs", "file", "test", "timeout")
DEFAULT_TIMEOUT = 180.0
OUTPUT_MARKER = "<!-- output -->"
MAX_OUTPUT_LINES = 60
COPIED = ("tests/baselines", "tests/fmus")  # repository files the pages' commands use, copied into their working dirs

log = logging.getLogger("mkdocs.hooks.quadmpc")
_FENCE = re.compile(r"^(?P<indent>[ ]*)(?P<fence>`{3,}|~{3,})\s*(?P<lang>[A-Za-z0-9_+-]*)[^`]*$")
_COMMENT = re.compile(r"^\s*<!--\s*(?P<body>.*?)\s*-->\s*$")
_PUBLISH = re.compile(r"^\s*<!--\s*publish:\s*(?P<src>\S+)\s+as\s+(?P<dest>\S+)\s*-->\s*$", re.M)
# a valid 1x1 PNG: what a published figure is when the blocks are not run (QUADMPC_DOCS_EXECUTE=0)
PLACEHOLDER_PNG = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489000000"
    "0b49444154789c6360000200000500017a5eab3f0000000049454e44ae426082"
)


class BlockError(ValueError):
    """A malformed marker or block; the message names the page and the line."""


@dataclass
class Block:
    """One fenced code block of a page and what its markers say."""

    page: str
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    skip: str | None = None  # why it is not run by the build (None: it is run)
    needs: tuple[str, ...] = ()  # programs outside the project it needs
    file: str | None = None
    name: str | None = None
    timeout: float | None = None
    output: bool = False  # `<!-- output -->` follows it
    end_line: int = 0  # 1-based line of the closing fence
    index: int = 0  # its position among the page's blocks (0-based)

    @property
    def runs(self) -> bool:
        """Run by the docs build: a shell or Python block without not-run / needs markers."""
        return self.lang in RUN_LANGS and self.skip is None and not self.needs

    def where(self) -> str:
        return f"{self.page}:{self.line} (```{self.lang} block)"


def _markers(lines: list[str], i: int, page: str) -> dict[str, str]:
    """The marker comments on the lines directly above line i (0-based)."""
    found: dict[str, str] = {}
    j = i - 1
    while j >= 0:
        m = _COMMENT.match(lines[j])
        if not m:
            break
        key, _, value = m.group("body").partition(":")
        key = key.strip().lower()
        if key in MARKERS:
            if key in found:
                raise BlockError(f"{page}:{j + 1}: marker {key!r} given twice for one block")
            found[key] = value.strip()
        elif ":" in m.group("body") and re.fullmatch(r"[a-z ]+", key) and key != "output":
            raise BlockError(f"{page}:{j + 1}: unknown block marker {key!r} (known: {', '.join(MARKERS)})")
        j -= 1
    return found


def extract_blocks(text: str, page: str) -> list[Block]:
    """Every fenced code block of a Markdown page, with its markers checked."""
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = len(m.group("indent")), m.group("fence"), m.group("lang").lower()
        close = re.compile(rf"^[ ]{{0,{indent + 3}}}{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise BlockError(f"{page}:{i + 1}: code block not closed")
        code = "\n".join(ln[indent:] if ln[:indent].strip() == "" else ln for ln in lines[i + 1 : j]) + "\n"
        mk = _markers(lines, i, page)
        b = Block(page=page, line=i + 1, lang=lang, code=code, end_line=j + 1, index=len(blocks))
        if "not run" in mk:
            if not mk["not run"]:
                raise BlockError(f"{b.where()}: `not run` needs its reason: <!-- not run: why -->")
            b.skip = mk["not run"]
        if "needs" in mk:
            b.needs = tuple(mk["needs"].replace(",", " ").split())
            if not b.needs:
                raise BlockError(f"{b.where()}: `needs` names no program")
        if "file" in mk:
            name = mk["file"]
            if not name or Path(name).is_absolute() or ".." in Path(name).parts:
                raise BlockError(f"{b.where()}: file: {name!r} must be a relative path inside the working directory")
            b.file = name
        b.name = mk.get("test") or None
        if "timeout" in mk:
            try:
                b.timeout = float(mk["timeout"])
            except ValueError:
                raise BlockError(f"{b.where()}: timeout: {mk['timeout']!r} is not a number of seconds") from None
        nxt = lines[j + 1].strip() if j + 1 < len(lines) else ""
        if nxt == OUTPUT_MARKER:
            if not b.runs:
                raise BlockError(f"{b.where()}: {OUTPUT_MARKER} after a block the build does not run")
            b.output = True
        if lang == "toml" and b.file is None and b.skip is None:
            try:
                tomllib.loads(b.code)
            except tomllib.TOMLDecodeError as exc:
                raise BlockError(f"{b.where()}: not valid TOML: {exc}") from None
        blocks.append(b)
        i = j + 1
    return blocks


def block_env(extra_path: tuple[str, ...] = ()) -> dict[str, str]:
    """The environment blocks run in: the build's, with this interpreter's scripts first on PATH."""
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join((*extra_path, str(Path(sys.executable).parent), env.get("PATH", "")))
    env.setdefault("MPLBACKEND", "Agg")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # the CLI does the same; python blocks share 2 cores
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.pop("QUADMPC_DOCS_EXECUTE", None)
    return env


def prepare_workdir(work: Path, text: str) -> None:
    """Copy the repository files a page's commands refer to (e.g. tests/baselines) into its directory."""
    for rel in COPIED:
        if rel in text and (ROOT / rel).exists():
            shutil.copytree(ROOT / rel, work / rel, dirs_exist_ok=True)


@dataclass
class BlockResult:
    block: Block
    returncode: int | None  # None: timed out
    output: str
    seconds: float


def run_block(b: Block, work: Path, env: dict[str, str], timeout: float | None = None) -> BlockResult:
    """Run one block (or write its file) in `work`; the output is stdout and stderr together."""
    t0 = time.perf_counter()
    if b.file is not None:
        dest = work / b.file
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(b.code)
        if b.lang not in RUN_LANGS:
            return BlockResult(b, 0, "", 0.0)
    if b.lang not in RUN_LANGS:
        return BlockResult(b, 0, "", 0.0)
    if RUN_LANGS[b.lang] == "sh":
        cmd = ["bash", "-e", "-o", "pipefail", "-c", b.code]
    else:
        cmd = [sys.executable, "-c", b.code]
    limit = b.timeout or timeout or float(os.environ.get("QUADMPC_DOCS_TIMEOUT", DEFAULT_TIMEOUT))
    try:
        p = subprocess.run(
            cmd,
            cwd=work,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            timeout=limit,
            text=True,
            errors="replace",
        )
        return BlockResult(b, p.returncode, p.stdout, time.perf_counter() - t0)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return BlockResult(b, None, out + f"\n[timed out after {limit:g} s]", time.perf_counter() - t0)


@dataclass
class PageRun:
    page: str
    results: list[BlockResult] = field(default_factory=list)
    failure: str | None = None
    seconds: float = 0.0
    published: dict[str, bytes] = field(default_factory=dict)  # site path -> content


def published(text: str, page: str) -> list[tuple[str, str]]:
    """The page's `<!-- publish: PATH as SITE_PATH -->` lines, checked."""
    out = []
    for m in _PUBLISH.finditer(text):
        src, dest = m.group("src"), m.group("dest")
        for name in (src, dest):
            if Path(name).is_absolute() or ".." in Path(name).parts:
                raise BlockError(f"{page}: publish: {name!r} must be a relative path without '..'")
        out.append((src, dest))
    return out


def run_page(page: str, text: str, base: Path) -> PageRun:
    """Run a page's blocks in order in a new directory under `base`; stop at the first failure."""
    run = PageRun(page)
    blocks = [b for b in extract_blocks(text, page) if b.runs or (b.file and b.skip is None)]
    if not any(b.runs for b in blocks):
        return run
    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix=re.sub(r"\W", "_", page) + "-", dir=base))
    prepare_workdir(work, text)
    env = block_env()
    for b in blocks:
        r = run_block(b, work, env)
        run.results.append(r)
        if r.returncode != 0:
            status = "timed out" if r.returncode is None else f"exit status {r.returncode}"
            tail = "\n".join(r.output.rstrip().splitlines()[-40:])
            first = b.code.strip().splitlines()[0] if b.code.strip() else ""
            run.failure = (
                f"docs block failed: {b.where()}, {status} after {r.seconds:.1f} s\n"
                f"  block starts: {first}\n  output:\n" + "\n".join("    " + ln for ln in tail.splitlines())
            )
            break
    else:
        for src, dest in published(text, page):
            if not (work / src).is_file():
                run.failure = f"docs page {page}: publish: its blocks wrote no {src}"
                break
            run.published[dest] = (work / src).read_bytes()
    run.seconds = time.perf_counter() - t0
    return run


# ----------------------------------------------------------------------------- MkDocs events
_outputs: dict[tuple[str, int], str] = {}
_published: dict[str, bytes] = {}  # site path -> content, from the pages' publish lines
_done: dict[str, str] = {}  # page -> digest of the text last run successfully (mkdocs serve)
_tmp: tempfile.TemporaryDirectory | None = None


def _execute() -> bool:
    return os.environ.get("QUADMPC_DOCS_EXECUTE", "1") not in ("0", "no", "false", "")


def on_pre_build(config, **kwargs) -> None:
    """Write docs/reference/{scenario,sweep,cli,fmu}.md from the facts' own sources."""
    sys.path.insert(0, str(DOCS))
    try:
        import gen_reference
    finally:
        sys.path.remove(str(DOCS))
    gen_reference.write_all(Path(config["docs_dir"]))


def on_files(files, config, **kwargs):
    """Check every page's blocks and run those the build runs (pages side by side)."""
    from mkdocs.exceptions import PluginError

    global _tmp
    pages = {}
    for f in files.documentation_pages():
        text = Path(f.abs_src_path).read_text(encoding="utf-8")
        try:
            extract_blocks(text, f.src_uri)
            published(text, f.src_uri)
        except BlockError as exc:
            raise PluginError(str(exc)) from None
        pages[f.src_uri] = text
    if not _execute():
        log.info("docs blocks not run (QUADMPC_DOCS_EXECUTE=0): published figures are placeholders")
        for p, text in pages.items():
            for _, dest in published(text, p):
                _add(files, config, dest, _published.get(dest, PLACEHOLDER_PNG))
        return files
    todo = {p: t for p, t in pages.items() if _done.get(p) != hashlib.sha256(t.encode()).hexdigest()}
    if _tmp is None:
        _tmp = tempfile.TemporaryDirectory(prefix="quadmpc-docs-")
    jobs = max(1, int(os.environ.get("QUADMPC_DOCS_JOBS", "2")))
    t0 = time.perf_counter()
    # longest pages first, so that two workers end together
    order = sorted(todo, key=lambda p: -sum(1 for b in extract_blocks(todo[p], p) if b.runs))
    with ThreadPoolExecutor(jobs) as pool:
        runs = list(pool.map(lambda p: run_page(p, todo[p], Path(_tmp.name)), order))
    failures = [r.failure for r in runs if r.failure]
    n = sum(len(r.results) for r in runs)
    for r in runs:
        for res in r.results:
            _outputs[(r.page, res.block.index)] = res.output
        _published.update(r.published)
        if r.results:
            log.info(f"docs blocks: {r.page}: {len(r.results)} in {r.seconds:.1f} s")
        if not r.failure:
            _done[r.page] = hashlib.sha256(todo[r.page].encode()).hexdigest()
    log.info(f"docs blocks: {n} run on {len(runs)} pages in {time.perf_counter() - t0:.1f} s")
    if failures:
        raise PluginError("\n".join(failures))
    for p, text in pages.items():
        for _, dest in published(text, p):
            _add(files, config, dest, _published[dest])
    return files


def _add(files, config, dest: str, content: bytes) -> None:
    """Put a published file into the site (replacing one of the same path)."""
    from mkdocs.structure.files import File

    old = files.get_file_from_path(dest)
    if old is not None:
        files.remove(old)
    files.append(File.generated(config, dest, content=content))


def _shown(output: str) -> str:
    lines = output.rstrip().splitlines()
    if len(lines) > MAX_OUTPUT_LINES:
        lines = lines[: MAX_OUTPUT_LINES // 2] + ["..."] + lines[-MAX_OUTPUT_LINES // 2 :]
    return "\n".join(lines)


def on_page_markdown(markdown: str, page, config, files, **kwargs) -> str:
    """Replace each `<!-- output -->` by what the block above it printed in this build."""
    if OUTPUT_MARKER not in markdown:
        return markdown
    lines = markdown.splitlines()
    for b in reversed(extract_blocks(markdown, page.file.src_uri)):
        if not b.output:
            continue
        indent = " " * (len(lines[b.line - 1]) - len(lines[b.line - 1].lstrip()))
        out = _outputs.get((page.file.src_uri, b.index))
        body = _shown(out) if out is not None else "(not run in this build: QUADMPC_DOCS_EXECUTE=0)"
        shown = [
            f"{indent}Output (this build):",
            "",
            f"{indent}```text",
            *(indent + ln for ln in body.splitlines()),
            f"{indent}```",
        ]
        lines[b.end_line : b.end_line + 1] = shown
    return "\n".join(lines) + "\n"
