"""One offline-RL run (``prefekf offline-rl``): IQL on a dataset with a chosen reward,
evaluated in the dataset's environment, into a run directory.

Reward sources (``--reward``): ``gt`` (the dataset's own rewards), ``zero``, a
reward-learning run directory (its posterior-mean reward, :func:`.load_reward`), or a
D4RL-schema file with the same transitions (e.g. written by ``prefekf label``). Every
source goes through the one transform of :mod:`.reward_transform` (z-score, clip ±10),
and IQL bootstraps terminals from an absorbing state whose reward is the transformed
rewards' floor (``IQLConfig.terminal_reward``), so GT and learned rewards are treated
alike (a relabelled file's rewards are already transformed; transforming them again is
the identity unless values were clipped).

IQL is compiled once and trained in ``lax.scan`` chunks of ``eval_every`` steps; after
each chunk the deterministic policy is evaluated for ``eval_episodes`` episodes
(:func:`.evaluate_policy`, reset seeds fixed per evaluation index) and the IQL state is
checkpointed, so a killed run resumes from its last evaluation (``resume=True``) to the
same final result: chunk ``i`` uses the key ``fold_in(key(seed), i)``. The run
directory (:mod:`prefekf.experiments.rundir`, kind ``offline-rl``) follows the rules of
``prefekf run``: ``--out`` on anything that is not a run directory is refused, a complete
run is replaced only with ``overwrite``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from ..experiments.rundir import OFFLINE_RL_KIND, RunDirError, RunWriter, read_run, run_kind
from ..experiments.runner import environment
from . import iql
from .learned_reward import RewardSourceError, load_reward
from .reference_scores import env_id_of, reference_scores
from .relabel import TRANSFORM_NAME, git_commit, learned_rewards, resolve_dataset
from .reward_transform import transform_rewards
from .rollouts import evaluate_policy, normalized_score
from .transitions import Transitions, load_transitions, read_file_attrs

__all__ = ["CSV_COLUMNS", "OfflineRLConfig", "OfflineRLResult", "reward_label", "run_offline_rl"]

#: Columns of ``metrics.csv``; ``metrics.json`` rows add diagnostics.
CSV_COLUMNS = ("step", "return_mean", "return_std", "normalized_score")
_IQL_OPTIONS = {f.name for f in dataclasses.fields(iql.IQLConfig)} - {"num_steps", "terminal_reward"}


@dataclass(frozen=True)
class OfflineRLConfig:
    """One offline-RL run.

    Attributes:
        dataset: built-in task name or D4RL-schema file.
        reward: ``"gt"``, ``"zero"``, a run directory or a ``.hdf5`` rewards file.
        steps, eval_every, eval_episodes: IQL steps, steps between evaluations, episodes
            per evaluation.
        seed: IQL initialisation, minibatches and evaluation seeds.
        dataset_seed: seed of a built-in dataset.
        iql: IQL hyper-parameters other than the schedule length and terminal reward
            (keys of :class:`prefekf.offline_rl.IQLConfig`, e.g. ``{"lr_decay": "actor"}``).
    """

    dataset: str
    reward: str
    steps: int = 1_000_000
    eval_every: int = 50_000
    eval_episodes: int = 5
    seed: int = 0
    dataset_seed: int = 0
    iql: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..config import ConfigError

        for name in ("steps", "eval_every", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"--{name.replace('_', '-')}={getattr(self, name)}: must be >= 1")
        if self.eval_every > self.steps:
            raise ConfigError(f"--eval-every={self.eval_every} exceeds --steps={self.steps}")
        unknown = sorted(set(self.iql) - _IQL_OPTIONS)
        if unknown:
            raise ConfigError(f"iql options {unknown}: unknown; known: {', '.join(sorted(_IQL_OPTIONS))}")

    def iql_config(self, terminal_reward: float) -> iql.IQLConfig:
        opts = dict(self.iql)
        if "hidden" in opts:
            opts["hidden"] = tuple(opts["hidden"])
        return iql.IQLConfig(num_steps=int(self.steps), terminal_reward=float(terminal_reward), **opts)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OfflineRLConfig":
        return cls(**{k: d[k] for k in (f.name for f in dataclasses.fields(cls)) if k in d})


@dataclass
class OfflineRLResult:
    """What :func:`run_offline_rl` returns."""

    config: OfflineRLConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    policy: iql.Policy
    out_dir: Path | None = None

    @property
    def final(self) -> dict[str, Any]:
        return self.rows[-1]


def reward_label(reward: str) -> str:
    """``gt`` / ``zero``, or ``learned`` (a run directory) / ``file`` (an .hdf5)."""
    if reward in ("gt", "zero"):
        return reward
    return "file" if Path(reward).suffix.lower() in (".hdf5", ".h5") else "learned"


def _rewards(config: OfflineRLConfig, tr: Transitions, path: Path, raw_obs: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The raw per-transition rewards of the source and a record of where they came from."""
    src = config.reward
    if src == "gt":
        return tr.rewards, {"source": "gt", "what": f"the rewards of {path.name}"}
    if src == "zero":
        return np.zeros(tr.size, np.float32), {"source": "zero"}
    p = Path(src).expanduser()
    if reward_label(src) == "file":
        if not p.is_file():
            raise RewardSourceError(f"--reward {src}: no such file")
        other = load_transitions(p)
        if other.obs.shape != tr.obs.shape or not np.array_equal(other.obs, tr.obs):
            raise RewardSourceError(f"--reward {src}: its {other.size} transitions (observation size {other.obs_dim}) are not "
                                    f"those of --dataset {config.dataset} ({tr.size}, size {tr.obs_dim})")
        return other.rewards, {"source": "file", "path": str(p.resolve()), "attrs": read_file_attrs(p)}
    if not p.is_dir() or run_kind(p) is None:
        raise RewardSourceError(f"--reward {src}: unknown reward source (expected gt, zero, a run directory or a .hdf5 file)")
    reward = load_reward(p)
    r_obs = learned_rewards(reward, tr.obs, where=f"--dataset {config.dataset}")[1]
    return r_obs, {"source": "learned", "run_dir": str(p.resolve()), "method": reward.method,
                   "acquisition": reward.config.get("acquisition", {}).get("name"), "run_seed": reward.config.get("seed"),
                   "run_dataset": reward.config.get("task", {}).get("dataset"), "num_models": reward.num_models,
                   "reward_quality": (reward.summary or {}).get("reward_quality")}


