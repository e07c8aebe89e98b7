"""The artifact store: the committed run's datasets, models and training state, carried by the repository.

    python -m cfb_lib.store restore [PATH...]  # after a clone: fetch the stored outputs into data/ (dvc pull),
                                               # then check each restored file's md5 against dvc.lock (exit 1 if not)
    python -m cfb_lib.store verify             # is every output dvc.lock names in the store, and is every
                                               # object in the store intact (its content has the md5 it is named by)?
    python -m cfb_lib.store track PATH...      # record training state (a checkpoint folder) as a .dvc file
    python -m cfb_lib.store push               # copy the new outputs into the store, drop superseded ones, check it

The store is a DVC remote inside the repository (`data/store`, the default remote in `.dvc/config`): DVC's
content-addressed objects, `files/md5/<2 hex>/<30 hex>`, tracked by git. A clone therefore holds every
object that `dvc.lock` and the `.dvc` files name, and `dvc pull` (what `restore` runs) puts them in place
without a network. Stage outputs get there with `dvc push`; training state that is not a stage output (a
checkpoint folder under `data/checkpoints/` of a run that needs more than one sitting) is tracked with
`dvc add` (a `data/checkpoints/<run>.dvc` file) and pushed the same way. `push` then removes from the store
(and the local cache) every object that nothing in the workspace names any more (`dvc gc --workspace
--cloud`), so the store keeps one run: the superseded objects stay only in git's history.

A damaged object must not be restored silently: the remote has `verify = true` (DVC re-hashes what it pulls
and leaves out what does not match), and `restore` ends by re-hashing every restored file (a folder: each
file its `.dir` listing names) against the md5 that `dvc.lock` or the `.dvc` file records. `verify` and
`push` re-hash every object in the store against its name. A failure names the workspace file, the store
object behind it, and how to recover (`dvc repro <stage>`, or `git checkout <commit> -- <object>`).
Hashes are DVC 3's (`hash: md5`): the md5 of a file's bytes as they are; a folder's is the md5 of its
`.dir` object, a JSON list of {md5, relpath}.

Another store (S3, SSH, a shared disk) is plain DVC: `dvc remote add -d mine s3://bucket/cfb` then
`dvc push`; `dvc remote default store` returns to this one.

Outputs that `dvc.lock` names but no store holds (a stage whose recorded run was made on a machine that is
gone, before this store existed) are listed, with the reason, in `data/store/unrestored.yaml`; `verify`
fails on any missing output not listed there, and on a listed stage whose outputs are all stored (the list
may only shrink as stages are re-run and stored); `restore` does not check a listed stage's outputs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import yaml

STORE = Path("data/store")
"""the store, relative to the repository root (the `store` remote of `.dvc/config`)"""
UNRESTORED = STORE / "unrestored.yaml"
"""stage name -> why its recorded outputs cannot be restored (until it is re-run and stored)"""
CACHE = Path(".dvc/cache")
"""DVC's local cache, relative to the repository root (`dvc pull` copies objects through it)"""
OBJECT_NAME = re.compile(r"[0-9a-f]{32}(\.dir)?")


@dataclass(frozen=True)
class Output:
    """One cached output that dvc.lock or a .dvc file names."""

    stage: str  # stage address (fb@0) or the .dvc file's path
    path: str  # workspace path of the output
    md5: str  # DVC's md5 (".dir" suffix for a folder)


def object_path(md5: str, root: str | Path = ".", base: Path = STORE) -> Path:
    """Where DVC keeps the object `md5` in the store (DVC 3 layout); `base=CACHE`: in the local cache."""
    return Path(root) / base / "files" / "md5" / md5[:2] / md5[2:]


def file_md5(path: str | Path, chunk: int = 2**20) -> str:
    """DVC 3's hash of a file (`hash: md5`): the md5 of its bytes as they are (no newline normalising)."""
    h = hashlib.md5()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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
        entries = _read_listing(top)
    except ValueError as e:
        return [f"{output.md5} ({e})"]
    return [f"{e['md5']} ({e['relpath']})" for e in entries if not object_path(e["md5"], root).exists()]


