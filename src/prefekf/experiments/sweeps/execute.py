"""Executing a sweep: every incomplete run, on Ray (local, or a cluster by address) or in
this process; resumable.

On (re-)start a sweep skips complete runs and *resumes* incomplete ones from their last
checkpoint (a killed process or worker loses at most the label in flight of each run).
Each run directory is written by :func:`prefekf.experiments.runner.run`, which locks it,
so two sweeps on one RESULTS_DIR cannot write the same run. ``backend="ray"`` runs one
Ray task per run (``num_cpus=cpus_per_run``); ``backend="serial"`` runs them one after
another in this process. A Python exception in a run is caught in the worker and returned
as its traceback; a crashed worker process (killed, out of memory) is retried by Ray
``max_retries`` times and then recorded as failed. Failures go to
``RESULTS_DIR/failures.json`` and never stop the sweep; ``RESULTS_DIR/sweep.json`` records
the spec, machine, date, Ray address and counts.

:func:`run_jobs` is the same machinery for any planned runs and any picklable
``execute(config_dict, out_dir, jax_cache) -> result dict`` (the offline-RL sweep,
:mod:`prefekf.offline_rl.sweep`, runs IQL with it); :func:`run_sweep` plans a
:class:`SweepSpec` and runs it with :func:`prefekf.experiments.runner.run`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import shutil
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ...common.extras import require
from ...learning.config import ConfigError, RunConfig, default_selection
from ..runner import environment
from ..rundir import RunDirError, is_complete, is_run_dir, read_json, write_json
from .plan import RESULTS_SUBDIR, PlannedRun, plan
from .recorded import recorded_image_defaults, with_recorded_defaults
from .spec import SweepSpec, spec_summary

__all__ = ["SweepResult", "check_results_dir", "run_sweep", "run_jobs", "Execute"]

#: ``execute(config_dict, out_dir, jax_cache) -> {"ok": bool, "seconds": float, "error": str, …}``; never raises.
Execute = Callable[[dict[str, Any], str, "str | None"], dict[str, Any]]


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns."""

    out: Path
    planned: list[Any]
    counts: dict[str, int]
    failures: list[dict[str, Any]]
    ray_address: str | None = None


def worker_outcome(job: Callable[[], dict[str, Any]], jax_cache: str | None = None) -> dict[str, Any]:
    """Run ``job`` (one sweep run, in a worker or in-process) and report how it went:
    ``{"ok", "seconds", "host", **job()}``, or ``"error"`` with the traceback — never
    raises an ``Exception``, so one failed run does not stop a sweep."""
    t0 = time.perf_counter()
    try:
        if jax_cache:
            import jax

            jax.config.update("jax_compilation_cache_dir", jax_cache)
        return {"ok": True, **job(), "seconds": time.perf_counter() - t0, "host": socket.gethostname()}
    except Exception:
        return {"ok": False, "seconds": time.perf_counter() - t0, "error": traceback.format_exc(),
                "host": socket.gethostname()}


