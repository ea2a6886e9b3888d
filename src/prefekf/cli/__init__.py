"""Command-line interface (thin: parses flags, calls library functions, prints)."""

from __future__ import annotations

import sys
from typing import Any

import typer
from typer.core import TyperGroup

from .annotate import annotate, export_labels
from .experiments import MultiValueCommand, datasets, report, sweep
from .offline_rl import label, offline_rl
from .run import run

__all__ = ["app", "main"]


def _base(name: str) -> type[BaseException]:
    """click's exception class ``name`` as Typer raises it (Typer may vendor its own click)."""
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == name)


_UsageError, _ClickException = _base("UsageError"), _base("ClickException")


class OneLineErrors(TyperGroup):
    """The command group, with a flag click refuses (``--budget 2.5``, an unknown option, a
    missing value) reported like every other bad input (architecture.md, "Conventions"):
    one ``error:`` line naming the flag, exit 2 — not a usage box. ``--help`` and the help
    shown for a bare ``prefekf`` are unchanged."""

    def main(self, args: Any = None, prog_name: Any = None, complete_var: Any = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _UsageError as e:
            if type(e).__name__ == "NoArgsIsHelpError":  # a bare `prefekf`: the help is already printed
                sys.exit(e.exit_code)
            _usage_error(e)
        except _ClickException as e:
            e.show()
            sys.exit(e.exit_code)
        except typer.Abort:
            print("Aborted!", file=sys.stderr)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


def _usage_error(e: Any) -> None:
    from rich.markup import escape

    from .common import console

    where = f" (see `{e.ctx.command_path} --help`)" if e.ctx is not None else ""
    message = " ".join(e.format_message().split())
    console.print(f"[bold red]error:[/] {escape(message)}{escape(where)}", highlight=False, soft_wrap=True)
    sys.exit(e.exit_code)


app = typer.Typer(cls=OneLineErrors, add_completion=False, no_args_is_help=True,
                  help="prefekf: active preference-based reward learning with subspace EKF.")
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