def _read_listing(path: Path) -> list[dict[str, str]]:
    """The entries ({md5, relpath}) of a `.dir` object; ValueError if it is not such a listing."""
    try:
        entries = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:
        raise ValueError(f"unreadable folder listing: {e}") from e
    if not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("md5"), str) and isinstance(e.get("relpath"), str)
            for e in entries):
        raise ValueError("not a folder listing (a JSON list of {md5, relpath})")
    return entries


def _object_state(md5: str, root: Path, base: Path = STORE) -> str:
    """How the store object `md5` is: 'intact', 'missing', or 'corrupt (its content has md5 ...)'."""
    p = object_path(md5, root, base)
    if not p.is_file():
        return "missing"
    got = file_md5(p)
    return "intact" if got == md5.removesuffix(".dir") else f"corrupt (its content has md5 {got})"


def _added_in(obj: Path, root: Path) -> str:
    """The commit that added the object `obj` to git (it holds the intact content), or '<commit>'."""
    try:
        r = subprocess.run(["git", "log", "--diff-filter=A", "--format=%h", "-1", "--",
                            obj.relative_to(root).as_posix()], cwd=root, capture_output=True, text=True)
    except OSError:
        return "<commit>"
    return r.stdout.strip() or "<commit>"


def _remake(stage: str) -> str:
    """How to make an output of `stage` again: `dvc repro`, or (training state) training and `track`."""
    return ("re-make it and `python -m cfb_lib.store track` it" if stage.endswith(".dvc")
            else f"`dvc repro {stage}` re-makes it")


def _recovery(stage: str, md5: str, root: Path) -> str:
    """How to get a good object `md5` back: re-make the output, or take the object from git's history."""
    obj = object_path(md5, root)
    cached = _bad_cache_copy(md5, root)
    then = f" delete {cached} and" if cached else ""
    return (f"{_remake(stage)}, or `git checkout {_added_in(obj, root)} -- {obj.relative_to(root)}` restores the "
            f"object from an earlier commit; then{then} restore again")


def _bad_cache_copy(md5: str, root: Path) -> str:
    """The path of DVC's cached copy of `md5` where it is damaged (pull would reuse it), else ''."""
    state = _object_state(md5, root, CACHE)
    return "" if state in ("intact", "missing") else str(object_path(md5, root, CACHE).relative_to(root))


def check_workspace(outputs: list[Output], root: str | Path = ".", excused: Collection[str] = ()) -> list[str]:
    """Problems with the restored outputs: each file (a folder: each file its `.dir` listing names) that is
    missing or whose md5 differs from the recorded one, naming the store object behind it and the remedy.
    Outputs of the stages in `excused` (unrestored.yaml) are not checked."""
    root = Path(root)
    problems = []
    for o in outputs:
        if o.stage in excused:
            continue
        files = [(Path(o.path), o.md5)]
        if o.md5.endswith(".dir"):
            state = _object_state(o.md5, root)
            # an output made here and not yet pushed: its listing is in the local cache only
            where = CACHE if state == "missing" and _object_state(o.md5, root, CACHE) == "intact" else STORE
            if state != "intact" and where == STORE:
                problems.append(f"{o.stage}: {o.path} cannot be checked: its folder listing "
                                f"{object_path(o.md5, root).relative_to(root)} is {state}; "
                                + _recovery(o.stage, o.md5, root))
                continue
            try:
                files = [(Path(o.path) / e["relpath"], e["md5"])
                         for e in _read_listing(object_path(o.md5, root, where))]
            except ValueError as e:
                problems.append(f"{o.stage}: {o.path} cannot be checked: {e}")
                continue
        bad = []  # (workspace path, md5, what is wrong, state of its store object)
        for path, md5 in files:
            ws = root / path
            if not ws.is_file():
                what = "is missing"
            elif (got := file_md5(ws)) != md5:
                what = f"has md5 {got}, not the {md5} recorded"
            else:
                continue
            bad.append((path, md5, what, _object_state(md5, root)))
        damaged = any(state != "intact" for *_, state in bad)
        for path, md5, what, state in bad:
            if state != "intact":
                fix = _recovery(o.stage, md5, root)
            elif damaged and what == "is missing":
                fix = "DVC leaves a folder out while one of its objects is damaged (named here)"
            else:
                c = _bad_cache_copy(md5, root)
                fix = f"delete it{f' and {c}' if c else ''} and restore again, or {_remake(o.stage)}"
            obj = object_path(md5, root).relative_to(root)
            problems.append(f"{o.stage}: {path.as_posix()} {what}; its store object {obj} is {state}; {fix}")
    return problems


