"""The co-simulation side of quadmpc: the plant FMU and its slave (fmu.py), scenarios (scenario/),
the build of a run's collaborators (build.py), the master loop (master.py), result files
(results.py), figures and comparisons; sweeps (sweep/), export (export/), benchmarks (bench/)
and the command line (cli/) above them.

Modules that moved when the package was given its rooms still import from their old names,
with a DeprecationWarning naming the new place (see MOVED)."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {  # old module -> where it lives now
    "cosim.sweepfile": "cosim.sweep.file",
    "cosim.sweeptable": "cosim.sweep.table",
    "cosim.sweepworker": "cosim.sweep.worker",
    "cosim.sweepfigures": "cosim.sweep.figures",
    "cosim.controller_fmu": "cosim.export.runtime",
    "cosim.robustness": "cosim.bench.robustness",
    "cosim.scenarios": "cosim.scenario.packaged",
    "cosim.sweeps": "cosim.sweep.packaged",
}


class _MovedLoader(importlib.abc.Loader):
    def __init__(self, new: str):
        self.new = new

    def create_module(self, spec):
        warnings.warn(f"{spec.name} has moved to {self.new}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module(self.new)

    def exec_module(self, module) -> None:
        pass  # the new module is already executed


class _MovedFinder(importlib.abc.MetaPathFinder):
    """Finds the old names of moved modules and hands out the new module under them."""

    def find_spec(self, fullname, path, target=None):
        if fullname in MOVED:
            return importlib.util.spec_from_loader(fullname, _MovedLoader(MOVED[fullname]))
        return None


if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
    sys.meta_path.append(_MovedFinder())
