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

The run is a program of one run (:func:`.multirun.train_runs`): IQL is compiled once
and trained in ``lax.scan`` chunks of ``eval_every`` steps; after each chunk the
deterministic policy is evaluated for ``eval_episodes`` episodes (reset seeds fixed per
evaluation index) and the IQL state is checkpointed in the run directory, so a killed run
resumes from its last evaluation (``resume=True``) to the same final result: chunk ``i``
uses the key ``fold_in(key(seed), i)`` (:func:`.multirun.run_schedule`). The run
directory (:mod:`prefekf.experiments.rundir`, kind ``offline-rl``) follows the rules of
``prefekf run``: ``--out`` on anything that is not a run directory is refused, a complete
run is replaced only with ``overwrite``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..learning.config import ConfigError
from ..experiments.rundir import OFFLINE_RL_KIND, RunDirError, RunWriter, is_run_dir, read_run, run_kind
from ..experiments.runner import environment
from . import iql
from .learned_reward import RewardSourceError, load_reward
from .multirun import CSV_COLUMNS, Checkpoint, RunSpec, run_schedule, train_runs
from .reference_scores import env_id_of, reference_scores
from .relabel import TRANSFORM_NAME, frame_rewards, git_commit, learned_rewards, resolve_dataset
from .reward_transform import transform_rewards
from .transitions import Transitions, load_transitions, read_file_attrs

__all__ = ["CSV_COLUMNS", "OfflineRLConfig", "OfflineRLResult", "RunDirCheckpoints", "finish_run_dir", "load_reward_source",
           "reward_label", "run_offline_rl", "run_offline_rl_together"]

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


def load_reward_source(reward: str, transitions: Transitions, *, dataset: str, path: str | os.PathLike[str]
                       ) -> tuple[np.ndarray, dict[str, Any]]:
    """The raw per-transition rewards ``[N]`` of a reward source (``gt``, ``zero``, a
    reward-learning run directory — its posterior-mean reward — or a D4RL-schema file with
    the same transitions) on ``transitions`` (those of ``dataset``, read from ``path``),
    and a record of where they came from (``summary.json``'s ``reward``).

    Raises:
        RewardSourceError: an unknown source, a missing file, other transitions or
            observation sizes (one line naming ``--reward`` / ``--dataset``).
    """
    tr, src = transitions, reward
    if src == "gt":
        return tr.rewards, {"source": "gt", "what": f"the rewards of {Path(path).name}"}
    if src == "zero":
        return np.zeros(tr.size, np.float32), {"source": "zero"}
    p = Path(src).expanduser()
    if reward_label(src) == "file":
        if not p.is_file():
            raise RewardSourceError(f"--reward {src}: no such file")
        other = load_transitions(p)
        if other.obs.shape != tr.obs.shape or not np.array_equal(other.obs, tr.obs):
            raise RewardSourceError(f"--reward {src}: its {other.size} transitions (observation size {other.obs_dim}) are not "
                                    f"those of --dataset {dataset} ({tr.size}, size {tr.obs_dim})")
        return other.rewards, {"source": "file", "path": str(p.resolve()), "attrs": read_file_attrs(p)}
    if not p.is_dir() or run_kind(p) is None:
        raise RewardSourceError(f"--reward {src}: unknown reward source (expected gt, zero, a run directory or a .hdf5 file)")
    learned = load_reward(p)
    if learned.takes_frames:  # a reward of frames on the state twin of a built-in pixel task (docs/pixels.md)
        r_obs = frame_rewards(learned, dataset, 0, tr.size, where=f"--dataset {dataset}")[0]
    else:
        r_obs = learned_rewards(learned, tr.obs, where=f"--dataset {dataset}")[1]
    return r_obs, {"source": "learned", "run_dir": str(p.resolve()), "method": learned.method,
                   "acquisition": learned.config.get("acquisition", {}).get("name"), "run_seed": learned.config.get("seed"),
                   "run_dataset": learned.config.get("task", {}).get("dataset"), "num_models": learned.num_models,
                   "reward_quality": (learned.summary or {}).get("reward_quality")}


