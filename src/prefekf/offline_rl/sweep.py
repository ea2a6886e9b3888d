"""The ``offline-rl`` sweep: IQL on every reward of a reward-learning sweep, plus the
ground-truth and zero-reward references, on Ray like every sweep.

Given a reward sweep's RESULTS_DIR (``--reward-sweep``), :func:`plan_offline_rl` finds
its complete reward-learning runs (every method × acquisition present, e.g. the ``main``
preset's methods × {InfoGain, random}) and plans one offline-RL run per reward run — on
the run's own dataset, with the run's seed as IQL seed — plus one ``gt`` and one
``zero`` run per (task, dataset seed, seed). Run directories::

    RESULTS_DIR/runs/<task>/<reward>_seed<seed>_<hash8>

with ``<reward>`` = ``gt``, ``zero`` or the reward run's directory name, and ``hash8``
of the offline-RL config (so another step count gives new directories and a re-run
finds the same ones). :func:`run_offline_rl_sweep` runs them with
:func:`prefekf.experiments.sweeps.run_jobs` (skips complete runs, resumes incomplete ones
from their last evaluation, records failures). Datasets that offline RL cannot use
(SOAR, Minari folders) are left out of the plan.

Each run is one program of :mod:`.multirun` (:func:`.run_offline_rl`). With
``together=True`` the runs that share a dataset and the IQL settings — every reward and
seed of a task — are trained as one vmapped program instead
(:func:`.run_offline_rl_together`, one sweep job per program; numbers then differ from
separate runs by float rounding): the same run directories, plus the program's own
``RESULTS_DIR/runs/<task>/.together-<hash8>`` (hidden from the report) holding its
checkpoint. Runs that are complete, or have progress of their own, are not grouped.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ..learning.config import ConfigError
from ..experiments.rundir import REWARD_KIND, has_progress, is_complete, is_run_dir, iter_run_dirs, json_safe, read_run
from ..experiments.sweeps import RESULTS_SUBDIR, run_jobs
from ..experiments.sweeps.execute import worker_outcome
from ..experiments.sweeps.presets import OFFLINE_RL_PRESET, offline_rl_preset, task_label
from .runner import OfflineRLConfig, run_offline_rl, run_offline_rl_together

__all__ = ["PlannedOfflineRun", "PlannedProgram", "ProgramConfig", "execute_offline_rl", "group_offline_rl", "plan_offline_rl",
           "run_offline_rl_sweep"]


@dataclass(frozen=True)
class PlannedOfflineRun:
    """One offline-RL run of the sweep: directory (relative to RESULTS_DIR/runs), config,
    and the settings the report groups by (task, seed, reward, method, acquisition)."""

    run_id: str
    config: OfflineRLConfig
    settings: dict[str, Any]


def _usable(dataset: str) -> bool:
    from ..data.datasets import detect_kind

    try:
        kind = detect_kind(dataset)
    except ValueError:
        return False
    return (kind == "builtin" and dataset.strip().lower() != "synthetic") or kind == "d4rl"


def _planned(config: OfflineRLConfig, name: str, settings: dict[str, Any]) -> PlannedOfflineRun:
    digest = hashlib.sha1(json.dumps(json_safe(config.to_dict()), sort_keys=True).encode()).hexdigest()[:8]
    return PlannedOfflineRun(f"{settings['task']}/{name}_seed{config.seed}_{digest}", config, settings)


def plan_offline_rl(
    reward_sweep: str | os.PathLike[str],
    *,
    paper_scale: bool = False,
    steps: int | None = None,
    eval_every: int | None = None,
    eval_episodes: int | None = None,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    methods: Sequence[str] | None = None,
    acquisitions: Sequence[str] | None = None,
    iql: dict[str, Any] | None = None,
) -> list[PlannedOfflineRun]:
    """Every offline-RL run for the reward runs under ``reward_sweep`` (module docstring);
    ``tasks`` (labels or dataset names), ``seeds``, ``methods``, ``acquisitions`` filter
    the reward runs; ``steps`` … override the preset's scale.

    Raises:
        ConfigError: ``reward_sweep`` missing, or it holds no usable reward run.
    """
    root = Path(reward_sweep).expanduser()
    if not root.is_dir():
        raise ConfigError(f"--reward-sweep {root}: no such directory")
    scale = offline_rl_preset(paper_scale=paper_scale)
    kw = {"steps": steps or scale["steps"], "eval_every": eval_every or scale["eval_every"],
          "eval_episodes": eval_episodes or scale["eval_episodes"], "iql": dict(iql or {})}
    base = root / RESULTS_SUBDIR if (root / RESULTS_SUBDIR).is_dir() else root
    runs: dict[str, PlannedOfflineRun] = {}
    refs: dict[tuple[str, int, int], str] = {}
    for d in iter_run_dirs(base, kind=REWARD_KIND):
        cfg = read_run(d).config
        task, method, acq = cfg.get("task", {}), cfg.get("method", {}).get("name"), cfg.get("acquisition", {}).get("name")
        dataset, seed = str(task.get("dataset")), int(cfg.get("seed", 0))
        label = task_label(dataset)
        if not _usable(dataset) or (tasks and label not in tasks and dataset not in tasks) or (seeds and seed not in seeds) \
                or (methods and method not in methods) or (acquisitions and acq not in acquisitions):
            continue
        ds_seed = int(task.get("dataset_seed", 0))
        config = OfflineRLConfig(dataset=dataset, reward=str(d.resolve()), seed=seed, dataset_seed=ds_seed, **kw)
        p = _planned(config, d.name, {"task": label, "dataset": dataset, "seed": seed, "reward": "learned", "method": method,
                                      "acquisition": acq, "reward_run": str(d.relative_to(base))})
        runs.setdefault(p.run_id, p)
        refs[(dataset, ds_seed, seed)] = label
    if not runs:
        raise ConfigError(f"--reward-sweep {root}: no complete reward-learning run on a dataset offline RL can use "
                          "(a built-in MuJoCo task or a D4RL .hdf5 file) matches")
    for (dataset, ds_seed, seed), label in sorted(refs.items()):
        for ref in scale["references"]:
            config = OfflineRLConfig(dataset=dataset, reward=ref, seed=seed, dataset_seed=ds_seed, **kw)
            p = _planned(config, ref, {"task": label, "dataset": dataset, "seed": seed, "reward": ref, "method": None,
                                       "acquisition": None, "reward_run": None})
            runs.setdefault(p.run_id, p)
    return sorted(runs.values(), key=lambda p: (p.settings["seed"], p.settings["task"], p.settings["reward"] != "gt",
                                                p.settings["reward"] != "zero", p.run_id))


@dataclass(frozen=True)
class ProgramConfig:
    """Planned runs trained together: their run ids (under ``RESULTS_DIR/runs``) and configs."""

    run_ids: tuple[str, ...]
    configs: tuple[OfflineRLConfig, ...]

    @property
    def dataset(self) -> str:  # for the sweep's dataset preparation
        return self.configs[0].dataset

    @property
    def dataset_seed(self) -> int:
        return self.configs[0].dataset_seed

    def to_dict(self) -> dict[str, Any]:
        return {"together": [{"run_id": r, "config": c.to_dict()} for r, c in zip(self.run_ids, self.configs)]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ProgramConfig":
        runs = d["together"]
        return cls(tuple(r["run_id"] for r in runs), tuple(OfflineRLConfig.from_dict(r["config"]) for r in runs))


@dataclass(frozen=True)
class PlannedProgram:
    """One sweep job that trains several planned runs as one program (module docstring)."""

    run_id: str
    config: ProgramConfig
    settings: dict[str, Any]


def group_offline_rl(planned: list[PlannedOfflineRun], out: str | os.PathLike[str]) -> list[PlannedOfflineRun | PlannedProgram]:
    """The sweep's jobs with runs trained together: per (task, dataset, settings) one
    :class:`PlannedProgram` of the runs under ``out`` that are neither complete nor have
    progress of their own; every other run stays a job of its own (a complete one is skipped)."""
    runs_root = Path(out).expanduser().resolve() / RESULTS_SUBDIR
    groups: dict[str, list[PlannedOfflineRun]] = {}
    jobs: list[PlannedOfflineRun | PlannedProgram] = []
    for p in planned:
        d = runs_root / p.run_id
        if is_complete(d) or (is_run_dir(d) and has_progress(d)):
            jobs.append(p)
            continue
        shared = {k: v for k, v in p.config.to_dict().items() if k not in ("reward", "seed")}
        groups.setdefault(json.dumps(json_safe({"task": p.settings["task"], **shared}), sort_keys=True), []).append(p)
    for members in groups.values():
        if len(members) == 1:
            jobs.extend(members)
            continue
        ids = tuple(m.run_id for m in members)
        digest = hashlib.sha1(json.dumps(ids).encode()).hexdigest()[:8]
        task = members[0].settings["task"]
        jobs.append(PlannedProgram(f"{task}/.together-{digest}", ProgramConfig(ids, tuple(m.config for m in members)),
                                   {"task": task, "dataset": members[0].settings["dataset"], "runs": len(members)}))
    return jobs


def execute_offline_rl(config_dict: dict[str, Any], out_dir: str, jax_cache: str | None = None) -> dict[str, Any]:
    """Run one offline-RL config — or, for a :class:`ProgramConfig`, its runs together —
    into ``out_dir`` (a sweep worker; failures come back with their traceback,
    :func:`prefekf.experiments.sweeps.execute.worker_outcome`)."""
    def job() -> dict[str, Any]:
        if "together" in config_dict:
            prog = ProgramConfig.from_dict(config_dict)
            runs_root = Path(out_dir).parents[len(Path(prog.run_ids[0]).parts) - 1]
            res = run_offline_rl_together(list(prog.configs), [runs_root / r for r in prog.run_ids], out_dir)
            return {"normalized_score": [r.final["normalized_score"] for r in res]}
        res = run_offline_rl(OfflineRLConfig.from_dict(config_dict), out_dir, resume=is_run_dir(out_dir))
        return {"normalized_score": res.final["normalized_score"]}

    return worker_outcome(job, jax_cache)


def run_offline_rl_sweep(reward_sweep: str | os.PathLike[str], out: str | os.PathLike[str], *,
                         planned: list[PlannedOfflineRun] | None = None, paper_scale: bool = False, together: bool = False,
                         **kwargs: Any):
    """Plan (unless ``planned`` is given) and run the offline-RL sweep into ``out``, its
    runs trained together per task with ``together`` (module docstring); ``kwargs`` go to
    :func:`prefekf.experiments.sweeps.run_jobs` (backend, num_cpus, …). Returns its
    :class:`~prefekf.experiments.sweeps.SweepResult`."""
    planned = planned if planned is not None else plan_offline_rl(reward_sweep, paper_scale=paper_scale)
    c = planned[0].config
    settings = [p.settings for p in planned]
    jobs = group_offline_rl(planned, out) if together else planned
    programs = sum(isinstance(j, PlannedProgram) for j in jobs)
    record = {"name": OFFLINE_RL_PRESET,
              "grid": f"{len(planned)} IQL runs: {sum(s['reward'] == 'learned' for s in settings)} learned rewards + gt and zero "
                      f"per task and seed · {c.steps} steps, evaluated every {c.eval_every} ({c.eval_episodes} episodes)"
                      + (f" · {programs} programs of runs trained together" if programs else ""),
              "spec": {"preset": OFFLINE_RL_PRESET, "paper_scale": paper_scale, "reward_sweep": str(Path(reward_sweep).resolve()),
                       "tasks": sorted({s["dataset"] for s in settings}), "seeds": sorted({s["seed"] for s in settings}),
                       "methods": sorted({s["method"] for s in settings if s["method"]}),
                       "acquisitions": sorted({s["acquisition"] for s in settings if s["acquisition"]}),
                       "base": {"steps": c.steps, "eval_every": c.eval_every, "eval_episodes": c.eval_episodes, **c.iql}}}
    if together:
        record["spec"]["together"] = True
    return run_jobs(jobs, out, record, execute=execute_offline_rl, **kwargs)
