"""The build cache under damage and misconfiguration (issue 18, items 12, 14, 15): a truncated,
emptied or foreign cached plant FMU, native library or linearisation is rebuilt instead of
failing every run; an unusable QUADMPC_CACHE is one line naming it; fmpy's failed library load
leaves the working directory where it was."""

from __future__ import annotations

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from controller import native
from cosim import cli
from cosim import fmu as fmu_mod

SHORT = "[scenario]\nduration = 0.5\n[estimator]\nkind = 'none'\n[controller]\nhorizon = 10\nsolver = 'daqp'\n"


def _damage(path: Path, how: str, good: Path | None = None) -> None:
    """Spoil a cached file the ways a crash, a full disk or a stray copy leave it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if how == "empty":
        path.write_bytes(b"")
    elif how == "truncated":
        path.write_bytes(good.read_bytes()[:3000])
    elif how == "random":
        path.write_bytes(np.random.default_rng(5).bytes(20_000))
    else:
        raise ValueError(how)


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache of this test's own; the FMU 'build' is a copy of the session's (the real
    compiler runs in test_fmu_build), so only the detection and the replacement are timed here."""
    d = tmp_path / "cache"
    monkeypatch.setenv("QUADMPC_CACHE", str(d))
    return d


@pytest.mark.parametrize("how", ["empty", "truncated", "random"])
def test_a_damaged_cached_plant_fmu_is_built_again(cache, fmu_path, monkeypatch, capsys, how, tmp_path):
    builds = []

    def build(out, fmi_version=2, cc=None):
        builds.append(out)
        shutil.copy(fmu_path, out)
        return Path(out)

    monkeypatch.setattr(fmu_mod, "build_fmu", build)
    cached = fmu_mod.default_fmu_path()
    _damage(cached, how, fmu_path)
    assert fmu_mod.ensure_fmu() == cached and builds == [cached]
    with zipfile.ZipFile(cached) as z:
        assert z.testzip() is None
    assert fmu_mod.ensure_fmu() == cached and len(builds) == 1  # whole now: used as it is
    # and through the command line: the run flies on the rebuilt FMU
    _damage(cached, how, fmu_path)
    (tmp_path / "s.toml").write_text(SHORT)
    rc = cli.main(
        [
            "run",
            str(tmp_path / "s.toml"),
            "--controller",
            "parametrized",
            "--out",
            str(tmp_path / "o"),
            "--quiet",
            "--no-figures",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0 and "internal error" not in err and len(builds) == 2
    assert (tmp_path / "o" / "parametrized.csv").is_file()


def test_a_cached_fmu_for_another_fmi_version_or_machine_is_not_taken(cache, fmu_path, tmp_path):
    cached = fmu_mod.default_fmu_path(3)
    cached.parent.mkdir(parents=True)
    shutil.copy(fmu_path, cached)  # an FMI 2.0 FMU under the FMI 3.0 name
    assert fmu_mod.intact(fmu_path, 2) and not fmu_mod.intact(cached, 3)
    other = tmp_path / "other.fmu"  # the binary's ELF header says another machine
    binary = f"binaries/{fmu_mod.platform_dir(2)}/Quadrotor.so"
    with zipfile.ZipFile(fmu_path) as z, zipfile.ZipFile(other, "w") as o:
        for n in z.namelist():
            data = z.read(n)
            o.writestr(n, data[:18] + b"\xb7\x00" + data[20:] if n == binary else data)  # EM_AARCH64
    assert not fmu_mod.intact(other, 2)
    assert "another machine" in fmu_mod.binary_problem(other, 2)
    from controller import elf

    with zipfile.ZipFile(fmu_path) as z:
        so = z.read(binary)
    assert elf.problem(so) is None
    for cut in (40, 70, 2000, len(so) // 2, len(so) - 1):  # the loader would crash on these (SIGBUS)
        assert "cut off" in elf.problem(so[:cut]) or elf.problem(so[:cut]) == "not an ELF file"
    assert elf.problem(b"\x7fELF" + bytes(60)) is not None


@pytest.fixture
def fresh_native(monkeypatch):
    """Forget the libraries this process loaded, so the test's cache is the one read."""
    from controller import loop_native

    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.setattr(loop_native, "_lib", None)


def test_a_foreign_or_damaged_native_library_is_built_again(tmp_path, monkeypatch, fresh_native):
    """Another library copied over the solver's (it would load, but has none of its symbols), or
    a cut-off copy: both are rebuilt and the solver loads. Each build carries its key string.
    (One cache each: a path this process has loaded stays mapped under its name.)"""
    from controller import loop_native

    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "foreign"))
    target = native.library_path()
    target.parent.mkdir()
    shutil.copy(loop_native.library_path(), target)  # a real, loadable library of the wrong kind
    assert native.load().native_new is not None
    assert target.stem.encode() in target.read_bytes()  # the rebuilt file, with its key
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "cut"))
    native._loaded.clear()
    target = native.ensure_library()
    data = target.read_bytes()
    target.unlink()  # a new file, as a copy cut off by a full disk
    target.write_bytes(data[: len(data) // 2])
    assert native.load().native_step is not None and target.stat().st_size == len(data)


@pytest.mark.parametrize("how", ["empty", "truncated", "random", "shape", "nan"])
def test_a_damaged_linearisation_is_computed_again(tmp_path, model, how):
    from cosim import lincache

    good = lincache.hover_linearisation(model, 0.05, cache=tmp_path)
    path = next(tmp_path.glob("lin-*.npz"))
    if how == "shape":
        with open(path, "wb") as f:
            np.savez(f, **{k: np.zeros(3) for k in lincache.ARRAYS})
    elif how == "nan":
        arrays = {k: getattr(good, k) for k in lincache.ARRAYS}
        arrays["B"] = arrays["B"] * np.nan
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    else:
        _damage(path, how, path)
    lin = lincache.hover_linearisation(model, 0.05, cache=tmp_path)
    assert np.array_equal(lin.A, good.A) and np.array_equal(lin.B, good.B)
    assert lincache._read(path) is not None  # written again, whole
    assert path.stat().st_mode & 0o044 == 0o044  # readable by the others sharing the cache


@pytest.mark.parametrize("setting", ["/proc/quadmpc-cache", "FILE", "FILE/sub"])
def test_an_unusable_cache_is_one_line_naming_quadmpc_cache(setting, tmp_path, monkeypatch, capsys, fmu_path):
    (tmp_path / "FILE").write_text("x")
    value = setting.replace("FILE", str(tmp_path / "FILE"))
    monkeypatch.setenv("QUADMPC_CACHE", value)
    (tmp_path / "s.toml").write_text(SHORT)
    for args in (
        ["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--quiet", "--no-figures"],
        ["run", str(tmp_path / "s.toml"), "--fmu", str(fmu_path), "--out", str(tmp_path / "o")],
        ["robustness", "--flights", "1", "--duration", "3"],
    ):
        rc = cli.main(args)
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and f"QUADMPC_CACHE={value}" in line and "set QUADMPC_CACHE to a writable directory" in line
    assert not (tmp_path / "o").exists()
    with pytest.raises(native.CacheError, match="QUADMPC_CACHE"):
        fmu_mod.ensure_fmu()


def test_an_empty_cache_setting_is_the_default_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    for value in ("", None):
        if value is None:
            monkeypatch.delenv("QUADMPC_CACHE")
        else:
            monkeypatch.setenv("QUADMPC_CACHE", value)
        assert native.cache_dir() == fmu_mod.cache_dir() == tmp_path / "home" / ".cache" / "quadmpc"
    monkeypatch.setenv("QUADMPC_CACHE", "rel")  # relative: fixed where it was read
    assert fmu_mod.cache_dir() == tmp_path / "rel"


def _fmu_with_binary(fmu_path: Path, out: Path, data: bytes) -> Path:
    binary = f"binaries/{fmu_mod.platform_dir(2)}/Quadrotor.so"
    with zipfile.ZipFile(fmu_path) as z, zipfile.ZipFile(out, "w") as o:
        for n in z.namelist():
            o.writestr(n, data if n == binary else z.read(n))
    return out


def _library_missing_a_dependency(tmp_path: Path) -> bytes:
    """A whole shared library that the loader refuses cleanly: it needs libquadmpcgone.so, deleted."""
    cc = native.compiler()
    (tmp_path / "dep.c").write_text("int quadmpc_gone(void) { return 1; }\n")
    (tmp_path / "lib.c").write_text("int quadmpc_gone(void);\nint quadmpc_uses(void) { return quadmpc_gone(); }\n")
    subprocess.run(
        [cc, "-shared", "-fPIC", str(tmp_path / "dep.c"), "-o", str(tmp_path / "libquadmpcgone.so")], check=True
    )
    subprocess.run(
        [
            cc,
            "-shared",
            "-fPIC",
            str(tmp_path / "lib.c"),
            "-L",
            str(tmp_path),
            "-lquadmpcgone",
            "-o",
            str(tmp_path / "lib.so"),
        ],
        check=True,
    )
    (tmp_path / "libquadmpcgone.so").unlink()
    return (tmp_path / "lib.so").read_bytes()


def test_a_library_that_fails_to_load_leaves_the_working_directory(fmu_path, tmp_path, monkeypatch, capsys):
    """fmpy changes into the FMU's binaries folder to load it and stays there when the load fails;
    the Plant's folder is then removed. The working directory is kept, so a relative --out
    still receives the run's error log."""
    broken = _fmu_with_binary(fmu_path, tmp_path / "broken.fmu", _library_missing_a_dependency(tmp_path))
    assert fmu_mod.binary_problem(broken, 2) is None  # whole: only loading it tells
    monkeypatch.chdir(tmp_path)
    with pytest.raises(fmu_mod.PlantError, match="libquadmpcgone"):
        fmu_mod.Plant(broken)
    assert os.getcwd() == str(tmp_path)
    (tmp_path / "s.toml").write_text(SHORT)
    rc = cli.main(
        [
            "run",
            "s.toml",
            "--fmu",
            "broken.fmu",
            "--out",
            "rel/out",
            "--quiet",
            "--no-figures",
            "--controller",
            "parametrized",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "libquadmpcgone" in err and "cannot write" not in err and "instead" not in err, err
    assert (tmp_path / "rel" / "out" / "parametrized.error.log").is_file()
    # a binary that is no shared library at all, or a cut-off one (the loader would crash on it),
    # is refused before any work, naming the file
    so = zipfile.ZipFile(fmu_path).read(f"binaries/{fmu_mod.platform_dir(2)}/Quadrotor.so")
    for name, data in (("garbage", b"not a library"), ("cut", so[:2000])):
        bad = _fmu_with_binary(fmu_path, tmp_path / f"{name}.fmu", data)
        rc = cli.main(["run", "s.toml", "--fmu", str(bad), "--out", "rel/two", "--quiet", "--no-figures"])
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and f"--fmu {bad}: cannot be loaded here" in line and not (tmp_path / "rel" / "two").exists()
