"""Runs: the public ``run(config) -> Result``, resuming, and loading a run back.

:func:`run` loads the data, prepares the task, builds the method and drives the loop;
with ``out_dir`` it writes a run directory (:mod:`prefekf.experiments.rundir`) that is
checked and locked before any computation and flushed after every label, so a killed
run continues with ``resume=True`` to the same final metrics.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..learning.config import ConfigError, RunConfig, config_from_dict
from ..data.datasets import load_dataset
from ..learning.loop import METRIC_COLUMNS, LoopCheckpoint, LoopResult, build_method, resolve_beta, run_loop
from ..maths.reward_model import RewardMLP
from ..posteriors import PosteriorMethod
from ..data.features import observation_dim
from ..data.pairs import Normalizer
from ..learning.image_config import image_defaults
from ..learning.image_task import check_image_method_early
from ..learning.task import Task
from .image_runs import prepare_data_task
from .figures import plot_metrics
from .fingerprint import dataset_fingerprint
from .memory import check_memory
from .posterior_file import posterior_arrays, read_posterior, state_layout
from .reward_quality import run_reward_quality
from .rundir import RunDirError, RunWriter, check_target, read_run

__all__ = ["RunState", "Result", "reward_function", "enable_compile_cache", "config_record", "posterior_arrays", "run", "write_run", "load_run", "LoadedRun", "NonFiniteMetricError", "environment"]

_METRICS = ("test_loglik", "test_acc", "ece", "brier")


class NonFiniteMetricError(RuntimeError):
    """A metric became NaN or infinite; the message names the step and the metric."""


@dataclass
class RunState:
    """A run's config, metrics and summary with its live posterior (what :func:`run`
    returns and :func:`load_run` loads)."""

    config: RunConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    model: RewardMLP
    method: PosteriorMethod
    state: Any
    normalizer: Normalizer

    @property
    def final(self) -> dict[str, Any]:
        return self.rows[-1]

    def metric(self, name: str) -> np.ndarray:
        return np.asarray([np.nan if r.get(name) is None else r[name] for r in self.rows], np.float64)

    def sample_rewards(self, key: jax.Array, observations: np.ndarray, n: int | None = None) -> np.ndarray:
        """Per-state rewards ``[n, T]`` of ``n`` posterior samples on raw observations."""
        n = n or self.method.num_samples
        thetas = self.method.sample(key, self.state, n)
        x = jnp.asarray(self.normalizer(np.asarray(observations, np.float32)))
        return np.asarray(jax.vmap(self.model.reward, in_axes=(0, None))(thetas, x))

    def reward_function(self, key: jax.Array | None = None, n: int | None = None,
                        chunk: int = 8192) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """The learned reward as a function of raw observations ``[T, obs_dim]`` →
        ``(mean [T], std [T])`` over ``n`` posterior models (:func:`reward_function`)."""
        return reward_function(self.model, self.method, self.state, self.normalizer, self.config.seed, key=key, n=n,
                               chunk=chunk)


@dataclass
class Result(RunState):
    """What :func:`run` returns: the run and the task it ran on. On image data ``config``
    is the effective config (image defaults applied), ``given`` the one asked for (what
    ``config.json`` records at its top level) and ``image`` the ``resolved.image`` record."""

    task: Task | None = None
    out_dir: Path | None = None
    given: RunConfig | None = None
    image: dict[str, Any] | None = None
    frame_reward: Any = None


@dataclass
class LoadedRun(RunState):
    """A run directory loaded back (on image data ``config`` is the effective config and
    ``frame_reward`` the :class:`~prefekf.experiments.image_runs.FrameReward` maker)."""

    path: Path | None = None
    frame_reward: Any = None


def reward_function(model: RewardMLP, method: PosteriorMethod, state: Any, normalizer: Normalizer, seed: int, *,
                    key: jax.Array | None = None, n: int | None = None,
                    chunk: int = 8192) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """The learned reward as a function of raw observations ``[T, obs_dim]`` → ``(mean [T],
    std [T])`` (float32) over ``n`` posterior models (default the method's M), drawn
    **once** here so every call uses the same models; the run's feature normalisation is
    applied inside. ``key`` defaults to one fixed per run ``seed`` (used by nothing else),
    so a run and its directory loaded back give the same function. States go through in
    chunks of ``chunk`` rows (one compiled shape for every call: short chunks are padded),
    models one at a time (``lax.map``; a ``vmap`` over models would hold ``[n, chunk,
    width]`` activations).
    """
    n = n or method.num_samples
    obs_dim = observation_dim(normalizer.features, model.obs_dim)  # the raw observation's size
    key = jax.random.fold_in(jax.random.key(seed), 0x5E7A) if key is None else key
    thetas = method.sample(key, state, n)

    @jax.jit
    def stats(th: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:  # thetas an argument: no [n, P] constant in the program
        r = jax.lax.map(lambda t: model.reward(t, x), th)  # [n, c]
        return jnp.mean(r, axis=0), jnp.std(r, axis=0)

    def reward(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(observations, np.float32)
        if obs.ndim != 2 or obs.shape[1] != obs_dim:
            raise ValueError(f"observations have shape {obs.shape}; the run's reward takes [T, {obs_dim}]")
        T, size = obs.shape[0], chunk
        mean, std = np.zeros(T, np.float32), np.zeros(T, np.float32)
        for i in range(0, T, size):
            x = normalizer(obs[i:i + size])
            c = x.shape[0]
            m, s = stats(thetas, jnp.asarray(np.pad(x, ((0, size - c), (0, 0)))))
            mean[i:i + c], std[i:i + c] = np.asarray(m)[:c], np.asarray(s)[:c]
        return mean, std

    return reward


def environment() -> dict[str, Any]:
    """Versions and machine of this process (recorded in summary.json)."""
    import importlib.metadata as md

    def ver(p):
        try:
            return md.version(p)
        except md.PackageNotFoundError:
            return None

    return {"python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "hostname": platform.node(), "cpu_count": os.cpu_count(), "jax": ver("jax"), "jax_backend": jax.default_backend(),
            "prefekf": ver("prefekf"), "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def _resolved(config: RunConfig, task: Task, method: PosteriorMethod) -> dict[str, Any]:
    from ..common.fields import to_dict

    from ..maths.scoring.state_rewards import resolve_precision
    from ..learning.passes import refresh_group_count, resolved_scoring

    scoring = resolved_scoring(config, method)
    return {"pool_size": task.pool.size, "test_size": task.test.size, "num_samples": method.num_samples,
            "segment_length": task.max_len, "mode": task.mode, "model_beta": resolve_beta(config, task.max_len),
            "method": to_dict(config.method.method_config()), "scoring": scoring,
            "refresh_groups": refresh_group_count(config, method.num_samples) if scoring == "amortised" else None,
            "precision": resolve_precision(config.runtime.precision)}


def config_record(config: RunConfig, task: Task, method: PosteriorMethod, *, given: RunConfig | None = None,
                  image: dict[str, Any] | None = None) -> dict[str, Any]:
    """``config.json``: the config asked for (``given``, default ``config``) and the values
    ``config`` resolved to; image data add ``resolved.image``."""
    resolved = _resolved(config, task, method)
    if image is not None:
        resolved["image"] = image
    return {**(given or config).to_dict(), "resolved": resolved}


def _check_finite(row: dict[str, Any]) -> None:
    for k in _METRICS:
        v = row.get(k)
        if v is None or not np.isfinite(v):
            raise NonFiniteMetricError(f"step {row['step']}: metric {k} is {v} (the belief diverged; check the method options)")


def _summary(config, ds, task, model, method, loop: LoopResult, timing: dict[str, float], same_compute) -> dict[str, Any]:
    rows = loop.rows
    return {
        "final": {k: rows[-1][k] for k in _METRICS},
        "warmup_metrics": {k: rows[0][k] for k in _METRICS},
        "best_test_loglik": float(max(r["test_loglik"] for r in rows)),
        "timing": {**loop.summary, **timing},
        "dataset": {**ds.summary(), "fingerprint": dataset_fingerprint(ds)},
        "task": task.summary(),
        "method": method.name,
        "num_params": model.num_params,
        "same_compute": same_compute,
        "asked": loop.asked.tolist(),
        "reliability": loop.reliability,
        "environment": environment(),
    }


def _resume_point(writer: RunWriter, config: RunConfig, method: PosteriorMethod, model: RewardMLP, task: Task) -> LoopCheckpoint | None:
    saved = writer.read_checkpoint()
    if saved is None:
        return None
    meta, leaves = saved
    n_scoring = int(meta.get("scoring_leaves", 0))
    scoring = tuple(jnp.asarray(x) for x in leaves[len(leaves) - n_scoring:]) if n_scoring else None
    leaves = leaves[: len(leaves) - n_scoring]
    treedef = jax.tree.structure(state_layout(method, model.obs_dim, task.warmup.size, task.max_len, task.warmup.size + config.budget))
    if treedef.num_leaves != len(leaves):
        raise RunDirError(f"{writer.path}: checkpoint holds {len(leaves)} arrays, method {config.method.name!r} needs "
                          f"{treedef.num_leaves}; rerun with --overwrite")
    belief = jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves])
    return LoopCheckpoint(belief=belief, rows=meta["rows"], asked=[int(i) for i in meta["asked"]], init_s=float(meta.get("init_s", 0.0)),
                          scoring=scoring)


def run(config: RunConfig, out_dir: str | os.PathLike | None = None, *, overwrite: bool = False, resume: bool = False,
        on_step: Callable[[dict[str, Any]], None] | None = None, on_ready: Callable[[Task], None] | None = None,
        on_phase: Callable[[str], None] | None = None, image_defaults: dict[str, Any] | None = None) -> Result:
    """Run active preference learning as ``config`` says; write ``out_dir`` if given.

    ``out_dir`` is checked first (:func:`check_target`: ``overwrite`` replaces an earlier
    run, ``resume`` continues an incomplete one with the same config), then every input is
    validated — memory estimate, dataset, pool and test sizes, the method's options
    against the network — and only then is the directory created and locked
    (:meth:`RunWriter.open`), so a refused input leaves no run directory behind.
    ``on_phase`` hears "loading dataset", "preparing queries", "compiling", … as they start.
    ``image_defaults``: the image defaults that exist for a run not started yet (a sweep
    folder's record, :func:`~prefekf.learning.image_config.image_default_table`; None:
    today's); a resumed run keeps the ones it recorded.
    """
    t0 = time.perf_counter()
    phase = on_phase or (lambda _: None)
    recorded_defaults = _check_out(config, out_dir, overwrite=overwrite, resume=resume) if out_dir is not None else None
    prepared = _prepare(config, phase, on_ready, t0, image_defaults if recorded_defaults is None else recorded_defaults)
    writer = RunWriter.open(out_dir, overwrite=overwrite, resume=resume, budget=config.budget) if out_dir is not None else None
    with RunWriter.guarding(writer):
        if writer is not None and writer.status == "complete":
            raise RunDirError(f"{writer.path}: the run is already complete; nothing to do")
        if writer is not None and not resume:  # recorded first, so a run killed at any point can be resumed
            writer.write_config(config.to_dict())
        return _run(prepared, writer, t0, phase, on_step)


def _check_out(config: RunConfig, out_dir: str | os.PathLike, *, overwrite: bool, resume: bool) -> dict[str, Any] | None:
    """What :meth:`RunWriter.open` will check, plus a resumed run's recorded config; reads only.
    Returns a resumed image run's recorded ``resolved.image.defaults_applied`` (None
    otherwise): it resumes with the image defaults it was started with."""
    status = check_target(out_dir, overwrite=overwrite, resume=resume)
    p = Path(out_dir).expanduser().absolute()
    if resume and status == "complete":
        raise RunDirError(f"{p}: the run is already complete; nothing to do")
    if resume and (p / "config.json").is_file():
        files = read_run(p, require_complete=False)
        recorded = config_from_dict(files.config, where=str(p / "config.json"))
        if recorded != config:
            raise ConfigError(f"{p}: the run was started with another config; resume it with its own (prefekf run --resume DIR)")
        return recorded_image_defaults(files.config)
    return None


def recorded_image_defaults(record: dict[str, Any]) -> dict[str, Any] | None:
    """``resolved.image.defaults_applied`` of a ``config.json`` record, or None where it
    records none (a state run, or one killed before its data were prepared)."""
    resolved = record.get("resolved") if isinstance(record.get("resolved"), dict) else {}
    image = resolved.get("image") if isinstance(resolved.get("image"), dict) else {}
    applied = image.get("defaults_applied")
    return applied if isinstance(applied, dict) else None


def enable_compile_cache(folder: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``folder`` (default: the prefekf cache
    folder's ``jax/``) unless a cache folder is already configured; returns the folder in
    use. A second run with the same shapes then loads its programs instead of compiling."""
    from ..data.datasets import cache_root

    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    path = Path(folder) if folder is not None else cache_root() / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


@dataclass
class _Prepared:
    """A run's validated inputs: the data, the task and the method, before any directory exists."""

    config: RunConfig
    ds: Any
    task: Task
    model: RewardMLP
    method: PosteriorMethod
    same_compute: dict[str, Any] | None
    t_data: float
    t_task: float
    given: RunConfig | None = None          # image data: the config asked for (config is the effective one)
    image: dict[str, Any] | None = None     # image data: resolved.image


def _prepare(config: RunConfig, phase: Callable[[str], None], on_ready: Callable[[Task], None] | None, t0: float,
             recorded_defaults: dict[str, Any] | None = None) -> _Prepared:
    """Check the memory estimate, load the data, prepare the task and build the method
    (each refusal is one ConfigError / DatasetError / QueryError naming the input)."""
    check_memory(config)  # before the data: a lower bound from the settings alone
    check_image_method_early(config)  # Laplace / LLMCMC on image data: refused before loading or rendering
    if config.runtime.compile_cache:
        enable_compile_cache()
    phase("loading dataset")
    ds = load_dataset(config.task.dataset, seed=config.task.dataset_seed)
    t_data = time.perf_counter() - t0
    phase("preparing queries")
    given = config
    config, task, image = prepare_data_task(config, ds, progress=lambda what, done, total: phase(f"{what} {done}/{total}"),
                                            recorded=recorded_defaults)
    t_task = time.perf_counter() - t0 - t_data
    if on_ready is not None:
        on_ready(task)
    same_compute = None
    if config.method.same_compute and config.method.name != "ekf" and "update_steps" not in config.method.options:
        from .compute_match import matched_update_steps

        phase("measuring the EKF update cost (same compute)")
        same_compute = matched_update_steps(config, task)
        config = config.replace(**{"method.options.update_steps": same_compute["update_steps"]})
    fitted = task.image.theta_star if task.image is not None else None
    obs_dim = int(task.states.shape[1])
    model, method = build_method(config, obs_dim, task.max_len, fitted=fitted)
    check_memory(config, obs_dim, task.max_len)
    return _Prepared(config, ds, task, model, method, same_compute, t_data, t_task, given if image is not None else None, image)


def _run(prepared: _Prepared, writer: RunWriter | None, t0: float, phase: Callable[[str], None],
         on_step: Callable[[dict[str, Any]], None] | None) -> Result:
    config, ds, task, model, method = prepared.config, prepared.ds, prepared.task, prepared.model, prepared.method
    t_data, t_task, same_compute = prepared.t_data, prepared.t_task, prepared.same_compute
    capacity = task.warmup.size + config.budget
    resume_from = _resume_point(writer, config, method, model, task) if writer is not None else None
    records = dict(given=prepared.given, image=prepared.image)
    if writer is not None:
        writer.write_config(config_record(config, task, method, **records))

    def step_done(row: dict[str, Any], point: LoopCheckpoint) -> None:
        _check_finite(row)
        if writer is not None:
            writer.write_metrics(point.rows, METRIC_COLUMNS)
            scoring = list(point.scoring) if point.scoring is not None else []
            writer.checkpoint(jax.tree.leaves(point.belief) + scoring, {"step": row["step"], "rows": point.rows, "asked": point.asked,
                                                                        "init_s": point.init_s, "scoring_leaves": len(scoring)})
        if on_step is not None:
            on_step(row)

    loop = run_loop(config, task, model, method, on_step=step_done, resume=resume_from, on_phase=phase)
    timing = {"load_data_s": t_data, "prepare_task_s": t_task, "total_s": time.perf_counter() - t0,
              "resumed_at_step": None if resume_from is None else len(resume_from.rows) - 1}
    t_q = time.perf_counter()
    frame_reward = None
    if task.image is not None:
        from .image_runs import image_reward_quality

        frame_reward = _frame_reward(task.image.model, task.image.encoder_params, model, method, loop.state, config.seed)
        quality = image_reward_quality(jax.random.fold_in(jax.random.key(config.seed), 0xE71C), frame_reward, ds, task)
    else:
        fn = reward_function(model, method, loop.state, task.normalizer, config.seed)
        quality = run_reward_quality(jax.random.fold_in(jax.random.key(config.seed), 0xE71C), lambda o: fn(o)[0], ds, task)
    timing["reward_quality_s"] = time.perf_counter() - t_q
    timing["total_s"] = time.perf_counter() - t0
    summary = _summary(config, ds, task, model, method, loop, timing, same_compute)
    summary["reward_quality"] = quality
    if task.image is not None:
        summary["timing"]["image"] = task.image.record.get("timing")
    result = Result(config=config, rows=loop.rows, summary=summary, model=model, method=method, state=loop.state,
                    normalizer=task.normalizer, task=task, frame_reward=frame_reward, **records)
    if writer is not None:
        _complete(writer, result, capacity)
        result.out_dir = writer.path
    return result


def _complete(writer: RunWriter, result: Result, capacity: int) -> None:
    title = f"{result.config.method.name} / {result.config.acquisition.name} on {result.summary['dataset']['name']}"
    arrays = None
    if result.task.image is not None:
        from .image_runs import encoder_arrays

        arrays = {"encoder.npz": encoder_arrays(result.task, result.config)}
    writer.complete(config=config_record(result.config, result.task, result.method, given=result.given, image=result.image),
                    rows=result.rows, columns=METRIC_COLUMNS, summary=result.summary,
                    posterior=posterior_arrays(result.state, result.model, result.task, capacity),
                    figure=lambda path: plot_metrics(result.rows, path, title=title), arrays=arrays)


def write_run(result: Result, out_dir: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write a finished :class:`Result` as a complete run directory."""
    with RunWriter.open(out_dir, overwrite=overwrite, budget=result.config.budget) as writer:
        _complete(writer, result, result.summary["timing"]["capacity"])
        return writer.path


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Load a complete run directory, including its posterior (any format version this
    prefekf reads; older ones are refused with a message naming their version). The
    posterior is checked against the run's config (:func:`.posterior_file.read_posterior`:
    shapes, dtypes, finiteness), so a damaged file is one RunDirError naming the array."""
    files = read_run(run_dir)
    p = files.path
    config = config_from_dict(files.config, where=str(p / "config.json"))
    resolved = files.config.get("resolved") if isinstance(files.config.get("resolved"), dict) else {}
    image = resolved.get("image") if isinstance(resolved.get("image"), dict) else None
    if image is not None:  # the effective config the run used (learning.image_config): its recorded defaults
        config = image_defaults(config, True, recorded_image_defaults(files.config))[0]
    model, method, state, normalizer = read_posterior(p / "posterior.npz", config, files.config,
                                                      files.marker.get("format_version", 1))
    frame_reward = None
    if image is not None and image.get("model") == "conv":
        from .image_runs import read_encoder

        image_model, params, _ = read_encoder(p / "encoder.npz", config)
        frame_reward = lambda key=None, n=None: _frame_reward(image_model, params, model, method, state, config.seed,  # noqa: E731
                                                               key=key, n=n)
    return LoadedRun(config=config, rows=files.rows, summary=files.summary, model=model, method=method, state=state,
                     normalizer=normalizer, path=p, frame_reward=frame_reward)


def _frame_reward(image_model: Any, encoder_params: Any, model: RewardMLP, method: PosteriorMethod, state: Any, seed: int, *,
                  key: jax.Array | None = None, n: int | None = None) -> Any:
    """The learned reward of frames (:class:`~prefekf.experiments.image_runs.FrameReward`)
    over ``n`` posterior heads drawn once with the key :func:`reward_function` uses."""
    from .image_runs import FrameReward

    key = jax.random.fold_in(jax.random.key(seed), 0x5E7A) if key is None else key
    return FrameReward(image_model, encoder_params, model, method.sample(key, state, n or method.num_samples))
