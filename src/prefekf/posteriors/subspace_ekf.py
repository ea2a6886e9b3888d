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
component of the 2-vector); a scalar measurement with variance V = 0.07 is the paper's
filter with ``obs_var = 0.14``, i.e. half the weight per label.

Each label is one predict step and one iterated (Gauss–Newton, Bell & Cathey 1993)
measurement update with n_linearize relinearisations, all starting from the *predicted*
belief so the label is counted once. Covariance: Joseph form. Cost per label: O(d²)
memory, O(n_linearize·(d² + cost of one gradient of h)) time; old data are never revisited.

Options beyond the paper (off by default; measurements in BENCHMARKS.md):

- ``obs_noise="moment"``: the scalar measurement variance is the Bernoulli label's own
  variance p(1 − p) at each linearisation point (floored at ``obs_var_floor``, times
  ``obs_noise_scale``; :func:`~prefekf.posteriors.ekf_updates.moment_update`). The
  iterated update is then Newton's method (with a backtracking line search) on the
  Bradley–Terry log-likelihood plus the predicted belief, and the posterior the Laplace
  approximation at that MAP, instead of a Gaussian measurement whose fixed V/2 treats a
  near-coin-flip answer as several times more certain than it is.
- ``prior_curvature=True``: the belief after the warm-up (and after every re-fit) is the
  Laplace approximation at θ* of the labels θ* was fitted to, N(0, (W⁻¹ + Σ_i g_i g_iᵀ /
  V_i)⁻¹) with g_i the gradient of pair i's probability in the subspace, instead of
  N(0, W·I), which keeps no trace of what those labels pinned down.
- ``prior_shape="iterates"``: the belief after the warm-up (and after every re-fit) is
  N(0, W·diag(f)) with f_j ∝ the variance of the SGD iterates along basis direction j
  (mean 1, so the trace is the paper's d·W; SWAG's diagonal, Maddox et al. 2019): the
  subspace's trailing directions, which the trajectory barely explored, no longer carry as
  much prior uncertainty as its leading ones, so acquisition does not rank pairs by how
  much they depend on them.
- ``scale_direction=True``: the subspace's last column is θ* itself (not unit-norm), so
  its coordinate c gives (1 + c)·θ*, an output scale the filter can learn; meant for an
  overconfident θ* (the fine-tuned head on image data), unstable there (BENCHMARKS.md,
  "Pixels"). With ``scale_layers="last"`` the column is θ*'s output layer alone, so c
  scales the reward exactly, r = (1 + c)·r* (a temperature on the logits, linear in c).
- ``sgd.optimizer="adam"``: the warm-up fit with Adam instead of SGD with momentum (as the
  baselines train their networks).
- ``obs_noise="vb"``: the scalar measurement variance is learnt online from the
  innovations by variational Bayes, with an inverse-gamma belief IG(a, b) over it whose
  prior mean is obs_var/2 with ``obs_noise_count`` pseudo-observations (Särkkä &
  Nummenmaa 2009, static noise; :func:`vb_noise_update`). Meant for data whose label
  noise is unknown (flipped synthetic labels vs ambiguous SOAR pairs).
- ``prior_var_mode="evidence"``: W maximises the linearised (EKF) marginal likelihood of
  the warm-up labels, log N(y; h(0), W·H Hᵀ + V/2·I), over the log grid
  :data:`EVIDENCE_GRID` (:func:`warmup_log_evidence`). The warm-up pairs also fitted θ*,
  so with a large SGD step they are already explained and the evidence tends to prefer
  the grid's smallest W.
