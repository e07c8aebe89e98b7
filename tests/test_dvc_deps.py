"""dvc.yaml lists, for every stage, each cfb_lib module its notebook imports (directly or through other
modules), so that editing a module re-runs exactly the stages that use it."""

from pathlib import Path

import pytest
import yaml

from cfb_lib import common

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "cfb_lib"


def closure(path: Path) -> set[str]:
    """The cfb_lib modules a file (a notebook or a module) uses, directly or through other modules."""
    return set(common.module_closure(common.imported_modules(path.read_text())))


def test_closure_follows_function_level_imports():
    assert {"rnd", "envs", "common", "__init__"} <= closure(LIB / "data.py")
    assert "common" in closure(LIB / "config.py")  # imported inside a function


def test_cfb_lib_has_no_import_cycle():
    """Every module's imports (function-level ones included) form a graph without cycles, so each module
    can be read and tested on top of the ones below it."""
    ids = {p.relative_to(LIB).with_suffix("").as_posix(): p for p in LIB.rglob("*.py") if p.name != "__init__.py"
           or p.parent != LIB}
    graph = {m: common.imported_modules(p.read_text()) - {"__init__", m} for m, p in ids.items()}
    assert {"fb/training", "td7/agent", "data"} <= set(graph)
    state: dict[str, str] = {}

    def visit(m: str, path: list[str]) -> None:
        if state.get(m) == "open":
            cycle = path[path.index(m):] + [m]
            raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
        if state.get(m) != "done":
            state[m] = "open"
            for n in sorted(graph[m]):
                visit(n, path + [m])
            state[m] = "done"

    for m in sorted(graph):
        visit(m, [])


def test_every_stage_lists_the_modules_its_notebook_uses():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert stages, "dvc.yaml has no stages"
    for name, stage in stages.items():
        stage = stage.get("do", stage)
        notebook = [d for d in stage["deps"] if d.startswith("notebooks/")]
        if notebook:
            entry = notebook[0]
        else:  # a stage that runs a module (check, collect): `sh tools/python -m cfb_lib.<module> ...`
            entry = "cfb_lib/" + stage["cmd"].split("-m cfb_lib.")[1].split()[0] + ".py"
            assert entry in stage["deps"], (name, entry)
        needed = {f"cfb_lib/{m}.py" for m in closure(ROOT / entry)}
        missing = sorted(needed - set(stage["deps"]))
        assert not missing, f"stage {name!r}: dvc.yaml deps miss {missing} (imported by {entry})"


def test_code_digest_follows_the_code_a_module_runs(scratch_lib):
    """A function used by the collection changes its digest; an unrelated module, a comment, a docstring or
    the layout do not."""
    base = common.code_digest(["data"])
    assert base == common.code_digest(["data"], lib=LIB)  # the copy holds the same code
    scratch_lib.edit("td7/nets", "    return x / x.abs()", "    return 2 * x / x.abs()")  # not imported by data
    scratch_lib.edit("data", '"""Reward-free exploration', '# a new comment\n"""Reward-free, exploration')
    scratch_lib.edit("rnd", "import dataclasses\n", "import dataclasses\n\n\n")
    assert common.code_digest(["data"]) == base
    scratch_lib.edit("envs", "\ndef ", "\ndef _new_helper():\n    return 1\n\n\ndef ")  # imported by data
    assert common.code_digest(["data"]) != base
    with pytest.raises(FileNotFoundError, match="no_such_module"):
        common.code_digest(["no_such_module"])


