"""The seams stay cut: the planning pipeline, the features and the checkpoint format do not import
the network module; problem definitions live below the solvers; finetune and policies do not
reach into the benchmarks."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _imports(rel: str) -> set[str]:
    """Modules ``rel`` imports at run time (``if TYPE_CHECKING:`` blocks are only annotations)."""
    tree = ast.parse((ROOT / rel).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            node.body = []
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


@pytest.mark.parametrize("rel", ["se3gym/generator/plan.py", "se3gym/generator/features.py",
                                 "se3gym/generator/checkpoint.py"])
def test_no_import_of_the_model(rel):
    assert not {m for m in _imports(rel) if m.startswith("se3gym.generator.model")}, rel


@pytest.mark.parametrize("rel", ["se3gym/generator/model.py", "se3gym/generator/data.py",
                                 "se3gym/generator/losses.py", "finetune/data.py"])
def test_limits_come_from_the_problem_module(rel):
    mods = _imports(rel)
    assert "se3gym.solvers.report" not in mods and "se3gym.problem" in mods, rel


def test_finetune_and_policies_do_not_import_the_bench():
    for top in ("finetune", "policies"):
        for py in (ROOT / top).glob("*.py"):
            assert not {m for m in _imports(str(py.relative_to(ROOT))) if m.startswith("se3gym.bench")}, py
