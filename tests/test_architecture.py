"""DESIGN §1 import rules: stages never import sim, sim imports no stage."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "comatrack"
STAGES = ("perception", "memory", "planning")


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("stage", STAGES)
def test_stages_never_import_sim(stage):
    for path in (PACKAGE / stage).rglob("*.py"):
        bad = {m for m in imported_modules(path) if m.startswith("comatrack.sim")}
        assert not bad, f"{path.relative_to(PACKAGE)} imports {bad}"


def test_sim_imports_no_stage():
    for path in (PACKAGE / "sim").rglob("*.py"):
        bad = {m for m in imported_modules(path) if m.split(".")[:2] in [["comatrack", s] for s in (*STAGES, "learning")]}
        assert not bad, f"{path.relative_to(PACKAGE)} imports {bad}"
