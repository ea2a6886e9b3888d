"""Implicit Q-Learning (Kostrikov, Nair & Levine 2021, "Offline RL with implicit Q-learning").

Four networks over normalised observations ``ŝ = (s − μ_s) / (σ_s + 10⁻³)``: twin
critics ``Q_1, Q_2``, their Polyak-averaged targets ``Q̄_1, Q̄_2``, a state value ``V``
and a Gaussian policy ``π(a|s) = N(tanh(f(ŝ)), diag(exp(2 log σ)))`` with a
state-independent ``log σ`` (the original IQL actor). One step (the original order):

1. ``V``: expectile regression of ``V(s)`` onto ``min_i Q̄_i(s, a)`` (eq. 5 of the paper);
2. policy: advantage-weighted regression with ``A = min_i Q̄_i(s, a) − V(s)`` (eq. 7);
3. ``Q``: regression onto ``r + γ (1 − done) V(s')`` (eq. 6), both critics;
4. targets: ``Q̄ ← τ Q + (1 − τ) Q̄``.

A terminal transition bootstraps from an absorbing state of per-step reward
:attr:`IQLConfig.terminal_reward` (default 0, the usual convention); see
:mod:`.reward_transform` for why the offline-RL pipeline sets it to the transformed
rewards' floor on datasets with terminals.

Library functions are pure and never jitted here; the caller jits ``train`` once (with
``num_steps`` and ``config`` static) and calls it for each evaluation interval.

**Learning-rate decay.** Original IQL decays only the actor's rate (cosine); the
reward-learning paper's pipeline (Unifloral's IQL) decays all three optimisers (actor,
twin critic, value; the target has none). :attr:`IQLConfig.lr_decay` picks
``"all"`` (default), ``"actor"`` or ``"none"``. We default to ``"all"`` because
(i) it is what produced the GT / Zero / learned-reward numbers we compare with, and
(ii) AWR weights ``exp(β A)`` are exponentially sensitive to noise in ``A``; annealing
the critic and value rates settles ``Q`` and ``V`` before the end of training, so the
final policy is extracted against a converged advantage rather than the last few TD
steps' noise. The schedule runs over :attr:`IQLConfig.num_steps`: set it to the number
of steps actually trained (a 200K-step run must not use the 1M-step schedule).

Adam uses ``eps = 1e-5`` as Unifloral does (optax's default is 1e-8).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from .transitions import Transitions

__all__ = [
    "IQLConfig",
    "IQLData",
    "IQLInfo",
    "IQLState",
    "Policy",
    "act",
    "data_from_transitions",
    "init",
    "load_policy",
    "policy_arrays",
    "policy_of",
    "save_policy",
    "train",
    "update",
]

_LR_DECAYS = ("all", "actor", "none")
_OBS_EPS = 1e-3  # σ_s + 1e-3 in the observation normaliser (Unifloral)


@dataclass(frozen=True)
class IQLConfig:
    """IQL hyper-parameters; defaults are the paper's (its IQL table) and original IQL's.

    Attributes:
        learning_rate: Adam rate of all networks (3e-4).
        batch_size: transitions per step (256).
        discount: γ (0.99).
        target_update: Polyak step τ of the target critics (0.005).
        expectile: expectile τ of the value regression (0.7).
        temperature: AWR inverse temperature β (3.0).
        exp_adv_clip: upper clip of ``exp(β A)`` (100).
        hidden: hidden widths of every network ((256, 256)).
        num_steps: horizon of the cosine decay (1M); set it to the steps trained.
        lr_decay: ``"all" | "actor" | "none"`` -- which optimisers decay (module docstring).
        adam_eps: Adam ε (1e-5, Unifloral).
        log_std_min, log_std_max: clip of the policy's log σ (original IQL: −5, 2).
        terminal_reward: per-step reward ``ρ`` of the absorbing state after a terminal,
            so a terminal step's target is ``r + γ ρ / (1 − γ)`` (0: the usual ``r``).
            Use the reward transform's ``floor`` (:mod:`.reward_transform`).
    """

    learning_rate: float = 3e-4
    batch_size: int = 256
    discount: float = 0.99
    target_update: float = 0.005
    expectile: float = 0.7
    temperature: float = 3.0
    exp_adv_clip: float = 100.0
    hidden: tuple[int, ...] = (256, 256)
    num_steps: int = 1_000_000
    lr_decay: str = "all"
    adam_eps: float = 1e-5
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    terminal_reward: float = 0.0

    def __post_init__(self) -> None:
        if self.lr_decay not in _LR_DECAYS:
            raise ValueError(f"lr_decay must be one of {_LR_DECAYS}, got {self.lr_decay!r}")
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {self.expectile}")
        if not 0.0 <= self.discount < 1.0:
            raise ValueError(f"discount must be in [0, 1), got {self.discount}")
        if not 0.0 < self.target_update <= 1.0:
            raise ValueError(f"target_update must be in (0, 1], got {self.target_update}")
        for name in ("learning_rate", "temperature", "exp_adv_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.batch_size < 1 or self.num_steps < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError("batch_size, num_steps and hidden widths must be >= 1")


class IQLData(NamedTuple):
    """Transitions as device arrays (a minibatch has the same type, ``B`` rows).

    Fields: obs ``[N, D]``, actions ``[N, A]``, rewards ``[N]``, next_obs ``[N, D]``,
    dones ``[N]`` (1.0 = terminal, no bootstrapping).
    """

    obs: Array
    actions: Array
    rewards: Array
    next_obs: Array
    dones: Array


class Policy(NamedTuple):
    """What acting needs: the actor MLP's ``[(W, b), …]`` and the observation normaliser."""

    mlp: Any
    obs_mean: Array  # [D]
    obs_std: Array  # [D]