- ``refit_every=k``: every k labels the warm-up is re-run on *all* labels held (warm-up
  + queried, kept in a fixed-capacity buffer): ``refit_steps`` SGD steps from the same
  initial network give a new θ* and basis, and the belief restarts at the prior N(0, W)
  around them, as after the warm-up (the labels are in θ*; they are not filtered again).
  Between re-fits the filter is the plain EKF. ``refit_start="mean"`` starts each re-fit's
  SGD from the posterior mean A μ + θ* instead (it already explains the labels, so far
  fewer steps serve). Motivation: with the subspace fixed by 8 warm-up pairs the filter's
  own InfoGain labels teach it no more than random pairs, and it falls behind retraining
  baselines as labels accumulate (BENCHMARKS.md, "Active querying: diagnosis"). This
  config's own default is the paper's (0: never); a run's default option set ``refit20``
  of :data:`prefekf.posteriors.OPTION_DEFAULTS` re-fits every 20 labels with 2,000 steps
  from the initialisation (chosen on the tuning data with power selection), and ``refit``
  every 10 labels with 300 steps from the mean. The belief changes basis at
  a re-fit, which invalidates the models amortised scoring caches: the method says so
  (``rebases``) and the scoring redraws all M models after each re-fit (one full pass).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..common.fields import ConfigError, check, setting
from ..maths.linalg import sample_mvn, symmetrize
from ..maths.reward_model import LabelledPairs, RewardMLP, pair_probs
from .base import PosteriorMethod
from .ekf_updates import iterated_update, moment_update, moment_variance, predict, vb_noise_update, warmup_log_evidence
from .retraining import PairBuffer, append_pair, make_buffer
from .subspace import SUBSPACES, SGDConfig, build_subspace

__all__ = ["EKFConfig", "EKFState", "EKFVBState", "EKFRefitState", "EKFInfo", "EKFNoiseInfo", "EKFVBInfo", "refit_sgd_config",
           "make_ekf", "predict", "iterated_update", "moment_variance", "moment_update", "vb_noise_update", "warmup_log_evidence",
           "OBS_NOISE_MODES", "PRIOR_VAR_MODES", "PRIOR_SHAPES", "EVIDENCE_GRID"]

OBS_NOISE_MODES = ("fixed", "vb", "moment")
REFIT_STARTS = ("init", "mean")
SCALE_LAYERS = ("all", "last")
PRIOR_VAR_MODES = ("fixed", "evidence")
PRIOR_SHAPES = ("isotropic", "iterates")
#: ``prior_shape="iterates"``: a direction's prior variance is at least this fraction of W,
#: so the prior stays positive definite where the iterates did not move (zeroed columns).
PRIOR_SHAPE_FLOOR = 1e-4
#: ``prior_var_mode="evidence"``: W candidates, geomspace(lo, hi, n).
EVIDENCE_GRID = (1e-3, 10.0, 41)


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
    obs_var: float = setting(0.07, gt=0.0, help="Measurement-noise variance V of each component of the paper's 2-vector (p, 1 − p); the filter's scalar "
                          "update uses V/2 (obs_var=0.14: half the paper's weight per label).")
    prior_var_mode: str = setting("fixed", choices=PRIOR_VAR_MODES, help="fixed (W = prior_var) or evidence (W maximising the "
                                  "warm-up labels' linearised marginal likelihood over a log grid 1e-3…10).")
    obs_noise: str = setting("fixed", choices=OBS_NOISE_MODES, help="fixed V; vb: V learnt online from the innovations "
                             "(variational Bayes, inverse-gamma prior with mean obs_var); moment: the label's Bernoulli "
                             "variance p(1 − p) at each linearisation point (obs_var unused).")
    obs_var_floor: float = setting(1e-3, gt=0.0, help="obs_noise=moment: lower bound of p(1 − p), so that S > 0 where p saturates.")
    obs_noise_scale: float = setting(1.0, gt=0.0, help="obs_noise=moment: factor on the moment-matched variance (< 1: stronger updates).")
    obs_noise_count: float = setting(8.0, gt=0.0, help="obs_noise=vb: prior pseudo-observations of the noise belief.")
    vb_iters: int = setting(3, ge=1, help="obs_noise=vb: fixed-point iterations per label.")
    refit_every: int = setting(0, ge=0, help="Re-run the SGD warm-up on all labels held every k labels (new θ* and "
                               "subspace, belief reset to the prior there); 0 = never (the paper).")
    refit_steps: int = setting(2000, ge=2, help="refit_every > 0: SGD steps of each re-fit (iterates thinned to as many "
                               "as the warm-up keeps).")
    refit_start: str = setting("init", choices=REFIT_STARTS, help="refit_every > 0: where each re-fit's SGD starts: init (the "
                               "network's initialisation, as the warm-up) or mean (the posterior mean A μ + θ*, warm-started).")
    prior_shape: str = setting("isotropic", choices=PRIOR_SHAPES, help="isotropic (N(0, W·I), the paper's) or iterates: "
                               "W_j proportional to the SGD iterates' variance along direction j, with trace d·W.")
    scale_direction: bool = setting(False, help="Make the subspace's last direction θ* itself (not unit-norm): its coordinate "
                                    "c rescales the whole network to (1 + c)·θ*, a learnable output temperature.")
    scale_layers: str = setting("all", choices=SCALE_LAYERS, help="scale_direction: all (θ* itself) or last (θ*'s output "
                                "layer only, zero elsewhere: exactly the output scale, r = (1 + c)·r*).")
    prior_curvature: bool = setting(False, help="Start from the Laplace covariance of the labels θ* was fitted to "
                                    "(warm-up, and every re-fit) instead of the prior W·I.")
    sgd: SGDConfig = setting(factory=SGDConfig, help="SGD of the subspace warm-up.")

    def __post_init__(self) -> None:
        check(self, "method.options")
        if self.refit_every and self.obs_noise == "vb":
            raise ConfigError("method.options.refit_every: not supported together with obs_noise='vb' (the noise "
                              "belief would have to restart too); use one of them")