def _prepare(config: OfflineRLConfig) -> dict[str, Any]:
    """Dataset, rewards, transform, IQL config, environment and references."""
    path = resolve_dataset(config.dataset, seed=config.dataset_seed)
    tr = load_transitions(path)
    raw, source = load_reward_source(config.reward, tr, dataset=config.dataset, path=path)
    r, t = transform_rewards(raw)
    env_id = env_id_of(path)
    if not env_id:
        raise RewardSourceError(f"--dataset {config.dataset}: names no gymnasium environment (attribute 'env_id'); "
                                "evaluation needs one")
    attrs = read_file_attrs(path)
    return {"path": path, "transitions": tr, "rewards": r, "transform": t, "source": source, "env_id": env_id,
            "refs": reference_scores(path), "max_episode_steps": int(attrs.get("max_episode_steps", 1000)),
            "cfg": config.iql_config(t.floor)}


class RunDirCheckpoints:
    """A one-run program's checkpoint in its run directory (:meth:`RunWriter.checkpoint`,
    meta ``{"step", "rows"}``), with ``metrics.json`` and ``metrics.csv`` rewritten before
    each commit (a :class:`.multirun.CheckpointStore`)."""

    def __init__(self, writer: RunWriter):
        self.writer, self.where = writer, str(writer.path)

    def load(self) -> Checkpoint | None:
        saved = self.writer.read_checkpoint()
        return None if saved is None else Checkpoint([list(saved[0]["rows"])], saved[1])

    def save(self, checkpoint: Checkpoint) -> None:
        rows = checkpoint.rows[0]
        self.writer.write_metrics(rows, CSV_COLUMNS)
        self.writer.write_csv(rows, CSV_COLUMNS)
        self.writer.checkpoint(checkpoint.leaves, {"step": rows[-1]["step"], "rows": rows})


def finish_run_dir(writer: RunWriter, config: dict[str, Any], rows: list[dict[str, Any]], summary: dict[str, Any],
                   policy: iql.Policy | None) -> None:
    """Complete an offline-RL run directory: config, metrics (``metrics.csv`` with
    :data:`CSV_COLUMNS`), summary and, given a policy, ``policy.npz``
    (:func:`.iql.policy_arrays`, readable with :func:`.iql.load_policy`)."""
    arrays = {"policy.npz": iql.policy_arrays(policy)} if policy is not None else None
    writer.complete(config=config, rows=rows, columns=CSV_COLUMNS, summary=summary, posterior=None, arrays=arrays,
                    csv_columns=CSV_COLUMNS)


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
    run = RunSpec("run", int(config.seed), prep["rewards"], prep["transform"].floor)
    res = train_runs(prep["transitions"], [run], prep["cfg"], eval_every=config.eval_every, eval_episodes=config.eval_episodes,
                     env_id=prep["env_id"], refs=prep["refs"], max_episode_steps=prep["max_episode_steps"],
                     checkpoints=RunDirCheckpoints(writer) if writer is not None else None,
                     on_eval=None if on_eval is None else lambda rows: on_eval(rows[0][-1]), on_phase=phase)
    rows, policy = res.runs[0].rows, res.runs[0].policy
    summary = _summary(config, prep, rows, time.perf_counter() - t0)
    result = OfflineRLResult(config, rows, summary, policy)
    if writer is not None:
        finish_run_dir(writer, config.to_dict(), rows, summary, policy)
        result.out_dir = writer.path
    return result


class _ProgramCheckpoints:
    """The checkpoint of runs trained together, in the program's own run directory (meta
    ``{"step", "rows"}`` with one list of rows per run; its ``metrics.json`` lists every
    run's rows so far, with a ``run`` column)."""

    def __init__(self, writer: RunWriter, names: list[str]):
        self.writer, self.names, self.where = writer, names, str(writer.path)

    def load(self) -> Checkpoint | None:
        saved = self.writer.read_checkpoint()
        return None if saved is None else Checkpoint([list(r) for r in saved[0]["rows"]], saved[1])

    def save(self, checkpoint: Checkpoint) -> None:
        flat = [{"run": n, **r} for n, rows in zip(self.names, checkpoint.rows) for r in rows]
        self.writer.write_metrics(flat, ("run", *CSV_COLUMNS))
        self.writer.checkpoint(checkpoint.leaves, {"step": checkpoint.rows[0][-1]["step"], "rows": checkpoint.rows})


