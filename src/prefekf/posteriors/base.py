"""The protocol every posterior method implements.

A method is a NamedTuple of pure functions over its own NamedTuple state, so the
active-learning loop, the benchmarks, sweeps and the annotation app never branch on the
method (in the spirit of blackjax's ``SamplingAlgorithm`` and optax's
``GradientTransformation``):

- ``init(key, warmup, capacity) -> state``: ``warmup`` is a batched
  :class:`~prefekf.maths.reward_model.LabelledPairs` (``n >= 0`` rows); ``capacity`` is the maximum
  number of labelled pairs the run will ever hold (warm-up + budget), so methods that
  keep all data can preallocate fixed-shape buffers and compile once.
- ``update(key, state, pair) -> (state, info)``: condition on one new labelled pair
  (unbatched :class:`LabelledPairs`). ``info`` is a NamedTuple of scalar diagnostics.
- ``sample(key, state, n) -> thetas``: ``n`` (static) flat parameter vectors ``[n, P]``
  of the reward MLP drawn from the current posterior.

None of these is jitted inside the library: the loop jits each once per run.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Protocol

from jax import Array

from ..maths.reward_model import LabelledPairs

__all__ = ["PosteriorMethod", "InitFn", "UpdateFn", "SampleFn"]


class InitFn(Protocol):
    def __call__(self, key: Array, warmup: LabelledPairs, capacity: int = 0) -> Any: ...


class UpdateFn(Protocol):
    def __call__(self, key: Array, state: Any, pair: LabelledPairs) -> tuple[Any, Any]: ...


class SampleFn(Protocol):
    def __call__(self, key: Array, state: Any, n: int) -> Array: ...


class PosteriorMethod(NamedTuple):
    """init / update / sample for one posterior approximation (see module docstring).

    ``num_samples`` is the method's M (models per acquisition/prediction); ``name`` is
    the registry name. ``subspace_gaussian(state) -> (mean [d], cov [d, d], basis [P, d],
    offset [P])`` is set by methods whose posterior is a Gaussian over subspace coordinates
    (θ = basis z + offset; PreferenceEKF), which lets the loop reuse draws between labels
    (:mod:`prefekf.learning.passes`); None for the others. ``rebases``: True when ``update`` can
    replace that basis and offset (PreferenceEKF with ``refit_every``); amortised scoring
    then redraws all its models whenever the offset changes.
    """

    name: str
    init: InitFn
    update: UpdateFn
    sample: SampleFn
    num_samples: int
    subspace_gaussian: Callable[[Any], tuple[Any, Any, Any, Any]] | None = None
    rebases: bool = False
