"""``prefekf run``: one run of active preference learning into a run directory."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .common import console, fail, out, parse_hidden, parse_options, quiet_third_party, run_setting_flags, user_errors

__all__ = ["run"]


def _first_use_note(dataset: str, seed: int) -> str:
    """'generating dataset' when a built-in MuJoCo task is not cached yet."""
    from ..data.datasets import builtin_cached

    cached = builtin_cached(dataset, seed=seed)
    if cached is False and _pixel_task(dataset):
        return "rendering frames (first use; cached afterwards)"
    return "generating dataset (first use; cached afterwards)" if cached is False else "loading dataset"


def _pixel_task(dataset: str) -> str | None:
    from ..data.datasets.mujoco_pixels import PIXEL_TASKS

    name = dataset.strip().lower()
    return name if name in PIXEL_TASKS else None


def _render_first(dataset: str, seed: int, progress: Any, bar: Any) -> None:
    """A built-in pixel task not cached yet is rendered here, with its progress on the bar."""
    from ..data.datasets import builtin_cached
    from ..data.datasets.mujoco_pixels import generate_pixel_task

    name = _pixel_task(dataset)
    if name is None or builtin_cached(name, seed=seed) is not False:
        return
    generate_pixel_task(name, seed=seed, progress=lambda done, total: progress.update(
        bar, description=f"rendering frames {done:,}/{total:,} (first use; cached afterwards)"))


def _config(settings: dict[str, Any], options: list[str], resume: Optional[Path]):
    from ..learning.config import ConfigError, RunConfig, config_from_dict
    from ..experiments.rundir import read_run

    if resume is not None:
        given = sorted(settings) + (["--option"] if options else [])
        if given:
            raise ConfigError(f"--resume continues {resume} with its recorded config; drop {', '.join('--' + g.replace('_', '-') for g in given)}")
        files = read_run(resume, require_complete=False)
        return config_from_dict(files.config, where=str(Path(resume) / "config.json"))
    opts = parse_options(options)
    for name in ("hidden", "encoder_channels"):  # comma-separated integers
        if name in settings:
            settings = {**settings, name: parse_hidden(settings[name], "--" + name.replace("_", "-"))}
    return RunConfig(**settings, **({"method_options": opts} if opts else {}))


@run_setting_flags
def run(
    settings: dict[str, Any],
    option: list[str] = typer.Option([], "--option", "-o", help="Method option KEY=VALUE (e.g. n_linearize=3, sgd.learning_rate=3e-3), repeatable."),
    out_dir: Path = typer.Option(Path("runs/latest"), "--out", help="Run directory to write (created; refused if it holds anything else)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier run in --out (only the files prefekf wrote)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the incomplete run in this directory with its recorded config."),
    labels: Optional[Path] = typer.Option(None, "--labels", help="Replay recorded answers (a prefekf annotate store, or its .jsonl/.csv export) with their recorded settings instead of the synthetic annotator."),
    annotator: Optional[str] = typer.Option(None, "--annotator", help="With --labels: whose answers (a store of several annotators)."),
    quiet: bool = typer.Option(False, help="No progress bar."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Run active preference-based reward learning and write a run directory.

    A second identical command refuses to touch the finished run (pass --overwrite to
    replace it); a killed run continues with --resume DIR to the same final metrics.
    """
    from ..experiments.memory import check_memory
    from ..experiments.rundir import check_target
    from ..experiments.runner import NonFiniteMetricError, run as run_fn
    from ..learning.image_task import check_image_method_early

    quiet_third_party()
    if labels is not None:
        from .annotate import run_labels

        return run_labels(labels, out_dir, annotator=annotator, settings=settings, overwrite=overwrite, debug=debug)
    try:
        config = _config(settings, option, resume)
        target = resume if resume is not None else out_dir
        status = check_target(target, overwrite=overwrite, resume=resume is not None)
        if resume is not None and status == "complete":
            console.print(f"{target}: the run is already complete; nothing to do", highlight=False)
            return
        check_memory(config)  # before the progress display: a network that cannot fit is one line
        check_image_method_early(config)  # before a built-in pixel task is rendered (_render_first)
        first = _first_use_note(config.task.dataset, config.task.dataset_seed)
    except user_errors() as e:
        fail(e, debug)
        return
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("test log-lik {task.fields[ll]}"), TimeElapsedColumn(), console=console, disable=quiet)
    label = f"{config.method.name}/{config.acquisition.name}"
    with progress:
        bar = progress.add_task(first, total=config.budget + 1, ll="—")

        def on_phase(phase: str) -> None:
            text = first if phase == "loading dataset" else (label if phase == "querying" else phase + "…")
            progress.update(bar, description=text)

        def on_step(row: dict[str, Any]) -> None:
            progress.update(bar, completed=row["step"] + 1, ll=f"{row['test_loglik']:.4f}")

        try:
            _render_first(config.task.dataset, config.task.dataset_seed, progress, bar)
            result = run_fn(config, target, overwrite=overwrite, resume=resume is not None, on_step=on_step, on_phase=on_phase)
        except user_errors() as e:
            progress.stop()
            fail(e, debug)
            return
        except NonFiniteMetricError as e:
            progress.stop()
            fail(e, debug, code=1)
            return
    _print_summary(result, config)


def _print_summary(result: Any, config: Any) -> None:
    s = result.summary
    t = Table(title=f"{config.method.name} / {config.acquisition.name} on {s['dataset']['name']}", show_header=True)
    for c in ("", "test log-lik", "accuracy", "ECE", "Brier"):
        t.add_column(c)
    for name, m in (("after warm-up", s["warmup_metrics"]), (f"after {config.budget} labels", s["final"])):
        t.add_row(name, f"{m['test_loglik']:.4f}", f"{m['test_acc']:.3f}", f"{m['ece']:.3f}", f"{m['brier']:.3f}")
    out.print(t)
    tim, b = s["timing"], max(config.budget, 1)
    flips = s["task"]["label_flip_rate_test"]
    out.print(f"total {tim['total_s']:.1f} s · update {1e3 * tim['total_update_s'] / b:.1f} ms/label · "
              f"acquire {1e3 * tim['total_acquire_s'] / b:.0f} ms/label · compile {sum(tim['compile_s'].values()):.1f} s · "
              f"label flip rate {'n/a' if flips is None else f'{flips:.3f}'}\nrun directory: {result.out_dir}", highlight=False)
