"""Posterior methods behind one protocol, and a registry to build them by name.

``METHODS[name] = (factory, ConfigClass)``; every factory is
``factory(model, config, *, beta=1.0) -> PosteriorMethod``. :func:`make_method` builds the
config from the paper defaults plus keyword overrides.

Fairness variants (SPEC §6.3–6.4): ``num_samples=5`` gives every method the same M (for
the ensemble ``num_samples`` is accepted as an alias of ``num_members``);
``update_steps=k`` (or :func:`reduced_compute`) cuts the baselines' per-label gradient
steps to match the EKF's update cost.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any, Callable

from ..models import RewardMLP
from .base import PosteriorMethod
from .dropout import DropoutConfig, make_dropout
from .ensemble import EnsembleConfig, make_ensemble
from .laplace import LaplaceConfig, make_laplace
from .llmcmc import LLMCMCConfig, make_llmcmc
from .training import reduced_compute

__all__ = [
    "PosteriorMethod",
    "METHODS",
    "make_method",
    "reduced_compute",
    "EnsembleConfig",
    "make_ensemble",
    "DropoutConfig",
    "make_dropout",
    "LaplaceConfig",
    "make_laplace",
    "LLMCMCConfig",
    "make_llmcmc",
]

METHODS: dict[str, tuple[Callable[..., PosteriorMethod], type]] = {}

# The EKF lives in its own module; registered only where that module exists, so this
# package imports before it does (an error *inside* an existing module still raises).
if importlib.util.find_spec(f"{__name__}.subspace_ekf") is not None:
    from .subspace_ekf import EKFConfig, make_ekf

    METHODS["ekf"] = (make_ekf, EKFConfig)
    __all__ += ["EKFConfig", "make_ekf"]

METHODS.update(
    {
        "ensemble": (make_ensemble, EnsembleConfig),
        "dropout": (make_dropout, DropoutConfig),
        "laplace": (make_laplace, LaplaceConfig),
        "llmcmc": (make_llmcmc, LLMCMCConfig),
    }
)

_ALIASES: dict[str, dict[str, str]] = {"ensemble": {"num_samples": "num_members"}}


def make_method(name: str, model: RewardMLP, *, beta: float = 1.0, **overrides: Any) -> PosteriorMethod:
    """Build method ``name`` with its default config updated by ``overrides``.

    Raises ValueError for an unknown method or an override that is not a field of the
    method's config (the message names both).
    """
    if name not in METHODS:
        raise ValueError(f"unknown posterior method {name!r}; known: {sorted(METHODS)}")
    factory, config_cls = METHODS[name]
    aliases = _ALIASES.get(name, {})
    overrides = {aliases.get(k, k): v for k, v in overrides.items()}
    fields = {f.name for f in dataclasses.fields(config_cls)}
    for key in overrides:
        if key not in fields:
            raise ValueError(f"unknown option {key!r} for method {name!r}; options: {sorted(fields)}")
    return factory(model, config_cls(**overrides), beta=beta)
