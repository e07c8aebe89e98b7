"""The artifact store: the committed run's datasets, models and training state, carried by the repository.

    python -m cfb_lib.store restore            # after a clone: fetch every stored output into data/ (dvc pull)
    python -m cfb_lib.store verify             # is every output dvc.lock names in the store? (exit 1 if not)
    python -m cfb_lib.store track PATH...      # record training state (a checkpoint folder) as a .dvc file
    python -m cfb_lib.store push               # copy the new outputs into the store, drop superseded ones

The store is a DVC remote inside the repository (`data/store`, the default remote in `.dvc/config`): DVC's
content-addressed objects, `files/md5/<2 hex>/<30 hex>`, tracked by git. A clone therefore holds every
object that `dvc.lock` and the `.dvc` files name, and `dvc pull` (what `restore` runs) puts them in place
without a network. Stage outputs get there with `dvc push`; training state that is not a stage output (a
checkpoint folder under `data/checkpoints/` of a run that needs more than one sitting) is tracked with
`dvc add` (a `data/checkpoints/<run>.dvc` file) and pushed the same way. `push` then removes from the store
(and the local cache) every object that nothing in the workspace names any more (`dvc gc --workspace
--cloud`), so the store keeps one run: the superseded objects stay only in git's history.

Another store (S3, SSH, a shared disk) is plain DVC: `dvc remote add -d mine s3://bucket/cfb` then
`dvc push`; `dvc remote default store` returns to this one.

Outputs that `dvc.lock` names but no store holds (a stage whose recorded run was made on a machine that is
gone, before this store existed) are listed, with the reason, in `data/store/unrestored.yaml`; `verify`
fails on any missing output not listed there, and on a listed stage whose outputs are all stored (the list
may only shrink as stages are re-run and stored).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

STORE = Path("data/store")
"""the store, relative to the repository root (the `store` remote of `.dvc/config`)"""
UNRESTORED = STORE / "unrestored.yaml"
"""stage name -> why its recorded outputs cannot be restored (until it is re-run and stored)"""


@dataclass(frozen=True)
class Output:
    """One cached output that dvc.lock or a .dvc file names."""

    stage: str  # stage address (fb@0) or the .dvc file's path
    path: str  # workspace path of the output
    md5: str  # DVC's md5 (".dir" suffix for a folder)


def object_path(md5: str, root: str | Path = ".") -> Path:
    """Where DVC keeps the object `md5` in the store (DVC 3 layout)."""
    return Path(root) / STORE / "files" / "md5" / md5[:2] / md5[2:]


def _cached_outputs(root: Path) -> list[Output]:
    """Every output with `cache: true` that the pipeline's lock and the .dvc files record, from DVC itself."""
    from dvc.repo import Repo

    out = []
    with Repo(str(root)) as repo:
        top = repo.root_dir
        for stage in repo.index.stages:
            name = stage.addressing  # fb@0; a .dvc file: its path from the repository root
            if name.endswith(".dvc"):
                name = os.path.relpath(stage.path, top)
            for o in stage.outs:
                if o.use_cache and o.hash_info and o.hash_info.value:
                    out.append(Output(name, os.path.relpath(o.fs_path, top), o.hash_info.value))
    return sorted(out, key=lambda o: (o.stage, o.path))


