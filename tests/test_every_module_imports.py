"""Every module of the package imports (in the fast set, ``-m "not slow"``, too): a module
that only long end-to-end tests reach still fails fast when it breaks at import. The
entry points (``__main__``) run the command line when imported: they run here as
``python -m`` would, on ``--help``."""

from __future__ import annotations

import importlib
import runpy
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
MODULES = sorted(
    ".".join(p.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__")
    for p in (SRC / "prefekf").rglob("*.py")
    if p.name != "__main__.py"
)


def test_the_package_has_modules():
    assert len(MODULES) > 50 and "prefekf.learning.loop" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_module_imports(name):
    importlib.import_module(name)


@pytest.mark.parametrize("name", ["prefekf", "prefekf.cli"])
def test_python_dash_m_runs_the_command_line(name, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["prefekf", "--help"])
    with pytest.raises(SystemExit) as exit:
        runpy.run_module(name, run_name="__main__", alter_sys=False)
    assert exit.value.code == 0
    out = capsys.readouterr().out
    assert "run" in out and "annotate" in out and "sweep" in out
