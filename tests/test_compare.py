"""The reproduction check (cfb_lib.compare): Table 1 cells through their CIs, metrics by relative change."""

import json
import subprocess

import pandas as pd
import pytest

from cfb_lib import compare

ROWS = [  # context, task, method, iqm, ci_low, ci_high
    ("train", "reach_top_left", "FB", 770.0, 760.0, 790.0),
    ("top_left", "reach_top_left", "CFB", 500.0, 400.0, 600.0),
    ("top_left", "reach_top_left", "TD7", 900.0, 880.0, 920.0),
]


def _write(folder, rows, metrics):
    (folder / "results").mkdir(parents=True)
    (folder / "metrics").mkdir()
    pd.DataFrame(rows, columns=[*compare.KEY, "iqm", "ci_low", "ci_high"]).to_csv(folder / compare.TABLE, index=False)
    (folder / "metrics/fb_seed0.json").write_text(json.dumps(metrics))
    return folder


def test_cells_are_judged_by_their_intervals(tmp_path, capsys):
    ref = _write(tmp_path / "ref", ROWS, {"a": 1.0, "wall_seconds": 5.0})
    run_rows = [ROWS[0],                                          # identical
                ("top_left", "reach_top_left", "CFB", 650.0, 590.0, 700.0),  # overlaps [400, 600]
                ("top_left", "reach_top_left", "TD7", 700.0, 650.0, 750.0)]  # disjoint from [880, 920]
    run = _write(tmp_path / "run", run_rows, {"a": 1.2, "wall_seconds": 50.0})
    rc = compare.main(["--reference", str(ref), "--run", str(run), "--json", str(tmp_path / "cmp.json")])
    assert rc == 1
    report = json.loads((tmp_path / "cmp.json").read_text())
    status = {(c["context"], c["method"]): c["status"] for c in report["cells"]}
    assert status == {("train", "FB"): "identical", ("top_left", "CFB"): "agree", ("top_left", "TD7"): "DIFFER"}
    assert [(m["key"], m["run"]) for m in report["metrics_changed"]] == [("a", 1.2)]  # wall time not listed
    assert "REPRODUCTION DIFFERS" in capsys.readouterr().out


def test_a_missing_cell_fails_and_an_agreeing_run_passes(tmp_path):
    ref = _write(tmp_path / "ref", ROWS, {"a": 1.0})
    short = _write(tmp_path / "short", ROWS[:2], {"a": 1.0})
    cells = compare.compare_tables(compare._table(compare.Source(str(short), short)),
                                   compare._table(compare.Source(str(ref), ref)))
    assert cells.set_index("method").loc["TD7", "status"] == "missing in run"
    assert compare.main(["--reference", str(ref), "--run", str(short)]) == 1
    same = _write(tmp_path / "same", ROWS, {"a": 1.01})
    assert compare.main(["--reference", str(ref), "--run", str(same)]) == 0
    # a run with a context of its own: the extra cells are listed as new, not failed
    assert compare.main(["--reference", str(short), "--run", str(ref)]) == 0
    cells = compare.compare_tables(compare._table(compare.Source(str(ref), ref)),
                                   compare._table(compare.Source(str(short), short)))
    assert cells.set_index("method").loc["TD7", "status"] == "new in run"


def test_git_reference_and_clear_errors(tmp_path):
    repo = _write(tmp_path / "repo", ROWS, {"a": 1.0})
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    subprocess.run(["git", "add", "."], cwd=repo, check=True)
    subprocess.run([*git, "commit", "-qm", "ref"], cwd=repo, check=True)
    _write(tmp_path / "tmp", [(*ROWS[0][:3], 100.0, 90.0, 110.0)], {"a": 2.0})
    (repo / compare.TABLE).write_text((tmp_path / "tmp" / compare.TABLE).read_text())
    assert compare.main(["--run", str(repo)]) == 1  # HEAD's FB cell [760, 790] vs [90, 110]; two cells missing
    with pytest.raises(SystemExit, match="neither a folder nor a git revision"):
        compare.main(["--run", str(repo), "--reference", "no-such-rev"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit, match="has no results/table1.csv"):
        compare.main(["--run", str(empty), "--reference", str(repo)])


def test_flatten_keeps_short_lists_and_skips_long_ones():
    flat = compare.flatten({"x": {"y": [1, 2]}, "r": list(range(20)), "ok": True, "s": "text"})
    assert flat == {"x.y.0": 1.0, "x.y.1": 2.0}


def test_flatten_matches_records_by_their_context_not_their_position():
    ref = {"td7": [{"context": "top_left", "task": "reach_top_left", "iqm": 687.5},
                   {"context": "top_middle", "task": "reach_top_right", "iqm": 0.0}]}
    run = {"td7": [ref["td7"][0], {"context": "mine", "task": "reach_bottom_right", "iqm": 5.0}, ref["td7"][1]]}
    a, b = compare.flatten(run), compare.flatten(ref)
    assert a["td7.top_middle/reach_top_right.iqm"] == b["td7.top_middle/reach_top_right.iqm"] == 0.0
    assert set(a) - set(b) == {"td7.mine/reach_bottom_right.iqm"}
    # records without names, or with a shared name, fall back to positions
    assert set(compare.flatten({"x": [{"v": 1}, {"v": 2}]})) == {"x.0.v", "x.1.v"}
    assert set(compare.flatten({"x": [{"seed": 0, "v": 1}, {"seed": 0, "v": 2}]})) == {"x.0.seed", "x.0.v", "x.1.seed", "x.1.v"}