class EKFState(NamedTuple):
    """The plain filter's belief N(mean, cov) over z, and its subspace θ = basis z + offset.
    The other states repeat these four fields first (flat, so a saved posterior keeps one
    leaf layout for every variant)."""

    mean: Array    # [d]     posterior mean of z
    cov: Array     # [d, d]  posterior covariance of z
    basis: Array   # [P, d]  A
    offset: Array  # [P]     θ*


class EKFVBState(NamedTuple):
    """``obs_noise="vb"``: :class:`EKFState` plus the noise belief IG(noise_a, noise_b)."""

    mean: Array     # [d]
    cov: Array      # [d, d]
    basis: Array    # [P, d]
    offset: Array   # [P]
    noise_a: Array  # []  inverse-gamma shape of the scalar measurement variance
    noise_b: Array  # []  inverse-gamma scale; estimate V̂ = b / a


class EKFRefitState(NamedTuple):
    """``refit_every > 0``: :class:`EKFState` plus every label held and the warm-up's start."""

    mean: Array         # [d]
    cov: Array          # [d, d]
    basis: Array        # [P, d]
    offset: Array       # [P]
    data: PairBuffer    # warm-up + queried pairs, capacity rows
    theta0: Array       # [P]  the network initialisation every (re-)fit starts from
    since_refit: Array  # []   int32, labels since the warm-up or the last re-fit


