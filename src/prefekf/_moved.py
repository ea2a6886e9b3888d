"""Old module paths of prefekf, kept importable after the modules moved into layer folders.

``import prefekf.models`` (or any path in :data:`MOVED`, submodules of a moved package
included) gives the module at its new path — the same module object, not a copy, so
``prefekf.datasets.DatasetError is prefekf.data.datasets.DatasetError``. New code imports
the new paths (docs/architecture.md).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from typing import Any

__all__ = ["MOVED", "install"]

#: old module path → new module path (a package's submodules move with it)
MOVED: dict[str, str] = {
    "prefekf._fields": "prefekf.common.fields",
    "prefekf._optional": "prefekf.common.extras",
    "prefekf.linalg": "prefekf.maths.linalg",
    "prefekf.models": "prefekf.maths.reward_model",
    "prefekf.metrics": "prefekf.maths.evaluation.metrics",
    "prefekf.reward_metrics": "prefekf.maths.evaluation.reward_metrics",
    "prefekf.stats": "prefekf.maths.evaluation.stats",
    "prefekf.acquisition": "prefekf.maths.scoring.acquisition",
    "prefekf.amortised": "prefekf.maths.scoring.amortised",
    "prefekf.kernels": "prefekf.maths.scoring.state_rewards",
    "prefekf.datasets": "prefekf.data.datasets",
    "prefekf.queries": "prefekf.data.pairs",
    "prefekf.oracles": "prefekf.data.oracles",
    "prefekf.predictive": "prefekf.data.pair_scoring",
    "prefekf.config": "prefekf.learning.config",
    "prefekf.task": "prefekf.learning.task",
    "prefekf.scoring": "prefekf.learning.passes",
    "prefekf.schedule": "prefekf.learning.schedule",
    "prefekf.loop": "prefekf.learning.loop",
}


def _target(name: str) -> str | None:
    for old in sorted(MOVED, key=len, reverse=True):
        if name == old or name.startswith(old + "."):
            return MOVED[old] + name[len(old):]
    return None


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old path first (before the file finders, which would load a second copy of
    a moved package's submodule) and hands out the module imported at its new path."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None):
        new = _target(fullname)
        if new is None:
            return None
        spec = importlib.util.spec_from_loader(fullname, self)
        spec.loader_state = new
        return spec

    def create_module(self, spec):
        return importlib.import_module(spec.loader_state)

    def exec_module(self, module) -> None:  # already executed under its new name
        pass


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedModules())