def corrupt_objects(root: str | Path = ".", outputs: list[Output] | None = None) -> list[str]:
    """Problems with the objects in the store: each one whose content's md5 is not its name, each file a
    `.dir` listing names that the store lacks, and stray files; `outputs` name the workspace file of each."""
    root = Path(root)
    base = root / STORE / "files" / "md5"
    users: dict[str, list[str]] = {}  # object md5 -> "workspace path (stage)"
    for o in outputs or []:
        users.setdefault(o.md5, []).append(f"{o.path} ({o.stage})")
        if o.md5.endswith(".dir") and object_path(o.md5, root).is_file():
            try:
                for e in _read_listing(object_path(o.md5, root)):
                    users.setdefault(e["md5"], []).append(f"{o.path}/{e['relpath']} ({o.stage})")
            except ValueError:
                pass  # reported below
    problems = []
    for p in sorted(base.rglob("*")) if base.exists() else []:
        if not p.is_file():
            continue
        rel, md5 = p.relative_to(root).as_posix(), p.parent.name + p.name
        if not OBJECT_NAME.fullmatch(md5):
            problems.append(f"{rel} is not a DVC object (named <md5> or <md5>.dir); remove it")
            continue
        if (got := file_md5(p)) != md5.removesuffix(".dir"):
            of = f" (the object of {', '.join(users[md5])})" if md5 in users else ""
            problems.append(f"{rel} is corrupt: its content has md5 {got}{of}; `git checkout "
                            f"{_added_in(p, root)} -- {rel}` restores it from an earlier commit, or delete it and "
                            "run `python -m cfb_lib.store push` where the output is intact (`dvc repro` re-makes it)")
            continue
        if md5.endswith(".dir"):
            try:
                entries = _read_listing(p)
            except ValueError as e:
                problems.append(f"{rel}: {e}")
                continue
            for e in entries:
                if not object_path(e["md5"], root).is_file():
                    problems.append(f"{rel} lists {e['relpath']} as {e['md5']}, which the store lacks "
                                    f"({object_path(e['md5'], root).relative_to(root)})")
    return problems


def read_unrestored(root: str | Path = ".") -> dict[str, str]:
    path = Path(root) / UNRESTORED
    if not path.exists():
        return {}
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise ValueError(f"{path}: expected a mapping of stage name to reason")
    return data


def verify(root: str | Path = ".", outputs: list[Output] | None = None) -> tuple[list[str], list[str]]:
    """(problems, notes): problems name every output missing from the store that `unrestored.yaml` does not
    list, and every listed stage that is in fact fully stored (or unknown); notes name the listed ones.
    Presence only: `corrupt_objects` checks the objects' content."""
    root = Path(root)
    declared = read_unrestored(root)
    outputs = _cached_outputs(root) if outputs is None else outputs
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


def _dvc(*args: str, root: str | Path = ".", check: bool = True) -> int:
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=root, check=check).returncode


def _under(path: str, target: str) -> bool:
    return path == target or path.startswith(target.rstrip("/") + "/")


