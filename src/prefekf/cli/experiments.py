"""``prefekf sweep``, ``prefekf report`` and ``prefekf datasets``."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Optional

import typer
from rich.markup import escape
from rich.table import Table
from typer.core import TyperCommand

from .common import console, fail, out, parse_hidden, parse_options, quiet_third_party, run_setting_flags, user_errors

__all__ = ["sweep", "report", "datasets", "MultiValueCommand"]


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


class MultiValueCommand(TyperCommand):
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
            from ..learning.config import ConfigError

            raise ConfigError(f"--grid {it!r}: expected KEY=V1,V2,… or KEY=[JSON list]")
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
            vals = [list(parse_hidden(x, "--grid hidden")) if isinstance(x, str) else ([x] if isinstance(x, int) else x) for x in vals]
        grid.setdefault(k, []).extend(vals)
    return grid




@run_setting_flags
def sweep(
    settings: dict[str, Any],
    tasks: Optional[list[str]] = typer.Option(None, "--tasks", help="Tasks: built-in names ('default' = the default task) or dataset paths. Several values: --tasks a b c."),
    seeds: Optional[list[str]] = typer.Option(None, "--seeds", help="Seeds: --seeds 0 1 2, or a range 0-11."),
    methods: Optional[list[str]] = typer.Option(None, "--methods", help="Methods: ekf ensemble dropout laplace llmcmc."),
    acquisitions: Optional[list[str]] = typer.Option(None, "--acquisitions", help="Acquisitions (default infogain); random is added unless --no-random."),
    include_random: Optional[bool] = typer.Option(None, "--random/--no-random", help="Add random querying to the grid (default: yes)."),
    preset_name: Optional[str] = typer.Option(None, "--preset", help="Start from a preset: main, acquisition, same-m, same-compute, no-warmup, scaling-m, scaling-params, subspace-ablation, calibration, soar, pixels; or offline-rl (IQL on the runs of --reward-sweep)."),
    reward_sweep: Optional[Path] = typer.Option(None, "--reward-sweep", help="offline-rl preset: RESULTS_DIR of a reward-learning sweep whose runs' rewards train IQL (plus gt and zero per task and seed)."),
    iql_steps: Optional[int] = typer.Option(None, "--iql-steps", min=1, help="offline-rl preset: IQL steps per run (default 100000; paper scale 1000000)."),
    eval_every: Optional[int] = typer.Option(None, "--eval-every", min=1, help="offline-rl preset: steps between evaluations (default 10000; paper scale 50000)."),
    together: bool = typer.Option(False, "--together/--separate", help="offline-rl preset: train every reward and seed of a task as one vmapped program (one sweep job per task, for a GPU; numbers differ from separate runs by float rounding)."),
    paper_scale: Optional[bool] = typer.Option(None, "--paper-scale/--small-scale", help="Preset at the paper's scale (12 seeds, budget 60, pool 150000, test 3000) instead of the small CPU scale."),
    spec: Optional[Path] = typer.Option(None, "--spec", help="Sweep file (.toml, .yaml or .json); flags override it."),
    soar_root: Optional[Path] = typer.Option(None, help="Folder of SOAR task folders, for the soar preset (or $PREFEKF_SOAR_ROOT)."),
    grid: Optional[list[str]] = typer.Option(None, "--grid", help="Extra axis KEY=V1,V2,… over any run setting, e.g. num_samples=5,15 or hidden=32x32,64x64 or method_options.update_steps=20,420."),
    option: Optional[list[str]] = typer.Option(None, "--option", "-o", help="Method option KEY=VALUE for every method that has it (e.g. update_steps=20)."),
    address: Optional[str] = typer.Option(None, help="Ray cluster address (default: start a local Ray instance)."),
    backend: str = typer.Option("ray", help="ray, or serial (in this process, one run at a time)."),
    num_cpus: Optional[int] = typer.Option(None, help="CPUs of the local Ray instance (default: all)."),
    cpus_per_run: float = typer.Option(1.0, help="Ray CPUs reserved per run."),
    max_retries: int = typer.Option(1, help="Ray retries of a run whose worker process died."),
    jax_cache: Optional[Path] = typer.Option(None, help="Folder for JAX's persistent compilation cache shared by the runs (faster small runs; smaller reported compile times)."),
    out_dir: Path = typer.Option(..., "--out", help="RESULTS_DIR: run directories go to RESULTS_DIR/runs/."),
    dry_run: bool = typer.Option(False, help="List the planned runs and exit."),
    quiet: bool = typer.Option(False, help="No progress display."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Run a grid of runs (tasks × seeds × methods × acquisitions × …) on Ray; resumable.

    Random querying is part of the grid by default: --methods ekf gives an InfoGain and a random run per task and seed (--no-random to leave it out).

    Re-running the same command skips complete runs and resumes incomplete ones from their last label. Run directories: RESULTS_DIR/runs/; failures: RESULTS_DIR/failures.json (exit code 1).
    """
    from ..experiments import sweeps
    from ..experiments.rundir import run_status

    quiet_third_party()
    if preset_name == "offline-rl" or reward_sweep is not None:
        _offline_rl_sweep(reward_sweep, out_dir, preset_name, paper_scale=bool(paper_scale), together=together, steps=iql_steps, eval_every=eval_every,
                          tasks=tasks, seeds=seeds, methods=methods, acquisitions=acquisitions, dry_run=dry_run, debug=debug,
                          run_kwargs=dict(backend=backend, address=address, num_cpus=num_cpus, cpus_per_run=cpus_per_run,
                                          max_retries=max_retries, jax_cache=jax_cache, show_progress=not quiet))
        return
    if together:
        from ..learning.config import ConfigError

        fail(ConfigError("--together trains IQL runs as one program: it goes with --preset offline-rl --reward-sweep DIR"), debug)
    try:
        base = dict(settings)
        for name in ("hidden", "encoder_channels"):  # comma-separated integers, as in prefekf run
            if name in base:
                base[name] = list(parse_hidden(base[name], "--" + name.replace("_", "-")))
        seed_list = sweeps.parse_seeds(_split_values(seeds)) if seeds else None
        spec_obj = sweeps.resolve_spec(
            preset_name=preset_name, paper_scale=paper_scale, spec_file=spec, soar_root=soar_root, tasks=list(tasks or []) or None,
            seeds=seed_list, methods=_split_values(methods), acquisitions=_split_values(acquisitions), include_random=include_random,
            base=base, grid=_parse_grid(grid or []), method_options=parse_options(option or []))
        if dry_run:
            sweeps.check_results_dir(out_dir, backend=backend, cpus_per_run=cpus_per_run)  # what the real sweep checks first
            planned = sweeps.plan(spec_obj)
            for p in planned:
                state = run_status(out_dir / sweeps.RESULTS_SUBDIR / p.run_id) or "todo"
                out.print(f"{state:9s} {p.run_id}", highlight=False, soft_wrap=True)
            out.print(f"{len(planned)} runs: {sweeps.spec_summary(spec_obj)}", highlight=False, soft_wrap=True)
            return
        result = sweeps.run_sweep(spec_obj, out_dir, backend=backend, address=address, num_cpus=num_cpus, cpus_per_run=cpus_per_run,
                                  max_retries=max_retries, jax_cache=jax_cache, show_progress=not quiet)
    except user_errors() as e:
        fail(e, debug)
        return
    _print_counts(spec_obj.name, result)


