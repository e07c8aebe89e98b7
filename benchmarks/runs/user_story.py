"""The README's user story on a fresh clone, timed: restore, add a context of one's own, `dvc repro`.

    python benchmarks/runs/user_story.py --workdir DIR [--targets cfb] [--context-file mine.yaml]
                                    [--rerun results] [--runner dvc|sweep]

1. `git clone --no-local` of this repository into `<workdir>/clone` (its size measured as `du` of the
   clone), with this checkout's `.venv` linked in (what `make setup` would build from environment.lock);
2. `make restore`, timed, then `dvc status`: the stages that are not up to date (none, when every stage
   of the committed run is stored);
3. optionally `--rerun STAGE ...`: `dvc repro --force --single-item` of committed stages on the restored
   inputs, then `python -m cfb_lib.compare` against the committed outputs (identical on the CPU type that
   made them, "agrees" within the CIs on another);
4. the context of `--context-file` (a YAML mapping `name: {task, obstacles, ...}`; default the README's
   `bottom_gate`) is added to `contexts` in params.yaml, and `dvc repro [TARGETS]` runs, each stage's
   wall time taken from the moment DVC starts it; which stages ran, whether an `fb@<seed>` stage ran
   (it must not: FB depends only on the train data), `dvc status` afterwards, and whether Table 1 has the
   new context's row. With `--runner sweep` step 4 runs `python -m cfb_lib.sweep [TARGETS]` instead: the
   same stages, the independent ones side by side (one per core); each item's time is then from its
   submission to its end, so it includes any wait for a free core; `notebook_seconds` (papermill's record
   of each stage notebook run) has the time each stage itself ran.

Writes `results/user_story.json` here (machine, times per stage, sizes, checks) and prints it.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import common  # noqa: E402

EXAMPLE = {"bottom_gate": {"task": "reach_bottom_right",
                           "obstacles": [{"center": [0.0, -0.24], "half_size": [0.02, 0.06]}]}}
"""the README's example context (`## Your own context`)"""

SWEEP_EVENT = re.compile(r"^\[\s*([0-9.]+) s\] (\S+) (submitted|finished) ·")
"""a progress line of `cfb_lib.sweep`: seconds since its start, item, event"""


