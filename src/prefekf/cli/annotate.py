"""``prefekf annotate`` (serve the annotation app), ``prefekf export-labels``, and the
``prefekf run --labels`` replay."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import typer

from .common import console, fail, out, parse_hidden, parse_options, quiet_third_party, run_setting_flags, user_errors

__all__ = ["annotate", "export_labels", "run_labels"]


def _errors() -> tuple[type[BaseException], ...]:
    from ..app import SessionError, StoreError

    return (*user_errors(), StoreError, SessionError)


@run_setting_flags
def annotate(
    settings: dict[str, Any],
    store: Path = typer.Option(..., "--store", help="SQLite file of the answers: created, or reopened to continue where it stopped."),
    option: list[str] = typer.Option([], "--option", "-o", help="Method option KEY=VALUE (as for prefekf run), repeatable."),
    host: str = typer.Option("127.0.0.1", help="Address to bind; anything but localhost requires an access token."),
    port: int = typer.Option(8765, min=0, max=65535, help="Port to serve on."),
    annotator: str = typer.Option("default", help="Annotator id of the page and of requests that name none ([A-Za-z0-9_-], ≤ 64)."),
    token: Optional[str] = typer.Option(None, help="Access token (default: none on localhost, a generated one otherwise)."),
    shared_posterior: bool = typer.Option(False, "--shared-posterior", help="One posterior and one budget for all annotators (default: one each)."),
    autopilot: bool = typer.Option(False, "--autopilot", help="Answer with the synthetic oracle (demos, tests)."),
    autopilot_think: float = typer.Option(1.0, min=0.0, help="Seconds the autopilot waits before each answer."),
    render: bool = typer.Option(True, "--render/--no-render", help="MuJoCo videos when the dataset has simulator states (else plots)."),
    speculate: bool = typer.Option(True, "--speculate/--no-speculate", help="Precompute the next query for the likely answers."),
    media_dir: Optional[Path] = typer.Option(None, help="Folder of rendered videos (default: the dataset cache's media/)."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Serve the annotation app: a person answers in the browser, the posterior learns after every answer.

    Answers go to --store (SQLite, one committed transaction per answer); restarting on the same store replays them
    and continues. Export them with `prefekf export-labels`, or make a run directory with `prefekf run --labels STORE`.
    Every refusal (a flag, a port in use, a store made otherwise) is one line, exit 2, and leaves the store as it was.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    quiet_third_party()
    from urllib.parse import quote

    from ..common.extras import require

    sock = None
    try:
        require("fastapi", "app", "prefekf annotate")
        uvicorn = require("uvicorn", "app", "prefekf annotate")
        from ..app import AnnotationSession, Media, create_app, start_autopilot
        from ..app.guard import bind_socket
        from ..app.records import check_annotator, dataset_fingerprint, image_annotation_config
        from ..app.server import LOCAL_HOSTS, access_token
        from ..learning.config import RunConfig
        from ..learning.image_task import check_image_method_early
        from ..data.datasets import load_dataset

        check_annotator(annotator)
        opts = parse_options(option)
        if "hidden" in settings:
            settings = {**settings, "hidden": parse_hidden(settings["hidden"], "--hidden")}
        config = RunConfig(**settings, **({"method_options": opts} if opts else {}))
        check_image_method_early(config)  # before the socket, the store and the dataset
        local = host in LOCAL_HOSTS
        token, warning = access_token(host, token)
        sock = bind_socket(host, port)  # before the dataset and the store: a bind failure touches nothing
        port = sock.getsockname()[1]
        console.print(f"loading {config.task.dataset}…", highlight=False)
        ds = load_dataset(config.task.dataset, seed=config.task.dataset_seed, require_rewards=False)
        config = image_annotation_config(config, ds, finetune_given="finetune_steps" in settings)
        media = Media(ds, dataset_fingerprint(ds), render=render, cache_dir=media_dir)
        if media.kind == "plot" and render:
            console.print(f"showing plots of the state features ({media.reason})", highlight=False)
        console.print("preparing queries and compiling the step functions…", highlight=False)
        session = AnnotationSession(config, store, annotator=annotator, shared_posterior=shared_posterior, speculate=speculate,
                                    dataset=ds, on_media=media.prerender,
                                    adopt_option_defaults="option_defaults" not in settings,
                                    adopt_selection=not {"selection", "selection_power"} & set(settings))
    except BaseException as e:
        if sock is not None:
            sock.close()
        from ..app.guard import ServeError

        if isinstance(e, (*_errors(), ServeError)):
            fail(e, debug)
            return
        raise
    try:
        for note in session.store.notes:
            console.print(f"note: {note}", highlight=False, soft_wrap=True)
        st = session.state()
        app = create_app(session, media, token=token)
        url = f"http://{host if local or host not in ('0.0.0.0', '::') else 'HOST'}:{port}/" + (f"?token={quote(token, safe='')}" if token else "")
        out.print(f"prefekf annotate: {ds.name}, {config.method.name}/{config.acquisition.name}, store {session.store.path} "
                  f"({st['num_answers']} / {st['budget']} answers of {annotator})\nopen {url}", highlight=False, soft_wrap=True)
        if warning:
            console.print(f"[yellow]warning:[/] {warning}", highlight=False)
        if autopilot:
            start_autopilot(session, annotator, think_s=autopilot_think)
        uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=[sock])
    finally:
        sock.close()
        session.close()
        media.close()


def export_labels(
    store: Path = typer.Argument(..., help="The annotation store (prefekf annotate --store)."),
    out_file: Path = typer.Option(..., "--out", help="File to write: never the store or its -wal/-shm/.lock files, nor a file in a run directory."),
    fmt: str = typer.Option("jsonl", "--format", help="jsonl, csv or uni-rlhf (.npz with indices_1, indices_2, labels; -1 = equal)."),
    annotator: Optional[str] = typer.Option(None, help="Only this annotator's answers (refused if it has none)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out, if it is an earlier export in the same format."),
    debug: bool = typer.Option(False, help="Show tracebacks."),
) -> None:
    """Export the recorded answers (undone ones left out); the store may be in use.

    An existing --out is replaced only with --overwrite, and only if it is an earlier export of the same format (a .jsonl or .csv of answer rows, a Uni-RLHF .npz); a store, a dataset, a run directory's file or any other file is refused and left untouched.
    """
    try:
        from ..app import export_labels as export

        n = export(store, out_file, fmt, annotator=annotator, overwrite=overwrite)
    except _errors() as e:
        fail(e, debug)
        return
    out.print(f"{n} answers → {out_file}", highlight=False)


def run_labels(labels: Path, out_dir: Path, *, annotator: Optional[str], settings: dict[str, Any], overwrite: bool, debug: bool) -> None:
    """``prefekf run --labels``: replay recorded answers into a run directory."""
    try:
        from ..app import replay_labels

        if "hidden" in settings:
            settings = {**settings, "hidden": parse_hidden(settings["hidden"], "--hidden")}
        path = replay_labels(labels, out_dir, annotator=annotator, settings=settings, overwrite=overwrite)
    except _errors() as e:
        fail(e, debug)
        return
    from ..experiments.rundir import read_run

    final = read_run(path).summary["final"]
    ll = final.get("test_loglik")
    out.print(f"replayed {labels} → run directory {path}" + (f" (test log-lik {ll:.4f})" if ll is not None else " (no test labels)"),
              highlight=False, soft_wrap=True)
