"""What every command shares: the consoles, one-line user errors, and the run-setting
flags generated from the config dataclasses (:mod:`prefekf.learning.config`), so each setting's
flag, help and default are written once, in its field."""

from __future__ import annotations

import functools
import inspect
import json
import logging
import typing
from typing import Any, Callable, Optional

import typer
from rich.console import Console

from ..common.fields import describe
from ..learning.config import FLAT_NAMES, SECTIONS

__all__ = ["console", "out", "fail", "user_errors", "run_setting_flags", "parse_options", "parse_hidden", "quiet_third_party"]

console = Console(stderr=True)   # progress, messages, errors
out = Console()                  # results


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors that are the user's input: reported in one line, exit 2 (``--debug`` shows
    the traceback)."""
    from ..common.extras import MissingExtraError
    from ..learning.config import ConfigError
    from ..data.datasets import DatasetError
    from ..experiments.rundir import RunDirError
    from ..data.pairs import QueryError

    return (ConfigError, DatasetError, QueryError, RunDirError, MissingExtraError)


def fail(e: BaseException, debug: bool, code: int = 2) -> None:
    if debug:
        raise e
    from rich.markup import escape

    console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=code)


def quiet_third_party() -> None:
    """Keep warnings that mean nothing to a user (JAX's CPU-only notice, Ray's start-up
    chatter, deprecation notices inside dependencies) off the terminal."""
    import os
    import warnings

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for name in ("jax._src.xla_bridge", "jax._src.compiler", "absl", "ray", "matplotlib"):
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", message=".*os.fork.*")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _leaf_settings() -> list[tuple[str, Any, Any, dict]]:
    """(flat name, annotation, default, metadata) of every run setting that has a flag."""
    by_path = {path: flat for flat, path in FLAT_NAMES.items()}
    leaves = [("budget", int, 60, {"help": "Labels to query after warm-up (B)."}),
              ("seed", int, 0, {"help": "Seed for everything (split, pairs, labels, initialisation, sampling)."})]
    for section, cls in SECTIONS.items():
        for name, tp, default, meta in describe(cls):
            if meta.get("cli", True):
                leaves.append((by_path[(section, name)], tp, default, dict(meta)))
    from ..posteriors import EKFConfig

    for name, tp, default, meta in describe(EKFConfig):
        if name in ("subspace_dim", "subspace"):  # the EKF's options with flags of their own
            leaves.append((name, tp, default, {**meta, "help": f"PreferenceEKF: {meta['help']} (= -o {name}=…)"}))
    return leaves


def _click_type(tp: Any) -> Any:
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin is tuple:
        return str
    if args and origin is not None:
        return _click_type(args[0])
    return tp if tp in (int, float, str, bool) else str


def run_setting_flags(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Add one ``--flag`` per run setting to a Typer command; the command receives the
    ones given on the command line as ``settings: dict`` (flat names → values; ``hidden``
    as its text, for :func:`parse_hidden` inside the command's error handling)."""
    leaves = _leaf_settings()
    sig = inspect.signature(fn)
    params = [p for p in sig.parameters.values() if p.name != "settings"]
    taken = {p.name for p in params}
    extra = []
    for name, tp, default, meta in leaves:
        if name in taken:
            continue
        ctype = _click_type(tp)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else ("auto" if default is None else str(default))
        choices = meta.get("choices")
        help_text = meta.get("help", "")
        if choices is not None:
            help_text += f" One of: {', '.join(choices() if callable(choices) else choices)}."
        decls = [f"{_flag(name)}/--no-{name.replace('_', '-')}"] if ctype is bool else [_flag(name)] + (["-d"] if name == "dataset" else [])
        extra.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[ctype],
                                       default=typer.Option(None, *decls, help=help_text, show_default=shown)))
    names = [e.name for e in extra]

    @functools.wraps(fn)
    def wrapper(**kwargs: Any) -> Any:
        given = {k: kwargs.pop(k, None) for k in names}
        settings = {k: v for k, v in given.items() if v is not None}
        return fn(settings=settings, **kwargs)

    own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in params]
    wrapper.__signature__ = sig.replace(parameters=extra + own)  # type: ignore[attr-defined]
    return wrapper


def parse_hidden(text: str, flag: str) -> tuple[int, ...]:
    """``"64,64"`` (or ``64x64``) → ``(64, 64)``; one-line error naming ``flag`` otherwise."""
    from ..learning.config import ConfigError

    parts = [p.strip() for p in str(text).replace("x", ",").split(",")]
    if not parts or any(not p.isdigit() or int(p) < 1 for p in parts):
        raise ConfigError(f"{flag} {text!r}: expected positive widths separated by commas, e.g. 64,64")
    return tuple(int(p) for p in parts)


def parse_options(items: list[str], flag: str = "--option") -> dict[str, Any]:
    """``KEY=VALUE`` items (VALUE JSON-parsed where possible; dotted keys nest:
    ``sgd.learning_rate=3e-3`` → ``{"sgd": {"learning_rate": 0.003}}``)."""
    from ..learning.config import ConfigError

    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it or not it.split("=", 1)[0].strip():
            raise ConfigError(f"{flag} {it!r}: expected KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            value = json.loads(v)
        except json.JSONDecodeError:
            value = v
        node = out
        parts = k.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{flag} {it!r}: {p} is both a value and a table")
        node[parts[-1]] = value
    return out