def _print_counts(name: str, result: Any) -> None:
    c = result.counts
    out.print(f"sweep {name}: {c['planned']} runs · {c['done']} done · {c['skipped']} skipped (complete) · "
              f"{c['resumed']} resumed · {c['failed']} failed → {result.out}", highlight=False, soft_wrap=True)
    if result.failures:
        for f in result.failures[:5]:
            last = f["error"].strip().splitlines()[-1] if f["error"].strip() else "?"
            console.print(f"[red]failed[/] {escape(f['run_id'])}: {escape(last)}", highlight=False, soft_wrap=True)
        console.print(f"tracebacks in {result.out / 'failures.json'}", highlight=False)
        raise typer.Exit(code=1)


def _offline_rl_sweep(reward_sweep: Optional[Path], out_dir: Path, preset_name: Optional[str], *, paper_scale: bool, together: bool, steps, eval_every,
                      tasks, seeds, methods, acquisitions, dry_run: bool, debug: bool, run_kwargs: dict) -> None:
    from ..learning.config import ConfigError
    from ..experiments import sweeps
    from ..experiments.rundir import run_status
    from ..offline_rl.sweep import plan_offline_rl, run_offline_rl_sweep

    try:
        if preset_name not in (None, "offline-rl"):
            raise ConfigError(f"--reward-sweep goes with --preset offline-rl, not --preset {preset_name}")
        if reward_sweep is None:
            raise ConfigError("--preset offline-rl: give the reward-learning sweep's RESULTS_DIR with --reward-sweep DIR")
        planned = plan_offline_rl(reward_sweep, paper_scale=paper_scale, steps=steps, eval_every=eval_every,
                                  tasks=list(tasks or []) or None,
                                  seeds=sweeps.parse_seeds(_split_values(seeds)) if seeds else None,
                                  methods=_split_values(methods), acquisitions=_split_values(acquisitions))
        if dry_run:
            sweeps.check_results_dir(out_dir, backend=run_kwargs["backend"], cpus_per_run=run_kwargs["cpus_per_run"])
            for p in planned:
                state = run_status(out_dir / sweeps.RESULTS_SUBDIR / p.run_id) or "todo"
                out.print(f"{state:9s} {p.run_id}", highlight=False, soft_wrap=True)
            out.print(f"{len(planned)} offline-RL runs", highlight=False)
            return
        result = run_offline_rl_sweep(reward_sweep, out_dir, planned=planned, paper_scale=paper_scale, together=together, **run_kwargs)
    except user_errors() as e:
        fail(e, debug)
        return
    _print_counts("offline-rl", result)