class IQLState(NamedTuple):
    """Everything the next step needs.

    Fields:
        actor: ``(mlp, log_std [A])``; critic / target_critic: twin MLPs stacked on a
        leading axis of 2; value: MLP; ``*_opt``: optax states; obs_mean, obs_std ``[D]``;
        step: int32 scalar.
    """

    actor: Any
    critic: Any
    target_critic: Any
    value: Any
    actor_opt: Any
    critic_opt: Any
    value_opt: Any
    obs_mean: Array
    obs_std: Array
    step: Array


class IQLInfo(NamedTuple):
    """Per-step diagnostics (scalars; stacked over steps by :func:`train`)."""

    value_loss: Array
    critic_loss: Array
    actor_loss: Array
    q_mean: Array
    v_mean: Array
    adv_mean: Array
    weight_mean: Array


# --------------------------------------------------------------------------- maths


def _expectile_loss(diff: Array, expectile: float) -> Array:
    """Asymmetric L2 (eq. 5): ``mean_i |τ − 1(u_i < 0)| u_i²`` with ``u = Q̄(s, a) − V(s)``.

    ``diff [B] → scalar``; τ > 0.5 weights under-estimates (u > 0) more, so ``V``
    approaches an upper expectile of ``Q`` over the dataset's actions.
    """
    weight = jnp.where(diff < 0.0, 1.0 - expectile, expectile)
    return jnp.mean(weight * diff**2)


def _awr_weights(adv: Array, temperature: float, clip: float) -> Array:
    """AWR weights (eq. 7): ``w = min(exp(β A), clip)``, ``adv [B] → [B]``, no gradient."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(temperature * adv), clip))


def _soft_update(target: Any, online: Any, tau: float) -> Any:
    """Polyak averaging of every leaf: ``θ̄ ← τ θ + (1 − τ) θ̄``."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def _td_target(rewards: Array, dones: Array, v_next: Array, discount: float, terminal_reward: float) -> Array:
    """Critic target (eq. 6) with an absorbing state after terminals, all ``[B]``::

        y = r + γ [(1 − d) V(s') + d ρ / (1 − γ)],

    ``ρ`` the absorbing state's per-step reward (``ρ = 0``: the usual ``y = r`` at a
    terminal). Equivalent to adding ``−ρ`` to every reward with ``ρ = 0`` — the shift
    that makes a constant offset harmless with terminations — while the targets stay
    centred where the rewards are.
    """
    absorbing = terminal_reward / (1.0 - discount)
    return rewards + discount * ((1.0 - dones) * v_next + dones * absorbing)


