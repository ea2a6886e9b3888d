"""``prefekf label`` and ``prefekf offline-rl``: use a learned reward."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from .common import console, fail, out, parse_options, quiet_third_party, user_errors

__all__ = ["label", "offline_rl"]


def label(
    run_dir: Path = typer.Argument(..., help="A complete reward-learning run directory (prefekf run)."),
    out_file: Path = typer.Option(..., "--out", help="The relabelled D4RL-schema .hdf5 file to write (never the dataset read, nor a file in the run directory)."),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="Dataset to relabel: built-in name or D4RL .hdf5 (default: the run's own)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out, if an earlier `prefekf label` wrote it."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Relabel every transition with the run's learned reward (posterior mean, z-scored, clipped to ±10).

    The file keeps the dataset's actions, terminals, timeouts, next observations and infos/qpos, infos/qvel; its attributes record the run's config, method, commit, date, the transform and the reference scores.

    Relabelling the run's own dataset checks that it is still the data the run learned from (the fingerprint in its summary.json) and refuses otherwise.
    """
    from ..offline_rl.relabel import relabel

    quiet_third_party()
    try:
        path = relabel(run_dir, out_file, dataset=dataset, overwrite=overwrite)
    except user_errors() as e:
        fail(e, debug)
        return
    out.print(f"relabelled → {path}", highlight=False, soft_wrap=True)


def offline_rl(
    dataset: str = typer.Option(..., "--dataset", "-d", help="Built-in task name or D4RL .hdf5 file (with actions)."),
    reward: str = typer.Option(..., "--reward", help="gt, zero, a reward-learning run directory, or a relabelled .hdf5 file."),
    steps: int = typer.Option(1_000_000, min=1, help="IQL gradient steps."),
    eval_every: int = typer.Option(50_000, min=1, help="Steps between evaluations (one compiled lax.scan chunk)."),
    eval_episodes: int = typer.Option(5, min=1, help="Episodes per evaluation (deterministic policy)."),
    seed: int = typer.Option(0, min=0, help="IQL seed (initialisation, minibatches, evaluation resets)."),
    dataset_seed: int = typer.Option(0, min=0, help="Seed of a built-in dataset."),
    option: list[str] = typer.Option([], "--option", "-o", help="IQL option KEY=VALUE (e.g. lr_decay=actor, temperature=10)."),
    out_dir: Path = typer.Option(..., "--out", help="Run directory to write (refused if it holds anything else)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier run in --out (only the files prefekf wrote)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the incomplete run in --out from its last evaluation."),
    quiet: bool = typer.Option(False, help="No progress bar."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Train an IQL policy on a dataset with a ground-truth, zero or learned reward; evaluate it in the dataset's environment.

    Writes DIR/metrics.csv (step, return_mean, return_std, normalized_score), config.json, summary.json and policy.npz; a killed run continues with --resume.
    """
    from ..experiments.rundir import check_target
    from ..offline_rl.runner import OfflineRLConfig, run_offline_rl

    quiet_third_party()
    try:
        config = OfflineRLConfig(dataset=dataset, reward=reward, steps=steps, eval_every=eval_every, eval_episodes=eval_episodes,
                                 seed=seed, dataset_seed=dataset_seed, iql=parse_options(option))
        status = check_target(out_dir, overwrite=overwrite, resume=resume)
        if resume and status == "complete":
            console.print(f"{out_dir}: the run is already complete; nothing to do", highlight=False)
            return
    except user_errors() as e:
        fail(e, debug)
        return
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
                        TextColumn("· {task.fields[speed]} · score {task.fields[score]}"), TimeElapsedColumn(), console=console,
                        disable=quiet)
    with progress:
        bar = progress.add_task("loading", total=steps, speed="— steps/s", score="—")

        def on_phase(p: str) -> None:
            progress.update(bar, description=f"IQL ({reward if len(reward) < 24 else '…' + reward[-22:]})" if p == "training" else p)

        def on_eval(row: dict) -> None:
            s = row["normalized_score"]
            progress.update(bar, completed=row["step"], speed=f"{row['steps_per_s']:.0f} steps/s",
                            score=f"{s:.1f}" if s is not None else f"return {row['return_mean']:.0f}")

        try:
            result = run_offline_rl(config, out_dir, overwrite=overwrite, resume=resume, on_eval=on_eval, on_phase=on_phase)
        except user_errors() as e:
            progress.stop()
            fail(e, debug)
            return
    f = result.final
    score = "n/a" if f["normalized_score"] is None else f"{f['normalized_score']:.1f}"
    out.print(f"step {f['step']}: return {f['return_mean']:.1f} ± {f['return_std']:.1f} · normalised score {score} · "
              f"{result.summary['timing']['steps_per_s']:.0f} steps/s\nrun directory: {result.out_dir}", highlight=False)
