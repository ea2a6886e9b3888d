"""Posterior methods behind one protocol, and a registry to build them by name.

``METHODS[name] = (factory, ConfigClass)``; every factory is
``factory(model, config, *, beta=1.0) -> PosteriorMethod``. :func:`method_config` builds a
method's frozen config from the paper defaults plus validated overrides (nested ones as
dicts, e.g. ``sgd={"learning_rate": 3e-3}``); :func:`make_method` builds the method.

Fairness variants (paper appendix "Reward learning using same number of model samples", "Training runtime under the same compute budget"): ``num_samples=5`` gives every method the same M (for the
ensemble ``num_samples`` is an alias of ``num_members``); ``update_steps=k`` (or
:func:`reduced_compute`) cuts the baselines' per-label gradient steps to match the EKF's
update cost.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from ..common.fields import ConfigError, build
from ..maths.reward_model import RewardMLP
from .base import InitFn, PosteriorMethod, SampleFn, UpdateFn
from .dropout import DropoutConfig, make_dropout
from .ensemble import EnsembleConfig, make_ensemble
from .laplace import LaplaceConfig, make_laplace
from .llmcmc import LLMCMCConfig, make_llmcmc
from .retraining import reduced_compute
from .subspace_ekf import EKFConfig, make_ekf

__all__ = [
    "PosteriorMethod", "InitFn", "UpdateFn", "SampleFn", "METHODS", "OPTION_DEFAULTS", "method_config", "make_method", "reduced_compute",
    "EKFConfig", "make_ekf", "EnsembleConfig", "make_ensemble", "DropoutConfig", "make_dropout", "LaplaceConfig",
    "make_laplace", "LLMCMCConfig", "make_llmcmc",
]

METHODS: dict[str, tuple[Callable[..., PosteriorMethod], type]] = {
    "ekf": (make_ekf, EKFConfig),
    "ensemble": (make_ensemble, EnsembleConfig),
    "dropout": (make_dropout, DropoutConfig),
    "laplace": (make_laplace, LaplaceConfig),
    "llmcmc": (make_llmcmc, LLMCMCConfig),
}

_ALIASES: dict[str, dict[str, str]] = {"ensemble": {"num_samples": "num_members"}}

#: Named sets of option defaults (``--option-defaults``), applied under the given options.
#: ``refit20`` (the default of a run since 2026-12-25): PreferenceEKF re-fits its subspace
#: every 20 labels — the SGD warm-up re-run on every label held, 2,000 steps from the
#: network's initialisation — and restarts its belief around the new θ* (the best final
#: test log-likelihood found on the tuning data together with power selection, its AUC
#: above random pairs', at about 1.2× the run time; BENCHMARKS.md, "Active querying:
#: diagnosis"). ``paper``: every method's config as the paper has it (the fixed subspace of
#: the warm-up; a record without the setting means it). ``refit``: a cheaper re-fit, every
#: 10 labels with 300 SGD steps warm-started at the posterior mean. ``maze``: PreferenceEKF's
#: warm-up SGD at learning rate 3e-4 (not 3e-3) and moment-matched measurement noise, for
#: the sparse Maze2D tasks, where a faster warm-up fits the tie pairs' coin flips and fixed
#: noise lets InfoGain's labels pull the fit below chance (the best of the settings tried on
#: the mazes' tuning data; BENCHMARKS.md, "Maze2D"). The baselines are the same in all.
OPTION_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "refit20": {"ekf": {"refit_every": 20, "refit_steps": 2000, "refit_start": "init"}},
    "refit": {"ekf": {"refit_every": 10, "refit_steps": 300, "refit_start": "mean"}},
    "maze": {"ekf": {"sgd": {"learning_rate": 3e-4}, "obs_noise": "moment"}},
}
#: Given options that an option set gives way to: the re-fit cannot restart the learned
#: noise belief of ``obs_noise="vb"``, so a VB filter keeps the paper's fixed subspace.
_OPTION_SET_YIELDS: dict[str, tuple[tuple[str, Any], ...]] = {"ekf": (("obs_noise", "vb"),)}


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, nested option dicts key by key (a given
    ``sgd.num_steps`` keeps an option set's ``sgd.learning_rate``)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def method_config(name: str, options: dict[str, Any] | None = None, *, num_samples: int | None = None,
                  defaults: str = "paper") -> Any:
    """Method ``name``'s frozen config: paper defaults, then the option set ``defaults`` of
    :data:`OPTION_DEFAULTS` (unless ``options`` give one it yields to), then ``options`` (field names of its config class, nested
    dataclasses as dicts), then ``num_samples`` if given and not set in ``options``. Raises
    ConfigError naming an unknown method or option."""
    if name not in METHODS:
        raise ConfigError(f"method={name!r}: unknown posterior method; known: {', '.join(sorted(METHODS))}")
    if defaults not in OPTION_DEFAULTS:
        raise ConfigError(f"option_defaults={defaults!r}: unknown; known: {', '.join(OPTION_DEFAULTS)}")
    _, config_cls = METHODS[name]
    aliases = _ALIASES.get(name, {})
    given = {aliases.get(k, k): v for k, v in (options or {}).items()}
    option_set = OPTION_DEFAULTS[defaults].get(name, {})
    if any(given.get(k) == v for k, v in _OPTION_SET_YIELDS.get(name, ())):
        option_set = {}
    opts = _merged(option_set, given)
    if num_samples is not None:
        opts.setdefault(aliases.get("num_samples", "num_samples"), num_samples)
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(opts) - fields)
    if unknown:
        raise ConfigError(f"method.options: unknown option(s) {', '.join(unknown)} for method {name!r}; options: {', '.join(sorted(fields))}")
    return build(config_cls, opts, where="method.options")


def make_method(name: str, model: RewardMLP, *, beta: float = 1.0, **overrides: Any) -> PosteriorMethod:
    """Build method ``name`` with its default config updated by ``overrides``."""
    config = method_config(name, overrides)
    return METHODS[name][0](model, config, beta=beta)