def _prepare(config: OfflineRLConfig) -> dict[str, Any]:
    """Dataset, rewards, transform, IQL config, environment and references."""
    path = resolve_dataset(config.dataset, seed=config.dataset_seed)
    tr = load_transitions(path)
    raw, source = _rewards(config, tr, path, tr.obs)
    r, t = transform_rewards(raw)
    env_id = env_id_of(path)
    if not env_id:
        raise RewardSourceError(f"--dataset {config.dataset}: names no gymnasium environment (attribute 'env_id'); "
                                "evaluation needs one")
    attrs = read_file_attrs(path)
    return {"path": path, "transitions": tr, "rewards": r, "transform": t, "source": source, "env_id": env_id,
            "refs": reference_scores(path), "max_episode_steps": int(attrs.get("max_episode_steps", 1000)),
            "cfg": config.iql_config(t.floor)}


def _row(step: int, returns: np.ndarray, lengths: np.ndarray, refs: Any, info: iql.IQLInfo, train_s: float,
         chunk: int) -> dict[str, Any]:
    score = normalized_score(returns, refs.r_random, refs.r_best) if refs is not None else None
    return {"step": step, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "normalized_score": None if score is None else float(np.mean(score)),
            "normalized_score_std": None if score is None else float(np.std(score)),
            "episode_length_mean": float(np.mean(lengths)), "q_mean": float(info.q_mean[-1]), "v_mean": float(info.v_mean[-1]),
            "adv_mean": float(np.mean(info.adv_mean)), "critic_loss": float(np.mean(info.critic_loss)),
            "train_s": train_s, "steps_per_s": chunk / max(train_s, 1e-9)}


