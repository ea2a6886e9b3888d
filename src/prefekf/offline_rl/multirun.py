"""Many IQL runs in one program: reward sources × seeds on one dataset, trained together.

A *program* is ``R`` runs (:class:`RunSpec`) that share a dataset (observations, actions,
successors, terminals), the IQL hyper-parameters and the step schedule, and differ in
their reward array, their seed and their key schedule. :func:`train_runs` trains them
with one compiled ``jax.vmap`` of :func:`.iql.train` over their states, keys and reward
arrays, in ``lax.scan`` chunks of ``eval_every`` steps (the last chunk takes the
remainder of ``config.num_steps``). After every chunk all ``R`` deterministic policies are
evaluated in lockstep (:func:`.evaluate_policy` with ``R·E`` environments, one batched
policy call per environment step) and the program's state is checkpointed
(:class:`CheckpointStore`), so a killed program resumes from its last evaluation to the
same result.

**Terminals.** IQL's absorbing-state reward (:attr:`.IQLConfig.terminal_reward`) is a
static setting, one value per compiled program, while every reward source has its own
floor (:mod:`.reward_transform`). A program of several runs therefore folds each run's
terminal value into its rewards (:func:`.absorbing_rewards`) and trains with
``terminal_reward = 0``: the same targets. A program of one run trains :func:`.iql.train`
itself, not batched, with the run's floor as ``terminal_reward`` — that is one
``prefekf offline-rl`` run (:func:`prefekf.offline_rl.runner.run_offline_rl`).

**Keys** (:class:`KeySchedule`): run ``r`` starts from ``iql.init(key(seed_r))``; chunk
``i`` trains with ``fold_in(key(train_seed), i)`` (then ``fold_in(·, salt)`` where a salt
is set) and its evaluation resets the ``E`` episodes with ``episode_seeds(eval_seed + i,
E)``. :func:`run_schedule` is ``prefekf offline-rl``'s; :func:`paired_schedule` resets
every run of an evaluation with the same seeds, so reward sources are compared on the
same start states (``benchmarks/bench_offline_rl.py``, the runs of
docs/results/offline-rl).

Typical use::

    tr = load_transitions(path)
    runs = []
    for seed in (0, 1, 2):
        for name, raw in (("gt", tr.rewards), ("zero", np.zeros(tr.size))):
            r, t = transform_rewards(raw)
            runs.append(RunSpec(f"{name}/{seed}", seed, r, t.floor, paired_schedule(seed)))
    res = train_runs(tr, runs, IQLConfig(num_steps=30_000), eval_every=5_000, eval_episodes=5,
                     env_id=env_id_of(path), refs=reference_scores(path),
                     checkpoints=FolderCheckpoints(out / "checkpoint"))
    res.runs[0].rows[-1]["normalized_score"]
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..learning.config import ConfigError
from ..experiments.rundir import Checkpoints, RunDirError, json_safe
from . import iql
from .reward_transform import absorbing_rewards
from .rollouts import episode_seeds, evaluate_policy, normalized_score
from .transitions import Transitions

__all__ = [
    "CSV_COLUMNS",
    "Checkpoint",
    "CheckpointStore",
    "FolderCheckpoints",
    "KeySchedule",
    "MultiRunResult",
    "RunOutcome",
    "RunSpec",
    "chunk_sizes",
    "evaluation_row",
    "paired_schedule",
    "run_schedule",
    "train_runs",
]

#: Columns of an offline-RL run's ``metrics.csv``; ``metrics.json`` rows add diagnostics.
CSV_COLUMNS = ("step", "return_mean", "return_std", "normalized_score")


class KeySchedule(NamedTuple):
    """Where a run's randomness comes from after its initialisation (module docstring).

    Attributes:
        train_seed: chunk ``i`` trains with ``fold_in(key(train_seed), i)``.
        eval_seed: evaluation ``i`` resets its episodes with ``episode_seeds(eval_seed + i, E)``.
        salt: if set, the chunk key is folded once more with it.
    """

    train_seed: int
    eval_seed: int
    salt: int | None = None

    def train_key(self, i: int) -> jax.Array:
        """The key of chunk ``i`` (minibatch draws of its ``lax.scan``)."""
        key = jax.random.fold_in(jax.random.key(self.train_seed), i)
        return key if self.salt is None else jax.random.fold_in(key, self.salt)

    def reset_seeds(self, i: int, num_episodes: int) -> np.ndarray:
        """Reset seeds ``[E]`` of evaluation ``i``."""
        return episode_seeds(self.eval_seed + i, num_episodes)


def run_schedule(seed: int) -> KeySchedule:
    """``prefekf offline-rl``'s schedule: chunk keys from ``key(seed)``, resets from ``seed · 100003``."""
    return KeySchedule(train_seed=int(seed), eval_seed=int(seed) * 100_003)


