"""Command-line interface (thin: parses flags, calls library functions, prints)."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any, Optional

import typer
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
    budget: int = typer.Option(60, help="Labels to query after warm-up (B)."),
    num_samples: Optional[int] = typer.Option(None, help="Models per acquisition/prediction M (default: method's, 100; ensemble 5)."),
    subspace_dim: int = typer.Option(200, help="PreferenceEKF subspace dimension d."),
    subspace: str = typer.Option("svd", help="Subspace construction: svd or random."),
    segment_length: int = typer.Option(50, help="Segment length L (SOAR uses whole trajectories)."),
    pool_size: Optional[int] = typer.Option(None, help="Query pool size (default 150000, capped by the data)."),
    test_size: Optional[int] = typer.Option(None, help="Test pairs (default 3000, capped by the data)."),
    warmup: int = typer.Option(8, help="Labelled warm-up pairs (0 allowed: random subspace)."),
    seed: int = typer.Option(0, help="Seed for everything."),
    hidden: str = typer.Option("64,64", help="Hidden layer widths, comma-separated."),
    activation: str = typer.Option("relu", help="relu, tanh, gelu, leaky_relu, swish."),
    oracle_beta: float = typer.Option(7.0, help="Synthetic annotator temperature β."),
    oracle_norm: str = typer.Option("zscore", help="Return normalisation before the annotator: zscore or minmax."),
    model_beta: Optional[float] = typer.Option(None, help="Model BT temperature (default 1/segment length)."),
    test_fraction: float = typer.Option(0.2, help="Fraction of trajectories held out for test pairs."),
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
            activation=activation, oracle_beta=oracle_beta, oracle_norm=oracle_norm, model_beta=model_beta, test_fraction=test_fraction, method_options=_parse_options(option),
            same_compute=same_compute,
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