def _execute(config_dict: dict[str, Any], out_dir: str, jax_cache: str | None = None, *,
             image_defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run one reward-learning config into ``out_dir`` (:func:`worker_outcome`) with the
    sweep folder's ``image_defaults`` (:func:`run_sweep`)."""
    def job() -> dict[str, Any]:
        from ..runner import run

        result = run(RunConfig.from_dict(config_dict), out_dir, resume=is_run_dir(out_dir), image_defaults=image_defaults)
        return {"test_loglik": result.final["test_loglik"]}

    return worker_outcome(job, jax_cache)


def _prepare_dataset(dataset: str, seed: int) -> str | None:
    """Generate (and cache) a built-in dataset once before its runs start, so concurrent
    runs of the same task and seed do not all generate it. Returns an error or None."""
    try:
        from ...data.datasets import load_dataset

        load_dataset(dataset, seed=seed)
        return None
    except Exception as e:  # the runs will fail with the same error, with a traceback
        return f"{type(e).__name__}: {e}"


class _Tracker:
    """Counts, failures, sweep.json / failures.json and the rich progress display."""

    def __init__(self, out: Path, spec: dict[str, Any], planned: list[Any], backend: str, show_progress: bool,
                 on_result: Callable[[Any, dict], None] | None):
        self.out, self.spec, self.planned, self.backend = out, spec, planned, backend
        self.on_result = on_result
        self.counts = {"planned": len(planned), "done": 0, "skipped": 0, "failed": 0, "running": 0, "resumed": 0}
        self.status: dict[str, str] = {}
        self.failures: list[dict[str, Any]] = []
        self.ray_address: str | None = None
        self.extra: dict[str, Any] = {}
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self.history = _previous_invocations(out / "sweep.json")
        self.progress = None
        if show_progress:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(TextColumn("[bold]sweep {task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("done {task.fields[done]} · running {task.fields[running]} · "
                                                "failed {task.fields[failed]} · skipped {task.fields[skipped]}"),
                                     TimeElapsedColumn(), console=Console(stderr=True))
            self.bar = self.progress.add_task(spec["name"], total=len(planned), done=0, running=0, failed=0, skipped=0)

    def __enter__(self):
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc):
        if self.progress is not None:
            self.progress.stop()
        self.write_sweep_json(finished=exc[0] is None)

    def refresh(self) -> None:
        if self.progress is not None:
            c = self.counts
            self.progress.update(self.bar, completed=c["done"] + c["skipped"] + c["failed"], done=c["done"],
                                 running=c["running"], failed=c["failed"], skipped=c["skipped"])

    def skip(self, p: PlannedRun) -> None:
        self.counts["skipped"] += 1
        self.status[p.run_id] = "skipped"
        self.refresh()

    def record(self, p: PlannedRun, res: dict[str, Any]) -> None:
        if res.get("ok"):
            self.counts["done"] += 1
            self.status[p.run_id] = "done"
        else:
            self.counts["failed"] += 1
            self.status[p.run_id] = "failed"
            self.failures.append({"run_id": p.run_id, "settings": p.settings, "config": p.config.to_dict(),
                                  "error": res.get("error", "unknown error"), "host": res.get("host"),
                                  "seconds": res.get("seconds")})
            write_json(self.out / "failures.json", self.failures)
        # after every run, so a long sweep's progress can be followed (and the counts
        # survive a killed driver)
        self.write_sweep_json(finished=False)
        if self.on_result is not None:
            self.on_result(p, res)
        self.refresh()

    def write_sweep_json(self, *, finished: bool) -> None:
        c = {k: v for k, v in self.counts.items() if k != "running"}
        d = {
            "name": self.spec["name"],
            "grid": self.spec["grid"],
            "spec": self.spec["spec"],
            "backend": self.backend,
            "ray_address": self.ray_address,
            "machine": environment(),
            "started": self.started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z") if finished else None,
            "status": "finished" if finished else "interrupted or running",
            "counts": c,
            **{k: v for k, v in self.spec.items() if k not in ("name", "grid", "spec")},  # the defaults it was made with
            **self.extra,
            "runs": [{"run_id": p.run_id, "settings": p.settings, "status": self.status.get(p.run_id, "pending")}
                     for p in self.planned],
            "history": self.history,
        }
        write_json(self.out / "sweep.json", d)


