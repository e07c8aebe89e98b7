"""Run the DVC pipeline's out-of-date stages side by side on Ray: this machine or a cluster.

    python -m cfb_lib.sweep                   # a local Ray instance on this machine
    python -m cfb_lib.sweep --address auto    # join a running cluster (or set RAY_ADDRESS)
    python -m cfb_lib.sweep --dry-run         # list the items and their order, run nothing
    python -m cfb_lib.sweep fb@0 fb@1         # only these stages and what they need

The pipeline is read from `dvc.yaml` through DVC itself (its expanded stages: the same commands, deps and
outs `dvc repro` runs), so there is no second copy of it. Items run in dependency order as Ray tasks: an
item starts once every item whose outputs it depends on has finished; independent items (fb@s,
classifiers@s, td7@s for every seed) run side by side. Each task asks Ray for `runtime.threads` CPUs (all
of a node's CPUs when it is 0) and one GPU when the stage trains on CUDA. Just before an item would run,
DVC is asked whether it is still out of date, exactly as `dvc repro` decides, so an item whose inputs
came out unchanged is skipped. A finished item is recorded in `dvc.lock` with `dvc commit`, so that DVC
treats its outputs as its own and a re-run of the sweep (or `dvc repro`) skips it. A failed item stops the
items that depend on it; its log stays in `logs/sweep/<stage>.log`.

On a cluster every node needs the repository at the same path (a shared file system) with its `.venv`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


from cfb_lib import common, config

TRAINING_SECTIONS = {"collect": "data", "fb": "fb", "classifiers": "classifiers", "td7": "td7"}
"""stage name -> params.yaml section whose `device` says where the stage trains"""


@dataclasses.dataclass
class Item:
    """One expanded DVC stage (e.g. fb@0): its command, dependency and output paths, and resources."""

    name: str
    cmd: str
    deps: list[str]
    outs: list[str]
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    after: list[str] = dataclasses.field(default_factory=list)
    """items whose outputs this one depends on"""
    persist: list[str] = dataclasses.field(default_factory=list)
    """outputs DVC keeps while the stage runs (`persist: true`): not removed before it runs"""


def _under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def _resources(name: str, params: dict) -> tuple[float, float]:
    """(CPUs, GPUs) of a stage: runtime.threads CPUs (0 = all of a node's), one GPU if it trains on CUDA."""
    threads = config.from_dict(common.RuntimeConfig, params.get("runtime", {}), "runtime").threads
    cpus = float(threads or os.cpu_count() or 1)
    section = TRAINING_SECTIONS.get(name.split("@")[0])
    device = (params.get(section) or {}).get("device", "auto") if section else "cpu"
    try:
        import torch

        cuda = torch.cuda.is_available()
    except ImportError:
        cuda = False
    gpus = 1.0 if section and (device == "cuda" or (device == "auto" and cuda)) else 0.0
    return cpus, gpus


def load_items(root: str | os.PathLike = ".") -> dict[str, Item]:
    """Every expanded stage of root/dvc.yaml as an Item, with its upstream items, in dvc.yaml order."""
    from dvc.repo import Repo

    root = Path(root)
    params = config.load_params(root / "params.yaml")
    with Repo(str(root)) as repo:
        stages = list(repo.index.stages)
        items = {}
        for st in stages:
            if not st.cmd:
                continue
            cmd = st.cmd if isinstance(st.cmd, str) else " && ".join(st.cmd)
            cpus, gpus = _resources(st.name, params)
            items[st.name] = Item(st.name, cmd, [str(d.def_path) for d in st.deps],
                                  [str(o.def_path) for o in st.outs], cpus, gpus,
                                  persist=[str(o.def_path) for o in st.outs if o.persist])
    for it in items.values():
        it.after = [o.name for o in items.values() if o is not it
                    and any(_under(d, out) or _under(out, d) for d in it.deps for out in o.outs)]
    return items


def topological(items: dict[str, Item]) -> list[str]:
    """Item names with every item after those it depends on; a cycle raises ValueError."""
    order, state = [], {}

    def visit(n: str) -> None:
        if state.get(n) == 1:
            raise ValueError(f"dvc.yaml: dependency cycle through stage {n}")
        if state.get(n) == 2:
            return
        state[n] = 1
        for m in items[n].after:
            visit(m)
        state[n] = 2
        order.append(n)

    for n in items:
        visit(n)
    return order


def out_of_date(root: str | os.PathLike, name: str) -> bool:
    """Whether DVC would re-run stage `name` now (its deps, params, command or outputs changed)."""
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        with repo.lock:
            (stage,) = [s for s in repo.index.stages if getattr(s, "name", None) == name]  # .dvc files have no name
            return bool(stage.changed())


def remove_outs(root: Path, item: Item) -> None:
    """Delete a stage's outputs before it runs, as `dvc repro` does (no stale file survives), but for the
    outputs DVC keeps (`persist`)."""
    for out in item.outs:
        if out in item.persist:
            continue
        p = root / out
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _run_command(cmd: str, cwd: str, log_path: str) -> int:
    """Run one stage command in a shell (inside a Ray worker); its output goes to log_path."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        return subprocess.run(cmd, shell=True, cwd=cwd, stdout=log, stderr=subprocess.STDOUT).returncode


def dvc_commit(root: Path, name: str) -> None:
    """Record a finished stage's outputs in dvc.lock (and the DVC cache)."""
    subprocess.run([sys.executable, "-m", "dvc", "commit", "-f", "-q", name], cwd=root, check=True)


def with_upstream(items: dict[str, Item], targets: list[str]) -> dict[str, Item]:
    """The items `targets` and every item they depend on, directly or not (as `dvc repro targets`)."""
    unknown = [t for t in targets if t not in items]
    if unknown:
        raise ValueError(f"unknown stage {unknown[0]!r} (stages: {', '.join(items)})")
    keep, todo = set(), list(targets)
    while todo:
        n = todo.pop()
        if n not in keep:
            keep.add(n)
            todo += items[n].after
    return {n: it for n, it in items.items() if n in keep}


def sweep(root: str | os.PathLike = ".", address: str | None = None, dry_run: bool = False,
          log_dir: str = "logs/sweep", poll: float = 1.0, targets: list[str] | None = None) -> dict[str, str]:
    """Run the out-of-date items of the pipeline (or of `targets` and what they need) as Ray tasks;
    returns {item: finished|skipped|failed|blocked}."""
    root = Path(root).resolve()
    items = load_items(root)
    if targets:
        items = with_upstream(items, targets)
    order = topological(items)
    if dry_run:
        for n in order:
            it = items[n]
            print(f"{n:<16} cpus={it.num_cpus:g} gpus={it.num_gpus:g} after={','.join(it.after) or '-'}")
        return {n: "listed" for n in order}
    import ray

    # Ray starts its workers at nice 15, below any other work on the machine; the stages are the work here
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(address=address or os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False,
             num_cpus=None if (address or os.environ.get("RAY_ADDRESS")) else os.cpu_count())
    run_remote = ray.remote(_run_command)
    state: dict[str, str] = {n: "waiting" for n in order}
    running: dict = {}  # ray ObjectRef -> item name
    t0 = time.perf_counter()

    def report(event: str = "") -> None:
        # "submitted": handed to Ray, running or queued until Ray has a free CPU for it
        groups = {s: [n for n in order if state[n] == s] for s in ("submitted", "waiting", "finished", "skipped",
                                                                 "failed", "blocked")}
        line = " | ".join(f"{s} {len(v)}" + (f" ({', '.join(v)})" if s in ("submitted", "failed") and v else "")
                          for s, v in groups.items() if v)
        print(f"[{time.perf_counter() - t0:7.1f} s] {event + ' · ' if event else ''}{line}", flush=True)

    try:
        while True:
            for n in order:  # start every item whose upstream items are done
                if state[n] != "waiting":
                    continue
                ups = [state[m] for m in items[n].after]
                if any(u in ("failed", "blocked") for u in ups):
                    state[n] = "blocked"
                    report(f"{n} blocked: an item it depends on failed")
                    continue
                if not all(u in ("finished", "skipped") for u in ups):
                    continue
                if not out_of_date(root, n):
                    state[n] = "skipped"
                    report(f"{n} up to date")
                    continue
                remove_outs(root, items[n])
                ref = run_remote.options(num_cpus=items[n].num_cpus, num_gpus=items[n].num_gpus).remote(
                    items[n].cmd, str(root), str(root / log_dir / f"{n}.log"))
                running[ref], state[n] = n, "submitted"
                report(f"{n} submitted")
            if not running:
                break
            done, _ = ray.wait(list(running), num_returns=1, timeout=poll)
            for ref in done:
                n = running.pop(ref)
                if ray.get(ref) == 0:
                    dvc_commit(root, n)
                    state[n] = "finished"
                    report(f"{n} finished")
                else:
                    state[n] = "failed"
                    report(f"{n} FAILED (log: {Path(log_dir) / (n + '.log')})")
    finally:
        ray.shutdown()
    return state


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a local instance)")
    ap.add_argument("--dry-run", action="store_true", help="list the items in dependency order; run nothing")
    ap.add_argument("--root", default=".", help="the repository (default: the current folder)")
    ap.add_argument("targets", nargs="*", help="stages to bring up to date with what they need (default: all)")
    a = ap.parse_args(argv)
    try:
        state = sweep(a.root, a.address, a.dry_run, targets=a.targets)
    except (config.ConfigError, ValueError) as e:
        sys.exit(f"error: {e}")
    failed = [n for n, s in state.items() if s in ("failed", "blocked")]
    if failed:
        sys.exit(f"error: {len(failed)} item(s) did not finish: {', '.join(failed)}")


if __name__ == "__main__":
    main()
