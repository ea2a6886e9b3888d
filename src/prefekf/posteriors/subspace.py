"""Affine parameter subspaces θ(z) = A z + θ* for subspace inference.

Two constructions (paper §4 and appendix "Implementation details"), picked by name from :data:`SUBSPACES`:

- ``"svd"``: run plain SGD (lr 3e-3, momentum 0.9, batch size 1) on the warm-up pairs
  for 420 steps, drop the first 20 iterates and keep every other one (200 iterates);
  A = top-d right singular vectors of the iterate matrix, θ* = last iterate.
  By default the iterates are not centred: the span then contains θ* itself, so z can
  rescale the whole network, and 200 iterates give a full rank-200 basis for the default
  d = 200. ``center=True`` subtracts the iterates' mean first (the principal components
  of the SGD trajectory the paper speaks of; rank ≤ 199). If d exceeds the number of
  iterates, the basis is completed with random directions orthogonalised against it.
  ``energy=e`` (0 < e ≤ 1) keeps only the r leading directions whose squared singular
  values reach the fraction e of the total (r ≤ d) and zeroes the other columns of A, so
  shapes stay ``[P, d]`` (one compilation) and a zero column carries no signal. With
  uncentred iterates the first direction (≈ θ*) holds nearly all the energy, so the
  energy rule is meant for ``center=True``.
- ``"random"``: A = Gaussian matrix with unit-norm columns (Li et al. 2018);
  θ* = the SGD result when warm-up data exist, else the network's initialisation.
  This is the mode used when there is no warm-up data.

Learning rate: the paper's appendix text says 1e-4, the authors' released configuration
3e-3. At 1e-4 the iterates barely move and few of the 200 singular directions carry more
than float32 noise; 3e-3 won the tuning comparison of {1e-4, 1e-3, 3e-3, 1e-2} on tuning
data (BENCHMARKS.md, "EKF fidelity: tuning"), so it is the default;
``-o sgd.learning_rate=1e-4`` gives the paper text's value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import Array

from ..common.fields import ConfigError, check, setting
from ..maths.reward_model import LabelledPairs, RewardMLP, bt_loss

__all__ = ["SGDConfig", "Subspace", "iterate_spread", "sgd_iterates", "kept_sgd_iterates", "energy_rank", "svd_subspace", "random_subspace", "SUBSPACES", "build_subspace"]


@dataclass(frozen=True)
class SGDConfig:
    """SGD used to find θ* and the SVD directions (paper appendix defaults, except the
    learning rate: 3e-3 as in the authors' released configuration, chosen on tuning data;
    see the module docstring)."""

    learning_rate: float = setting(3e-3, gt=0.0, help="SGD learning rate of the subspace warm-up (paper text 1e-4; 3e-3 chosen on tuning data, BENCHMARKS.md).")
    momentum: float = setting(0.9, ge=0.0, lt=1.0, help="SGD momentum.")
    batch_size: int = setting(1, ge=1, help="SGD minibatch size.")
    num_steps: int = setting(420, ge=1, help="SGD steps on the warm-up pairs.")
    optimizer: str = setting("sgd", choices=("sgd", "adam"), help="sgd (with momentum, the paper's) or adam (momentum "
                             "unused; as the baselines train their networks).")
    burnin: int = setting(20, ge=0, help="Iterates dropped before the SVD.")
    thin: int = setting(2, ge=1, help="Keep every thin-th iterate.")

    @property
    def num_kept(self) -> int:
        """Iterates kept for the subspace: steps burnin, burnin + thin, … (200 with the defaults)."""
        return len(range(self.burnin, self.num_steps, self.thin))

    def __post_init__(self) -> None:
        check(self, "method.options.sgd")
        if self.burnin >= self.num_steps:
            raise ConfigError(f"method.options.sgd.burnin={self.burnin}: must be < num_steps={self.num_steps}")


class Subspace(NamedTuple):
    """θ(z) = basis @ z + offset.  basis: ``[P, d]``; offset: ``[P]``; spread: ``[d]``, the
    variance of the kept SGD iterates along each basis column (:func:`iterate_spread`), or
    None where no SGD ran (a random basis around a model fitted before the method)."""

    basis: Array
    offset: Array
    spread: Array | None = None


def iterate_spread(kept: Array, basis: Array) -> Array:
    """Var_t(⟨θ_t, a_j⟩) for kept iterates ``[T, P]`` and basis columns a_j ``[P, d]`` → ``[d]``:
    how far the SGD trajectory moved along each direction (SWAG's diagonal, Maddox et al.
    2019, in the subspace's coordinates). A zeroed column (``energy``) gets 0."""
    coords = kept @ basis  # [T, d]
    return jnp.var(coords, axis=0)


def _sgd_step(model: RewardMLP, data: LabelledPairs, cfg: SGDConfig, beta: float):
    """The optimiser and one SGD step ``(θ, opt_state), key -> (θ', opt_state')`` on a
    minibatch of ``data`` drawn with replacement, rows weighted by w (w = 0: never drawn)."""
    opt = optax.adam(cfg.learning_rate) if cfg.optimizer == "adam" else optax.sgd(cfg.learning_rate, momentum=cfg.momentum)
    probs = data.w / jnp.sum(data.w)

    def step(carry, k):
        theta, opt_state = carry
        idx = jax.random.choice(k, data.y.shape[0], (cfg.batch_size,), p=probs)
        batch = jax.tree.map(lambda a: a[idx], data)
        grads = jax.grad(bt_loss, argnums=1)(model, theta, batch, beta)
        updates, opt_state = opt.update(grads, opt_state, theta)
        return (optax.apply_updates(theta, updates), opt_state)

    return opt, step


def sgd_iterates(key: Array, model: RewardMLP, theta0: Array, data: LabelledPairs, cfg: SGDConfig, beta: float = 1.0) -> Array:
    """All SGD iterates ``[num_steps, P]`` on ``data`` (rows with w > 0), minibatches drawn
    with replacement (batch size may exceed the number of pairs). The subspaces use
    :func:`kept_sgd_iterates`, which holds only the iterates they keep."""
    opt, step = _sgd_step(model, data, cfg, beta)

    def scan_step(carry, k):
        carry = step(carry, k)
        return carry, carry[0]

    _, iterates = jax.lax.scan(scan_step, (theta0, opt.init(theta0)), jax.random.split(key, cfg.num_steps))
    return iterates


def kept_sgd_iterates(key: Array, model: RewardMLP, theta0: Array, data: LabelledPairs, cfg: SGDConfig,
                      beta: float = 1.0) -> tuple[Array, Array]:
    """``(kept, last)``: ``sgd_iterates(...)[burnin::thin]`` ``[n_kept, P]`` and the last
    iterate ``[P]``, the same steps with the same keys, without ever holding the other
    iterates: ``[num_steps, P]`` is 17 GB for the paper's widest scaling network (2.1 M
    parameters) over a 2,000-step re-fit, the kept ``[220, P]`` 1.9 GB.

    Steps 0 … burnin give the first kept iterate; each further one is ``thin`` steps on
    (a scan over ``[n_kept − 1, thin]`` keys); the steps after the last kept one give
    ``last``."""
    opt, step = _sgd_step(model, data, cfg, beta)
    keys = jax.random.split(key, cfg.num_steps)
    n_kept = cfg.num_kept
    last_kept = cfg.burnin + (n_kept - 1) * cfg.thin

    def run(carry, ks):
        return jax.lax.scan(lambda c, k: (step(c, k), None), carry, ks)[0]

    carry = run((theta0, opt.init(theta0)), keys[: cfg.burnin + 1])
    first = carry[0]
    blocks = keys[cfg.burnin + 1 : last_kept + 1].reshape(n_kept - 1, cfg.thin, *keys.shape[1:])

    def block(c, ks):
        c = run(c, ks)
        return c, c[0]

    carry, later = jax.lax.scan(block, carry, blocks)
    kept = jnp.concatenate([first[None], later])
    return kept, run(carry, keys[last_kept + 1 :])[0]


def _orthonormal_complement(key: Array, basis: Array, extra: int) -> Array:
    """``extra`` random unit directions ``[P, extra]`` orthogonal to the columns of ``basis``."""
    g = jax.random.normal(key, (basis.shape[0], extra), dtype=basis.dtype)
    g = g - basis @ (basis.T @ g)
    q, _ = jnp.linalg.qr(g)
    return q


def energy_rank(sv: Array, energy: float) -> Array:
    """Smallest r with Σ_{i<r} s_i² ≥ energy · Σ_i s_i² for singular values ``sv [n]``
    (descending); int32 scalar in [1, n]."""
    frac = jnp.cumsum(sv**2) / jnp.maximum(jnp.sum(sv**2), jnp.finfo(sv.dtype).tiny)
    return jnp.minimum(jnp.sum(frac < energy * (1 - 1e-6)) + 1, sv.shape[0]).astype(jnp.int32)


def svd_subspace(key: Array, model: RewardMLP, theta0: Array, warmup: LabelledPairs, dim: int, cfg: SGDConfig = SGDConfig(),
                 beta: float = 1.0, *, center: bool = False, energy: float | None = None) -> Subspace:
    """SVD of SGD iterates (see module docstring)."""
    k_sgd, k_fill = jax.random.split(key)
    kept, last = kept_sgd_iterates(k_sgd, model, theta0, warmup, cfg, beta)  # [200, P] with the defaults
    if center:
        kept = kept - jnp.mean(kept, axis=0)
    _, sv, vt = jnp.linalg.svd(kept, full_matrices=False)  # vt: [min(200, P), P]
    n_dir = min(dim, vt.shape[0])
    basis = vt[:n_dir].T
    if dim > n_dir:
        basis = jnp.concatenate([basis, _orthonormal_complement(k_fill, basis, dim - n_dir)], axis=1)
    if energy is not None:
        rank = jnp.minimum(energy_rank(sv, energy), dim)
        basis = basis * (jnp.arange(dim) < rank).astype(basis.dtype)
    return Subspace(basis=basis, offset=last, spread=iterate_spread(kept, basis))  # a variance: centring changes nothing


def random_subspace(key: Array, model: RewardMLP, theta0: Array, warmup: LabelledPairs, dim: int, cfg: SGDConfig = SGDConfig(),
                    beta: float = 1.0, **_svd_only: object) -> Subspace:
    """Gaussian projection with unit-norm columns; offset = SGD result (or θ0 without data,
    or when the model was fitted before the method: ``model.fitted``, image runs).
    (``center`` / ``energy`` concern the SVD construction and are ignored.)"""
    k_sgd, k_proj = jax.random.split(key)
    a = jax.random.normal(k_proj, (theta0.shape[0], dim), dtype=theta0.dtype)
    a = a / jnp.linalg.norm(a, axis=0, keepdims=True)
    fitted = warmup.y.shape[0] == 0 or model.fitted is not None
    if fitted:
        return Subspace(basis=a, offset=theta0)
    kept, last = kept_sgd_iterates(k_sgd, model, theta0, warmup, cfg, beta)
    return Subspace(basis=a, offset=last, spread=iterate_spread(kept, a))


SUBSPACES: dict[str, Callable[..., Subspace]] = {"svd": svd_subspace, "random": random_subspace}


def build_subspace(name: str, key: Array, model: RewardMLP, theta0: Array, warmup: LabelledPairs, dim: int, cfg: SGDConfig = SGDConfig(),
                   beta: float = 1.0, *, center: bool = False, energy: float | None = None) -> Subspace:
    """Pick a construction by name. With no warm-up pairs, SVD is impossible: random is used."""
    if name not in SUBSPACES:
        raise ValueError(f"subspace must be one of {sorted(SUBSPACES)}, got {name!r}")
    if warmup.y.shape[0] == 0:
        name = "random"
    return SUBSPACES[name](key, model, theta0, warmup, dim, cfg, beta, center=center, energy=energy)
