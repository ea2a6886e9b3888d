"""Full-network Laplace approximation with the full generalised Gauss–Newton (GGN).

Paper (appendix "Baseline algorithms"): after gradient descent on all data seen so far,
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
  (``ggn_precision`` / ``laplace_samples``) is tested against closed forms.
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
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from ..common.fields import setting
from ..maths.linalg import add_jitter, symmetrize
from ..maths.reward_model import LabelledPairs, RewardMLP, bt_loss, pair_logits
from .base import PosteriorMethod
from .retraining import Retraining, RetrainState, TrainingConfig, make_optimizer, make_retraining_method, make_trainer

__all__ = ["LaplaceConfig", "LaplaceState", "LaplaceInfo", "DenseFactor", "LowRankFactor", "make_laplace", "ggn_precision", "bt_curvature",
           "precision_cholesky", "laplace_samples", "lowrank_factor", "lowrank_samples", "lowrank_precision"]


@dataclass(frozen=True)
class LaplaceConfig(TrainingConfig):
    """Laplace hyperparameters, paper defaults (see module docstring for the choices)."""

    num_samples: int = setting(100, ge=1, help="Posterior samples per acquisition/prediction M.")
    prior_precision: float = setting(1000.0, gt=0.0, help="Prior precision λ of the Laplace posterior.")
    optimizer: str = setting("adam", choices=("adam", "sgd"), help="MAP optimiser.")
    momentum: float = setting(0.9, ge=0.0, lt=1.0, help="SGD momentum (optimizer='sgd').")
    map_prior: bool = setting(False, help="Add the prior to the MAP objective (default: likelihood only, post-hoc prior).")
    curvature: str = setting("lowrank", choices=("lowrank", "dense"), help="Exact low-rank factor or dense Cholesky of the GGN precision.")


class DenseFactor(NamedTuple):
    chol: Array  # [P, P]  lower Cholesky factor L of the posterior precision Λ


class LowRankFactor(NamedTuple):
    vt: Array      # [n, P]  right singular vectors Vᵀ of B = G/√λ
    shrink: Array  # [n]     D = (1 + S²)^{-1/2} − 1
    scale: Array   # scalar  λ^{-1/2}


#: The Laplace state: θ̂ ``params [P]``, optimiser state, ``posterior`` = the
#: DenseFactor or LowRankFactor of Λ (see module docstring), the pair buffer.
LaplaceState = RetrainState


class LaplaceInfo(NamedTuple):
    loss: Array            # BT NLL (mean over pairs) at θ̂
    curvature_trace: Array  # tr(Σ_i w_i σ'(l_i) J_iᵀ J_i), the data part of Λ


def ggn_precision(jacobians: Array, output_hessians: Array, prior_precision: float | Array) -> Array:
    """Λ = Σ_i J_iᵀ H_i J_i + λ I.

    jacobians ``[n, k, P]`` (∂f_i/∂θ of the k outputs of datum i), output_hessians
    ``[n, k, k]`` (∂²ℓ_i/∂f_i² of the per-datum negative log-likelihood, PSD), λ scalar.
    Returns the symmetric ``[P, P]`` precision. Computed as one ``[P, nk] @ [nk, P]`` product.
    """
    n, k, p = jacobians.shape
    weighted = jnp.einsum("nkl,nlp->nkp", output_hessians, jacobians)
    data = weighted.reshape(n * k, p).T @ jacobians.reshape(n * k, p)
    return symmetrize(data) + prior_precision * jnp.eye(p, dtype=jacobians.dtype)


def bt_curvature(logit_fn: Callable[[Array, LabelledPairs], Array], theta: Array, pairs: LabelledPairs) -> tuple[Array, Array]:
    """Jacobians and output Hessians of the w-weighted Bernoulli(σ(l)) NLL.

    ``logit_fn(theta [P], one unbatched pair) -> scalar l``. Returns J ``[n, 1, P]`` (one
    reverse-mode gradient per row, vmapped) and H ``[n, 1, 1]`` with H_i = w_i σ(l_i)(1 − σ(l_i)),
    so padding rows (w = 0) contribute nothing.
    """
    logits, grads = jax.vmap(jax.value_and_grad(logit_fn), in_axes=(None, 0))(theta, pairs)
    p = jax.nn.sigmoid(logits)
    h = pairs.w * p * (1.0 - p)
    return grads[:, None, :], h[:, None, None].astype(grads.dtype)


def precision_cholesky(precision: Array) -> Array:
    """Lower L with L Lᵀ = Λ (jittered by :data:`~prefekf.maths.linalg.JITTER`)."""
    return jnp.linalg.cholesky(add_jitter(symmetrize(precision)))


def laplace_samples(key: Array, mean: Array, chol_precision: Array, n: int) -> Array:
    """n draws from N(mean, Λ⁻¹) given L = chol(Λ): θ_m = mean + L⁻ᵀ ε_m. ``[n, P]``.

    Cov(L⁻ᵀ ε) = L⁻ᵀ L⁻¹ = (L Lᵀ)⁻¹ = Λ⁻¹; one triangular solve for all n.
    """
    eps = jax.random.normal(key, (mean.shape[-1], n), dtype=mean.dtype)
    return mean + jsl.solve_triangular(chol_precision, eps, lower=True, trans="T").T


def lowrank_factor(jacobians: Array, output_hessians: Array, prior_precision: float) -> LowRankFactor:
    """Exact factor of Λ = Σ_i J_iᵀ H_i J_i + λI for scalar outputs (k = 1).

    jacobians ``[n, 1, P]``, output_hessians ``[n, 1, 1]`` (≥ 0). B = √H_i J_i / √λ ``[n, P]``,
    thin SVD B = U S Vᵀ; returns Vᵀ ``[n, P]``, D = (1 + S²)^{-1/2} − 1 ``[n]`` and λ^{-1/2}.
    """
    b = jacobians[:, 0, :] * jnp.sqrt(jnp.maximum(output_hessians[:, 0, :], 0.0)) / jnp.sqrt(prior_precision)
    _, sv, vt = jnp.linalg.svd(b, full_matrices=False)
    return LowRankFactor(vt=vt, shrink=jax.lax.rsqrt(1.0 + sv**2) - 1.0, scale=jnp.asarray(prior_precision, b.dtype) ** -0.5)


def lowrank_samples(key: Array, mean: Array, factor: LowRankFactor, n: int) -> Array:
    """n draws θ̂ + λ^{-1/2} (ε + V (D ⊙ Vᵀε)), ε ~ N(0, I_P): exactly N(θ̂, Λ⁻¹). ``[n, P]``."""
    eps = jax.random.normal(key, (n, mean.shape[-1]), dtype=mean.dtype)
    proj = (eps @ factor.vt.T) * factor.shrink  # [n, rank]
    return mean + factor.scale * (eps + proj @ factor.vt)


def lowrank_precision(factor: LowRankFactor) -> Array:
    """Λ = λ (I + V S² Vᵀ) rebuilt densely from the factor ``[P, P]`` (tests, diagnostics)."""
    s2 = (1.0 + factor.shrink) ** -2 - 1.0
    p = factor.vt.shape[-1]
    return factor.scale**-2 * (jnp.eye(p, dtype=factor.vt.dtype) + (factor.vt.T * s2) @ factor.vt)


def make_laplace(model: RewardMLP, config: LaplaceConfig = LaplaceConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """Full-network GGN Laplace behind the posterior-method protocol (see module docstring)."""
    lam = float(config.prior_precision)
    dense = config.curvature == "dense"

    def logit_fn(theta, pair):
        return pair_logits(model, theta, pair, beta)

    def make_loss(pairs):
        num_data = jnp.sum(pairs.w)  # the number of labelled pairs (padding rows have w = 0)

        def loss_fn(theta, batch, key):
            del key
            nll = bt_loss(model, theta, batch, beta)
            if config.map_prior:
                nll = nll + 0.5 * lam * jnp.sum(theta**2) / jnp.maximum(num_data, 1.0)
            return nll

        return loss_fn

    def fit(key, theta, buffer, previous):
        del key, previous
        jac, hess = bt_curvature(logit_fn, theta, buffer.pairs)
        factor = DenseFactor(chol=precision_cholesky(ggn_precision(jac, hess, lam))) if dense else lowrank_factor(jac, hess, lam)
        info = LaplaceInfo(loss=bt_loss(model, theta, buffer.pairs, beta), curvature_trace=jnp.einsum("nkl,nkp,nlp->", hess, jac, jac))
        return factor, info

    def sample(key, theta, factor, n):
        if dense:
            return laplace_samples(key, theta, factor.chol, n)
        return lowrank_samples(key, theta, factor, n)

    optimizer = make_optimizer(config.optimizer, config.learning_rate, config.momentum)
    spec = Retraining(init_params=model.init, trainer=make_trainer(make_loss, optimizer, config.batch_size), fit=fit, sample=sample)
    return make_retraining_method("laplace", spec, warmup_steps=config.warmup_steps, update_steps=config.update_steps,
                                  num_samples=config.num_samples)
