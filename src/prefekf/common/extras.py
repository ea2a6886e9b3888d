"""Optional dependencies: import one, or say in one line which extra installs it.

The core install (``pip install prefekf``) runs experiments on the built-in, D4RL, SOAR
and generated MuJoCo datasets. Features that need more pull it in through an extra
(see ``pyproject.toml``): ``sweeps`` (Ray, PyYAML), ``mcmc`` (BlackJAX), ``minari``,
``app`` (FastAPI, Uvicorn), ``offline-rl`` (rliable); ``dev`` installs all of them plus
the test tools. Modules that serve such a feature import the package inside the function
that needs it, through :func:`require`, never at module import time.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingExtraError", "require"]

# How the error message names a package (import name -> project name).
_DISPLAY = {
    "ray": "Ray",
    "yaml": "PyYAML",
    "blackjax": "BlackJAX",
    "minari": "Minari",
    "fastapi": "FastAPI",
    "uvicorn": "Uvicorn",
    "rliable": "rliable",
}


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, extra: str, feature: str) -> ModuleType:
    """Import and return ``module``, or raise :class:`MissingExtraError`.

    Args:
        module: dotted import name (``"ray"``, ``"blackjax.adaptation"``).
        extra: the prefekf extra that installs it (``"sweeps"``).
        feature: what needs it, as the user knows it (``"prefekf sweep"``).

    Raises:
        MissingExtraError: one line, e.g. ``prefekf sweep needs Ray: pip install
            'prefekf[sweeps]'``. When the package is installed but fails to import
            (a broken dependency), the reason is appended.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".", 1)[0]
        name = _DISPLAY.get(top, top)
        msg = f"{feature} needs {name}: pip install 'prefekf[{extra}]'"
        missing = getattr(exc, "name", None)
        if missing is not None and missing != top and not missing.startswith(top + "."):
            msg += f" (importing {module} failed: {' '.join(str(exc).split())})"
        raise MissingExtraError(msg, name=missing) from exc
