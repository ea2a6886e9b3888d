"""The layout keeps its promises (docs/architecture.md): every module lives in a layer
folder, no module imports from a layer above its own, every folder and module is in the
architecture document, modules and functions stay small, and comments cite the paper or
the repo's own docs, never a file outside the repository."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "prefekf"
DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"

#: Layer folders, bottom to top; a module may import from its own layer and the ones below.
LAYERS = [
    ("common", {"common"}),
    ("maths", {"maths"}),
    ("data", {"data"}),
    ("methods", {"posteriors"}),
    ("learning", {"learning"}),
    ("experiments", {"experiments"}),
    ("tools", {"app", "offline_rl"}),
    ("cli", {"cli"}),
]
RANK = {folder: i for i, (_, folders) in enumerate(LAYERS) for folder in folders}
#: The only modules outside a layer folder: the package's entry points and the old-path table.
TOP_LEVEL = {"__init__.py": len(LAYERS), "__main__.py": len(LAYERS), "_moved.py": 0}
MODULES = sorted(SRC.rglob("*.py"))


def _layer(path: Path) -> int:
    rel = path.relative_to(SRC)
    return TOP_LEVEL[rel.name] if len(rel.parts) == 1 else RANK[rel.parts[0]]


def _imported_tops(path: Path) -> set[str]:
    """The first folder under ``prefekf`` of every module ``path`` imports (or the
    top-level module's name)."""
    tree = ast.parse(path.read_text())
    package = list(path.relative_to(SRC).parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1] if node.level > 1 else package
                mod = base + (node.module.split(".") if node.module else [])
                out |= {mod[0]} if mod else {a.name for a in node.names}
            elif node.module and node.module.startswith("prefekf."):
                out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("prefekf.")}
    return {t.removesuffix(".py") for t in out}


def test_every_module_is_in_a_layer_folder():
    stray = [p.name for p in SRC.glob("*.py") if p.name not in TOP_LEVEL]
    assert not stray, f"modules outside a layer folder: {stray} (move them into one of {sorted(RANK)})"
    folders = {p.name for p in SRC.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(RANK), f"folders without a layer: {sorted(folders - set(RANK))}; layers without a folder: {sorted(set(RANK) - folders)}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(SRC)))
def test_no_module_imports_from_a_layer_above_it(path):
    own = _layer(path)
    for top in _imported_tops(path):
        if top in ("__init__", "_moved") or (top + ".py") in TOP_LEVEL:
            continue
        assert top in RANK, f"{path.relative_to(SRC)} imports {top!r}, which is not a layer folder"
        assert RANK[top] <= own, f"{path.relative_to(SRC)} ({LAYERS[own][0] if own < len(LAYERS) else 'package'}) imports {top} ({LAYERS[RANK[top]][0]})"


def test_the_architecture_document_names_every_folder_and_module():
    text = DOC.read_text()
    folders = sorted({str(p.parent.relative_to(SRC)) + "/" for p in MODULES if p.parent != SRC})
    missing = [f for f in folders if f not in text]
    assert not missing, f"docs/architecture.md does not name the folders {missing}"
    modules = sorted({p.stem for p in MODULES if p.stem not in ("__init__", "__main__")})
    missing = [m for m in modules if f"{m}.py" not in text and f"{m}/" not in text]
    assert not missing, f"docs/architecture.md does not name the modules {missing}"


def _long_functions(path: Path, limit: int = 80) -> list[str]:
    """Functions longer than ``limit`` lines, docstring excluded."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str):
                body = body[1:]
            if body and body[-1].end_lineno - body[0].lineno + 1 > limit:
                out.append(f"{node.name} ({body[-1].end_lineno - body[0].lineno + 1} lines)")
    return out


def test_modules_and_functions_stay_small_and_cite_the_paper_not_outside_files():
    long = {str(p.relative_to(SRC)): n for p in MODULES if (n := len(p.read_text().splitlines())) > 450}
    assert not long, long
    long_fns = {str(p.relative_to(SRC)): f for p in MODULES if (f := _long_functions(p))}
    assert not long_fns, long_fns
    spec = [str(p.relative_to(SRC)) for p in MODULES if "SPEC §" in p.read_text() or "../shared" in p.read_text()]
    assert not spec, spec
