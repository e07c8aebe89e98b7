"""dvc.yaml lists, for every stage, each cfb_lib module its notebook imports (directly or through other
modules), so that editing a module re-runs exactly the stages that use it."""

import ast
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "cfb_lib"


def _imports(tree: ast.AST) -> set[str]:
    """cfb_lib modules named by the imports anywhere in `tree` (function-level imports included)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "cfb_lib":
            if node.module == "cfb_lib":
                found |= {a.name for a in node.names}
            else:
                found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "cfb_lib":
                    found.add(parts[1] if len(parts) > 1 else "__init__")
    return {m for m in found if (LIB / f"{m}.py").exists()}


def closure(path: Path) -> set[str]:
    todo, seen = list(_imports(ast.parse(path.read_text()))), set()
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += _imports(ast.parse((LIB / f"{m}.py").read_text()))
    return seen


def test_closure_follows_function_level_imports():
    assert {"rnd", "envs", "common", "__init__"} <= closure(LIB / "data.py")
    assert "evaluation" in closure(LIB / "planner.py")  # imported inside a function


def test_every_stage_lists_the_modules_its_notebook_uses():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert stages, "dvc.yaml has no stages"
    for name, stage in stages.items():
        stage = stage.get("do", stage)
        if name == "check":  # runs a module, not a notebook
            entry = "cfb_lib/check.py"
            assert entry in stage["deps"]
        else:
            entry = next(d for d in stage["deps"] if d.startswith("notebooks/"))
        needed = {f"cfb_lib/{m}.py" for m in closure(ROOT / entry)}
        missing = sorted(needed - set(stage["deps"]))
        assert not missing, f"stage {name!r}: dvc.yaml deps miss {missing} (imported by {entry})"
