"""Shared fixtures: one FMU built from the sources per test session."""

from __future__ import annotations

import pytest

from cosim import fmu as fmu_mod


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory):
    """A fresh build of fmu_src/ (tests exercise the build itself as well as the plant)."""
    return fmu_mod.build_fmu(tmp_path_factory.mktemp("fmu") / "Quadrotor.fmu")


@pytest.fixture(scope="session")
def model(fmu_path):
    from controller import QuadrotorModel

    return QuadrotorModel.from_fmu(fmu_path)


@pytest.fixture(scope="session")
def paper():
    from cosim.scenario import load_scenario

    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_runs(fmu_path, paper):
    """The paper scenario flown once per session by each controller (DAQP)."""
    from cosim.build import run_scenario

    return {k: run_scenario(fmu_path, paper, k) for k in ("full", "parametrized")}


@pytest.fixture(scope="session")
def fmu3_path(tmp_path_factory):
    """The FMI 3.0 build of the same sources."""
    return fmu_mod.build_fmu(tmp_path_factory.mktemp("fmu3") / "Quadrotor.fmu", fmi_version=3)