def restore(root: str | Path = ".", targets: list[str] | None = None,
            outputs: list[Output] | None = None) -> tuple[float, list[str]]:
    """`dvc pull` of everything the store holds (or of the outputs at `targets`), then `check_workspace` of
    what it should have restored (outputs the store lacks are `verify`'s to report); (seconds, problems)."""
    t0 = time.perf_counter()
    root = Path(root)
    targets = [os.path.normpath(t) for t in targets or []]
    outputs = _cached_outputs(root) if outputs is None else outputs
    problems = [f"{t}: no output dvc.lock or a .dvc file names is there" for t in targets
                if not any(_under(o.path, t) for o in outputs)]
    if problems:
        return time.perf_counter() - t0, problems
    rc = _dvc("pull", "--allow-missing", *targets, root=root, check=False)
    if rc:
        problems.append(f"dvc pull failed (exit {rc}), see above")
    chosen = [o for o in outputs if not targets or any(_under(o.path, t) for t in targets)]
    problems += check_workspace(chosen, root, set(read_unrestored(root)))
    return time.perf_counter() - t0, problems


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


def _git_bytes(commit: str, path: str, root: Path) -> bytes:
    r = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=root, capture_output=True)
    if r.returncode:
        raise FileNotFoundError(f"{path} is not in commit {commit}: {r.stderr.decode().strip()}")
    return r.stdout


def from_history(commit: str, dvc_file: str, relpath: str, root: str | Path = ".") -> bytes:
    """The bytes of file `relpath` of the folder output that `dvc_file` tracked at `commit`, read from that
    commit's store (git history keeps objects that later pushes pruned), md5-checked against the listing."""
    root = Path(root)
    outs = yaml.safe_load(_git_bytes(commit, dvc_file, root))["outs"]
    if len(outs) != 1 or not str(outs[0].get("md5", "")).endswith(".dir"):
        raise ValueError(f"{dvc_file} at {commit} does not track one folder")
    listing = json.loads(_git_bytes(commit, object_path(outs[0]["md5"], ".").as_posix(), root))
    md5 = {e["relpath"]: e["md5"] for e in listing}.get(relpath)
    if md5 is None:
        raise FileNotFoundError(f"{dvc_file} at {commit} holds no {relpath!r} (it holds {sorted(e['relpath'] for e in listing)})")
    blob = _git_bytes(commit, object_path(md5, ".").as_posix(), root)
    if hashlib.md5(blob).hexdigest() != md5:
        raise ValueError(f"{relpath} of {dvc_file} at {commit}: the stored object is corrupt (md5 mismatch)")
    return blob


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cfb_lib.store", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("restore", help="fetch the stored outputs into the workspace (dvc pull) and check them")
    r.add_argument("paths", nargs="*", help="outputs to restore (default: all)")
    sub.add_parser("verify", help="check that every output dvc.lock names is in the store, and the store intact")
    t = sub.add_parser("track", help="record checkpoint folders as .dvc files")
    t.add_argument("paths", nargs="+")
    p = sub.add_parser("push", help="copy outputs into the store, prune superseded objects, check the store")
    p.add_argument("--no-prune", action="store_true")
    a = ap.parse_args(argv)
    if a.cmd == "track":
        track(a.paths)
        return
    problems, seconds = [], 0.0
    if a.cmd == "push":
        push(prune=not a.no_prune)
        print(f"store: {store_size() / 2**20:.1f} MiB")
    outputs = _cached_outputs(Path("."))
    if a.cmd == "restore":
        seconds, problems = restore(targets=a.paths, outputs=outputs)
    else:
        problems = corrupt_objects(outputs=outputs)
    missing, notes = verify(outputs=outputs)
    for n in notes:
        print(f"not restorable: {n}")
    for pr in problems + missing:
        print(f"error: {pr}", file=sys.stderr)
    if problems or missing:
        print(f"{a.cmd} failed: {len(problems) + len(missing)} problem(s), listed above", file=sys.stderr)
        sys.exit(1)
    if a.cmd == "restore":
        print(f"restored in {seconds:.1f} s; every restored file has the md5 dvc.lock records")
    else:
        but = f" but the {len(notes)} listed above" if notes else ""
        print(f"every output dvc.lock names is in the store{but}, and every object in it is intact")


if __name__ == "__main__":
    main()
