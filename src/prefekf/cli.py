"""Command-line interface (thin: parses flags, calls library functions, prints)."""

from __future__ import annotations

import json
import logging
import re
import sys
from pathlib import Path
from typing import Any, Optional

import typer
from typer.core import TyperCommand
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, help="prefekf: active preference-based reward learning with subspace EKF.")
console = Console(stderr=True)

#: Errors that are the user's input, reported in one line (no traceback unless --debug).
def _user_errors() -> tuple[type[BaseException], ...]:
    from .config import ConfigError
    from .datasets import DatasetError
    from .queries import QueryError
    from .runs import RunDirError

    return (ConfigError, DatasetError, QueryError, RunDirError, FileNotFoundError, ValueError)


def _fail(e: BaseException, debug: bool) -> None:
    if debug:
        raise e
    console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=2)


def _parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"--option {it!r}: expected KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


@app.command()
def run(
    dataset: str = typer.Option("default", "--dataset", "-d", help="Built-in task name, a D4RL .hdf5 file, a Minari dataset dir or a SOAR task dir (detected)."),
    method: str = typer.Option("ekf", help="Posterior method: ekf, ensemble, dropout, laplace, llmcmc."),
    acquisition: str = typer.Option("infogain", help="infogain, disagreement, entropy or random."),
    selection: str = typer.Option("argmax", help="Pick the next query: argmax (the paper) or power (a draw ∝ score^power)."),
    selection_power: float = typer.Option(1.0, help="Exponent of --selection power."),
    budget: int = typer.Option(60, help="Labels to query after warm-up (B)."),
    num_samples: Optional[int] = typer.Option(None, help="Models per acquisition/prediction M (default: method's, 100; ensemble 5)."),
    subspace_dim: int = typer.Option(200, help="PreferenceEKF subspace dimension d."),
    subspace: str = typer.Option("svd", help="Subspace construction: svd or random."),
    segment_length: int = typer.Option(50, help="Segment length L (SOAR uses whole trajectories)."),
    pool_size: Optional[int] = typer.Option(None, help="Query pool size (default 150000, capped by the data)."),
    test_size: Optional[int] = typer.Option(None, help="Test pairs (default 3000, capped by the data)."),
    warmup: int = typer.Option(8, help="Labelled warm-up pairs (0 allowed: random subspace)."),
    seed: int = typer.Option(0, help="Seed for everything."),
    dataset_seed: int = typer.Option(0, help="Seed of a generated built-in dataset (fixed across run seeds by default)."),
    hidden: str = typer.Option("64,64", help="Hidden layer widths, comma-separated."),
    activation: str = typer.Option("relu", help="relu, tanh, gelu, leaky_relu, swish."),
    oracle_beta: float = typer.Option(7.0, help="Synthetic annotator temperature β."),
    oracle_norm: str = typer.Option("zscore", help="Return normalisation before the annotator: zscore or minmax."),
    model_beta: Optional[float] = typer.Option(None, help="Model BT temperature (default 1/segment length)."),
    test_split: str = typer.Option("pairs", help="Hold out test pairs (the paper) or whole trajectories: pairs or trajectories."),
    test_fraction: float = typer.Option(0.2, help="Fraction of trajectories held out (--test-split trajectories)."),
    option: list[str] = typer.Option([], "--option", "-o", help="Method option KEY=VALUE (e.g. n_linearize=3), repeatable."),
    same_compute: bool = typer.Option(False, "--same-compute", help="Baselines: gradient steps per update matched to the EKF update's cost on this machine."),
    out: Path = typer.Option(Path("runs/latest"), "--out", help="Run directory to write."),
    quiet: bool = typer.Option(False, help="No progress bar."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Run active preference-based reward learning and write a run directory."""
    from .config import RunConfig
    from .runs import run as run_fn

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        config = RunConfig(
            dataset=dataset, method=method, acquisition=acquisition, budget=budget, num_samples=num_samples,
            subspace_dim=subspace_dim, subspace=subspace, segment_length=segment_length, pool_size=pool_size,
            test_size=test_size, warmup=warmup, seed=seed, hidden=tuple(int(h) for h in hidden.split(",") if h.strip()),
            activation=activation, oracle_beta=oracle_beta, oracle_norm=oracle_norm, model_beta=model_beta, test_split=test_split, test_fraction=test_fraction, method_options=_parse_options(option),
            selection=selection, selection_power=selection_power,
            same_compute=same_compute, dataset_seed=dataset_seed,
        )
    except _user_errors() as e:
        _fail(e, debug)
        return

    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("test log-lik {task.fields[ll]}"), TimeElapsedColumn(), console=console, disable=quiet)
    with progress:
        bar = progress.add_task("preparing", total=budget + 1, ll="—")

        def on_ready(task):
            progress.update(bar, description=f"{method}/{acquisition}")

        def on_step(row):
            progress.update(bar, advance=1, ll=f"{row['test_loglik']:.4f}")

        try:
            result = run_fn(config, out, on_step=on_step, on_ready=on_ready)
        except _user_errors() as e:
            progress.stop()
            _fail(e, debug)
            return
    s = result.summary
    t = Table(title=f"{method} / {acquisition} on {s['dataset']['name']}", show_header=True)
    for c in ("", "test log-lik", "accuracy", "ECE", "Brier"):
        t.add_column(c)
    for name, m in (("after warm-up", s["warmup_metrics"]), (f"after {budget} labels", s["final"])):
        t.add_row(name, f"{m['test_loglik']:.4f}", f"{m['test_acc']:.3f}", f"{m['ece']:.3f}", f"{m['brier']:.3f}")
    Console().print(t)
    tim = s["timing"]
    Console().print(
        f"total {tim['total_s']:.1f} s · update {1e3 * tim['total_update_s'] / max(budget, 1):.1f} ms/label · "
        f"acquire {1e3 * tim['total_acquire_s'] / max(budget, 1):.0f} ms/label · compile {sum(tim['compile_s'].values()):.1f} s · "
        f"label flip rate {s['task']['label_flip_rate_test']:.3f}\nrun directory: {result.out_dir}"
    )


@app.command()
def datasets(
    generate: Optional[list[str]] = typer.Argument(None, help="Built-in tasks to generate and cache ('all' for every one)."),
    force: bool = typer.Option(False, help="Regenerate even if cached."),
    seed: int = typer.Option(0, help="Generator seed."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """List built-in tasks; with names, generate and cache them."""
    from .datasets import generate_builtin, list_builtin, load_dataset

    try:
        names = [b["name"] for b in list_builtin()]
        if generate:
            todo = names if "all" in generate else list(generate)
            for name in todo:
                path = generate_builtin(name, seed=seed, force=force)
                ds = load_dataset(name, seed=seed)
                s = ds.summary()
                Console().print(f"{name}: {s['num_trajectories']} trajectories, {s['num_states']} states, "
                                f"returns {s['return_min']:.1f} … {s['return_max']:.1f} → {path or '(in memory)'}")
            return
        t = Table(title="built-in tasks")
        for c in ("name", "description", "cached"):
            t.add_column(c)
        for b in list_builtin():
            t.add_row(b["name"], b.get("description", ""), "yes" if b.get("cached") else ("n/a" if b.get("cached") is None else "no"))
        Console().print(t)
    except _user_errors() as e:
        _fail(e, debug)


# ---------------------------------------------------------------------------- sweep / report

#: Options of ``sweep`` that take several values: ``--tasks a b c`` or repeated (seeds, methods and
#: acquisitions also comma-separated; tasks are not split, a path may hold a comma).
_MULTI = ("--tasks", "--seeds", "--methods", "--acquisitions", "--option", "-o", "--grid")
_NUMBER = re.compile(r"-\d")  # a negative number is a value, not an option


def _expand_multi(args: list[str]) -> list[str]:
    """``--tasks a b --seeds 0 1`` → ``--tasks a --tasks b --seeds 0 --seeds 1``: every
    non-option token after a multi-value option belongs to it (negative numbers too)."""
    out: list[str] = []
    current: str | None = None  # the multi-value option collecting values
    bare = False                # it has no value yet (left bare so click reports the error)
    for tok in args:
        is_opt = tok.startswith("-") and not _NUMBER.match(tok)
        if (is_opt or tok == "--") and bare:
            out.append(current)
        if tok == "--":
            current, bare = None, False
            out.append(tok)
        elif is_opt:
            name = tok.split("=", 1)[0]
            current = name if name in _MULTI else None
            bare = current is not None and "=" not in tok
            if not bare:
                out.append(tok)
        elif current is not None:
            out += [current, tok]
            bare = False
        else:
            out.append(tok)
    if bare:
        out.append(current)
    return out


class _MultiValueCommand(TyperCommand):
    def parse_args(self, ctx, args):  # noqa: D401 - click hook
        return super().parse_args(ctx, _expand_multi(list(args)))


def _split_values(items: Optional[list[str]]) -> Optional[list[str]]:
    if not items:
        return None
    return [v.strip() for it in items for v in it.split(",") if v.strip()]


def _parse_grid(items: list[str]) -> dict[str, list[Any]]:
    """``KEY=V1,V2`` or ``KEY=[JSON list]`` → ``{KEY: [values]}``; each value JSON-parsed
    where possible (``hidden=[[32,32],[64,64]]`` or ``hidden=32x32,64x64``)."""
    grid: dict[str, list[Any]] = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"--grid {it!r}: expected KEY=V1,V2,… or KEY=[JSON list]")
        k, v = it.split("=", 1)
        k = k.strip().replace("-", "_")
        try:
            vals = json.loads(v)
            if not isinstance(vals, list):
                vals = [vals]
        except json.JSONDecodeError:
            vals = []
            for part in v.split(","):
                part = part.strip()
                try:
                    vals.append(json.loads(part))
                except json.JSONDecodeError:
                    vals.append(part)
        if k == "hidden":
            vals = [[int(h) for h in str(x).split("x")] if isinstance(x, str) else ([x] if isinstance(x, int) else x) for x in vals]
        grid.setdefault(k, []).extend(vals)
    return grid


@app.command(cls=_MultiValueCommand)
def sweep(
    tasks: Optional[list[str]] = typer.Option(None, "--tasks", help="Tasks: built-in names ('default' = the default task) or dataset paths. Several values: --tasks a b c."),
    seeds: Optional[list[str]] = typer.Option(None, "--seeds", help="Seeds: --seeds 0 1 2, or a range 0-11."),
    methods: Optional[list[str]] = typer.Option(None, "--methods", help="Methods: ekf ensemble dropout laplace llmcmc."),
    acquisitions: Optional[list[str]] = typer.Option(None, "--acquisitions", help="Acquisitions (default infogain); random is added unless --no-random."),
    include_random: Optional[bool] = typer.Option(None, "--random/--no-random", help="Add random querying to the grid (default: yes)."),
    preset_name: Optional[str] = typer.Option(None, "--preset", help="Start from a preset: main, acquisition, same-m, same-compute, no-warmup, scaling-m, scaling-params, subspace-ablation, calibration, soar."),
    paper_scale: Optional[bool] = typer.Option(None, "--paper-scale/--small-scale", help="Preset at the paper's scale (12 seeds, budget 60, pool 150000, test 3000) instead of the small CPU scale."),
    spec: Optional[Path] = typer.Option(None, "--spec", help="Sweep file (.toml, .yaml or .json); flags override it."),
    soar_root: Optional[Path] = typer.Option(None, help="SOAR root for the soar preset (default ../shared/data/soar)."),
    grid: Optional[list[str]] = typer.Option(None, "--grid", help="Extra axis KEY=V1,V2,… over any run setting, e.g. num_samples=5,15 or hidden=32x32,64x64 or method_options.update_steps=20,420."),
    budget: Optional[int] = typer.Option(None, help="Labels per run (B)."),
    num_samples: Optional[int] = typer.Option(None, help="Models per acquisition/prediction M."),
    subspace_dim: Optional[int] = typer.Option(None, help="PreferenceEKF subspace dimension d."),
    subspace: Optional[str] = typer.Option(None, help="Subspace construction: svd or random."),
    segment_length: Optional[int] = typer.Option(None, help="Segment length L."),
    pool_size: Optional[int] = typer.Option(None, help="Query pool size."),
    test_size: Optional[int] = typer.Option(None, help="Test pairs."),
    warmup: Optional[int] = typer.Option(None, help="Labelled warm-up pairs."),
    hidden: Optional[str] = typer.Option(None, help="Hidden layer widths, comma-separated."),
    activation: Optional[str] = typer.Option(None, help="relu, tanh, gelu, leaky_relu, swish."),
    oracle_beta: Optional[float] = typer.Option(None, help="Synthetic annotator temperature β."),
    oracle_norm: Optional[str] = typer.Option(None, help="zscore or minmax."),
    model_beta: Optional[float] = typer.Option(None, help="Model BT temperature."),
    test_split: Optional[str] = typer.Option(None, help="pairs (the paper) or trajectories."),
    test_fraction: Optional[float] = typer.Option(None, help="Fraction of trajectories held out (--test-split trajectories)."),
    selection: Optional[str] = typer.Option(None, help="argmax (the paper) or power."),
    selection_power: Optional[float] = typer.Option(None, help="Exponent of --selection power."),
    option: Optional[list[str]] = typer.Option(None, "--option", "-o", help="Method option KEY=VALUE for every method that has it (e.g. update_steps=20)."),
    same_compute: Optional[bool] = typer.Option(None, "--same-compute/--no-same-compute", help="Baselines: gradient steps per update matched to the EKF update's cost on the machine running each run."),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (default: start a local Ray instance)."),
    backend: str = typer.Option("ray", help="ray, or serial (in this process, one run at a time)."),
    num_cpus: Optional[int] = typer.Option(None, help="CPUs of the local Ray instance (default: all)."),
    cpus_per_run: float = typer.Option(1.0, help="Ray CPUs reserved per run."),
    max_retries: int = typer.Option(1, help="Ray retries of a run whose worker process died."),
    jax_cache: Optional[Path] = typer.Option(None, help="Folder for JAX's persistent compilation cache shared by the runs (faster small runs; smaller reported compile times)."),
    out: Path = typer.Option(..., "--out", help="RESULTS_DIR: run directories go to RESULTS_DIR/runs/."),
    dry_run: bool = typer.Option(False, help="List the planned runs and exit."),
    quiet: bool = typer.Option(False, help="No progress display."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Run a grid of runs (tasks × seeds × methods × acquisitions × …) on Ray; resumable.

    Random querying is part of the grid by default: --methods ekf gives an InfoGain and a random run per task and seed (--no-random to leave it out).

    Re-running the same command skips complete runs and redoes incomplete ones. Run directories: RESULTS_DIR/runs/; failures: RESULTS_DIR/failures.json (exit code 1).
    """
    from . import sweeps

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        base: dict[str, Any] = {k: v for k, v in dict(
            budget=budget, num_samples=num_samples, subspace_dim=subspace_dim, subspace=subspace,
            segment_length=segment_length, pool_size=pool_size, test_size=test_size, warmup=warmup,
            activation=activation, oracle_beta=oracle_beta, oracle_norm=oracle_norm, model_beta=model_beta,
            test_split=test_split, test_fraction=test_fraction, selection=selection, selection_power=selection_power,
            same_compute=same_compute).items() if v is not None}
        if hidden is not None:
            base["hidden"] = [int(h) for h in hidden.split(",") if h.strip()]
        seed_list = sweeps.parse_seeds(_split_values(seeds)) if seeds else None
        spec_obj = sweeps.resolve_spec(
            preset_name=preset_name, paper_scale=paper_scale, spec_file=spec, soar_root=soar_root,
            tasks=[t for t in (tasks or [])] or None, seeds=seed_list, methods=_split_values(methods),
            acquisitions=_split_values(acquisitions), include_random=include_random, base=base,
            grid=_parse_grid(grid or []), method_options=_parse_options(option or []))
        if dry_run:
            planned = sweeps.plan(spec_obj)
            for p in planned:
                state = "complete" if sweeps.is_complete(out / sweeps.RESULTS_SUBDIR / p.run_id) else "todo"
                Console().print(f"{state:9s} {p.run_id}", highlight=False, soft_wrap=True)
            Console().print(f"{len(planned)} runs: {sweeps.spec_summary(spec_obj)}", highlight=False, soft_wrap=True)
            return
        result = sweeps.run_sweep(spec_obj, out, backend=backend, address=address, num_cpus=num_cpus,
                                  cpus_per_run=cpus_per_run, max_retries=max_retries, jax_cache=jax_cache,
                                  show_progress=not quiet)
    except _user_errors() as e:
        _fail(e, debug)
        return
    c = result.counts
    Console().print(f"sweep {spec_obj.name}: {c['planned']} runs · {c['done']} done · {c['skipped']} skipped (complete) · "
                    f"{c['failed']} failed → {result.out}", highlight=False, soft_wrap=True)
    if result.failures:
        for f in result.failures[:5]:
            last = f["error"].strip().splitlines()[-1] if f["error"].strip() else "?"
            console.print(f"[red]failed[/] {f['run_id']}: {last}", highlight=False, soft_wrap=True)
        console.print(f"tracebacks in {result.out / 'failures.json'}", highlight=False)
        raise typer.Exit(code=1)


@app.command()
def report(
    results_dir: Path = typer.Argument(..., help="RESULTS_DIR of a sweep (or any folder of run directories)."),
    n_resamples: int = typer.Option(10000, help="Bootstrap resamples for CIs and tests."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Aggregate the runs under RESULTS_DIR: statistics, figures and report.md."""
    from .report import make_report

    try:
        path = make_report(results_dir, n_resamples=n_resamples)
    except _user_errors() as e:
        _fail(e, debug)
        return
    Console().print(f"report: {path}", highlight=False, soft_wrap=True)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
