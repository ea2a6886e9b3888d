"""PreferenceEKF: iterated extended Kalman filtering of reward-network weights in a subspace.

Belief over subspace coordinates z ∈ R^d, θ(z) = A z + θ* (see :mod:`prefekf.posteriors.subspace`):

- prior        b_0 = N(0, W),                       W = 0.07·I
- dynamics     z_i = z_{i−1} + u,  u ~ N(0, U),     U = 1e-4·I
- measurement  the paper's 2-vector y_i = (p, 1 − p) + v,  v ~ N(0, V·I₂),  V = 0.07
               (paper appendix "EKF with Bradley-Terry Likelihood": |y| = 2; "On EKF
               hyperparameters": V = 0.07·I), p = h(z_i, Q_i) = σ(β (R_θ(z)(τ_a) − R_θ(z)(τ_b))).

The 2-vector update is carried out as the equivalent *scalar* update on p with variance
V/2: with H₂ = (g, −g)ᵀ (g = ∇p) the information H₂ᵀ (V I₂)⁻¹ H₂ = 2 g gᵀ / V and the
innovation term H₂ᵀ (V I₂)⁻¹ (y₂ − h₂) = 2 g (y − p) / V both equal those of one scalar
measurement with variance V/2, so mean and covariance are identical and the innovation
covariance stays 1×1. ``obs_var`` keeps the paper's meaning (the variance V of *each*
component of the 2-vector). Before this was fixed the code used ``obs_var`` as the scalar
variance, which is the paper's filter with ``obs_var = 0.14`` (half the weight per label);
``-o obs_var=0.14`` reproduces that behaviour.

Each label is one predict step and one iterated (Gauss–Newton, Bell & Cathey 1993)
measurement update with n_linearize relinearisations, all starting from the *predicted*
belief so the label is counted once. Covariance: Joseph form. Cost per label: O(d²)
memory, O(n_linearize·(d² + cost of one gradient of h)) time; old data are never revisited.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .._fields import ConfigError, check, setting
from ..linalg import joseph_update, sample_mvn, symmetrize
from ..models import LabelledPairs, RewardMLP, pair_probs
from .subspace import SUBSPACES, SGDConfig, build_subspace
from .base import PosteriorMethod

__all__ = ["EKFConfig", "EKFState", "EKFInfo", "make_ekf", "predict", "iterated_update"]


@dataclass(frozen=True)
class EKFConfig:
    """PreferenceEKF hyperparameters, paper defaults (§4 and appendix "Implementation details")."""

    num_samples: int = setting(100, ge=1, help="Posterior samples per acquisition/prediction M.")
    subspace_dim: int = setting(200, ge=1, help="Subspace dimension d.")
    subspace: str = setting("svd", choices=lambda: sorted(SUBSPACES), help="Subspace construction: svd or random.")
    subspace_center: bool = setting(False, help="SVD subspace: centre the SGD iterates first (principal components of the trajectory).")
    subspace_energy: float | None = setting(None, gt=0.0, le=1.0, help="SVD subspace: keep only the leading directions holding this "
                                            "fraction of the iterates' squared singular values (others zeroed); default all d.")
    n_linearize: int = setting(5, ge=1, help="Iterated-EKF relinearisations per label.")
    prior_var: float = setting(0.07, gt=0.0, help="Prior variance W of the subspace coordinates.")
    process_var: float = setting(1e-4, ge=0.0, help="Process-noise variance U per label.")
    obs_var: float = setting(0.07, gt=0.0, help="Measurement-noise variance V of each component of the paper's 2-vector (p, 1 − p); the filter's scalar update uses V/2. obs_var=0.14 is the behaviour before the 2-vector fix.")
    sgd: SGDConfig = setting(factory=SGDConfig, help="SGD of the subspace warm-up.")

    def __post_init__(self) -> None:
        check(self, "method.options")


class EKFState(NamedTuple):
    mean: Array    # [d]     posterior mean of z
    cov: Array     # [d, d]  posterior covariance of z
    basis: Array   # [P, d]  A
    offset: Array  # [P]     θ*


class EKFInfo(NamedTuple):
    predicted_prob: Array  # h(μ⁻) before the update
    innovation: Array      # y − h(z_final) after the last relinearisation
    innovation_var: Array  # S = H Σ⁻ Hᵀ + V/2 at the last linearisation point (scalar form)
    cov_trace: Array       # tr Σ after the update


def predict(mean: Array, cov: Array, process_var: float) -> tuple[Array, Array]:
    """Identity dynamics: μ⁻ = μ, Σ⁻ = Σ + U with U = process_var·I."""
    return mean, cov + process_var * jnp.eye(cov.shape[-1], dtype=cov.dtype)


def iterated_update(
    mean_pred: Array, cov_pred: Array, h: Callable[[Array], Array], y: Array, obs_var: float, n_linearize: int
) -> tuple[Array, Array, tuple[Array, Array]]:
    """Gauss–Newton iterated EKF measurement update for a scalar measurement.

    From the predicted belief (μ⁻ ``[d]``, Σ⁻ ``[d, d]``) and linearisation point z_0 = μ⁻,
    for k = 0 … n−1:
        H_k = ∇h(z_k)                                   ``[d]``
        S_k = H_k Σ⁻ H_kᵀ + V                           scalar (V = ``obs_var`` here is the
                                                        variance of the scalar measurement)
        K_k = Σ⁻ H_kᵀ / S_k                             ``[d]``
        z_{k+1} = μ⁻ + K_k (y − h(z_k) − H_k (μ⁻ − z_k))
    Posterior: μ = z_n, Σ = (I − K H) Σ⁻ (I − K H)ᵀ + K V Kᵀ with the last (K, H).
    Only the linearisation point moves; every iteration conditions the *predicted* belief
    on the label once, so n = 1 is the standard EKF and a linear h gives the exact Kalman
    update for any n.

    Returns (mean, cov, (S_last, h(z_n))).
    """

    def relinearise(z, _):
        h_z, jac = jax.value_and_grad(h)(z)
        s = jac @ cov_pred @ jac + obs_var
        gain = cov_pred @ jac / s
        z_next = mean_pred + gain * (y - h_z - jac @ (mean_pred - z))
        return z_next, (gain, jac, s)

    z, (gains, jacs, ss) = jax.lax.scan(relinearise, mean_pred, None, length=n_linearize)
    gain, jac, s = gains[-1], jacs[-1], ss[-1]
    cov = joseph_update(cov_pred, gain[:, None], jac[None, :], jnp.full((1, 1), obs_var, cov_pred.dtype))
    return z, cov, (s, h(z))


def make_ekf(model: RewardMLP, config: EKFConfig = EKFConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """PreferenceEKF behind the posterior-method protocol."""
    if config.subspace_dim > model.num_params:
        raise ConfigError(f"method.options.subspace_dim={config.subspace_dim}: exceeds the reward MLP's {model.num_params} "
                          "parameters; lower it or widen the network (--hidden)")
    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> EKFState:
        del capacity  # the filter keeps no data
        k_net, k_sub = jax.random.split(key)
        theta0 = model.init(k_net)
        sub = build_subspace(config.subspace, k_sub, model, theta0, warmup, config.subspace_dim, config.sgd, beta,
                             center=config.subspace_center, energy=config.subspace_energy)
        d = config.subspace_dim
        return EKFState(
            mean=jnp.zeros((d,), theta0.dtype),
            cov=config.prior_var * jnp.eye(d, dtype=theta0.dtype),
            basis=sub.basis.astype(theta0.dtype),
            offset=sub.offset,
        )

    scalar_var = config.obs_var / 2.0  # the paper's 2-vector noise V·I₂ as one scalar measurement

    def update(key: Array, state: EKFState, pair: LabelledPairs) -> tuple[EKFState, EKFInfo]:
        del key  # the EKF update is deterministic
        batched = jax.tree.map(lambda a: a[None], pair)

        def h(z):
            return pair_probs(model, state.basis @ z + state.offset, batched, beta)[0]

        mean_pred, cov_pred = predict(state.mean, state.cov, config.process_var)
        p_before = h(mean_pred)
        mean, cov, (s, h_post) = iterated_update(mean_pred, cov_pred, h, pair.y, scalar_var, config.n_linearize)
        info = EKFInfo(predicted_prob=p_before, innovation=pair.y - h_post, innovation_var=s, cov_trace=jnp.trace(cov))
        return state._replace(mean=mean, cov=symmetrize(cov)), info

    def sample(key: Array, state: EKFState, n: int) -> Array:
        z = sample_mvn(key, state.mean, state.cov, n)  # [n, d]
        return z @ state.basis.T + state.offset

    return PosteriorMethod(name="ekf", init=init, update=update, sample=sample, num_samples=config.num_samples,
                           subspace_gaussian=lambda state: (state.mean, state.cov, state.basis, state.offset))