def check_results_dir(out: str | os.PathLike, *, backend: str = "ray", cpus_per_run: float = 1.0) -> Path:
    """What :func:`run_jobs` refuses before it starts (ConfigError naming the flag): an
    unknown backend, ``cpus_per_run`` ≤ 0, an ``out`` that is a file or a non-empty folder
    that is not a sweep's RESULTS_DIR. Changes nothing; returns ``out`` resolved. A dry
    run calls it too, so it plans only what the real sweep would run."""
    if backend not in ("ray", "serial"):
        raise ConfigError(f"backend={backend!r}: must be 'ray' or 'serial'")
    if cpus_per_run <= 0:
        raise ConfigError(f"cpus_per_run={cpus_per_run!r}: must be > 0")
    p = Path(out).expanduser().resolve()
    if p.exists() and not p.is_dir():
        raise ConfigError(f"--out {p}: exists and is not a directory")
    parent = next((a for a in p.parents if a.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ConfigError(f"--out {p}: {parent} is not a directory")
    if p.is_dir() and any(p.iterdir()) and not (p / "sweep.json").is_file() and not (p / RESULTS_SUBDIR).is_dir():
        raise ConfigError(f"--out {p}: not empty and not a sweep's RESULTS_DIR; nothing there is touched — choose another --out")
    return p


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    **kwargs: Any,
) -> SweepResult:
    """Run every incomplete run of ``spec`` into ``out`` (RESULTS_DIR) and return the counts
    (keyword arguments: :func:`run_jobs`). The runs on image data get the image defaults
    the folder was made with (sweep.json's ``image_defaults``; a folder without the record
    predates :data:`~prefekf.learning.image_config.ADDED_IMAGE_DEFAULTS`)."""
    spec = with_recorded_defaults(spec, Path(out))
    planned = plan(spec)
    table = recorded_image_defaults(Path(out))
    record = {"name": spec.name, "grid": spec_summary(spec), "spec": spec.to_dict(),
              "option_defaults": spec.base.get("option_defaults", RunConfig().method.option_defaults),
              "selection_defaults": {m: list(default_selection(m)) for m in spec.methods}, "image_defaults": table}
    return run_jobs(planned, out, record, execute=functools.partial(_execute, image_defaults=table), **kwargs)


def run_jobs(
    planned: list[Any],
    out: str | os.PathLike,
    spec_record: dict[str, Any],
    *,
    execute: Execute,
    backend: str = "ray",
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    max_retries: int = 1,
    worker_max_calls: int = 10,
    jax_cache: str | os.PathLike | None = None,
    show_progress: bool = True,
    on_result: Callable[[PlannedRun, dict], None] | None = None,
) -> SweepResult:
    """Run every incomplete planned run into ``out`` (RESULTS_DIR) and return the counts.

    Args:
        planned: runs with ``run_id`` (directory under ``RESULTS_DIR/runs/``), ``settings``
            and ``config`` (``to_dict()``; ``task.dataset`` / ``task.dataset_seed`` or
            ``dataset`` / ``dataset_seed`` name a built-in dataset to prepare once).
        spec_record: ``{"name", "grid" (one line), "spec" (dict)}`` for sweep.json.
        execute: runs one config into a directory (:data:`Execute`).
        backend: ``"ray"`` or ``"serial"`` (in this process, one run after another).
        address: Ray cluster address (``ray.init(address=...)``); None starts a local Ray
            instance with ``num_cpus`` CPUs (default: all), no dashboard, its temp files
            in a fresh ``/tmp/prefekf-ray-*`` folder removed afterwards.
        cpus_per_run: Ray CPUs reserved per run (the runs' concurrency = CPUs / this).
        max_retries: Ray retries of a run whose worker process died (crash, kill, out of
            memory) before it is recorded as failed; exceptions inside a run are not
            retried (they are deterministic) but recorded with their traceback.
        worker_max_calls: a Ray worker process is replaced after this many runs, which
            bounds memory growth from per-run JIT caches (0 = never).
        jax_cache: a folder for JAX's persistent compilation cache, shared by the runs
            (on a cluster: a path every node can write). Runs with the same shapes then
            compile once, which saves most of a small run's time — but later runs report
            smaller compile and total times, so leave it off for runtime comparisons.
        on_result: called with (run, result dict) after every executed run.
    """
    out = check_results_dir(out, backend=backend, cpus_per_run=cpus_per_run)
    cache = str(Path(jax_cache).expanduser().resolve()) if jax_cache else None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot create ({e.strerror})") from None
    (out / "failures.json").unlink(missing_ok=True)
    todo: list[PlannedRun] = []
    with _Tracker(out, spec_record, planned, backend, show_progress, on_result) as tr:
        for p in planned:
            d = out / RESULTS_SUBDIR / p.run_id
            if is_complete(d):
                tr.skip(p)
            else:
                if is_run_dir(d):
                    tr.counts["resumed"] += 1
                todo.append(p)
        tr.write_sweep_json(finished=False)
        if todo:
            if backend == "serial":
                _run_serial(todo, out, tr, cache, execute)
            else:
                _run_ray(todo, out, tr, execute, address=address, num_cpus=num_cpus, cpus_per_run=cpus_per_run,
                         max_retries=max_retries, worker_max_calls=worker_max_calls, jax_cache=cache)
        tr.counts["running"] = 0
    counts = {k: v for k, v in tr.counts.items() if k != "running"}
    return SweepResult(out, planned, counts, tr.failures, tr.ray_address)


def _previous_invocations(path: Path) -> list[dict[str, Any]]:
    """The invocation history kept in an existing sweep.json, plus that file's own entry."""
    try:
        old = read_json(path)
    except RunDirError:
        return []
    keep = ("name", "grid", "started", "finished", "status", "counts", "backend", "ray_address")
    return (list(old.get("history") or []) + [{k: old.get(k) for k in keep}])[-50:]


def _dataset_of(config: Any) -> tuple[str, int]:
    """The (dataset, dataset seed) a run's config names (a RunConfig's task, or the config itself)."""
    task = getattr(config, "task", config)
    return str(task.dataset), int(task.dataset_seed)


def _run_serial(todo: list[Any], out: Path, tr: _Tracker, jax_cache: str | None, execute: Execute) -> None:
    for p in todo:
        tr.counts["running"] = 1
        tr.refresh()
        res = execute(p.config.to_dict(), str(out / RESULTS_SUBDIR / p.run_id), jax_cache)
        tr.counts["running"] = 0
        tr.record(p, res)


def _run_ray(todo: list[Any], out: Path, tr: _Tracker, execute: Execute, *, address: str | None, num_cpus: int | None,
             cpus_per_run: float, max_retries: int, worker_max_calls: int, jax_cache: str | None) -> None:
    if address is None:
        # A private local instance: no token authentication (nothing else connects to it; a
        # token would be written to ~/.ray) and no usage statistics. Ray reads these on import.
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray = require("ray", "sweeps", "prefekf sweep on Ray (or pass --backend serial)")

    temp_dir = None
    pending: dict[Any, Any] = {}
    started_here = not ray.is_initialized()
    try:
        if started_here and address is None:
            # Short path: Ray's unix sockets live under it (length limit ~107 characters).
            temp_dir = tempfile.mkdtemp(prefix="prefekf-ray-", dir="/tmp" if os.path.isdir("/tmp") else None)
            # Bound to loopback: nothing outside this machine can reach the private instance, so
            # Ray's warning about disabled token authentication does not apply and is muted.
            logging.getLogger("ray._private.node").setLevel(logging.ERROR)
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, _temp_dir=temp_dir,
                     log_to_driver=False, configure_logging=False, _node_ip_address="127.0.0.1")
        elif started_here:
            env = {k: v for k, v in os.environ.items() if k.startswith("PREFEKF_")}
            try:
                ray.init(address=address, log_to_driver=False, configure_logging=False,
                         runtime_env={"env_vars": env} if env else None)
            except (ConnectionError, TimeoutError, RuntimeError, ValueError) as e:
                raise ConfigError(f"address={address!r}: cannot connect to a Ray cluster ({type(e).__name__}: {e})") from e
        ctx = ray.get_runtime_context()
        tr.ray_address = getattr(ctx, "gcs_address", None) or address or "local"
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        slots = max(1, int(cpus // cpus_per_run))
        tr.extra["ray"] = {"address": tr.ray_address, "cluster_cpus": cpus, "cpus_per_run": cpus_per_run,
                           "max_retries": max_retries, "nodes": len(ray.nodes())}
        tr.write_sweep_json(finished=False)
        prep = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries)(_prepare_dataset)
        run_remote = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries, retry_exceptions=False,
                                max_calls=worker_max_calls)(_execute_after)
        generated = _generated_builtin_names()
        prep_refs: dict[tuple[str, int], Any] = {}
        for p in todo:
            key = _dataset_of(p.config)
            if key[0] in generated and key not in prep_refs:
                prep_refs[key] = prep.remote(*key)
        # Ray queues a task when its arguments are ready: runs waiting on a dataset would
        # queue behind every run without one, and a sweep stopped midway would hold whole
        # tasks instead of whole seeds. With every dataset ready first the runs start in
        # plan order (seed-major; see :func:`.plan.plan`).
        _wait_all(ray, list(prep_refs.values()), tr)
        for p in todo:
            dep = prep_refs.get(_dataset_of(p.config))
            ref = run_remote.remote(dep, execute, p.config.to_dict(), str(out / RESULTS_SUBDIR / p.run_id), jax_cache)
            pending[ref] = p
        while pending:
            tr.counts["running"] = min(len(pending), slots)
            tr.refresh()
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                p = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:  # worker died more than max_retries times, or the task was cancelled
                    res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                tr.counts["running"] = min(len(pending), slots)
                tr.record(p, res)
    except BaseException:  # Ctrl-C or a driver error: stop the runs in flight
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        raise
    finally:
        if started_here and ray.is_initialized():
            ray.shutdown()
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


def _execute_after(_dependency: Any, execute: Execute, config_dict: dict[str, Any], out_dir: str,
                   jax_cache: str | None) -> dict[str, Any]:
    """``execute`` once ``_dependency`` (a dataset preparation, or None) is done."""
    return execute(config_dict, out_dir, jax_cache)


def _wait_all(ray: Any, refs: list[Any], tr: _Tracker) -> None:
    """Block until every ref is ready, refreshing the progress display meanwhile."""
    while refs:
        tr.refresh()
        _, refs = ray.wait(refs, num_returns=len(refs), timeout=1.0)


def _generated_builtin_names() -> set[str]:
    from ...data.datasets import list_builtin

    return {b["name"] for b in list_builtin() if b.get("kind") == "generated"}