def report(
    results_dir: Path = typer.Argument(..., help="RESULTS_DIR of a sweep (or any folder of run directories)."),
    n_resamples: int = typer.Option(10000, min=1, help="Bootstrap resamples for CIs and tests."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Aggregate the runs under RESULTS_DIR: statistics, figures and report.md."""
    from ..experiments.report import make_report

    quiet_third_party()
    try:
        path = make_report(results_dir, n_resamples=n_resamples)
    except user_errors() as e:
        fail(e, debug)
        return
    out.print(f"report: {path}", highlight=False, soft_wrap=True)


def datasets(
    generate: Optional[list[str]] = typer.Argument(None, help="Built-in tasks to generate and cache ('all' for every one)."),
    force: bool = typer.Option(False, help="Regenerate even if cached."),
    seed: int = typer.Option(0, min=0, help="Generator seed."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """List built-in tasks; with names, generate and cache them."""
    from ..data.datasets import generate_builtin, list_builtin, load_dataset

    quiet_third_party()
    try:
        names = [b["name"] for b in list_builtin()]
        if generate:
            todo = names if "all" in generate else list(generate)
            for name in todo:
                console.print(f"generating {name} (seed {seed})…", highlight=False)
                path = generate_builtin(name, seed=seed, force=force)
                s = load_dataset(name, seed=seed).summary()
                out.print(f"{name}: {s['num_trajectories']} trajectories, {s['num_states']} states, "
                          f"returns {s['return_min']:.1f} … {s['return_max']:.1f} → {path or '(in memory)'}", highlight=False)
            return
        t = Table(title=f"built-in tasks (seed {seed})")
        t.add_column("name", no_wrap=True, min_width=max(map(len, names)))  # a name is typed back whole: never cut
        for c in ("description", "cached", "reference build"):
            t.add_column(c)
        for b in list_builtin(seed=seed):
            ref = b.get("reference")
            shown = "—" if ref is None else {True: "yes", False: "no: " + ", ".join(ref["differs"]), None: ref["note"]}[ref["reference"]]
            t.add_row(b["name"], b.get("description", ""), {True: "yes", False: "no", None: "in memory"}[b.get("cached")], shown)
        out.print(t)
        console.print("reference build: whether the cached file holds the arrays the published results (BENCHMARKS.md, "
                      "docs/results) used; another MuJoCo build or CPU can simulate differently", highlight=False)
    except user_errors() as e:
        fail(e, debug)
