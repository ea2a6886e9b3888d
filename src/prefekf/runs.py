"""Runs: the public ``run(config) -> Result``, run directories, and loading them back.

A run directory holds (written to a temporary sibling first, then moved into place,
so a directory is either complete or absent):

    config.json     every setting used (RunConfig) plus resolved sizes
    metrics.json    {"columns": [...], "rows": [{...}, ...]} one row per step (step 0 = after warm-up)
    metrics.csv     the same rows as CSV
    summary.json    final metrics, timings (compile / init / totals), dataset and task summary,
                    final reliability diagram, versions, machine
    posterior.npz   the final posterior state, the feature normaliser and what is needed
                    to rebuild the method (see :func:`load_run`)
    metrics.png     test log-likelihood, accuracy, ECE and Brier vs labels
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .config import RunConfig, with_legacy_defaults
from .datasets import load_dataset
from .loop import METRIC_COLUMNS, LoopResult, Task, build_method, prepare_task, run_loop
from .models import LabelledPairs, RewardMLP
from .posteriors import PosteriorMethod
from .queries import Normalizer

__all__ = ["Result", "run", "write_run", "load_run", "LoadedRun", "plot_metrics", "RunDirError"]

RUN_FILES = ("config.json", "metrics.json", "metrics.csv", "summary.json", "posterior.npz", "metrics.png")


class RunDirError(ValueError):
    """A run directory is missing or incomplete; the message names the file."""


@dataclass
class Result:
    """What :func:`run` returns."""

    config: RunConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    state: Any
    model: RewardMLP
    method: PosteriorMethod
    normalizer: Normalizer
    task: Task
    out_dir: Path | None = None

    @property
    def final(self) -> dict[str, Any]:
        return self.rows[-1]

    def metric(self, name: str) -> np.ndarray:
        return np.asarray([r[name] for r in self.rows], np.float64)


def run(
    config: RunConfig,
    out_dir: str | os.PathLike | None = None,
    *,
    on_step: Callable[[dict[str, Any]], None] | None = None,
    on_ready: Callable[[Task], None] | None = None,
) -> Result:
    """Run active preference learning as ``config`` says; write ``out_dir`` if given."""
    t0 = time.perf_counter()
    ds = load_dataset(config.dataset, seed=config.dataset_seed)
    t_data = time.perf_counter() - t0
    task = prepare_task(config, ds)
    t_task = time.perf_counter() - t0 - t_data
    if on_ready is not None:
        on_ready(task)
    same_compute = None
    if config.same_compute and config.method != "ekf":
        from .compute_match import matched_update_steps

        same_compute = matched_update_steps(config, task)
        config = config.replace(method_options={**config.method_options, "update_steps": same_compute["update_steps"]})
    model, method = build_method(config, ds.obs_dim, task.max_len)
    loop: LoopResult = run_loop(config, task, model, method, on_step=on_step)
    total = time.perf_counter() - t0
    rows = loop.rows
    summary = {
        "final": {k: rows[-1][k] for k in ("test_loglik", "test_acc", "ece", "brier")},
        "warmup_metrics": {k: rows[0][k] for k in ("test_loglik", "test_acc", "ece", "brier")},
        "best_test_loglik": float(max(r["test_loglik"] for r in rows)),
        "timing": {**loop.summary, "load_data_s": t_data, "prepare_task_s": t_task, "total_s": total},
        "dataset": ds.summary(),
        "task": task.summary(),
        "method": method.name,
        "num_params": model.num_params,
        "same_compute": same_compute,
        "asked": loop.asked.tolist(),
        "reliability": loop.reliability,
        "environment": _environment(),
    }
    result = Result(config, rows, summary, loop.state, model, method, task.normalizer, task)
    if out_dir is not None:
        result.out_dir = write_run(result, out_dir)
    return result


def _environment() -> dict[str, Any]:
    import importlib.metadata as md

    def ver(p):
        try:
            return md.version(p)
        except md.PackageNotFoundError:
            return None

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": ver("jax"),
        "jax_backend": jax.default_backend(),
        "prefekf": ver("prefekf"),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    return x


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(_json_safe(obj), indent=2, allow_nan=False) + "\n")


def write_run(result: Result, out_dir: str | os.PathLike) -> Path:
    """Write the run directory atomically (temp dir, then rename); replaces an old one."""
    out = Path(out_dir).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        cfg = result.config.to_dict()
        cfg["resolved"] = {"pool_size": result.task.pool.size, "test_size": result.task.test.size,
                           "num_samples": result.method.num_samples, "segment_length": result.task.max_len,
                           "mode": result.task.mode, "model_beta": 1.0 / result.task.max_len if result.config.model_beta is None else result.config.model_beta}
        _write_json(tmp / "config.json", cfg)
        columns = list(METRIC_COLUMNS) + sorted({k for r in result.rows for k in r} - set(METRIC_COLUMNS))
        _write_json(tmp / "metrics.json", {"columns": columns, "rows": result.rows})
        with open(tmp / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns)
            w.writeheader()
            for r in result.rows:
                w.writerow({k: r.get(k, "") for k in columns})
        _write_json(tmp / "summary.json", result.summary)
        _save_posterior(tmp / "posterior.npz", result)
        plot_metrics(result.rows, tmp / "metrics.png", title=f"{result.config.method} / {result.config.acquisition} on {result.summary['dataset']['name']}")
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / "run")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _save_posterior(path: Path, result: Result) -> None:
    leaves = jax.tree.leaves(result.state)
    arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["normalizer_mean"] = result.normalizer.mean
    arrays["normalizer_std"] = result.normalizer.std
    meta = {"obs_dim": result.model.obs_dim, "warmup": result.task.warmup.size, "max_len": result.task.max_len,
            "capacity": result.summary["timing"]["capacity"], "num_leaves": len(leaves)}
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@dataclass
class LoadedRun:
    """A run directory loaded back: config, metrics, summary, and the live posterior."""

    path: Path
    config: RunConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    model: RewardMLP
    method: PosteriorMethod
    state: Any
    normalizer: Normalizer

    def sample_rewards(self, key: jax.Array, observations: np.ndarray, n: int | None = None) -> np.ndarray:
        """Per-state rewards ``[n, T]`` of ``n`` posterior samples on raw observations."""
        n = n or self.method.num_samples
        thetas = self.method.sample(key, self.state, n)
        x = jnp.asarray(self.normalizer(np.asarray(observations, np.float32)))
        return np.asarray(jax.vmap(self.model.reward, in_axes=(0, None))(thetas, x))


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Load a run directory written by :func:`write_run`, including its posterior."""
    p = Path(run_dir)
    if not p.is_dir():
        raise RunDirError(f"{p}: run directory does not exist")
    for name in ("config.json", "metrics.json", "summary.json", "posterior.npz"):
        if not (p / name).is_file():
            raise RunDirError(f"{p / name}: missing (incomplete run directory)")
    try:
        cfg_d = json.loads((p / "config.json").read_text())
        cfg_d.pop("resolved", None)
        config = RunConfig.from_dict(with_legacy_defaults(cfg_d))
        rows = json.loads((p / "metrics.json").read_text())["rows"]
        summary = json.loads((p / "summary.json").read_text())
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise RunDirError(f"{p}: unreadable run files ({e})") from e
    with np.load(p / "posterior.npz") as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        leaves = [z[f"state_{i}"] for i in range(meta["num_leaves"])]
        normalizer = Normalizer(z["normalizer_mean"], z["normalizer_std"])
    model, method = build_method(config, meta["obs_dim"], meta["max_len"])
    n, L, D = meta["warmup"], meta["max_len"], meta["obs_dim"]
    warm = LabelledPairs(jnp.zeros((n, L, D)), jnp.ones((n, L)), jnp.zeros((n, L, D)), jnp.ones((n, L)), jnp.zeros(n), jnp.ones(n))
    shape = jax.eval_shape(lambda k, w: method.init(k, w, meta["capacity"]), jax.random.PRNGKey(0), warm)
    treedef = jax.tree.structure(shape)
    if treedef.num_leaves != len(leaves):
        raise RunDirError(f"{p / 'posterior.npz'}: holds {len(leaves)} arrays, method {config.method!r} needs {treedef.num_leaves}")
    state = jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves])
    return LoadedRun(p, config, rows, summary, model, method, state, normalizer)


def plot_metrics(rows: list[dict[str, Any]], path: str | os.PathLike, title: str = "") -> None:
    """2×2 panel of test log-likelihood, accuracy, ECE and Brier vs number of labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for ax, (key, label) in zip(axes.ravel(), [("test_loglik", "test log-likelihood"), ("test_acc", "test accuracy"),
                                               ("ece", "ECE (10 bins)"), ("brier", "Brier score")]):
        ax.plot(steps, [r[key] for r in rows], marker=".", lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if key == "test_loglik":
            ax.axhline(math.log(0.5), color="grey", ls=":", lw=1, label="chance (−0.693)")
            ax.legend(loc="lower right", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("labels queried after warm-up")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
