"""Import paths of version 0.2 that moved in 0.3, kept working: `import sidechannel.compare`
(or `from sidechannel.compare import plan`) gives the module at its new place, with a
DeprecationWarning naming it. The CHANGELOG lists the same moves."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    **{f"sidechannel.{m}": f"sidechannel.experiments.{m}" for m in ("compare", "equal_time", "recipes", "probe", "presets")},
    **{f"sidechannel.{m}": f"sidechannel.experiments.{m}" for m in ("tune", "tune_report", "report", "plots")},
    **{f"sidechannel.{m}": f"sidechannel.deploy.{m}" for m in ("predict", "export", "planner")},
    "sidechannel.datasets": "sidechannel.data",
}


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old module name and loads it as the module now at its new place."""

    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec):
        warnings.warn(f"{spec.name} moved to {MOVED[spec.name]}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module) -> None:
        pass  # the module at the new place is already executed


def install() -> None:
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