def run_offline_rl(
    config: OfflineRLConfig,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    overwrite: bool = False,
    resume: bool = False,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> OfflineRLResult:
    """Train and evaluate IQL as ``config`` says (module docstring); write ``out_dir``.

    Raises:
        RunDirError: ``out_dir`` refused (not a run directory, complete without
            ``overwrite``, another writer, another kind).
        RewardSourceError / TransitionsError / DatasetError / ConfigError: bad input,
            one line naming the flag, file or field.
    """
    phase = on_phase or (lambda _: None)
    writer = RunWriter.open(out_dir, overwrite=overwrite, resume=resume, budget=config.steps, kind=OFFLINE_RL_KIND) \
        if out_dir is not None else None
    with RunWriter.guarding(writer):
        if writer is not None and writer.status == "complete":
            raise RunDirError(f"{writer.path}: the run is already complete; nothing to do")
        if writer is not None and resume and (writer.path / "config.json").is_file():
            recorded = OfflineRLConfig.from_dict(read_run(writer.path, require_complete=False).config)
            if recorded != config:
                raise RunDirError(f"{writer.path}: the run was started with another config; resume it with its own")
        if writer is not None:
            writer.write_config(config.to_dict())
        return _run(config, writer, phase, on_eval)


def _run(config: OfflineRLConfig, writer: RunWriter | None, phase: Callable[[str], None],
         on_eval: Callable[[dict[str, Any]], None] | None) -> OfflineRLResult:
    t0 = time.perf_counter()
    phase("loading dataset and rewards")
    prep = _prepare(config)
    tr, cfg = prep["transitions"], prep["cfg"]
    data, mu, sd = iql.data_from_transitions(tr, prep["rewards"])
    phase("compiling")
    state = jax.jit(iql.init, static_argnums=(1, 2, 3))(jax.random.key(config.seed), tr.obs_dim, tr.act_dim, cfg,
                                                         obs_mean=mu, obs_std=sd)
    chunks = [config.eval_every] * (config.steps // config.eval_every)
    if config.steps % config.eval_every:
        chunks.append(config.steps % config.eval_every)
    rows: list[dict[str, Any]] = []
    if writer is not None and (saved := writer.read_checkpoint()) is not None:
        meta, leaves = saved
        treedef = jax.tree.structure(state)
        if treedef.num_leaves != len(leaves):
            raise RunDirError(f"{writer.path}: checkpoint holds {len(leaves)} arrays, IQL needs {treedef.num_leaves}; "
                              "rerun with --overwrite")
        state = jax.tree.unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])
        rows = list(meta["rows"])
    train = {n: jax.jit(lambda k, s, d, n=n: iql.train(k, s, d, n, cfg)) for n in set(chunks)}
    act = jax.jit(iql.act)
    base = jax.random.key(config.seed)
    phase("training")
    for i in range(len(rows), len(chunks)):
        t1 = time.perf_counter()
        state, info = train[chunks[i]](jax.random.fold_in(base, i), state, data)
        jax.block_until_ready(state)
        train_s = time.perf_counter() - t1
        pol = iql.policy_of(state)
        res = evaluate_policy(prep["env_id"], lambda o: np.asarray(act(pol, o)), config.eval_episodes,
                              seed=config.seed * 100_003 + i, max_episode_steps=prep["max_episode_steps"])
        rows.append(_row(sum(chunks[: i + 1]), res.returns, res.lengths, prep["refs"], info, train_s, chunks[i]))
        if writer is not None:
            writer.write_metrics(rows, CSV_COLUMNS)
            writer.write_csv(rows, CSV_COLUMNS)
            writer.checkpoint(jax.tree.leaves(state), {"step": rows[-1]["step"], "rows": rows})
        if on_eval is not None:
            on_eval(rows[-1])
    policy = iql.policy_of(state)
    summary = _summary(config, prep, rows, time.perf_counter() - t0)
    result = OfflineRLResult(config, rows, summary, policy)
    if writer is not None:
        arrays = {f"W{i}": np.asarray(w) for i, (w, _) in enumerate(policy.mlp)}
        arrays |= {f"b{i}": np.asarray(b) for i, (_, b) in enumerate(policy.mlp)}
        arrays |= {"obs_mean": np.asarray(policy.obs_mean), "obs_std": np.asarray(policy.obs_std)}
        writer.complete(config=config.to_dict(), rows=rows, columns=CSV_COLUMNS, summary=summary, posterior=None,
                        arrays={"policy.npz": arrays}, csv_columns=CSV_COLUMNS)
        result.out_dir = writer.path
    return result


def _summary(config: OfflineRLConfig, prep: dict[str, Any], rows: list[dict[str, Any]], total_s: float) -> dict[str, Any]:
    t, refs, tr = prep["transform"], prep["refs"], prep["transitions"]
    last = rows[-5:]
    scores = [r["normalized_score"] for r in last if r["normalized_score"] is not None]
    train_s = sum(r["train_s"] for r in rows)
    return {
        "final": {k: rows[-1][k] for k in CSV_COLUMNS},
        "final_moving_average": {"normalized_score": float(np.mean(scores)) if scores else None,
                                 "return_mean": float(np.mean([r["return_mean"] for r in last])), "evaluations": len(last)},
        "reward": {**prep["source"], "label": reward_label(config.reward)},
        "reward_transform": {"name": TRANSFORM_NAME, "mean": t.mean, "std": t.std, "clip": t.clip, "floor": t.floor,
                             "terminal_reward": prep["cfg"].terminal_reward},
        "iql": dataclasses.asdict(prep["cfg"]),
        "dataset": {"name": config.dataset, "path": str(prep["path"]), "env_id": prep["env_id"], "transitions": tr.size,
                    "obs_dim": tr.obs_dim, "act_dim": tr.act_dim, "terminals": int(tr.dones.sum()),
                    "max_episode_steps": prep["max_episode_steps"]},
        "reference_scores": None if refs is None else {"r_random": refs.r_random, "r_best": refs.r_best, "source": refs.source},
        "timing": {"total_s": total_s, "train_s": train_s, "steps_per_s": config.steps / max(train_s, 1e-9) if rows else None},
        "git_commit": git_commit(),
        "environment": environment(),
    }