def test_record_deps_keeps_outputs_and_clears_a_code_only_change(tmp_path):
    """tools/dvc_record_deps.py: after an edit of a stage's code dependency, the stage is out of date; recording
    its dependencies makes `dvc repro --allow-missing --dry` skip it, also with its output deleted; the
    output's recorded hash stays the one of the original run, and so does a downstream stage's record of it
    (an output that differs in the workspace is never written into the lock)."""
    import subprocess
    import sys

    def run(*cmd):
        return subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True, text=True).stdout

    dvc = [sys.executable, "-m", "dvc"]
    run(*dvc, "init", "--no-scm", "-q")
    (tmp_path / "code.py").write_text("print('v1')\n")
    (tmp_path / "params.yaml").write_text("k: 1\n")
    (tmp_path / "dvc.yaml").write_text("stages:\n  s:\n    cmd: python -c \"open('out.txt', 'w').write('x')\"\n"
                                       "    deps: [code.py]\n    params: [k]\n    outs: [out.txt]\n"
                                       "  t:\n    cmd: python -c \"open('t.txt', 'w').write(open('out.txt').read())\"\n"
                                       "    deps: [out.txt]\n    outs: [t.txt]\n")
    run(*dvc, "repro", "-q")
    lock = yaml.safe_load((tmp_path / "dvc.lock").read_text())["stages"]
    (tmp_path / "code.py").write_text("print('v1')  # a comment\n")
    (tmp_path / "out.txt").write_text("another run's output")
    assert "Running stage 's'" in run(*dvc, "repro", "--allow-missing", "--dry")
    out = run(sys.executable, str(ROOT / "tools" / "dvc_record_deps.py"))
    assert "recorded the dependencies of s" in out
    new = yaml.safe_load((tmp_path / "dvc.lock").read_text())["stages"]
    assert new["s"]["outs"] == lock["s"]["outs"] and new["s"]["deps"] != lock["s"]["deps"]
    assert new["s"]["params"] == lock["s"]["params"] and new["t"] == lock["t"]
    (tmp_path / "out.txt").unlink()
    (tmp_path / "t.txt").unlink()
    assert "Running stage" not in run(*dvc, "repro", "--allow-missing", "--dry")
    with pytest.raises(subprocess.CalledProcessError):
        run(sys.executable, str(ROOT / "tools" / "dvc_record_deps.py"), "no_such_stage")


def test_the_families_are_packages_whose_init_only_hands_names_on():
    """fb and td7 are packages (no flat fb_*.py / td7_*.py modules); each package's __init__ holds only its
    docstring, imports and __all__, so its modules never need to import it (`common.imported_modules`), and
    every name in __all__ is there; no module exceeds 600 lines."""
    import ast
    import importlib

    assert not list(LIB.glob("fb_*.py")) and not list(LIB.glob("td7_*.py"))
    for package in ("fb", "td7"):
        init = LIB / package / "__init__.py"
        tree = ast.parse(init.read_text())
        for node in tree.body[1:]:  # after the docstring
            is_all = isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["__all__"]
            assert isinstance(node, (ast.Import, ast.ImportFrom)) or is_all, (package, ast.dump(node)[:80])
        mod = importlib.import_module(f"cfb_lib.{package}")
        assert all(hasattr(mod, name) for name in mod.__all__), package
        assert callable(mod.train)  # the training function, not the `training` module
    for p in LIB.rglob("*.py"):
        assert len(p.read_text().splitlines()) <= 600, p


def test_closure_and_digest_follow_modules_inside_packages(scratch_lib):
    """A package import reaches its modules; the digest names modules by their flat names, so it does not
    depend on whether a module is imported as `cfb_lib.td7.nets` or sits in a package at all."""
    assert {"td7/__init__", "td7/agent", "td7/lap", "td7/nets", "td7/training"} <= set(common.module_closure(["td7"]))
    assert common.imported_modules("from cfb_lib.td7 import nets") == {"__init__", "td7/__init__", "td7/nets"}
    assert common.imported_modules("from cfb_lib.fb.model import FBModel") == {"__init__", "fb/model"}
    assert common.imported_modules("import cfb_lib.td7.lap") == {"__init__", "td7/lap"}
    base = common.code_digest(["td7"])
    scratch_lib.edit("td7/nets", "    return x / x.abs()", "    return 2 * x / x.abs()")
    assert common.code_digest(["td7"]) != base


def test_record_deps_keeps_upstream_outputs_and_the_folders_that_hold_them():
    """`tools/dvc_record_deps.py` re-hashes code only: a dependency that is an upstream output, lies inside one,
    or is a folder holding one (a stage that depends on `data/datasets`) keeps its recorded hash."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("dvc_record_deps", ROOT / "tools" / "dvc_record_deps.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    outs = {"data/datasets/train.npz", "data/models/fb"}
    assert tool._inside("data/datasets/train.npz", outs)
    assert tool._inside("data/models/fb/seed0/model.pt", outs)
    assert tool._inside("data/datasets", outs)  # holds an upstream output
    assert not tool._inside("data/datasets_old", outs) and not tool._inside("cfb_lib/data.py", outs)
    assert not tool._inside("data/models/fb2", outs)
