"""Full-network Laplace approximation with the full generalised Gauss–Newton (GGN).

Paper (SPEC §3, appendix "Baselines"): after gradient descent on all data seen so far,
a Laplace approximation over the *entire* reward network with full curvature (GGN) and
prior precision λ = 1000 is built at the final iterate; M = 100 samples are drawn from it.
The same happens at initialisation (warm-up data) and after every label.

Posterior:  p(θ | D) ≈ N(θ̂, Λ⁻¹),

    Λ = Σ_i w_i σ'(l_i) J_iᵀ J_i + λ I,        J_i = ∂l_i/∂θ ``[P]``,
    l_i = β (R_θ̂(τ_a,i) − R_θ̂(τ_b,i)),          σ'(l) = σ(l)(1 − σ(l)),

the Bernoulli-logit GGN (the Hessian of the BT negative log-likelihood *summed* over the
data with the network linearised at θ̂; for a model linear in θ it is the exact Hessian).
Two exact representations of the same full-GGN posterior (``curvature``):

- ``"lowrank"`` (default): with n labelled pairs, Λ = λ (I + BᵀB), B = [√(w_i σ'(l_i)) J_i]/√λ
  ``[n, P]``, rank ≤ n ≪ P. From the thin SVD B = U S Vᵀ (O(n²P)),
      Λ^{-1/2} = λ^{-1/2} (I + V D Vᵀ),   D = (1 + S²)^{-1/2} − 1,
  since (I + V D Vᵀ)² = I + V((1 + S²)^{-1} − 1)Vᵀ = (I + V S² Vᵀ)^{-1}. Samples
  θ_m = θ̂ + Λ^{-1/2} ε_m cost O(nP) each. Nothing is approximated: this *is* the full
  P × P GGN, stored as its rank-n factor (rows of padding have w = 0, S = 0, D = 0).
- ``"dense"``: Λ built as a ``[P, P]`` matrix (≈ 117 MB in float32 for P ≈ 5.4K) and its
  Cholesky factor L (Λ = L Lᵀ) kept in the state; θ_m = θ̂ + L⁻ᵀ ε_m. This is what a
  dense-curvature library (laplax "full") does; O(P³) per update (≈ 4 s on 2 CPU cores at
  P = 5.4K), kept for comparison with the paper's timings.

Choices, documented:

- Implementation: direct (a few lines of JAX) rather than ``laplax`` 0.0.2 (the paper's
  library). laplax is not in the project's dependencies (it also pulls ``loguru``); its
  dense "full" curvature is built from P GGN-vector products, whereas with n ≤ a few
  hundred labelled pairs Λ is a rank-n update of λI and n per-pair gradients give it
  exactly (n ≪ P). The curvature is the same: laplax's binary-cross-entropy GGN uses the
  output Hessian σ(l)(1 − σ(l)), summed over the data. The direct core
  (``_ggn_precision`` / ``_laplace_samples``) is tested against closed forms.
- MAP objective: by default the network is trained on the BT NLL only (``map_prior =
  False``) and λ enters only the posterior precision — the post-hoc Laplace workflow the
  paper uses (laplax: "perform LA on the final SGD iterate"). A zero-mean prior with
  λ = 1000 inside the training objective would pull every weight to ≈ 0 against ≤ 68
  labels (a constant reward). ``map_prior = True`` adds it anyway, for a self-consistent
  MAP: minibatch loss = mean NLL + λ/(2N) ||θ||² with N the number of labelled pairs, so N
  times it is the negative log-joint.
- Optimiser: the paper says "SGD" loosely for all gradient baselines; the default is Adam
  with the ensemble's settings (lr 1e-4, batch 8, 420 steps on warm-up);
  ``optimizer = "sgd"`` (with ``momentum``) is available. ``update_steps`` defaults to the
  warm-up count since the paper gives no per-update count. Training continues from the
  current MAP and optimiser state after each label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from ..linalg import add_jitter, symmetrize
from ..models import LabelledPairs, RewardMLP, bt_loss, pair_logits
from .base import PosteriorMethod
from .training import PairBuffer, append_pair, make_buffer, make_optimizer, train_steps

__all__ = ["LaplaceConfig", "LaplaceState", "LaplaceInfo", "make_laplace"]


@dataclass(frozen=True)
class LaplaceConfig:
    """Laplace hyperparameters, paper defaults (see module docstring for the choices)."""

    num_samples: int = 100
    prior_precision: float = 1000.0
    learning_rate: float = 1e-4
    batch_size: int = 8
    warmup_steps: int = 420
    update_steps: int = 420
    optimizer: str = "adam"
    momentum: float = 0.9
    map_prior: bool = False
    curvature: str = "lowrank"


class DenseFactor(NamedTuple):
    chol: Array  # [P, P]  lower Cholesky factor L of the posterior precision Λ


class LowRankFactor(NamedTuple):
    vt: Array      # [n, P]  right singular vectors Vᵀ of B = G/√λ
    shrink: Array  # [n]     D = (1 + S²)^{-1/2} − 1
    scale: Array   # scalar  λ^{-1/2}


class LaplaceState(NamedTuple):
    params: Array       # [P]     θ̂, the final gradient-descent iterate
    opt_state: Any      # optimiser state (training continues from it)
    factor: Any         # DenseFactor or LowRankFactor of Λ (see module docstring)
    buffer: PairBuffer  # all labelled pairs so far


class LaplaceInfo(NamedTuple):
    loss: Array            # BT NLL (mean over pairs) at θ̂
    curvature_trace: Array  # tr(Σ_i w_i σ'(l_i) J_iᵀ J_i), the data part of Λ


def _ggn_precision(jacobians: Array, output_hessians: Array, prior_precision: float | Array) -> Array:
    """Λ = Σ_i J_iᵀ H_i J_i + λ I.

    jacobians ``[n, k, P]`` (∂f_i/∂θ of the k outputs of datum i), output_hessians
    ``[n, k, k]`` (∂²ℓ_i/∂f_i² of the per-datum negative log-likelihood, PSD), λ scalar.
    Returns the symmetric ``[P, P]`` precision. Computed as one ``[P, nk] @ [nk, P]`` product.
    """
    n, k, p = jacobians.shape
    weighted = jnp.einsum("nkl,nlp->nkp", output_hessians, jacobians)
    data = weighted.reshape(n * k, p).T @ jacobians.reshape(n * k, p)
    return symmetrize(data) + prior_precision * jnp.eye(p, dtype=jacobians.dtype)


def _bt_curvature(logit_fn: Callable[[Array, LabelledPairs], Array], theta: Array, pairs: LabelledPairs) -> tuple[Array, Array]:
    """Jacobians and output Hessians of the w-weighted Bernoulli(σ(l)) NLL.

    ``logit_fn(theta [P], one unbatched pair) -> scalar l``. Returns J ``[n, 1, P]`` (one
    reverse-mode gradient per row, vmapped) and H ``[n, 1, 1]`` with H_i = w_i σ(l_i)(1 − σ(l_i)),
    so padding rows (w = 0) contribute nothing.
    """
    logits, grads = jax.vmap(jax.value_and_grad(logit_fn), in_axes=(None, 0))(theta, pairs)
    p = jax.nn.sigmoid(logits)
    h = pairs.w * p * (1.0 - p)
    return grads[:, None, :], h[:, None, None].astype(grads.dtype)


def _precision_cholesky(precision: Array) -> Array:
    """Lower L with L Lᵀ = Λ (jittered by :data:`~prefekf.linalg.JITTER`)."""
    return jnp.linalg.cholesky(add_jitter(symmetrize(precision)))


def _laplace_samples(key: Array, mean: Array, chol_precision: Array, n: int) -> Array:
    """n draws from N(mean, Λ⁻¹) given L = chol(Λ): θ_m = mean + L⁻ᵀ ε_m. ``[n, P]``.

    Cov(L⁻ᵀ ε) = L⁻ᵀ L⁻¹ = (L Lᵀ)⁻¹ = Λ⁻¹; one triangular solve for all n.
    """
    eps = jax.random.normal(key, (mean.shape[-1], n), dtype=mean.dtype)
    return mean + jsl.solve_triangular(chol_precision, eps, lower=True, trans="T").T


def _lowrank_factor(jacobians: Array, output_hessians: Array, prior_precision: float) -> LowRankFactor:
    """Exact factor of Λ = Σ_i J_iᵀ H_i J_i + λI for scalar outputs (k = 1).

    jacobians ``[n, 1, P]``, output_hessians ``[n, 1, 1]`` (≥ 0). B = √H_i J_i / √λ ``[n, P]``,
    thin SVD B = U S Vᵀ; returns Vᵀ ``[n, P]``, D = (1 + S²)^{-1/2} − 1 ``[n]`` and λ^{-1/2}.
    """
    b = jacobians[:, 0, :] * jnp.sqrt(jnp.maximum(output_hessians[:, 0, :], 0.0)) / jnp.sqrt(prior_precision)
    _, sv, vt = jnp.linalg.svd(b, full_matrices=False)
    return LowRankFactor(vt=vt, shrink=jax.lax.rsqrt(1.0 + sv**2) - 1.0, scale=jnp.asarray(prior_precision, b.dtype) ** -0.5)


def _lowrank_samples(key: Array, mean: Array, factor: LowRankFactor, n: int) -> Array:
    """n draws θ̂ + λ^{-1/2} (ε + V (D ⊙ Vᵀε)), ε ~ N(0, I_P): exactly N(θ̂, Λ⁻¹). ``[n, P]``."""
    eps = jax.random.normal(key, (n, mean.shape[-1]), dtype=mean.dtype)
    proj = (eps @ factor.vt.T) * factor.shrink  # [n, rank]
    return mean + factor.scale * (eps + proj @ factor.vt)


def _lowrank_precision(factor: LowRankFactor) -> Array:
    """Λ = λ (I + V S² Vᵀ) rebuilt densely from the factor ``[P, P]`` (tests, diagnostics)."""
    s2 = (1.0 + factor.shrink) ** -2 - 1.0
    p = factor.vt.shape[-1]
    return factor.scale**-2 * (jnp.eye(p, dtype=factor.vt.dtype) + (factor.vt.T * s2) @ factor.vt)


def make_laplace(model: RewardMLP, config: LaplaceConfig = LaplaceConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """Full-network GGN Laplace behind the posterior-method protocol (see module docstring)."""
    if config.prior_precision <= 0:
        raise ValueError(f"prior_precision must be > 0, got {config.prior_precision}")
    if config.batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {config.batch_size}")
    if config.curvature not in ("lowrank", "dense"):
        raise ValueError(f"curvature must be 'lowrank' or 'dense', got {config.curvature!r}")
    optimizer = make_optimizer(config.optimizer, config.learning_rate, config.momentum)
    lam = float(config.prior_precision)
    dense = config.curvature == "dense"

    def logit_fn(theta, pair):
        return pair_logits(model, theta, pair, beta)

    def make_loss(num_data):
        def loss_fn(theta, batch, key):
            del key
            nll = bt_loss(model, theta, batch, beta)
            if config.map_prior:
                nll = nll + 0.5 * lam * jnp.sum(theta**2) / jnp.maximum(num_data, 1.0)
            return nll

        return loss_fn

    def fit(key, theta, opt_state, buffer, num_steps):
        loss_fn = make_loss(buffer.count.astype(theta.dtype))
        theta, opt_state, _ = train_steps(
            key, theta, opt_state, buffer.pairs, num_steps=num_steps, batch_size=config.batch_size, loss_fn=loss_fn, optimizer=optimizer
        )
        jac, hess = _bt_curvature(logit_fn, theta, buffer.pairs)
        if dense:
            factor = DenseFactor(chol=_precision_cholesky(_ggn_precision(jac, hess, lam)))
        else:
            factor = _lowrank_factor(jac, hess, lam)
        info = LaplaceInfo(
            loss=bt_loss(model, theta, buffer.pairs, beta),
            curvature_trace=jnp.einsum("nkl,nkp,nlp->", hess, jac, jac),
        )
        return LaplaceState(params=theta, opt_state=opt_state, factor=factor, buffer=buffer), info

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> LaplaceState:
        buffer = make_buffer(warmup, max(capacity, int(warmup.y.shape[0])))
        k_init, k_train = jax.random.split(key)
        theta = model.init(k_init)
        steps = config.warmup_steps if warmup.y.shape[0] > 0 else 0
        state, _ = fit(k_train, theta, optimizer.init(theta), buffer, steps)
        return state

    def update(key: Array, state: LaplaceState, pair: LabelledPairs) -> tuple[LaplaceState, LaplaceInfo]:
        return fit(key, state.params, state.opt_state, append_pair(state.buffer, pair), config.update_steps)

    def sample(key: Array, state: LaplaceState, n: int) -> Array:
        if dense:
            return _laplace_samples(key, state.params, state.factor.chol, n)
        return _lowrank_samples(key, state.params, state.factor, n)

    return PosteriorMethod(name="laplace", init=init, update=update, sample=sample, num_samples=config.num_samples)