def _gaussian_log_prob(mean: Array, log_std: Array, x: Array) -> Array:
    """``log N(x; mean, diag σ²)`` summed over the last axis: ``[B, A] → [B]``."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def _mlp_sizes(sizes: tuple[int, ...]) -> int:
    return sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))


def _mlp_init(z: Array, sizes: tuple[int, ...]) -> list[tuple[Array, Array]]:
    """``[(W [in, out], b [out]), …]`` from standard normals ``z [Σ in·out]``:
    LeCun-normal weights ``z / √in`` (flax ``Dense``'s default), zero biases.

    One normal draw for every network keeps the (slow on CPU) PRNG compilation to one.
    """
    out, off = [], 0
    for i, o in zip(sizes[:-1], sizes[1:]):
        out.append((z[off : off + i * o].reshape(i, o) / jnp.sqrt(float(i)), jnp.zeros((o,))))
        off += i * o
    return out


def _mlp(params: list[tuple[Array, Array]], x: Array) -> Array:
    """ReLU MLP with a linear output: ``x [..., in] → [..., out]``."""
    for w, b in params[:-1]:
        x = jax.nn.relu(x @ w + b)
    w, b = params[-1]
    return x @ w + b


def _normalise(obs: Array, mean: Array, std: Array) -> Array:
    return (obs - mean) / (std + _OBS_EPS)


def _twin_q(critic: Any, x: Array, a: Array) -> Array:
    """Both critics on normalised ``x [B, D]`` and ``a [B, A]``: ``[2, B]``."""
    xa = jnp.concatenate([x, a], axis=-1)
    return jax.vmap(_mlp, in_axes=(0, None))(critic, xa)[..., 0]


def _optimizers(config: IQLConfig) -> tuple[optax.GradientTransformation, ...]:
    """Adam for (actor, critic, value) with cosine decay over ``num_steps`` where chosen."""
    cosine = optax.cosine_decay_schedule(config.learning_rate, config.num_steps)
    decays = {"all": (True, True, True), "actor": (True, False, False), "none": (False, False, False)}
    return tuple(
        optax.adam(cosine if d else config.learning_rate, b1=0.9, b2=0.999, eps=config.adam_eps)
        for d in decays[config.lr_decay]
    )


# --------------------------------------------------------------------------- API


def init(
    key: Array,
    obs_dim: int,
    act_dim: int,
    config: IQLConfig,
    *,
    obs_mean: Array | np.ndarray | None = None,
    obs_std: Array | np.ndarray | None = None,
) -> IQLState:
    """Fresh networks and optimiser states; targets start equal to the critics.

    ``obs_mean`` / ``obs_std`` ``[obs_dim]`` are the dataset's observation statistics
    (default 0 / 1: no normalisation); :func:`data_from_transitions` returns them.
    Pure JAX, so it can be jitted (``static_argnums=(1, 2, 3)``; eagerly it dispatches
    ~100 small ops, ~2 s on a busy 2-core CPU) or vmapped over keys.
    """
    h = tuple(config.hidden)
    sizes = {"actor": (obs_dim, *h, act_dim), "critic": (obs_dim + act_dim, *h, 1), "value": (obs_dim, *h, 1)}
    counts = [_mlp_sizes(sizes["actor"]), _mlp_sizes(sizes["critic"]), _mlp_sizes(sizes["critic"]), _mlp_sizes(sizes["value"])]
    z = jax.random.normal(key, (sum(counts),))
    za, zq1, zq2, zv = jnp.split(z, np.cumsum(counts)[:-1])
    actor = (_mlp_init(za, sizes["actor"]), jnp.zeros((act_dim,)))
    critic = jax.tree_util.tree_map(
        lambda a, b: jnp.stack([a, b]), _mlp_init(zq1, sizes["critic"]), _mlp_init(zq2, sizes["critic"])
    )
    value = _mlp_init(zv, sizes["value"])
    tx_actor, tx_critic, tx_value = _optimizers(config)
    mean = jnp.zeros((obs_dim,)) if obs_mean is None else jnp.asarray(obs_mean, jnp.float32)
    std = jnp.ones((obs_dim,)) if obs_std is None else jnp.asarray(obs_std, jnp.float32)
    if mean.shape != (obs_dim,) or std.shape != (obs_dim,):
        raise ValueError(f"obs_mean/obs_std must have shape ({obs_dim},), got {mean.shape} / {std.shape}")
    return IQLState(
        actor=actor,
        critic=critic,
        target_critic=jax.tree_util.tree_map(jnp.copy, critic),
        value=value,
        actor_opt=tx_actor.init(actor),
        critic_opt=tx_critic.init(critic),
        value_opt=tx_value.init(value),
        obs_mean=mean,
        obs_std=std,
        step=jnp.zeros((), jnp.int32),
    )


def update(key: Array, state: IQLState, batch: IQLData, config: IQLConfig) -> tuple[IQLState, IQLInfo]:
    """One IQL step on a minibatch: V, policy, twin Q, target (module docstring).

    ``key`` is unused (the step is deterministic) and kept for the common protocol.
    """
    del key
    tx_actor, tx_critic, tx_value = _optimizers(config)
    x = _normalise(batch.obs, state.obs_mean, state.obs_std)
    x_next = _normalise(batch.next_obs, state.obs_mean, state.obs_std)
    q_target = jnp.min(_twin_q(state.target_critic, x, batch.actions), axis=0)  # [B]

    def value_loss(v_params: Any) -> Array:
        return _expectile_loss(q_target - _mlp(v_params, x)[..., 0], config.expectile)

    v_loss, v_grad = jax.value_and_grad(value_loss)(state.value)
    v_upd, value_opt = tx_value.update(v_grad, state.value_opt, state.value)
    value = optax.apply_updates(state.value, v_upd)

    v = _mlp(value, x)[..., 0]
    adv = q_target - v
    weights = _awr_weights(adv, config.temperature, config.exp_adv_clip)

    def actor_loss(actor: Any) -> Array:
        mlp, log_std = actor
        log_std = jnp.clip(log_std, config.log_std_min, config.log_std_max)
        mean = jnp.tanh(_mlp(mlp, x))
        return -jnp.mean(weights * _gaussian_log_prob(mean, log_std, batch.actions))

    a_loss, a_grad = jax.value_and_grad(actor_loss)(state.actor)
    a_upd, actor_opt = tx_actor.update(a_grad, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, a_upd)

    y = _td_target(batch.rewards, batch.dones, _mlp(value, x_next)[..., 0], config.discount, config.terminal_reward)

    def critic_loss(critic: Any) -> tuple[Array, Array]:
        q = _twin_q(critic, x, batch.actions)  # [2, B]
        return jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1)), jnp.mean(q)

    (c_loss, q_mean), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
    c_upd, critic_opt = tx_critic.update(c_grad, state.critic_opt, state.critic)
    critic = optax.apply_updates(state.critic, c_upd)

    new_state = IQLState(
        actor=actor,
        critic=critic,
        target_critic=_soft_update(state.target_critic, critic, config.target_update),
        value=value,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        value_opt=value_opt,
        obs_mean=state.obs_mean,
        obs_std=state.obs_std,
        step=state.step + 1,
    )
    info = IQLInfo(
        value_loss=v_loss,
        critic_loss=c_loss,
        actor_loss=a_loss,
        q_mean=q_mean,
        v_mean=jnp.mean(v),
        adv_mean=jnp.mean(adv),
        weight_mean=jnp.mean(weights),
    )
    return new_state, info


def train(key: Array, state: IQLState, data: IQLData, num_steps: int, config: IQLConfig) -> tuple[IQLState, IQLInfo]:
    """``num_steps`` IQL steps in one ``lax.scan``, minibatches drawn uniformly with replacement.

    Returns the final state and the per-step :class:`IQLInfo` stacked ``[num_steps]``.
    Jit with ``static_argnames=("num_steps", "config")``; ``data`` is an argument (not a
    closure constant) so the dataset is not baked into the compiled program.
    """
    n = data.obs.shape[0]

    def step(st: IQLState, k: Array) -> tuple[IQLState, IQLInfo]:
        k_batch, k_update = jax.random.split(k)
        idx = jax.random.randint(k_batch, (config.batch_size,), 0, n)
        batch = jax.tree_util.tree_map(lambda a: a[idx], data)
        return update(k_update, st, batch, config)

    return jax.lax.scan(step, state, jax.random.split(key, num_steps))


def policy_of(state: IQLState) -> Policy:
    """The deterministic policy's parameters (actor mean network and normaliser)."""
    return Policy(mlp=state.actor[0], obs_mean=state.obs_mean, obs_std=state.obs_std)


def act(policy: Policy, obs: Array) -> Array:
    """Deterministic action ``tanh(f(ŝ))``: ``obs [..., D] → [..., A]`` in [−1, 1]."""
    return jnp.tanh(_mlp(policy.mlp, _normalise(jnp.asarray(obs, jnp.float32), policy.obs_mean, policy.obs_std)))


def data_from_transitions(transitions: Transitions, rewards: np.ndarray | None = None) -> tuple[IQLData, np.ndarray, np.ndarray]:
    """Device arrays for :func:`train`, plus the observation mean and std ``[D]``.

    ``rewards [N]`` replaces the file's rewards (e.g. the transformed GT, learned or
    zero rewards); the observation statistics are over ``transitions.obs``.
    """
    r = transitions.rewards if rewards is None else np.asarray(rewards, dtype=np.float32).reshape(-1)
    if r.shape != (transitions.size,):
        raise ValueError(f"rewards has shape {r.shape}, expected ({transitions.size},) (one per transition)")
    data = IQLData(
        obs=jnp.asarray(transitions.obs),
        actions=jnp.asarray(transitions.actions),
        rewards=jnp.asarray(r, jnp.float32),
        next_obs=jnp.asarray(transitions.next_obs),
        dones=jnp.asarray(transitions.dones, jnp.float32),
    )
    obs = transitions.obs.astype(np.float64)
    return data, obs.mean(axis=0).astype(np.float32), obs.std(axis=0).astype(np.float32)


def policy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """``W{i}`` ``[in, out]`` and ``b{i}`` per layer, ``obs_mean``, ``obs_std``: ``policy.npz``'s layout."""
    arrays = {f"W{i}": np.asarray(w) for i, (w, _) in enumerate(policy.mlp)}
    arrays |= {f"b{i}": np.asarray(b) for i, (_, b) in enumerate(policy.mlp)}
    return arrays | {"obs_mean": np.asarray(policy.obs_mean), "obs_std": np.asarray(policy.obs_std)}


def save_policy(path: str | Path, policy: Policy) -> Path:
    """Write the policy as ``.npz`` (:func:`policy_arrays`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as f:
        np.savez(f, **policy_arrays(policy))
    return p


def load_policy(path: str | Path) -> Policy:
    """Read a policy written by :func:`save_policy`."""
    with np.load(Path(path)) as z:
        n = sum(1 for k in z.files if k.startswith("W"))
        mlp = [(jnp.asarray(z[f"W{i}"]), jnp.asarray(z[f"b{i}"])) for i in range(n)]
        return Policy(mlp=mlp, obs_mean=jnp.asarray(z["obs_mean"]), obs_std=jnp.asarray(z["obs_std"]))
