"""The layout keeps its promises (docs/architecture.md): no module imports from a layer
above its own, no module is over ~450 lines, and comments cite the paper or the repo's
own docs, never a file outside the repository."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "prefekf"

#: Bottom to top; a module may import from its own layer and the ones below.
LAYERS = [
    ("maths", {"_fields", "_optional", "linalg", "models", "metrics", "acquisition", "stats", "kernels", "amortised", "reward_metrics"}),
    ("data", {"datasets", "queries", "oracles", "predictive"}),
    ("methods", {"posteriors"}),
    ("run", {"config", "task", "scoring", "schedule", "loop"}),
    ("experiments", {"experiments"}),
    ("tools", {"app", "offline_rl"}),
    ("cli", {"cli", "__init__", "__main__"}),
]
RANK = {name: i for i, (_, names) in enumerate(LAYERS) for name in names}


def _top(path: Path) -> str:
    rel = path.relative_to(SRC)
    return rel.parts[0].removesuffix(".py")


def _imported_tops(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    rel = path.relative_to(SRC)
    package = list(rel.parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1] if node.level > 1 else package
                mod = (base + (node.module.split(".") if node.module else []))
                top = mod[0] if mod else None
                if top is None:  # "from . import x" at the package root
                    out |= {a.name for a in node.names}
                else:
                    out.add(top)
            elif node.module and node.module.startswith("prefekf."):
                out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("prefekf.")}
    return {t.removesuffix(".py") for t in out}


MODULES = sorted(p for p in SRC.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(SRC)))
def test_no_module_imports_from_a_layer_above_it(path):
    own = _top(path)
    assert own in RANK, f"{own}: add it to a layer in tests/test_architecture.py and docs/architecture.md"
    for top in _imported_tops(path) - {own}:
        assert top in RANK, f"{path.name} imports unknown top-level module {top!r}"
        assert RANK[top] <= RANK[own], f"{path.relative_to(SRC)} ({LAYERS[RANK[own]][0]}) imports {top} ({LAYERS[RANK[top]][0]})"


def test_modules_stay_small_and_cite_the_paper_not_outside_files():
    long = {str(p.relative_to(SRC)): n for p in MODULES if (n := len(p.read_text().splitlines())) > 460}
    assert not long, long
    spec = [str(p.relative_to(SRC)) for p in MODULES if "SPEC §" in p.read_text() or "../shared" in p.read_text()]
    assert not spec, spec
