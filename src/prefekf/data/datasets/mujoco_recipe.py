"""The generation recipe of the built-in MuJoCo datasets (version :data:`RECIPE_VERSION`).

Exactly:

1. **Controller family.** For an env with ``nj`` actuated joints, observation ``o``
   (``o[1]`` torso pitch, ``o[2:2+nj]`` joint angles ``q``, ``o[4+nj]`` pitch velocity,
   ``o[5+nj:5+2nj]`` joint velocities ``qd`` -- the layout shared by the three envs) and
   step ``t`` (time ``t * dt``), a parameter vector ``theta`` of size ``5 nj + 4`` gives
   a PD controller tracking a sinusoidal gait with torso-pitch feedback::

       target_j = b_j + A_j sin(2 pi f t dt + pi phi_j) + c_j (pitch - p_ref) + d_j pitch_vel
       a_j      = clip(kp (target_j - q_j) - kd qd_j, -1, 1)

   with ``f = 1 + tanh(theta_f)`` Hz, ``kp = 2 exp(theta_kp / 2)``,
   ``kd = 0.1 exp(theta_kd / 2)``, ``p_ref = 0.3 theta_p`` (``theta = 0`` is a PD
   controller holding every joint at 0).
2. **Search.** Cross-entropy method over ``theta``: start at mean 0, std 0.5; each of
   ``search_iters`` iterations samples ``search_pop`` candidates, scores each by the
   undiscounted env return of one rollout of at most ``search_horizon`` steps, refits a
   diagonal Gaussian to the top 20 % (std + 0.05). The means at the start of each
   iteration are the "search iterates" (the first is the hold-still controller); each
   of them and the final mean is scored by one more rollout, and the best-scoring one
   is ``pi_best``. Defaults: HalfCheetah 12 x 20 x 300 steps,
   Hopper 12 x 20 x 1000, Walker2d 14 x 20 x 1000 (rollouts that fall end early).
3. **Data.** Episodes of at most ``max_episode_steps = 1000`` steps (truncation at the
   limit is a ``timeout``; falling is a ``terminal``) are recorded in three groups,
   filling cumulative shares of ``num_states``:

   * 5 % ``random``: uniform random actions in [-1, 1];
   * 30 % ``iterate``: the search iterates in turn, each episode with action noise
     ``eps ~ U(0, 0.2)``;
   * 65 % ``mixture``: ``pi_best`` with noise level ``eps_k = frac(k * 0.618...)``
     (``0, 0.618, 0.236, 0.854, ...``, so any prefix spreads over [0, 1)).

   A noisy action is ``clip((1 - eps) * pi(o, t) + eps * u, -1, 1)`` with
   ``u ~ U(-1, 1)^nj`` drawn fresh every step. The last episode is cut so that exactly
   ``num_states`` steps are stored; its last step is marked as a timeout.
   **Replay mix** (``GenRecipe(mix="replay")``, D4RL "medium-replay" style: the data a
   search leaves behind, mostly poor to medium, little of the best): the same search,
   then 5 % ``random``; 85 % ``candidate``: the search's candidates in search order
   (iteration by iteration, every ``stride``-th one so that the episodes span the whole
   search, wrapping around), each episode with noise ``eps ~ U(0, 0.1)``; 10 % ``best``:
   ``pi_best`` with ``eps ~ U(0, 0.1)``. ``infos/policy`` is then the CEM iteration a
   candidate came from (``search_iters`` for ``pi_best``). Adding the mix changed no
   array of the ``"mixed"`` tasks (same random streams, same draws).
4. **Determinism.** One ``np.random.SeedSequence(seed)`` spawns a search and a data
   stream; every episode (search or data) resets the env with its own seed drawn from
   them. Same seed and options give identical arrays.

Each step stores ``observations``, ``actions``, ``rewards`` (env reward), ``terminals``,
``timeouts``, ``next_observations``, and ``infos/qpos`` / ``infos/qvel`` (the simulator
state before the step, from ``env.unwrapped.data``), plus ``infos/epsilon`` (noise
level) and ``infos/policy`` (-1 random, k = search iterate k, ``search_iters`` = ``pi_best``), in the
D4RL schema. :mod:`prefekf.data.datasets.mujoco_generated` names the tasks and caches the results.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from .d4rl_hdf5 import split_episodes

__all__ = ["MIXES", "RECIPE_VERSION", "GenRecipe", "GaitController", "generate_arrays", "make_env", "mujoco_warnings_to_log", "recipe_identity", "run_episode"]

log = logging.getLogger(__name__)

RECIPE_VERSION = 2
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
_SHARES = (("random", 0.05), ("iterate", 0.30), ("mixture", 0.65))
_REPLAY_SHARES = (("random", 0.05), ("candidate", 0.85), ("best", 0.10))
_REPLAY_NOISE = 0.1
MIXES = {"mixed": _SHARES, "replay": _REPLAY_SHARES}


@dataclass(frozen=True)
class GenRecipe:
    """Generation settings of one built-in MuJoCo task."""

    env_id: str
    description: str
    search_iters: int = 12
    search_pop: int = 20
    search_horizon: int = 1000
    max_episode_steps: int = 1000
    mix: str = "mixed"


# --------------------------------------------------------------------------- controller


class GaitController:
    """The PD + sinusoid gait controller of the module docstring, for one ``theta``.

    Its transcendental functions are the C library's scalar ones (:mod:`math`), never
    NumPy's: ``np.sin``/``np.tanh``/``np.exp`` on float64 pick a SIMD kernel at run time
    (AVX2, AVX-512 or SVML) whose last bit differs between CPUs, so the same seed gave other
    actions on an AMD EPYC than on a Xeon. Additions, products and ``clip`` are IEEE-exact
    in any kernel; ``tests/test_datasets_replay.py`` checks the arrays do not change when
    NumPy's SIMD dispatch is switched off.
    """

    def __init__(self, theta: np.ndarray, nj: int, dt: float) -> None:
        th = np.asarray(theta, dtype=np.float64)
        self.b = th[0:nj]
        self.A = th[nj : 2 * nj]
        self.phi = th[2 * nj : 3 * nj] * np.pi
        self.c = th[3 * nj : 4 * nj]
        self.d = th[4 * nj : 5 * nj]
        self.omega = 2.0 * math.pi * (1.0 + math.tanh(float(th[5 * nj]))) * dt
        self.kp = 2.0 * math.exp(0.5 * float(th[5 * nj + 1]))
        self.kd = 0.1 * math.exp(0.5 * float(th[5 * nj + 2]))
        self.pref = 0.3 * float(th[5 * nj + 3])
        self.nj = nj

    def __call__(self, o: np.ndarray, t: int) -> np.ndarray:
        nj = self.nj
        q = o[2 : 2 + nj]
        qd = o[5 + nj : 5 + 2 * nj]
        phase = self.omega * t + self.phi
        wave = np.array([math.sin(x) for x in phase.tolist()])
        tgt = self.b + self.A * wave + self.c * (o[1] - self.pref) + self.d * o[4 + nj]
        return np.clip(self.kp * (tgt - q) - self.kd * qd, -1.0, 1.0)


def _num_params(nj: int) -> int:
    return 5 * nj + 4


@contextlib.contextmanager
def mujoco_warnings_to_log() -> Iterator[None]:
    """Route MuJoCo's warnings (e.g. HalfCheetah's deprecated 'settotalmass', or
    simulation-instability warnings) to logging instead of stderr / MUJOCO_LOG.TXT;
    a no-op without MuJoCo (rollouts in another gymnasium environment)."""
    try:
        import mujoco
    except ImportError:
        yield
        return
    prev = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: log.debug("mujoco: %s", msg))
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(prev)


def make_env(env_id: str, max_episode_steps: int) -> Any:
    import gymnasium as gym

    return gym.make(env_id, max_episode_steps=max_episode_steps, disable_env_checker=True)


def run_episode(
    env: Any,
    policy: Callable[[np.ndarray, int], np.ndarray] | None,
    eps: float,
    reset_seed: int,
    rng: np.random.Generator | None,
    max_steps: int,
    record: bool,
) -> tuple[float, dict[str, np.ndarray] | None]:
    """Run one episode; returns its return and (if ``record``) its per-step arrays."""
    o, _ = env.reset(seed=int(reset_seed))
    act_dim = env.action_space.shape[0]
    data = env.unwrapped.data
    rows: dict[str, list[Any]] = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "next", "qpos", "qvel")}
    total = 0.0
    for t in range(max_steps):
        if policy is None:
            a = rng.uniform(-1.0, 1.0, act_dim)  # type: ignore[union-attr]
        else:
            a = policy(o, t)
            if eps > 0.0:
                a = np.clip((1.0 - eps) * a + eps * rng.uniform(-1.0, 1.0, act_dim), -1.0, 1.0)  # type: ignore[union-attr]
        if record:
            rows["obs"].append(o)
            rows["qpos"].append(data.qpos.copy())
            rows["qvel"].append(data.qvel.copy())
        o2, r, term, trunc, _ = env.step(a.astype(np.float32))
        total += float(r)
        if record:
            rows["act"].append(a)
            rows["rew"].append(r)
            rows["term"].append(term)
            rows["trunc"].append(trunc)
            rows["next"].append(o2)
        o = o2
        if term or trunc:
            break
    if not record:
        return total, None
    return total, {k: np.asarray(v) for k, v in rows.items()}


def _cem_search(
    env: Any, recipe: GenRecipe, rng: np.random.Generator
) -> tuple[list[np.ndarray], np.ndarray, list[float], list[float], np.ndarray]:
    """CEM over controller parameters.

    Returns ``(iterates, best, candidate_best_scores, mean_scores, candidates)``: the mean
    at the start of each iteration, the evaluated mean (start-of-iteration means and the
    final mean, one rollout each) with the highest return, the best candidate score and
    the evaluated mean score per iteration (the final mean's score appended last), and
    every candidate ``[search_iters, search_pop, P]`` in search order.
    """
    nj = env.action_space.shape[0]
    dt = float(env.unwrapped.dt)
    P = _num_params(nj)
    mu, sd = np.zeros(P), np.full(P, 0.5)
    n_elite = max(2, recipe.search_pop // 5)
    iterates: list[np.ndarray] = []
    cand_scores: list[float] = []
    mean_scores: list[float] = []
    all_cands: list[np.ndarray] = []

    def evaluate(theta: np.ndarray) -> float:
        s = int(rng.integers(0, 2**31 - 1))
        return run_episode(env, GaitController(theta, nj, dt), 0.0, s, None, recipe.search_horizon, record=False)[0]

    for _ in range(recipe.search_iters):
        iterates.append(mu.copy())
        mean_scores.append(evaluate(mu))
        cands = mu + sd * rng.standard_normal((recipe.search_pop, P))
        all_cands.append(cands)
        rets = np.array([evaluate(th) for th in cands])
        elite = cands[np.argsort(rets, kind="stable")[-n_elite:]]  # stable: ties never depend on the sort kernel
        mu, sd = elite.mean(axis=0), elite.std(axis=0) + 0.05
        cand_scores.append(float(rets.max()))
    mean_scores.append(evaluate(mu))
    evaluated = [*iterates, mu]
    best = evaluated[int(np.argmax(mean_scores))]
    return iterates, best, cand_scores, mean_scores, np.asarray(all_cands)

def recipe_identity(name: str, seed: int, num_states: int, recipe: "GenRecipe") -> dict[str, Any]:
    """The metadata that identifies a generated file: a cached file whose metadata differs
    in any of these was made by another recipe or settings (``mix`` only when it is not
    the original ``"mixed"``, so the files of the mixed tasks keep their identity)."""
    ident = {"name": name, "env_id": recipe.env_id, "recipe_version": RECIPE_VERSION, "seed": int(seed),
             "num_states": int(num_states), "search_iters": recipe.search_iters, "search_pop": recipe.search_pop,
             "search_horizon": recipe.search_horizon, "max_episode_steps": recipe.max_episode_steps}
    if recipe.mix != "mixed":
        ident["mix"] = recipe.mix
    return ident


def generate_arrays(name: str, seed: int, num_states: int, recipe: GenRecipe) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run the whole recipe; returns the D4RL arrays and the metadata dict."""
    with mujoco_warnings_to_log():
        return _generate_arrays_impl(name, seed, num_states, recipe)


def _generate_arrays_impl(
    name: str, seed: int, num_states: int, recipe: GenRecipe
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    t0 = time.perf_counter()
    env = make_env(recipe.env_id, recipe.max_episode_steps)
    try:
        ss_search, ss_data = np.random.SeedSequence(int(seed)).spawn(2)
        rng_search, rng = np.random.default_rng(ss_search), np.random.default_rng(ss_data)
        search = _cem_search(env, recipe, rng_search)
        t_search = time.perf_counter() - t0
        chunks, labels = _record_episodes(env, recipe, num_states, search, rng)
    finally:
        env.close()
    arrays = _stack(chunks, labels)
    md = _metadata(name, seed, num_states, recipe, arrays, labels, search, t_search, time.perf_counter() - t0)
    return arrays, md


def _record_episodes(env: Any, recipe: GenRecipe, num_states: int, search: tuple, rng: np.random.Generator
                     ) -> tuple[list[dict[str, np.ndarray]], list[tuple[str, int, float, int]]]:
    """The data episodes of the mix's groups in order (step 3 of the module docstring);
    returns their per-step arrays and (group, policy id, eps, steps) per episode."""
    iterates, best, _, _, cands = search
    nj = env.action_space.shape[0]
    dt = float(env.unwrapped.dt)
    pi_best = GaitController(best, nj, dt)
    K = len(iterates)
    shares = MIXES[recipe.mix]
    flat_cands = cands.reshape(-1, cands.shape[-1])
    n_cand_eps = max(1, int(round(dict(shares).get("candidate", 0.0) * num_states / recipe.max_episode_steps)))
    stride = max(1, flat_cands.shape[0] // n_cand_eps)
    chunks: list[dict[str, np.ndarray]] = []
    labels: list[tuple[str, int, float, int]] = []
    total, target = 0, 0.0
    counters = {"iterate": 0, "mixture": 0, "candidate": 0}
    for group, share in shares:
        target += share * num_states
        limit = num_states if group == shares[-1][0] else int(round(target))
        while total < limit:
            if group == "random":
                policy, pid, eps = None, -1, 1.0
            elif group == "iterate":
                k = counters["iterate"] % K
                policy, pid, eps = GaitController(iterates[k], nj, dt), k, float(rng.uniform(0.0, 0.2))
            elif group == "mixture":
                k = counters["mixture"]
                policy, pid, eps = pi_best, K, float((k * _GOLDEN) % 1.0)
            elif group == "candidate":
                c = (counters["candidate"] * stride) % flat_cands.shape[0]
                policy, pid = GaitController(flat_cands[c], nj, dt), c // cands.shape[1]
                eps = float(rng.uniform(0.0, _REPLAY_NOISE))
            else:  # "best"
                policy, pid, eps = pi_best, K, float(rng.uniform(0.0, _REPLAY_NOISE))
            if group in counters:
                counters[group] += 1
            reset_seed = int(rng.integers(0, 2**31 - 1))
            _, ep = run_episode(env, policy, eps, reset_seed, rng, recipe.max_episode_steps, record=True)
            assert ep is not None
            n = int(ep["rew"].shape[0])
            if total + n > num_states:  # cut the last episode to hit num_states exactly
                n = num_states - total
                ep = {k2: v[:n] for k2, v in ep.items()}
                ep["trunc"] = ep["trunc"].copy()
                ep["trunc"][-1] = True
            chunks.append(ep)
            labels.append((group, pid, eps, n))
            total += n
    return chunks, labels


def _stack(chunks: list[dict[str, np.ndarray]], labels: list[tuple[str, int, float, int]]) -> dict[str, np.ndarray]:
    """The episodes' arrays concatenated under their D4RL names."""
    cat = {k: np.concatenate([c[k] for c in chunks], axis=0) for k in chunks[0]}
    return {
        "observations": cat["obs"], "actions": cat["act"], "rewards": cat["rew"], "terminals": cat["term"],
        "timeouts": cat["trunc"], "next_observations": cat["next"], "qpos": cat["qpos"], "qvel": cat["qvel"],
        "epsilon": np.concatenate([np.full(n, e, dtype=np.float32) for _, _, e, n in labels]),
        "policy": np.concatenate([np.full(n, p, dtype=np.int32) for _, p, _, n in labels]),
    }


def _metadata(name: str, seed: int, num_states: int, recipe: GenRecipe, arrays: dict[str, np.ndarray],
              labels: list[tuple[str, int, float, int]], search: tuple, t_search: float, t_total: float) -> dict[str, Any]:
    """The file's metadata: identity, the search's scores, composition and return statistics."""
    _, best, search_scores, mean_scores, _ = search
    shares = MIXES[recipe.mix]
    starts, lengths = split_episodes(arrays["terminals"] | arrays["timeouts"])
    csum = np.concatenate([[0.0], np.cumsum(arrays["rewards"], dtype=np.float64)])
    rets = csum[starts + lengths] - csum[starts]
    groups = np.array([g for g, *_ in labels])
    q = np.quantile(rets, [0.0, 0.1, 0.5, 0.9, 1.0])
    composition = {
        g: {"episodes": int(np.sum(groups == g)), "states": int(sum(n for gg, *_, n in labels if gg == g))}
        for g, _ in shares
    }
    random_rets = rets[groups == "random"] if len(rets) == len(groups) else np.array([])
    return {
        **recipe_identity(name, seed, num_states, recipe),
        "description": recipe.description,
        "recipe": ("cem-pd-sinusoid-gait + eps-mixture" if recipe.mix == "mixed" else
                   "cem-pd-sinusoid-gait + search-replay") + " (see prefekf.data.datasets.mujoco_recipe)",
        "search_best_scores": [round(s, 3) for s in search_scores],
        "search_mean_scores": [round(s, 3) for s in mean_scores],
        "best_params": [round(float(x), 6) for x in best],
        "composition": composition,
        "num_trajectories": int(len(rets)),
        "return_quantiles": {"min": float(q[0]), "p10": float(q[1]), "p50": float(q[2]), "p90": float(q[3]), "max": float(q[4])},
        "return_mean": float(rets.mean()),
        "random_return_mean": float(random_rets.mean()) if random_rets.size else None,
        "search_seconds": round(t_search, 3),
        "generation_seconds": round(t_total, 3),
    }
