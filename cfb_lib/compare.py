"""Reproduction check: compare a run's Table 1 and metrics with a reference (by default the committed ones).

    python -m cfb_lib.compare                      # working tree against the last commit (HEAD)
    python -m cfb_lib.compare --reference v1.0     # against any git revision
    python -m cfb_lib.compare --reference ../other-run --run .   # two folders (each with results/, metrics/)

A run on another CPU type diverges bit-wise from the committed one (float reductions differ), so equality is
the wrong test. Table 1 cells are compared through their 95 % bootstrap CIs: a cell *differs* when the two
intervals are disjoint, *agrees* when they overlap and is *identical* when IQM and CI are equal. The scalar
metrics (`metrics/*.json`, wall times and machine facts left out) have no CI; the ones whose relative change
exceeds `--rtol` are listed for information; records of a list are matched by their context, task, method
and seed where they carry them. The exit status is 1 when a Table 1 cell differs or the run lacks one of the
reference's cells, else 0. Cells only the run has (*new in run*: a context of your own) are listed, not failed.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import pandas as pd

TABLE = "results/table1.csv"
KEY = ["context", "task", "method"]
TIMING_KEYS = ("seconds", "timing", "machine", "ms_per_update", "started")
"""metrics keys that hold wall times or the machine: they differ between any two runs"""
MAX_LIST = 8
"""numeric lists up to this length are compared element-wise; longer ones (per-episode returns) are skipped"""


def without_timings(obj):
    """obj with every dict key that names a wall time or the machine removed (recursively)."""
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if not any(t in k for t in TIMING_KEYS)}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


class Source:
    """Files of one side: a folder, or a git revision of the repository at `repo`."""

    def __init__(self, where: str, repo: Path):
        self.repo = repo
        path = Path(where)
        self.folder = path if path.is_dir() else None
        self.rev = None if self.folder is not None else where
        if self.rev is not None:
            ok = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{self.rev}^{{commit}}"], cwd=repo,
                                capture_output=True, text=True)
            if ok.returncode != 0:
                raise ValueError(f"reference {where!r} is neither a folder nor a git revision of {repo}")
        self.name = str(self.folder) if self.folder is not None else f"git {self.rev}"

    def read(self, rel: str) -> str | None:
        if self.folder is not None:
            f = self.folder / rel
            return f.read_text() if f.is_file() else None
        out = subprocess.run(["git", "show", f"{self.rev}:{rel}"], cwd=self.repo, capture_output=True, text=True)
        return out.stdout if out.returncode == 0 else None

    def metric_files(self) -> list[str]:
        if self.folder is not None:
            return sorted(str(f.relative_to(self.folder)) for f in (self.folder / "metrics").rglob("*.json"))
        out = subprocess.run(["git", "ls-tree", "-r", "--name-only", self.rev, "metrics"], cwd=self.repo,
                             capture_output=True, text=True, check=True)
        return sorted(p for p in out.stdout.split() if p.endswith(".json"))


def _table(src: Source) -> pd.DataFrame:
    text = src.read(TABLE)
    if text is None:
        raise FileNotFoundError(f"{src.name} has no {TABLE}: run the pipeline (dvc repro) first")
    df = pd.read_csv(io.StringIO(text))
    missing = [c for c in [*KEY, "iqm", "ci_low", "ci_high"] if c not in df.columns]
    if missing:
        raise ValueError(f"{src.name}: {TABLE} lacks the columns {missing}")
    return df


def compare_tables(run: pd.DataFrame, ref: pd.DataFrame) -> pd.DataFrame:
    """One row per Table 1 cell of either side: both IQMs and CIs and a status
    (identical | agree | DIFFER | missing in run | new in run)."""
    cols = [*KEY, "iqm", "ci_low", "ci_high"]
    m = run[cols].merge(ref[cols], on=KEY, how="outer", suffixes=("_run", "_ref"), indicator=True)

    def status(r) -> str:
        if r["_merge"] == "right_only":
            return "missing in run"
        if r["_merge"] == "left_only":
            return "new in run"
        a = (r["iqm_run"], r["ci_low_run"], r["ci_high_run"])
        b = (r["iqm_ref"], r["ci_low_ref"], r["ci_high_ref"])
        if a == b:
            return "identical"
        overlap = r["ci_low_run"] <= r["ci_high_ref"] and r["ci_low_ref"] <= r["ci_high_run"]
        return "agree" if overlap else "DIFFER"

    m["status"] = m.apply(status, axis=1)
    return m.drop(columns="_merge").sort_values(KEY).reset_index(drop=True)


ITEM_KEYS = ("context", "task", "method", "seed")
"""fields that name a list item (a Table 1 cell's record): such items are matched by them, not by position"""


def _item_names(items: list) -> list[str]:
    """`top_left/reach_top_left` for each record that carries ITEM_KEYS, so that a context added to a run
    leaves the other records matched with their own reference records; positions when any item lacks them
    or two items share a name."""
    names = []
    for item in items:
        fields = [item.get(k) for k in ITEM_KEYS] if isinstance(item, dict) else []
        names.append("/".join(str(v) for v in fields if isinstance(v, (str, int)) and not isinstance(v, bool)))
    if all(names) and len(set(names)) == len(names):
        return names
    return [str(i) for i in range(len(items))]


def flatten(obj, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a metrics object as {'a.b.0': value}; long lists are left out."""
    out: dict[str, float] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(obj, list):
        if len(obj) <= MAX_LIST:
            for name, v in zip(_item_names(obj), obj):
                out.update(flatten(v, f"{prefix}{name}."))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix[:-1]] = float(obj)
    return out


def compare_metrics(run: Source, ref: Source, rtol: float) -> pd.DataFrame:
    """Scalar metrics whose relative change exceeds rtol (or that exist on one side only)."""
    rows = []
    for rel in sorted(set(run.metric_files()) | set(ref.metric_files())):
        texts = run.read(rel), ref.read(rel)
        a, b = ({} if t is None else flatten(without_timings(json.loads(t))) for t in texts)
        for key in sorted(set(a) | set(b)):
            x, y = a.get(key, math.nan), b.get(key, math.nan)
            if x == y or (math.isnan(x) and math.isnan(y)):
                continue
            rel_change = abs(x - y) / max(abs(y), 1e-9) if not (math.isnan(x) or math.isnan(y)) else math.inf
            if rel_change > rtol and abs(x - y) > 1e-9:
                rows.append({"file": rel, "key": key, "run": x, "reference": y, "relative_change": rel_change})
    return pd.DataFrame(rows, columns=["file", "key", "run", "reference", "relative_change"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", default="HEAD", help="git revision or folder to compare against (default HEAD)")
    ap.add_argument("--run", default=".", help="folder of the run to check (default: the working tree)")
    ap.add_argument("--rtol", type=float, default=0.05, help="relative change above which a metric is listed")
    ap.add_argument("--json", help="also write the comparison to this JSON file")
    a = ap.parse_args(argv)
    run_dir = Path(a.run).resolve()
    if not run_dir.is_dir():
        raise SystemExit(f"--run {a.run!r} is not a folder")
    try:
        run, ref = Source(str(run_dir), run_dir), Source(a.reference, run_dir)
        cells = compare_tables(_table(run), _table(ref))
        metrics = compare_metrics(run, ref, a.rtol)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None

    pd.set_option("display.width", 200)
    print(f"Table 1: run {run.name} against reference {ref.name} (95 % CIs)\n")
    print(cells.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    counts = cells["status"].value_counts().to_dict()
    print("\n" + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    if len(metrics):
        print(f"\nMetrics changed by more than {a.rtol:.0%} (no CI; for information):\n")
        print(metrics.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    else:
        print(f"\nNo scalar metric changed by more than {a.rtol:.0%}.")
    bad = cells["status"].isin(["DIFFER", "missing in run"])
    if a.json:
        from cfb_lib.common import write_json
        write_json(a.json, {"reference": ref.name, "run": run.name, "cells": cells.to_dict("records"),
                            "metrics_changed": metrics.to_dict("records"), "cells_differ": int(bad.sum())})
    print(f"\n{'REPRODUCTION DIFFERS' if bad.any() else 'Reproduction agrees'}: "
          f"{int(bad.sum())} of {int((cells['status'] != 'new in run').sum())} reference Table 1 cells differ beyond "
          "their CIs or are missing from the run.")
    return 1 if bad.any() else 0


if __name__ == "__main__":
    sys.exit(main())
