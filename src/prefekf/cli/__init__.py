"""Command-line interface (thin: parses flags, calls library functions, prints)."""

from __future__ import annotations

import typer

from .annotate import annotate, export_labels
from .experiments import MultiValueCommand, datasets, report, sweep
from .offline_rl import label, offline_rl
from .run import run

__all__ = ["app", "main"]

app = typer.Typer(add_completion=False, no_args_is_help=True, help="prefekf: active preference-based reward learning with subspace EKF.")
app.command()(run)
app.command(cls=MultiValueCommand)(sweep)
app.command()(report)
app.command()(datasets)
app.command()(annotate)
app.command(name="export-labels")(export_labels)
app.command()(label)
app.command("offline-rl")(offline_rl)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