def run(cmd: list[str], cwd: Path, log: Path) -> tuple[float, list[tuple[str, float]]]:
    """Run `cmd`, its output appended to `log`; (wall seconds, [(DVC stage, seconds from its start to the
    next stage's start or the end)]). Raises with the log's tail when it fails."""
    t0 = time.perf_counter()
    starts: list[tuple[str, float]] = []
    events: list[tuple[str, str, float]] = []  # (sweep item, "submitted" | "finished", seconds)
    with open(log, "a") as fh:
        fh.write(f"\n$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            fh.write(line)
            fh.flush()
            m = re.match(r"Running stage '([^']+)'", line.strip())
            if m:
                starts.append((m.group(1), time.perf_counter()))
            m = SWEEP_EVENT.match(line.strip())
            if m:
                events.append((m.group(2), m.group(3), float(m.group(1))))
        rc = proc.wait()
    end = time.perf_counter()
    if rc != 0:
        tail = log.read_text()[-3000:]
        raise SystemExit(f"{' '.join(cmd)} failed ({rc}); the end of {log}:\n{tail}")
    stages = [(name, round((starts[i + 1][1] if i + 1 < len(starts) else end) - t, 1))
              for i, (name, t) in enumerate(starts)]
    submitted = {n: t for n, e, t in events if e == "submitted"}
    stages += [(n, round(t - submitted[n], 1)) for n, e, t in events if e == "finished" and n in submitted]
    return round(end - t0, 1), stages


def notebook_seconds(clone: Path, since: float) -> dict[str, float]:
    """Run time of each report notebook executed after `since` (a Unix time), from papermill's own record
    (`metadata.papermill.duration`): a stage's time without any wait for a free core."""
    out = {}
    for nb in sorted((clone / "reports").glob("*.ipynb")):
        meta = json.loads(nb.read_text()).get("metadata", {}).get("papermill", {})
        start = meta.get("start_time")
        if start and datetime.fromisoformat(start).timestamp() >= since and meta.get("duration") is not None:
            out[nb.name] = round(float(meta["duration"]), 1)
    return out


def stale_stages(clone: Path) -> list[str]:
    """Stage names that `dvc status` reports as changed."""
    out = subprocess.run([str(clone / ".venv/bin/dvc"), "status"], cwd=clone, capture_output=True, text=True,
                         check=True).stdout
    return [line[:-1] for line in out.splitlines() if re.match(r"^[A-Za-z0-9_@.\-]+:$", line)]


def add_context(params: Path, entry: dict) -> None:
    """Insert `entry` (name -> settings) at the top of params.yaml's `contexts` mapping, comments kept."""
    text = params.read_text()
    name = next(iter(entry))
    if name in (yaml.safe_load(text).get("contexts") or {}):
        raise SystemExit(f"params.yaml already has a context {name!r}")
    block = yaml.safe_dump(entry, default_flow_style=None, sort_keys=False)
    block = "".join(f"  {line}\n" for line in block.splitlines())
    new, n = re.subn(r"^contexts:[^\n]*\n", lambda m: m.group(0) + block, text, count=1, flags=re.M)
    if n != 1:
        raise SystemExit(f"{params}: no top-level `contexts:` key")
    common.atomic_write_text(params, new)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="a new or empty folder for the clone")
    ap.add_argument("--context-file", default=None, help="YAML: {name: {task: ..., obstacles: [...]}}")
    ap.add_argument("--targets", nargs="*", default=[], help="dvc repro targets (default: everything)")
    ap.add_argument("--rerun", nargs="*", default=[], help="committed stages to re-run and compare first")
    ap.add_argument("--runner", choices=("dvc", "sweep"), default="dvc",
                    help="dvc: `dvc repro` (one stage after another); sweep: `python -m cfb_lib.sweep` (side by side)")
    a = ap.parse_args()
    entry = EXAMPLE if a.context_file is None else yaml.safe_load(Path(a.context_file).read_text())
    if not isinstance(entry, dict) or len(entry) != 1:
        raise SystemExit("--context-file must hold one mapping `name: {task: ..., obstacles: [...]}`")
    work = Path(a.workdir)
    clone, log = work / "clone", work / "user_story.log"
    if clone.exists():
        raise SystemExit(f"{clone} exists: give a new --workdir")
    work.mkdir(parents=True, exist_ok=True)
    rec: dict = {"machine": common.machine_info(), "commit": subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip(),
        "context": entry, "targets": a.targets, "runner": a.runner}
    rec["clone_seconds"], _ = run(["git", "clone", "-q", "--no-local", str(ROOT), str(clone)], work, log)
    rec["clone_mb"] = round(sum(f.stat().st_size for f in clone.rglob("*") if f.is_file()) / 2 ** 20, 1)
    (clone / ".venv").symlink_to(ROOT / ".venv")
    rec["restore_seconds"], _ = run(["make", "restore"], clone, log)
    rec["stale_after_restore"] = stale_stages(clone)
    dvc = str(clone / ".venv/bin/dvc")
    if a.rerun:
        rec["rerun_seconds"] = {}
        for stage in a.rerun:
            rec["rerun_seconds"][stage], _ = run([dvc, "repro", "--force", "--single-item", stage], clone, log)
        cmp = subprocess.run([str(clone / ".venv/bin/python"), "-m", "cfb_lib.compare"], cwd=clone,
                             capture_output=True, text=True)
        rec["compare_exit"], rec["compare"] = cmp.returncode, cmp.stdout[-4000:].replace(str(clone), "<clone>")
    add_context(clone / "params.yaml", entry)
    cmd = ([dvc, "repro", *a.targets] if a.runner == "dvc"
           else [str(clone / ".venv/bin/python"), "-m", "cfb_lib.sweep", *a.targets])
    since = time.time()
    rec["repro_seconds"], stages = run(cmd, clone, log)
    rec["stages_seconds"] = dict(stages)
    rec["notebook_seconds"] = notebook_seconds(clone, since)
    rec["fb_retrained"] = sorted(s for s, _ in stages if s.startswith("fb@"))
    rec["stale_after_repro"] = stale_stages(clone)
    table = clone / "results/table1.csv"
    name = next(iter(entry))
    rec["table1_has_context"] = table.exists() and any(
        line.split(",")[0] == name for line in table.read_text().splitlines()[1:])
    rec["log"] = f"{log.name} in --workdir"
    common.write_json(ROOT / "results/user_story.json", rec)
    print(common.read_json(ROOT / "results/user_story.json"))


if __name__ == "__main__":
    main()