def paired_schedule(seed: int) -> KeySchedule:
    """Chunk keys from ``key(1000 + seed)`` folded with 7; every run of an evaluation
    reset with ``episode_seeds(10000 + i, E)`` (the same start states for every reward
    source and seed)."""
    return KeySchedule(train_seed=1000 + int(seed), eval_seed=10_000, salt=7)


@dataclass(frozen=True, eq=False)
class RunSpec:
    """One run of a program.

    Attributes:
        name: unique within the program (e.g. ``"gt/0"``).
        seed: ``iql.init`` key ``key(seed)``.
        rewards: float ``[N]``, one per transition, already transformed
            (:func:`.transform_rewards`).
        floor: per-step reward of the absorbing state after a terminal (the transform's
            ``floor``).
        schedule: chunk keys and evaluation resets (default :func:`run_schedule` of ``seed``).
    """

    name: str
    seed: int
    rewards: np.ndarray
    floor: float = 0.0
    schedule: KeySchedule | None = None

    @property
    def keys(self) -> KeySchedule:
        return self.schedule if self.schedule is not None else run_schedule(self.seed)


class Checkpoint(NamedTuple):
    """A program after an evaluation: every run's rows so far, and the state's leaves
    (``jax.tree.leaves`` of the :class:`.IQLState`, stacked over runs when ``R > 1``)."""

    rows: list[list[dict[str, Any]]]
    leaves: list[Any]


class CheckpointStore(Protocol):
    """Where a program's checkpoint lives: ``load()`` (None: start afresh) and ``save()``,
    called after every evaluation. ``where`` names it in error messages."""

    where: str

    def load(self) -> Checkpoint | None: ...

    def save(self, checkpoint: Checkpoint) -> None: ...


class FolderCheckpoints:
    """A program's checkpoint in ``folder`` (:class:`prefekf.experiments.rundir.Checkpoints`:
    one ``.npy`` per leaf, ``meta.json`` the commit point). The meta keeps ``program``, the
    caller's description of the program (its runs and settings); :meth:`load` refuses a
    checkpoint whose description differs (RunDirError, one line)."""

    def __init__(self, folder: str | Path, program: dict[str, Any] | None = None):
        self.folder = Path(folder)
        self.where = str(self.folder)
        self.program = json_safe(program or {})
        self._store = Checkpoints(self.folder)

    def load(self) -> Checkpoint | None:
        saved = self._store.read()
        if saved is None:
            return None
        meta, leaves = saved
        if meta.get("program") != self.program:
            raise RunDirError(f"{self.folder}: checkpoint of another program (other runs or settings); "
                              "remove it or write elsewhere")
        return Checkpoint([list(r) for r in meta["rows"]], leaves)

    def save(self, checkpoint: Checkpoint) -> None:
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        self._store.write(checkpoint.leaves, {"step": int(checkpoint.rows[0][-1]["step"]), "program": self.program,
                                              "rows": checkpoint.rows})


