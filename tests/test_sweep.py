"""The Ray sweep: the pipeline read from dvc.yaml, dependency order, failures, re-runs, and DVC's records."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cfb_lib import sweep

ROOT = Path(__file__).resolve().parents[1]


def test_items_come_from_dvc_yaml_in_dependency_order():
    items = sweep.load_items(ROOT)
    seeds = yaml.safe_load((ROOT / "params.yaml").read_text())["seeds"]
    contexts = yaml.safe_load((ROOT / "params.yaml").read_text())["contexts"]
    assert set(items) == {"check", "data", "cfb", "dataset_size", "results", *(f"collect@{c}" for c in contexts),
                          *(f"{s}@{i}" for s in ("fb", "classifiers", "td7") for i in seeds)}
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert items["check"].cmd == stages["check"]["cmd"]  # the same command DVC runs
    assert items["fb@0"].cmd == stages["fb"]["do"]["cmd"].replace("${item}", "0")
    assert set(items["fb@0"].after) == {"check", "collect@train"}  # train.npz only: a new context keeps FB
    assert {f"collect@{c}" for c in contexts} <= set(items["classifiers@0"].after)
    assert items["td7@0"].persist == ["data/models/td7/seed0"] and items["fb@0"].persist == []
    assert {"fb@0", "classifiers@0"} <= set(items["cfb"].after) and "td7@0" in items["results"].after
    assert {"fb@0", "td7@0"} <= set(items["dataset_size"].after)
    order = sweep.topological(items)
    for n, it in items.items():
        assert all(order.index(m) < order.index(n) for m in it.after)


def test_a_dependency_cycle_is_refused():
    a = sweep.Item("a", "true", ["b.txt"], ["a.txt"], after=["b"])
    b = sweep.Item("b", "true", ["a.txt"], ["b.txt"], after=["a"])
    with pytest.raises(ValueError, match="cycle"):
        sweep.topological({"a": a, "b": b})


def _dvc(cwd, *args):
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "DVC_NO_ANALYTICS": "1"})


@pytest.fixture()
def tiny_repo(tmp_path):
    """A three-stage DVC project: `bad` fails, `after_bad` depends on it, `good` is independent."""
    (tmp_path / "params.yaml").write_text("runtime: {threads: 1}\n")
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {
        "good": {"cmd": "echo good > good.txt", "outs": [{"good.txt": {"cache": False}}]},
        "bad": {"cmd": "echo 'something broke' && exit 3", "outs": [{"bad.txt": {"cache": False}}]},
        "after_bad": {"cmd": "cp bad.txt after.txt", "deps": ["bad.txt"], "outs": [{"after.txt": {"cache": False}}]},
    }}))
    assert _dvc(tmp_path, "init", "--no-scm", "-q").returncode == 0
    return tmp_path


def test_a_failed_item_blocks_its_dependants_keeps_its_log_and_a_rerun_skips_finished_items(tiny_repo):
    state = sweep.sweep(tiny_repo)
    assert state == {"good": "finished", "bad": "failed", "after_bad": "blocked"}
    assert "something broke" in (tiny_repo / "logs/sweep/bad.log").read_text()
    assert (tiny_repo / "good.txt").read_text() == "good\n"
    assert "good" in (tiny_repo / "dvc.lock").read_text()  # recorded for DVC
    status = _dvc(tiny_repo, "status", "good")
    assert status.returncode == 0 and "changed" not in status.stdout
    # fix the failing stage: the re-run skips `good` and runs the other two
    spec = yaml.safe_load((tiny_repo / "dvc.yaml").read_text())
    spec["stages"]["bad"]["cmd"] = "echo fixed > bad.txt"
    (tiny_repo / "dvc.yaml").write_text(yaml.safe_dump(spec))
    assert sweep.sweep(tiny_repo) == {"good": "skipped", "bad": "finished", "after_bad": "finished"}
    assert (tiny_repo / "after.txt").read_text() == "fixed\n"
    assert _dvc(tiny_repo, "status").stdout.strip() in ("", "Data and pipelines are up to date.")


def test_targets_bring_their_upstream_items_and_nothing_else():
    items = sweep.load_items(ROOT)
    assert set(sweep.with_upstream(items, ["fb@0"])) == {"check", "collect@train", "fb@0"}
    assert "td7@0" not in sweep.with_upstream(items, ["cfb"])
    with pytest.raises(ValueError, match="unknown stage 'fb@99'"):
        sweep.with_upstream(items, ["fb@99"])
