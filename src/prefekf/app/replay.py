"""Recorded answers → an ordinary run directory (``prefekf run --labels``).

:func:`replay_labels` reads a store or an exported ``.jsonl``/``.csv``
(:func:`prefekf.app.export.read_labels`), rebuilds the task from the recorded settings,
checks that the dataset is the one answered (fingerprint) and that every recorded pair is
the task's pair, and replays the answers in their recorded order through the same step
functions as the live session (:class:`~prefekf.app.engine.Engine`): the posterior is the
live one, bit for bit. After the warm-up and after every update it records the metrics row
``prefekf run`` records (test metrics are null without test labels); skipped pairs make
no row. Every answer, the target and the dataset are checked before the run directory is
created. The result is written with :class:`~prefekf.experiments.rundir.RunWriter`, so
reports, ``load_run`` and the offline-RL relabelling take it like any run.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from ..learning.config import ConfigError, RunConfig, config_from_dict
from ..data.datasets import load_dataset
from ..experiments.figures import plot_metrics
from ..experiments.fingerprint import dataset_fingerprint
from ..experiments.memory import check_memory
from ..experiments.rundir import RunWriter, check_target
from ..experiments.runner import config_record, posterior_arrays, environment
from ..learning.loop import METRIC_COLUMNS
from ..maths.evaluation.metrics import evaluate, reliability
from .engine import Engine, posterior_digest
from .export import read_labels
from .records import annotation_task, config_differences, learner_record, segments_of
from .store import StoreError

__all__ = ["replay_labels", "labels_config"]

_METRICS = ("test_loglik", "test_acc", "ece", "brier")


def labels_config(meta: dict[str, str], settings: dict[str, Any] | None = None, where: str = "labels") -> RunConfig:
    """The recorded config; flags that would change it are refused, naming them."""
    recorded = config_from_dict(json.loads(meta["config"]), where=f"{where} (config)")
    if settings:
        given = recorded.replace(**settings)
        diffs = config_differences(learner_record(recorded), learner_record(given))
        if diffs:
            raise ConfigError(f"--labels replays {where} with its recorded settings; drop: {'; '.join(diffs)}")
        recorded = given  # runtime knobs only
    return recorded


def _check_pairs(task, rows: list[dict[str, Any]], where: str) -> None:
    for r in rows:
        qs = task.warmup if r["phase"] == "warmup" else task.pool
        if not 0 <= r["pair_index"] < qs.size:
            raise StoreError(f"{where}: answer {r['answer_id']}: {r['phase']} pair {r['pair_index']} is not in the task")
        a, b = segments_of(qs, r["pair_index"])
        if (a.start, a.length, b.start, b.length) != (r["a_start"], r["a_len"], r["b_start"], r["b_len"]):
            raise StoreError(f"{where}: answer {r['answer_id']}: its segments are not the task's {r['phase']} pair "
                             f"{r['pair_index']} (the dataset or the settings changed)")


def _info_row(info: Any) -> dict[str, float]:
    if info is None:
        return {}
    return {f"info_{k}": float(np.asarray(getattr(info, k))) for k in info._fields if np.ndim(getattr(info, k)) == 0}


def _metrics(engine: Engine, p: np.ndarray) -> dict[str, float]:
    return evaluate(p, engine.task.test_y) if engine.has_labels else {k: float("nan") for k in _METRICS}


def _replay_rows(engine: Engine, rows: list[dict[str, Any]], on_step: Callable[[dict[str, Any]], None] | None):
    """Replay ``rows``; returns (final position, metrics rows, asked pool indices)."""
    pos = engine.start(evaluate=False)
    out, asked = [], []
    num_warm = sum(1 for r in rows if r["phase"] == "warmup" and r["label"] is not None)

    def record(pos, update_s, pass_s, query, info):
        p = np.asarray(pos.test_p, np.float64)
        idx, label, score = query
        acquire_s, eval_s = (pass_s, 0.0) if engine.scores_pool and pos.u < engine.budget else (0.0, pass_s)
        row = {"step": pos.u, "num_labels": num_warm + pos.u, **_metrics(engine, p), "update_s": update_s, "acquire_s": acquire_s,
               "eval_s": eval_s, "query_index": idx, "query_label": label, "query_score": score, **_info_row(info)}
        out.append(row)
        if on_step is not None:
            on_step(row)

    if pos.ready:  # no warm-up pairs
        t0 = time.perf_counter()
        pos = engine.evaluated(pos)
        record(pos, 0.0, time.perf_counter() - t0, (-1, float("nan"), float("nan")), None)
    for r in rows:
        t0 = time.perf_counter()
        new, info = engine.advance(pos, r["phase"], r["pair_index"], r["label"], evaluate=False)
        jax.block_until_ready(new.belief)
        t1 = time.perf_counter()
        grew = (r["phase"] == "warmup" and new.ready and not pos.ready) or (r["phase"] == "pool" and r["label"] is not None)
        pos = new
        if not grew:
            if engine.amortised and pos.ready:  # the live session ran a pass after the skip: its draws moved on
                pos = engine.evaluated(pos)
            continue
        pos = engine.evaluated(pos)
        pass_s = time.perf_counter() - t1
        if r["phase"] == "warmup":
            record(pos, 0.0, pass_s, (-1, float("nan"), float("nan")), None)
        else:
            asked.append(int(r["pair_index"]))
            score = float("nan") if r.get("acq_score") is None else float(r["acq_score"])
            record(pos, t1 - t0, pass_s, (int(r["pair_index"]), float(r["label"]), score), info)
    return pos, out, asked


def _check_order(rows: list[dict[str, Any]], num_warmup: int, budget: int, where: str) -> None:
    """The answers must be replayable as the live session gave them: each warm-up pair
    once, every pool answer after the warm-up, at most ``budget`` pool updates."""
    seen: set[int] = set()
    updates = 0
    for r in rows:
        name = f"{where}: answer {r.get('answer_id') or r['pair_index']}"
        if r["phase"] == "warmup":
            if r["pair_index"] in seen:
                raise StoreError(f"{name}: warm-up pair {r['pair_index']} is answered twice")
            seen.add(r["pair_index"])
        elif len(seen) < num_warmup:
            raise StoreError(f"{name}: a pool answer before the warm-up's {num_warmup} answers")
        else:
            updates += r["label"] is not None
            if updates > budget:
                raise StoreError(f"{name}: more pool updates than the recorded budget ({budget})")
    if len(seen) < num_warmup:
        raise StoreError(f"{where}: {len(rows)} answers; the warm-up needs {num_warmup} before a posterior exists")


def _summary(engine: Engine, ds, task, pos, out, asked, rows, labels, annotator, t_start: float, capacity: int) -> dict[str, Any]:
    has = engine.has_labels
    return {
        "final": {k: out[-1][k] for k in _METRICS}, "warmup_metrics": {k: out[0][k] for k in _METRICS},
        "best_test_loglik": float(np.nanmax([r["test_loglik"] for r in out])) if has else None,
        "timing": {"compile_s": engine.compile_s, "total_s": time.perf_counter() - t_start,
                   "total_update_s": float(sum(r["update_s"] for r in out)), "num_samples": engine.method.num_samples,
                   "capacity": capacity},
        "dataset": {**ds.summary(), "fingerprint": dataset_fingerprint(ds)}, "task": task.summary(), "method": engine.method.name,
        "num_params": engine.model.num_params, "asked": asked,
        "reliability": reliability(pos.test_p, task.test_y) if has else None, "environment": environment(),
        "labels": {"source": str(Path(labels).absolute()), "annotator": annotator, "num_answers": len(rows),
                   "num_equal": sum(r["answer"] == "equal" for r in rows), "num_skipped": sum(r["answer"] == "skip" for r in rows),
                   "posterior_digest": posterior_digest(pos.belief)},
    }


def _prepare(labels, annotator, settings, out_dir, overwrite: bool):
    """Read and check everything before the run directory exists: the answers, the
    settings, the target, the memory estimate, the dataset (fingerprint), every pair and
    the answers' order; returns (rows, config, dataset, task, engine)."""
    rows, meta = read_labels(labels, annotator=annotator)
    where = str(labels)
    posteriors = sorted({r.get("posterior") or r.get("annotator") or "" for r in rows})
    if len(posteriors) > 1:
        raise StoreError(f"{where}: answers of several annotators ({', '.join(posteriors)}), each with its own posterior; "
                         "pick one with --annotator")
    config = labels_config(meta, settings, where)
    check_target(out_dir, overwrite=overwrite)
    check_memory(config)
    ds = load_dataset(config.task.dataset, seed=config.task.dataset_seed, require_rewards=False)
    fp = meta.get("dataset_fingerprint")
    if fp and fp != dataset_fingerprint(ds):
        raise StoreError(f"{where}: the answers were given on another dataset than {config.task.dataset} as it is now "
                         f"(fingerprint {fp[:12]}…)")
    task = annotation_task(config, ds)
    _check_pairs(task, rows, where)
    _check_order(rows, task.warmup.size, config.budget, where)
    check_memory(config, int(task.states.shape[1]), task.max_len)
    return rows, config, ds, task, Engine(config, task)