@dataclass
class RunOutcome:
    """One run's evaluations (rows with :data:`CSV_COLUMNS` and diagnostics) and final policy."""

    name: str
    rows: list[dict[str, Any]]
    policy: iql.Policy


@dataclass
class MultiRunResult:
    """What :func:`train_runs` returns: one :class:`RunOutcome` per run (in order), the
    final state (stacked over runs when ``R > 1``) and the evaluation it resumed after."""

    runs: list[RunOutcome]
    state: iql.IQLState
    resumed_at: int = 0

    @property
    def train_s(self) -> float:
        """Seconds spent training the program (its chunks, summed; evaluation excluded)."""
        return float(sum(r["train_s"] for r in self.runs[0].rows))


def chunk_sizes(steps: int, eval_every: int) -> list[int]:
    """Steps of each ``lax.scan`` chunk: ``eval_every`` each, the last one the remainder."""
    chunks = [eval_every] * (steps // eval_every)
    if steps % eval_every:
        chunks.append(steps % eval_every)
    return chunks


def evaluation_row(step: int, returns: np.ndarray, lengths: np.ndarray, refs: Any, info: iql.IQLInfo, train_s: float,
                   steps_per_s: float) -> dict[str, Any]:
    """One metrics row of a run after an evaluation: returns, normalised scores (D4RL
    convention, None without references), episode length, and the last chunk's IQL
    diagnostics (``info`` of that run, ``[chunk]`` per field)."""
    score = normalized_score(returns, refs.r_random, refs.r_best) if refs is not None else None
    return {"step": step, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "normalized_score": None if score is None else float(np.mean(score)),
            "normalized_score_std": None if score is None else float(np.std(score)),
            "episode_length_mean": float(np.mean(lengths)), "q_mean": float(info.q_mean[-1]), "v_mean": float(info.v_mean[-1]),
            "adv_mean": float(np.mean(info.adv_mean)), "critic_loss": float(np.mean(info.critic_loss)),
            "train_s": train_s, "steps_per_s": steps_per_s}


class _Program(NamedTuple):
    """The compiled pieces of a program (:func:`_compile`)."""

    state: iql.IQLState
    data: iql.IQLData
    train: dict[int, Callable[..., Any]]
    act: Callable[[iql.Policy, np.ndarray], np.ndarray]
    batched: bool


def _check(transitions: Transitions, runs: Sequence[RunSpec], config: iql.IQLConfig, eval_every: int,
           eval_episodes: int) -> None:
    if not runs:
        raise ConfigError("runs: empty; a program needs at least one run")
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ConfigError(f"runs: names must be unique, got {sorted({n for n in names if names.count(n) > 1})} twice")
    if int(eval_every) < 1 or int(eval_episodes) < 1:
        raise ConfigError(f"eval_every={eval_every}, eval_episodes={eval_episodes}: must be >= 1")
    if eval_every > config.num_steps:
        raise ConfigError(f"eval_every={eval_every} exceeds the steps trained (IQLConfig.num_steps={config.num_steps})")
    for r in runs:
        rew = np.asarray(r.rewards)
        if rew.shape != (transitions.size,):
            raise ConfigError(f"runs[{r.name!r}].rewards: shape {rew.shape}, expected ({transitions.size},) (one per transition)")
        if not np.all(np.isfinite(rew)) or not np.isfinite(r.floor):
            raise ConfigError(f"runs[{r.name!r}]: non-finite rewards or floor")


_RUN_AXES = iql.IQLData(obs=None, actions=None, rewards=0, next_obs=None, dones=None)  # vmapped: only the rewards per run
_act = jax.jit(iql.act)
_act_batched = jax.jit(jax.vmap(iql.act))


@functools.lru_cache(maxsize=32)
def _train_fn(config: iql.IQLConfig, num_steps: int, batched: bool) -> Callable[..., Any]:
    """``iql.train`` of ``num_steps`` jitted (vmapped over runs when ``batched``), kept so
    that programs with the same settings compile once per process."""
    if batched:
        return jax.jit(jax.vmap(lambda k, s, d: iql.train(k, s, d, num_steps, config), in_axes=(0, 0, _RUN_AXES)))
    return jax.jit(lambda k, s, d: iql.train(k, s, d, num_steps, config))


@functools.lru_cache(maxsize=32)
def _init_batched(obs_dim: int, act_dim: int, config: iql.IQLConfig) -> Callable[..., Any]:
    return jax.jit(jax.vmap(lambda k, mu, sd: iql.init(k, obs_dim, act_dim, config, obs_mean=mu, obs_std=sd),
                            in_axes=(0, None, None)))


def _compile(transitions: Transitions, runs: Sequence[RunSpec], config: iql.IQLConfig, chunks: list[int]) -> _Program:
    """Initial state, data and jitted ``train`` / ``act``: vmapped over runs when ``R > 1``
    (terminal values folded into the rewards), plain :func:`.iql.train` when ``R = 1``."""
    D, A = transitions.obs_dim, transitions.act_dim
    if len(runs) == 1:
        run = runs[0]
        cfg = dataclasses.replace(config, terminal_reward=float(run.floor))
        data, mu, sd = iql.data_from_transitions(transitions, run.rewards)
        state = jax.jit(iql.init, static_argnums=(1, 2, 3))(jax.random.key(run.seed), D, A, cfg, obs_mean=mu, obs_std=sd)
        return _Program(state, data, {n: _train_fn(cfg, n, False) for n in set(chunks)}, _act, batched=False)
    cfg = dataclasses.replace(config, terminal_reward=0.0)
    data, mu, sd = iql.data_from_transitions(transitions, np.zeros(transitions.size, np.float32))
    folded = [absorbing_rewards(r.rewards, transitions.dones, r.floor, cfg.discount) for r in runs]
    data = data._replace(rewards=jnp.asarray(np.stack(folded)))
    keys = jax.vmap(jax.random.key)(jnp.asarray([r.seed for r in runs]))
    state = _init_batched(D, A, cfg)(keys, jnp.asarray(mu), jnp.asarray(sd))
    return _Program(state, data, {n: _train_fn(cfg, n, True) for n in set(chunks)}, _act_batched, batched=True)


def _restore(like: iql.IQLState, saved: Checkpoint, runs: Sequence[RunSpec], where: str) -> iql.IQLState:
    treedef = jax.tree.structure(like)
    if len(saved.leaves) != treedef.num_leaves:
        raise RunDirError(f"{where}: checkpoint holds {len(saved.leaves)} arrays, IQL needs {treedef.num_leaves}; "
                          "rerun with --overwrite")
    if [np.shape(x) for x in saved.leaves] != [np.shape(x) for x in jax.tree.leaves(like)]:
        raise RunDirError(f"{where}: checkpoint arrays have other shapes than this program's IQL state; rerun with --overwrite")
    if len(saved.rows) != len(runs) or len({len(r) for r in saved.rows}) != 1:
        raise RunDirError(f"{where}: checkpoint rows are not those of this program's {len(runs)} runs; rerun with --overwrite")
    return jax.tree.unflatten(treedef, [jnp.asarray(x) for x in saved.leaves])


def _evaluate(prog: _Program, state: iql.IQLState, runs: Sequence[RunSpec], i: int, env_id: str, episodes: int,
              max_episode_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths ``[R, E]`` of every run's deterministic policy, all in lockstep."""
    R, E = len(runs), episodes
    pol = iql.policy_of(state)
    if prog.batched:
        policy_fn = lambda o: np.asarray(prog.act(pol, o.reshape(R, E, -1))).reshape(R * E, -1)  # noqa: E731
    else:
        policy_fn = lambda o: np.asarray(prog.act(pol, o))  # noqa: E731
    seeds = np.concatenate([r.keys.reset_seeds(i, E) for r in runs])
    res = evaluate_policy(env_id, policy_fn, R * E, reset_seeds=seeds, max_episode_steps=max_episode_steps)
    return res.returns.reshape(R, E), res.lengths.reshape(R, E)


def _chunk_keys(runs: Sequence[RunSpec], i: int, batched: bool) -> jax.Array:
    keys = [r.keys.train_key(i) for r in runs]
    return jax.random.wrap_key_data(jnp.stack([jax.random.key_data(k) for k in keys])) if batched else keys[0]


def train_runs(
    transitions: Transitions,
    runs: Sequence[RunSpec],
    config: iql.IQLConfig,
    *,
    eval_every: int,
    eval_episodes: int,
    env_id: str,
    refs: Any = None,
    max_episode_steps: int = 1000,
    checkpoints: CheckpointStore | None = None,
    on_eval: Callable[[list[list[dict[str, Any]]]], None] | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> MultiRunResult:
    """Train and evaluate every run of the program (module docstring).

    Args:
        transitions: the shared dataset; each run brings its own rewards.
        runs: the runs, in the order of the result (``R = len(runs)``).
        config: IQL hyper-parameters of every run; ``num_steps`` is the steps trained
            (and the cosine schedule's horizon); ``terminal_reward`` is replaced by the
            runs' floors.
        eval_every, eval_episodes: steps per chunk; episodes per run and evaluation.
        env_id: gymnasium environment of the evaluations.
        refs: :class:`.ReferenceScores` for normalised scores (None: no scores).
        max_episode_steps: time limit of an evaluation episode.
        checkpoints: where the program is checkpointed after every evaluation and
            resumed from (None: not checkpointed).
        on_eval: called after every evaluation (and its checkpoint) with every run's
            rows so far (the new evaluation last).
        on_phase: called with ``"compiling"``, then ``"training"``.

    Raises:
        ConfigError: no runs, duplicate names, rewards of the wrong shape or not finite,
            ``eval_every`` outside ``[1, num_steps]``.
        RunDirError: a checkpoint that does not fit the program.
    """
    _check(transitions, runs, config, eval_every, eval_episodes)
    phase = on_phase or (lambda _: None)
    chunks = chunk_sizes(config.num_steps, int(eval_every))
    phase("compiling")
    prog = _compile(transitions, runs, config, chunks)
    state, rows = prog.state, [[] for _ in runs]
    if checkpoints is not None and (saved := checkpoints.load()) is not None:
        state, rows = _restore(prog.state, saved, runs, checkpoints.where), saved.rows
    resumed_at = len(rows[0])
    R = len(runs)
    phase("training")
    for i in range(resumed_at, len(chunks)):
        t1 = time.perf_counter()
        state, info = prog.train[chunks[i]](_chunk_keys(runs, i, prog.batched), state, prog.data)
        jax.block_until_ready(state)
        train_s = time.perf_counter() - t1
        returns, lengths = _evaluate(prog, state, runs, i, env_id, int(eval_episodes), int(max_episode_steps))
        step, speed = sum(chunks[: i + 1]), R * chunks[i] / max(train_s, 1e-9)
        # per-run slices of the device arrays: the rows' means are JAX reductions (np.mean defers to them)
        infos = [jax.tree.map(lambda x, j=j: x[j], info) for j in range(R)] if prog.batched else [info]
        for j in range(R):
            rows[j].append(evaluation_row(step, returns[j], lengths[j], refs, infos[j], train_s, speed))
        if checkpoints is not None:
            checkpoints.save(Checkpoint(rows, jax.tree.leaves(state)))
        if on_eval is not None:
            on_eval(rows)
    policy = iql.policy_of(state)
    policies = [jax.tree.map(lambda x, j=j: x[j], policy) for j in range(R)] if prog.batched else [policy]
    return MultiRunResult([RunOutcome(r.name, rows[j], policies[j]) for j, r in enumerate(runs)], state, resumed_at)
