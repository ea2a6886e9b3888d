"""The memory a run needs, estimated before anything is computed, so a network or a
method that cannot fit is refused in one line instead of dying in the allocator.

The estimate is a lower bound of what must be resident at once:

- the method's state after ``init`` — exact, from :func:`jax.eval_shape` of
  ``method.init`` on the warm-up shapes (no array is allocated): the EKF's basis
  ``A [P, d]``, offset and ``d × d`` covariance (paper §4), the ensemble's ``M`` networks
  with their optimiser state, Laplace's ``[P, P]`` Cholesky factor with the dense GGN
  (``curvature = "dense"``), the label buffers of the retraining baselines;
- plus the larger of two transients: the ``M`` posterior draws ``[M, P]`` every
  acquisition and prediction uses, or, for the EKF's SVD subspace, the kept SGD iterates
  ``[200, P]`` it decomposes (220 for a 2,000-step re-fit; paper appendix "Implementation
  details"; the SGD holds only those, for the warm-up and every re-fit).

Scoring buffers are chunked (``--model-chunk``, ``--state-chunk``) and the data are
already loaded, so neither is counted. A run is refused only when this lower bound
exceeds the machine's physical memory; the paper's scaling experiments (widths up to
1024, depth 3, ~2M parameters, M = 100) estimate a few GB. :func:`check_memory` skips the
tracing when a crude upper bound is already far below the memory, so ordinary runs pay
nothing for the check.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..learning.config import ConfigError, RunConfig

__all__ = ["MemoryEstimate", "physical_memory", "mlp_num_params", "estimate_memory", "check_memory"]

_F32 = 4


def physical_memory() -> int | None:
    """Bytes of physical memory of this machine (``os.sysconf``, else ``/proc/meminfo``), or None."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def mlp_num_params(obs_dim: int, hidden: Sequence[int]) -> int:
    """Parameters of the reward MLP ``obs_dim → hidden… → 1`` (weights and biases)."""
    sizes = (int(obs_dim), *map(int, hidden), 1)
    return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))


def _gb(n: float) -> str:
    return f"{n / 1e9:,.1f} GB" if n >= 1e8 else f"{n / 1e6:,.1f} MB"


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a run needs at least (see the module docstring)."""

    method: str
    num_params: int
    state_bytes: int
    transient_bytes: int
    transient: str
    exact: bool = True  # False: before the data were loaded (one feature, one-state segments)

    @property
    def total_bytes(self) -> int:
        return self.state_bytes + self.transient_bytes

    def describe(self) -> str:
        at_least = "" if self.exact else "at least "
        return (f"the reward MLP has {at_least}{self.num_params:,} parameters and method {self.method} needs {at_least or 'about '}"
                f"{_gb(self.total_bytes)} (its state {_gb(self.state_bytes)} + {self.transient} {_gb(self.transient_bytes)})")


def _held_iterates(config: RunConfig) -> int:
    """SGD iterates the EKF's SVD subspace holds at once (0 for a random subspace or another
    method): the kept ones only (:func:`prefekf.posteriors.subspace.kept_sgd_iterates`; 200
    for the warm-up, 220 for a 2,000-step re-fit)."""
    if config.method.name != "ekf":
        return 0
    cfg = config.method.method_config()
    if cfg.subspace != "svd" and not cfg.refit_every:
        return 0
    if not cfg.refit_every:
        return cfg.sgd.num_kept
    from ..posteriors.subspace_ekf import refit_sgd_config

    return max(cfg.sgd.num_kept, refit_sgd_config(cfg.sgd, cfg.refit_steps).num_kept)


def estimate_memory(config: RunConfig, obs_dim: int, max_len: int, *, exact: bool = True) -> MemoryEstimate:
    """The lower bound of the module docstring for ``config`` on data of ``obs_dim``
    features and segments of ``max_len`` states (ConfigError if the method cannot be
    built, e.g. a subspace larger than the network)."""
    import jax
    import jax.numpy as jnp

    from ..learning.loop import build_method
    from ..maths.reward_model import LabelledPairs

    model, method = build_method(config, obs_dim, max_len)
    n, L, D = config.task.warmup, int(max_len), int(obs_dim)
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    warm = LabelledPairs(f32(n, L, D), f32(n, L), f32(n, L, D), f32(n, L), f32(n), f32(n))
    capacity = n + config.budget
    state = jax.eval_shape(lambda k, w: method.init(k, w, capacity), jax.random.key(0), warm)
    state_bytes = sum(int(np.prod(x.shape, dtype=np.float64)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(state))
    P, M = int(model.num_params), int(method.num_samples)
    draws, iterates = M * P * _F32, _held_iterates(config) * P * _F32
    transient = (f"{M} posterior draws", draws) if draws >= iterates else (f"{_held_iterates(config)} kept SGD iterates of the subspace", iterates)
    return MemoryEstimate(config.method.name, P, state_bytes, transient[1], transient[0], exact)


def _upper_bound(config: RunConfig, obs_dim: int, max_len: int) -> float:
    """A crude upper bound of :func:`estimate_memory` (no tracing): two ``[P, P]``
    matrices (a dense GGN and its factor; the EKF's ``d ≤ P``), ``4 M + 10⁴`` vectors of
    ``P`` plus the SGD iterates, and the label buffers."""
    P = mlp_num_params(obs_dim, config.model.hidden)
    M = config.method.num_samples or 100
    capacity = config.task.warmup + config.budget
    vectors = 4 * M + 10_000 + _held_iterates(config)
    return _F32 * (2.0 * P * P + float(P) * vectors + 4.0 * capacity * max_len * (obs_dim + 1)) + 64e6


def check_memory(config: RunConfig, obs_dim: int | None = None, max_len: int | None = None, *,
                 available: int | None = None) -> MemoryEstimate | None:
    """Refuse (ConfigError, one line with the numbers) a run whose estimate exceeds the
    physical memory (``available``, default :func:`physical_memory`). Without the data's
    ``obs_dim`` / ``max_len`` (before loading it) the estimate takes one feature and
    one-state segments — still a lower bound — and a method that cannot be built at that
    size is left to the check with the data. Returns the estimate, or None when it was
    not needed (far below the memory) or not possible."""
    limit = physical_memory() if available is None else available
    if limit is None:
        return None
    exact = obs_dim is not None and max_len is not None
    D, L = (int(obs_dim), int(max_len)) if exact else (1, 1)
    if _upper_bound(config, D, L) <= limit / 2:
        return None
    try:
        est = estimate_memory(config, D, L, exact=exact)
    except ConfigError:
        if exact:
            raise
        return None
    if est.total_bytes > limit:
        hidden = ",".join(map(str, config.model.hidden))
        raise ConfigError(f"--hidden {hidden} (method {config.method.name}): {est.describe()}, more than this machine's "
                          f"{_gb(limit)} of physical memory; "
                          "use a smaller network (--hidden), fewer posterior samples (--num-samples) or a smaller method state "
                          "(e.g. --subspace-dim)")
    return est