def refit_sgd_config(sgd: SGDConfig, steps: int) -> SGDConfig:
    """The warm-up's SGD with ``steps`` steps, thinned so that it keeps as many iterates
    as the warm-up does (200 with the defaults: 2000 steps → burn-in 20, thin 9)."""
    kept = sgd.num_kept
    burnin = min(sgd.burnin, steps - 1)
    return SGDConfig(learning_rate=sgd.learning_rate, momentum=sgd.momentum, batch_size=sgd.batch_size, num_steps=steps,
                     burnin=burnin, thin=max(1, (steps - burnin) // kept))


class EKFInfo(NamedTuple):
    predicted_prob: Array  # h(μ⁻) before the update
    innovation: Array      # y − h(z_final) after the last relinearisation
    innovation_var: Array  # S = H Σ⁻ Hᵀ + V/2 at the last linearisation point (scalar form)
    cov_trace: Array       # tr Σ after the update


class EKFNoiseInfo(NamedTuple):
    """:class:`EKFInfo` plus the noise the update used (``obs_noise`` vb or moment)."""

    predicted_prob: Array
    innovation: Array
    innovation_var: Array
    cov_trace: Array
    obs_var: Array  # the paper's per-component V this update used: 2 × the scalar measurement variance


#: ``obs_noise="vb"``'s info (the same fields).
EKFVBInfo = EKFNoiseInfo


def _refit_sgd(config: EKFConfig) -> SGDConfig | None:
    return refit_sgd_config(config.sgd, config.refit_steps) if config.refit_every > 0 else None


def make_ekf(model: RewardMLP, config: EKFConfig = EKFConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """PreferenceEKF behind the posterior-method protocol: one builder per state type
    (the plain filter, the filter with a learnt noise belief, the re-fitting filter)."""
    if config.subspace_dim > model.num_params:
        raise ConfigError(f"method.options.subspace_dim={config.subspace_dim}: exceeds the reward MLP's {model.num_params} "
                          "parameters; lower it or widen the network (--hidden)")
    parts = _Parts(model, config, beta)
    if config.refit_every > 0:
        return _refit_method(parts)
    if config.obs_noise == "vb":
        return _vb_method(parts)
    return _plain_method(parts)


class _Parts:
    """What every builder shares: the warm-up fit, the measurement function, the update
    with the configured noise model (fixed V/2 or moment-matched), and sampling."""

    def __init__(self, model: RewardMLP, config: EKFConfig, beta: float):
        self.model, self.config, self.beta = model, config, beta
        self.scalar_var = config.obs_var / 2.0  # the paper's 2-vector noise V·I₂ as one scalar measurement

    def prior_var(self, basis: Array, offset: Array, warmup: LabelledPairs) -> Array:
        """W: ``prior_var``, or the evidence maximiser over :data:`EVIDENCE_GRID`."""
        config, model, beta = self.config, self.model, self.beta
        w = jnp.asarray(config.prior_var, basis.dtype)
        if config.prior_var_mode != "evidence" or warmup.y.shape[0] == 0:
            return w
        h = lambda z: pair_probs(model, basis @ z + offset, warmup, beta)  # [n]
        z0 = jnp.zeros((basis.shape[1],), basis.dtype)
        resid = (warmup.y - h(z0)) * warmup.w          # padding rows (w = 0) carry no signal
        jac = jax.jacrev(h)(z0) * warmup.w[:, None]    # [n, d]
        lo, hi, num = EVIDENCE_GRID
        grid = jnp.geomspace(lo, hi, num).astype(basis.dtype)
        return grid[jnp.argmax(warmup_log_evidence(resid, jac, grid, self.scalar_var))]

    def fitted_belief(self, key: Array, theta0: Array, pairs: LabelledPairs, sgd: SGDConfig) -> EKFState:
        """SGD on ``pairs`` (rows with w > 0) → subspace; belief N(0, W) around θ*."""
        config = self.config
        sub = build_subspace(config.subspace, key, self.model, theta0, pairs, config.subspace_dim, sgd, self.beta,
                             center=config.subspace_center, energy=config.subspace_energy)
        d = config.subspace_dim
        basis = sub.basis.astype(theta0.dtype)
        if config.scale_direction:  # θ(c·e_d) = (1 + c)·θ*: the filter can learn how sharp θ* is
            basis = basis.at[:, -1].set(self.scale_column(sub.offset.astype(theta0.dtype)))
        cov = self.prior_var(basis, sub.offset, pairs) * jnp.diag(self.prior_shape(sub, d, theta0.dtype))
        if config.prior_curvature:
            cov = self.fitted_curvature(cov, basis, sub.offset, pairs)
        return EKFState(mean=jnp.zeros((d,), theta0.dtype), cov=cov, basis=basis, offset=sub.offset)

    def scale_column(self, offset: Array) -> Array:
        """``scale_direction``'s column ``[P]``: θ* (``scale_layers="all"``), or θ*'s output
        layer with zeros elsewhere (``"last"``). The latter leaves the features unchanged, so
        θ* + c·column has reward exactly (1 + c)·r_θ*(s) and logits (1 + c)·l: the
        measurement is linear in c up to the sigmoid, where rescaling every layer of a
        multi-layer network is a polynomial of degree depth + 1 in c."""
        if self.config.scale_layers == "all":
            return offset
        start, stop = self.model.last_layer_slice
        return jnp.zeros_like(offset).at[start:stop].set(offset[start:stop])

    def prior_shape(self, sub, d: int, dtype) -> Array:
        """Per-direction factors ``[d]`` on W, mean 1: ones (``isotropic``), or with
        ``prior_shape="iterates"``

            f_j = max(d · s_j / Σ_k s_k, floor),   s_j = Var_t(⟨θ_t, a_j⟩)  (``Subspace.spread``),

        so the prior's trace stays d·W and its uncertainty sits in the directions the
        warm-up's SGD trajectory explored, not evenly on directions it barely moved along.
        Without a spread (no SGD ran), isotropic."""
        if self.config.prior_shape == "isotropic" or sub.spread is None:
            return jnp.ones((d,), dtype)
        s = sub.spread.astype(dtype)
        return jnp.maximum(d * s / jnp.maximum(jnp.sum(s), jnp.finfo(dtype).tiny), PRIOR_SHAPE_FLOOR)

    def fitted_curvature(self, prior_cov: Array, basis: Array, offset: Array, pairs: LabelledPairs) -> Array:
        """``prior_curvature``: the Laplace covariance at θ* of the labels it was fitted to,

            Σ = (W⁻¹ + Σ_i w_i g_i g_iᵀ / V_i)⁻¹,   g_i = ∇_z p_i(0)  ``[d]``,

        with V_i the measurement variance the filter would use for pair i (V/2, or
        p_i(1 − p_i) with ``obs_noise="moment"``): the curvature the warm-up labels leave,
        which the plain prior N(0, W·I) ignores — so acquisition does not keep asking
        about directions those labels already fix. Padding rows (w = 0) add nothing."""
        config, model, beta = self.config, self.model, self.beta
        h = lambda z: pair_probs(model, basis @ z + offset, pairs, beta)  # [n]
        z0 = jnp.zeros((basis.shape[1],), basis.dtype)
        p0, jac = h(z0), jax.jacrev(h)(z0)                             # [n], [n, d]
        if config.obs_noise == "moment":
            var = moment_variance(p0, config.obs_var_floor, config.obs_noise_scale)
        else:
            var = jnp.full_like(p0, self.scalar_var)
        info = (jac * (pairs.w / var)[:, None]).T @ jac                  # Σ_i w_i g_i g_iᵀ / V_i  [d, d]
        eye = jnp.eye(basis.shape[1], dtype=basis.dtype)
        return symmetrize(jnp.linalg.solve(eye + prior_cov @ info, prior_cov))  # (W⁻¹ + J)⁻¹ = (I + W J)⁻¹ W

    def warm_start(self, key: Array, warmup: LabelledPairs) -> tuple[EKFState, Array]:
        """The belief after the warm-up and the initial network θ₀ it was fitted from."""
        k_net, k_sub = jax.random.split(key)
        fitted = self.model.fitted  # image runs with --head-fit finetuned: θ* is the fine-tuned head (FittedMLP)
        theta0 = self.model.init(k_net) if fitted is None else jnp.asarray(fitted, jnp.float32)
        return self.fitted_belief(k_sub, theta0, warmup, self.config.sgd), theta0

    def measurement(self, state, pair: LabelledPairs) -> Callable[[Array], Array]:
        """h(z) = p(a ≻ b | θ = A z + θ*) for one unbatched pair, in the state's subspace."""
        batched = jax.tree.map(lambda a: a[None], pair)
        model, beta = self.model, self.beta
        return lambda z: pair_probs(model, state.basis @ z + state.offset, batched, beta)[0]

    def condition(self, state, pair: LabelledPairs):
        """One predict + iterated update with the configured noise (any state with
        EKFState's fields); returns (state, info)."""
        config = self.config
        h = self.measurement(state, pair)
        mean_pred, cov_pred = predict(state.mean, state.cov, config.process_var)
        p_before = h(mean_pred)
        if config.obs_noise == "moment":
            mean, cov, (s, h_post, v) = moment_update(mean_pred, cov_pred, h, pair.y, config.n_linearize,
                                                      config.obs_var_floor, config.obs_noise_scale)
            info = EKFNoiseInfo(predicted_prob=p_before, innovation=pair.y - h_post, innovation_var=s,
                                cov_trace=jnp.trace(cov), obs_var=2.0 * v)
        else:
            mean, cov, (s, h_post) = iterated_update(mean_pred, cov_pred, h, pair.y, self.scalar_var, config.n_linearize)
            info = EKFInfo(predicted_prob=p_before, innovation=pair.y - h_post, innovation_var=s, cov_trace=jnp.trace(cov))
        return state._replace(mean=mean, cov=symmetrize(cov)), info

    def method(self, init: Callable, update: Callable, *, rebases: bool = False) -> PosteriorMethod:
        def sample(key: Array, state: EKFState | EKFVBState | EKFRefitState, n: int) -> Array:
            z = sample_mvn(key, state.mean, state.cov, n)  # [n, d]
            return z @ state.basis.T + state.offset

        return PosteriorMethod(name="ekf", init=init, update=update, sample=sample, num_samples=self.config.num_samples,
                               subspace_gaussian=lambda state: (state.mean, state.cov, state.basis, state.offset),
                               rebases=rebases)


def _plain_method(parts: _Parts) -> PosteriorMethod:
    """The paper's filter (fixed or moment-matched noise): state :class:`EKFState`; the
    update is deterministic (its key is unused)."""

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> EKFState:
        return parts.warm_start(key, warmup)[0]

    def update(key: Array, state: EKFState, pair: LabelledPairs):
        return parts.condition(state, pair)

    return parts.method(init, update)


def _vb_method(parts: _Parts) -> PosteriorMethod:
    """``obs_noise="vb"``: state :class:`EKFVBState` (the belief plus IG(a, b) over V/2)."""
    config = parts.config

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> EKFVBState:
        state, theta0 = parts.warm_start(key, warmup)
        a0 = jnp.asarray(config.obs_noise_count / 2.0, theta0.dtype)
        return EKFVBState(*state, noise_a=a0, noise_b=a0 * parts.scalar_var)

    def update(key: Array, state: EKFVBState, pair: LabelledPairs) -> tuple[EKFVBState, EKFVBInfo]:
        h = parts.measurement(state, pair)
        mean_pred, cov_pred = predict(state.mean, state.cov, config.process_var)
        mean, cov, a, b, (s, v) = vb_noise_update(mean_pred, cov_pred, h, pair.y, state.noise_a, state.noise_b,
                                                  config.n_linearize, config.vb_iters)
        info = EKFVBInfo(predicted_prob=h(mean_pred), innovation=pair.y - h(mean), innovation_var=s,
                         cov_trace=jnp.trace(cov), obs_var=2.0 * v)
        return state._replace(mean=mean, cov=symmetrize(cov), noise_a=a, noise_b=b), info

    return parts.method(init, update)


def _refit_method(parts: _Parts) -> PosteriorMethod:
    """``refit_every > 0``: state :class:`EKFRefitState`. The filter keeps every label in
    a fixed-capacity buffer; every ``refit_every``-th label re-runs the warm-up on all of
    them (one compiled program: ``lax.cond`` runs one branch). The basis changes there,
    so the method ``rebases``."""
    config, refit_sgd = parts.config, _refit_sgd(parts.config)

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> EKFRefitState:
        state, theta0 = parts.warm_start(key, warmup)
        buffer = make_buffer(warmup, max(capacity, int(warmup.y.shape[0])))
        return EKFRefitState(*state, data=buffer, theta0=theta0, since_refit=jnp.zeros((), jnp.int32))

    def update(key: Array, state: EKFRefitState, pair: LabelledPairs):
        filtered, info = parts.condition(EKFState(state.mean, state.cov, state.basis, state.offset), pair)
        data = append_pair(state.data, pair)
        since = state.since_refit + 1

        def refitted(_):
            start = state.theta0 if config.refit_start == "init" else filtered.basis @ filtered.mean + filtered.offset
            return parts.fitted_belief(key, start, data.pairs, refit_sgd)

        belief = jax.lax.cond(since >= config.refit_every, refitted, lambda _: filtered, None)
        since = jnp.where(since >= config.refit_every, 0, since).astype(jnp.int32)
        return EKFRefitState(*belief, data=data, theta0=state.theta0, since_refit=since), info

    return parts.method(init, update, rebases=True)