def run_offline_rl_together(configs: list[OfflineRLConfig], out_dirs: list[str | os.PathLike[str]],
                            program_dir: str | os.PathLike[str]) -> list[OfflineRLResult]:
    """Several runs that differ only in ``reward`` and ``seed``, trained as one vmapped
    program (:func:`.multirun.train_runs`, each run on :func:`~.multirun.run_schedule` of
    its seed) into their own run directories, which end as :func:`run_offline_rl` leaves
    them (``summary.json`` adds ``trained_together``). The program's checkpoint is kept in
    ``program_dir``, a run directory of kind ``offline-rl`` whose ``config.json`` names the
    runs; a killed program resumes from it. A run directory resumed this way must have no
    progress of its own (the offline-rl sweep runs those alone).

    Raises:
        ConfigError: fewer than two runs, or runs that differ in more than reward and seed.
        RunDirError / RewardSourceError / …: as :func:`run_offline_rl`.
    """
    shared = [{k: v for k, v in c.to_dict().items() if k not in ("reward", "seed")} for c in configs]
    if len(configs) < 2 or len(out_dirs) != len(configs) or any(d != shared[0] for d in shared):
        raise ConfigError("runs trained together: need two or more configs (one output directory each) that differ "
                          "only in reward and seed")
    t0 = time.perf_counter()
    record = {"runs": [{"out": os.path.relpath(d, program_dir), "config": c.to_dict()} for c, d in zip(configs, out_dirs)]}
    with contextlib.ExitStack() as stack:
        program = RunWriter.open(program_dir, resume=is_run_dir(program_dir), budget=configs[0].steps, kind=OFFLINE_RL_KIND)
        stack.enter_context(RunWriter.guarding(program))
        if (program.path / "config.json").is_file() and read_run(program.path, require_complete=False).config != record:
            raise RunDirError(f"{program.path}: holds a program of other runs; remove it or choose another directory")
        program.write_config(record)
        writers = []
        for c, d in zip(configs, out_dirs):
            writers.append(RunWriter.open(d, resume=is_run_dir(d), budget=c.steps, kind=OFFLINE_RL_KIND))
            stack.enter_context(RunWriter.guarding(writers[-1]))
            if writers[-1].status == "complete":
                raise RunDirError(f"{writers[-1].path}: the run is already complete; leave it out")
            writers[-1].write_config(c.to_dict())
        preps = [_prepare(c) for c in configs]
        runs = [RunSpec(str(w.path), int(c.seed), p["rewards"], p["transform"].floor, run_schedule(c.seed))
                for c, w, p in zip(configs, writers, preps)]
        p0 = preps[0]
        res = train_runs(p0["transitions"], runs, p0["cfg"], eval_every=configs[0].eval_every,
                         eval_episodes=configs[0].eval_episodes, env_id=p0["env_id"], refs=p0["refs"],
                         max_episode_steps=p0["max_episode_steps"], checkpoints=_ProgramCheckpoints(program, [r.name for r in runs]))
        results = []
        for c, w, p, out in zip(configs, writers, preps, res.runs):
            summary = _summary(c, p, out.rows, time.perf_counter() - t0) | {"trained_together": {"runs": len(runs),
                                                                                             "program": str(program.path)}}
            finish_run_dir(w, c.to_dict(), out.rows, summary, out.policy)
            results.append(OfflineRLResult(c, out.rows, summary, out.policy, w.path))
        program.complete(config=record, rows=[], columns=["run", *CSV_COLUMNS], summary={"runs": [str(w.path) for w in writers]},
                         posterior=None)
        return results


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