def replay_labels(labels: str | os.PathLike, out_dir: str | os.PathLike, *, annotator: str | None = None,
                  settings: dict[str, Any] | None = None, overwrite: bool = False,
                  on_step: Callable[[dict[str, Any]], None] | None = None) -> Path:
    """Replay recorded answers into the run directory ``out_dir``; returns its path. Every
    input is checked before the directory is created (:func:`_prepare`), so a refusal
    leaves no run directory behind."""
    t_start = time.perf_counter()
    rows, config, ds, task, engine = _prepare(labels, annotator, settings, out_dir, overwrite)
    writer = RunWriter.open(out_dir, overwrite=overwrite, budget=config.budget)
    try:
        writer.write_config(config.to_dict())
        pos, out, asked = _replay_rows(engine, rows, on_step)
        if not pos.ready:
            raise StoreError(f"{labels}: {len(rows)} answers; the warm-up needs {engine.num_warmup} before a posterior exists")
        capacity = task.warmup.size + config.budget
        summary = _summary(engine, ds, task, pos, out, asked, rows, labels, annotator, t_start, capacity)
        title = f"{config.method.name} / {config.acquisition.name} on {ds.name} (human labels)"
        figure = (lambda path: plot_metrics(out, path, title=title)) if engine.has_labels else None
        writer.complete(config=config_record(config, task, engine.method), rows=out, columns=METRIC_COLUMNS, summary=summary,
                        posterior=posterior_arrays(pos.belief, engine.model, task, capacity), figure=figure)
    except BaseException as e:
        if writer.status != "complete":
            writer.fail(f"{type(e).__name__}: {e}")
        raise
    finally:
        writer.close()
    return writer.path