def missing_objects(output: Output, root: str | Path = ".") -> list[str]:
    """The objects of `output` (the folder listing and each file, for a folder) that the store lacks."""
    top = object_path(output.md5, root)
    if not top.exists():
        return [output.md5]
    if not output.md5.endswith(".dir"):
        return []
    try:
        entries = json.loads(top.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return [f"{output.md5} (unreadable folder listing: {e})"]
    return [f"{e['md5']} ({e['relpath']})" for e in entries if not object_path(e["md5"], root).exists()]


def read_unrestored(root: str | Path = ".") -> dict[str, str]:
    path = Path(root) / UNRESTORED
    if not path.exists():
        return {}
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise ValueError(f"{path}: expected a mapping of stage name to reason")
    return data


def verify(root: str | Path = ".") -> tuple[list[str], list[str]]:
    """(problems, notes): problems name every output missing from the store that `unrestored.yaml` does not
    list, and every listed stage that is in fact fully stored (or unknown); notes name the listed ones."""
    root = Path(root)
    declared = read_unrestored(root)
    outputs = _cached_outputs(root)
    problems, notes, incomplete = [], [], set()
    for o in outputs:
        lost = missing_objects(o, root)
        if not lost:
            continue
        incomplete.add(o.stage)
        if o.stage in declared:
            notes.append(f"{o.stage}: {o.path} not in the store ({declared[o.stage]})")
        else:
            problems.append(f"{o.stage}: {o.path} is not in the store with the hash dvc.lock records "
                            f"(missing {', '.join(lost[:3])}{' ...' if len(lost) > 3 else ''}); run "
                            "`python -m cfb_lib.store push` where the outputs are")
    stages = {o.stage for o in outputs}
    for name in sorted(set(declared) - incomplete):
        why = "is not a stage with cached outputs" if name not in stages else "has every output in the store"
        problems.append(f"{UNRESTORED}: {name} {why}; remove it from the list")
    return problems, notes


def _dvc(*args: str, root: str | Path = ".") -> None:
    subprocess.run([sys.executable, "-m", "dvc", *args], cwd=root, check=True)


def restore(root: str | Path = ".") -> float:
    """`dvc pull` of everything the store holds (outputs it lacks are reported, not fatal); seconds taken."""
    t0 = time.perf_counter()
    _dvc("pull", "--allow-missing", root=root)
    return time.perf_counter() - t0


def track(paths: list[str], root: str | Path = ".") -> None:
    """`dvc add` each checkpoint folder (its `.dvc` file goes beside it), so `push` stores it."""
    for p in paths:
        if not (Path(root) / p).is_dir():
            raise FileNotFoundError(f"{p}: no such checkpoint folder")
    _dvc("add", "-q", *paths, root=root)


def push(root: str | Path = ".", prune: bool = True) -> None:
    """`dvc push` to the store, then drop the objects nothing in the workspace names (one run is kept)."""
    _dvc("push", root=root)
    if prune:
        _dvc("gc", "--workspace", "--cloud", "--force", "-q", root=root)


def prune_folder(folder: str | Path, keep: list[str | Path]) -> list[Path]:
    """Delete the files directly in `folder` that `keep` does not name; the deleted paths, sorted.

    For a stage output that DVC keeps while the stage runs (`persist: true`, such as the dataset-size
    points): what the current run no longer reads (points of superseded inputs or of a removed context)
    would otherwise be stored with it, run after run."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder to prune")
    kept = {Path(k).resolve() for k in keep}
    gone = sorted(f for f in folder.iterdir() if f.is_file() and f.resolve() not in kept)
    for f in gone:
        f.unlink()
    return gone


def store_size(root: str | Path = ".") -> int:
    """Bytes of the objects in the store."""
    base = Path(root) / STORE / "files"
    return sum(p.stat().st_size for p in base.rglob("*") if p.is_file()) if base.exists() else 0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cfb_lib.store", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("restore", help="fetch every stored output into the workspace (dvc pull)")
    sub.add_parser("verify", help="check that every output dvc.lock names is in the store")
    t = sub.add_parser("track", help="record checkpoint folders as .dvc files")
    t.add_argument("paths", nargs="+")
    p = sub.add_parser("push", help="copy outputs into the store and prune superseded objects")
    p.add_argument("--no-prune", action="store_true")
    a = ap.parse_args(argv)
    if a.cmd == "restore":
        seconds = restore()
        print(f"restored in {seconds:.1f} s")
    elif a.cmd == "track":
        track(a.paths)
    elif a.cmd == "push":
        push(prune=not a.no_prune)
        print(f"store: {store_size() / 2**20:.1f} MiB")
    if a.cmd in ("restore", "verify", "push"):
        problems, notes = verify()
        for n in notes:
            print(f"not restorable: {n}")
        for pr in problems:
            print(f"error: {pr}", file=sys.stderr)
        if problems:
            sys.exit(1)
        if a.cmd == "verify":
            but = f" but the {len(notes)} listed above" if notes else ""
            print(f"every output dvc.lock names is in the store{but}")


if __name__ == "__main__":
    main()
