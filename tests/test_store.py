"""The artifact store (cfb_lib.store): what dvc.lock names is stored intact, a damaged object is refused, and
training continues in a fresh clone."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from cfb_lib import fb, store

ROOT = Path(__file__).resolve().parents[1]
CFG = dict(arch=fb.FBArch(z_dim=8, preprocessor_hidden_dim=32, preprocessor_output_dim=16, f_hidden_dim=32,
                          b_hidden_dim=32, actor_hidden_dim=32),
           batch_size=16, log_every=5, eval_every=0, checkpoint_every=10, device="cpu", seed=3)


def test_every_output_dvc_lock_names_is_in_the_store():
    """Nothing is committed that a clone cannot restore: each cached output of dvc.lock and of the .dvc files
    is in data/store with the recorded hash, or listed with its reason in data/store/unrestored.yaml."""
    problems, _ = store.verify(ROOT)
    assert not problems, "\n".join(problems)
    problems = store.corrupt_objects(ROOT)  # and each object's content has the md5 it is named by
    assert not problems, "\n".join(problems)


def _git(*args: str, cwd: Path) -> None:
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True,
                   capture_output=True)


def _project_like_repo(path: Path) -> Path:
    """A git + DVC repository with this project's ignore files and store configuration."""
    path.mkdir(parents=True)
    _git("init", "-q", cwd=path)
    subprocess.run([sys.executable, "-m", "dvc", "init", "-q"], cwd=path, check=True)
    for f in (".gitignore", ".dvcignore", ".dvc/config"):
        shutil.copy(ROOT / f, path / f)
    (path / "data" / "store").mkdir(parents=True)
    return path


def _toy_data(n: int = 400) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.3, 0.3, (n, 4)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    return {"observation": obs, "action": act, "next_observation": (obs + 0.01 * np.pad(act, ((0, 0), (0, 2))))}


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_training_continues_from_the_store_in_a_fresh_clone(tmp_path, one_thread):
    """Train N updates, store the checkpoint, clone afresh, restore, raise to 2N: the run starts at N and ends
    with exactly the parameters of a straight 2N run."""
    n, data = 10, _toy_data()
    origin = _project_like_repo(tmp_path / "origin")
    run = Path("data/checkpoints") / fb.stage_run_dir(fb.FBConfig(**CFG, num_steps=n), data).name
    fb.train(fb.FBConfig(**CFG, num_steps=n), data, origin / run, progress=False)
    store.track([str(run)], root=origin)
    store.push(root=origin)
    _git("add", "-A", cwd=origin)
    _git("commit", "-q", "-m", "stored run", cwd=origin)
    tracked = subprocess.run(["git", "ls-files"], cwd=origin, capture_output=True, text=True).stdout.split()
    assert f"{run}.dvc" in tracked and any(t.startswith("data/store/files/md5/") for t in tracked)
    assert not any(t.startswith(f"{run}/") for t in tracked)  # the folder itself is DVC's, not git's
    assert store.verify(origin) == ([], [])

    clone = tmp_path / "clone"
    _git("clone", "-q", str(origin), str(clone), cwd=tmp_path)
    assert not (clone / run).exists()
    assert store.restore(clone)[1] == []
    assert (clone / run / "checkpoint.pt").read_bytes() == (origin / run / "checkpoint.pt").read_bytes()
    longer = fb.train(fb.FBConfig(**CFG, num_steps=2 * n), data, clone / run, progress=False)
    pieces = fb.train_pieces(clone / run / "checkpoint.pt")
    assert [(p["from"], p["to"]) for p in pieces] == [(0, n), (n, 2 * n)]
    straight = fb.train(fb.FBConfig(**CFG, num_steps=2 * n), data, tmp_path / "straight", progress=False)
    for (k, x), (_, y) in zip(straight.state_dict().items(), longer.state_dict().items()):
        assert torch.equal(x, y), k

    # storing the continued run replaces the superseded checkpoint objects in the store
    before = store.store_size(clone)
    store.track([str(run)], root=clone)
    store.push(root=clone)
    problems, _ = store.verify(clone)
    assert not problems and store.store_size(clone) <= before * 1.2


def test_verify_names_a_missing_object_and_a_stale_declaration(tmp_path):
    repo = _project_like_repo(tmp_path / "r")
    folder = repo / "data" / "checkpoints" / "run_a"
    folder.mkdir(parents=True)
    (folder / "x.txt").write_text("state")
    store.track(["data/checkpoints/run_a"], root=repo)
    problems, _ = store.verify(repo)  # tracked but never pushed
    assert len(problems) == 1 and "data/checkpoints/run_a.dvc: data/checkpoints/run_a is not in the store" \
        in problems[0]
    (repo / store.UNRESTORED).write_text(yaml.safe_dump({"data/checkpoints/run_a.dvc": "made elsewhere"}))
    problems, notes = store.verify(repo)
    assert problems == [] and "made elsewhere" in notes[0]
    store.push(root=repo, prune=False)
    problems, _ = store.verify(repo)  # now stored: the declaration is stale and must go
    assert len(problems) == 1 and "has every output in the store; remove it" in problems[0]
    (repo / store.UNRESTORED).write_text(yaml.safe_dump({"fb@9": "typo"}))
    problems, _ = store.verify(repo)
    assert "fb@9 is not a stage with cached outputs" in problems[0]
    # a damaged store (a file object deleted) is found, naming the file
    (repo / store.UNRESTORED).unlink()
    for obj in (repo / "data" / "store" / "files").rglob("*"):
        if obj.is_file() and not obj.name.endswith(".dir"):
            obj.unlink()
    problems, _ = store.verify(repo)
    assert "(x.txt)" in problems[0]


def test_the_store_keeps_a_td7_oracle_model_but_an_fb_runs_training_state(tmp_path):
    """A finished TD7 oracle is stored as model.pt and curve.csv (its checkpoint.pt stays local, .dvcignore);
    an FB run that continues across sittings is stored with its checkpoint.pt."""
    repo = _project_like_repo(tmp_path / "repo")
    runs = {"td7_top_left_reach_top_left_seed0_0123456789": {"checkpoint.pt", "model.pt", "curve.csv"},
            "fb_seed0_0123456789": {"checkpoint.pt", "model_60000.pt", "curve.csv"}}
    for run, files in runs.items():
        folder = repo / "data" / "checkpoints" / run
        folder.mkdir(parents=True)
        for f in files:
            (folder / f).write_text(f"{run}/{f}")
        subprocess.run([sys.executable, "-m", "dvc", "add", "-q", f"data/checkpoints/{run}"], cwd=repo, check=True)
    listing = {}
    for run in runs:
        md5 = yaml.safe_load((repo / "data" / "checkpoints" / f"{run}.dvc").read_text())["outs"][0]["md5"]
        entries = json.loads((repo / ".dvc" / "cache" / "files" / "md5" / md5[:2] / md5[2:]).read_text())
        listing[run] = {e["relpath"] for e in entries}
    assert listing["td7_top_left_reach_top_left_seed0_0123456789"] == {"model.pt", "curve.csv"}
    assert listing["fb_seed0_0123456789"] == {"checkpoint.pt", "model_60000.pt", "curve.csv"}


def test_prune_folder_deletes_only_what_keep_does_not_name(tmp_path):
    folder = tmp_path / "points"
    folder.mkdir()
    for name in ("a.json", "b.json", "old.json"):
        (folder / name).write_text(name)
    (folder / "sub").mkdir()  # folders are left alone
    gone = store.prune_folder(folder, [folder / "a.json", str(folder / "b.json")])
    assert gone == [folder / "old.json"]
    assert sorted(f.name for f in folder.iterdir()) == ["a.json", "b.json", "sub"]
    assert store.prune_folder(folder, [folder / "a.json", folder / "b.json"]) == []
    with pytest.raises(FileNotFoundError, match="no such folder"):
        store.prune_folder(tmp_path / "missing", [])


CLF = "data/models/clf/seed0"  # a folder output of the committed run (three classifiers, 1.6 MiB)
CLF_FILE = f"{CLF}/middle_right.pt"


@pytest.fixture(scope="module")
def head_clone(tmp_path_factory) -> Path:
    """A clone of the committed HEAD (objects shared with this repository: no copy of git's history)."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: no committed HEAD to clone")
    clone = tmp_path_factory.mktemp("head") / "clone"
    _git("clone", "-q", "--shared", str(ROOT), str(clone), cwd=clone.parent)
    return clone


@pytest.fixture
def clone(head_clone, monkeypatch) -> Path:
    """The HEAD clone as the working directory, with CLF not restored and no DVC cache; the store objects of
    CLF (its folder listing and files) are put back as they were afterwards."""
    listing = _lock_md5(head_clone, CLF)
    entries = json.loads(store.object_path(listing, head_clone).read_bytes())
    objects = [store.object_path(m, head_clone) for m in [listing] + [e["md5"] for e in entries]]
    saved = {p: p.read_bytes() for p in objects}
    for p in (head_clone / CLF, head_clone / ".dvc" / "cache"):
        shutil.rmtree(p, ignore_errors=True)
    monkeypatch.chdir(head_clone)
    yield head_clone
    for p, data in saved.items():
        p.write_bytes(data)
    (head_clone / ".dvc" / "config.local").unlink(missing_ok=True)


def _lock_md5(repo: Path, path: str) -> str:
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    return next(o["md5"] for s in lock["stages"].values() for o in s.get("outs", []) if o["path"] == path)


def _store_cli(capsys, *argv: str) -> tuple[int, str, str]:
    """`python -m cfb_lib.store ARGV` in the working directory: (exit code, stdout, stderr)."""
    try:
        store.main(list(argv))
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def _file_object(repo: Path) -> Path:
    """The store object of CLF_FILE, found through the folder listing dvc.lock names."""
    entries = json.loads(store.object_path(_lock_md5(repo, CLF), repo).read_bytes())
    return store.object_path(next(e["md5"] for e in entries if e["relpath"] == "middle_right.pt"), repo)


@pytest.mark.parametrize("verify", ["false", "true"])
def test_restore_and_verify_refuse_a_corrupted_object(clone, capsys, verify):
    """Seven bytes of a classifier's object overwritten: restore exits 1 naming the output file and the object
    (whether DVC writes the bad bytes, verify = false, or leaves the folder out, verify = true), verify too."""
    subprocess.run([sys.executable, "-m", "dvc", "remote", "modify", "--local", "store", "verify", verify],
                   check=True)
    obj = _file_object(clone)
    rel = obj.relative_to(clone).as_posix()
    with open(obj, "r+b") as f:
        f.seek(1000)
        f.write(b"XXXXXXX")
    code, out, err = _store_cli(capsys, "restore", CLF)
    assert code == 1 and "restored in" not in out, err
    line = next(ln for ln in err.splitlines() if CLF_FILE in ln)
    assert f"its store object {rel} is corrupt" in line and "`dvc repro classifiers@0`" in line
    assert f"-- {rel}` restores the object from an earlier commit" in line
    assert ("is missing" if verify == "true" else "has md5") in line
    if verify == "false":  # DVC copied the bad bytes; the check read them
        assert (clone / CLF_FILE).exists()
    code, out, err = _store_cli(capsys, "verify")
    assert code == 1 and f"error: {rel} is corrupt" in err and f"the object of {CLF_FILE}" in err, err


def test_restore_refuses_a_missing_object(clone, capsys):
    obj = _file_object(clone)
    obj.unlink()
    code, out, err = _store_cli(capsys, "restore", CLF)
    assert code == 1 and "restored in" not in out
    assert f"{CLF_FILE} is missing; its store object {obj.relative_to(clone).as_posix()} is missing" in err, err
    code, _, err = _store_cli(capsys, "verify")
    assert code == 1 and f"{CLF} is not in the store" in err and "(middle_right.pt)" in err, err


def test_an_intact_store_passes_restore_and_verify(clone, capsys):
    code, out, err = _store_cli(capsys, "restore", CLF)
    assert code == 0 and "restored in" in out and "error" not in err, err
    obj = _file_object(clone)
    assert hashlib.md5((clone / CLF_FILE).read_bytes()).hexdigest() == obj.parent.name + obj.name
    code, out, err = _store_cli(capsys, "verify")
    assert code == 0 and "every object in it is intact" in out, err
    code, _, err = _store_cli(capsys, "restore", "data/models/nothing_here")
    assert code == 1 and "data/models/nothing_here: no output" in err


def test_the_checks_use_dvcs_own_hashes_and_name_what_is_wrong(tmp_path, monkeypatch, capsys):
    """On a toy repository: a folder (binary and CRLF text files) and a file, added and pushed by DVC, pass
    both checks; a changed or missing workspace file, a corrupt or stray object and a listing that names an
    absent object are each named, and `push` fails on them."""
    repo = _project_like_repo(tmp_path / "r")
    folder = repo / "data" / "checkpoints" / "run_a"
    folder.mkdir(parents=True)
    (folder / "state.bin").write_bytes(bytes(range(256)) * 8)
    (folder / "curve.csv").write_bytes(b"step,loss\r\n0,1.5\r\n")
    (repo / "data" / "one.txt").write_bytes(b"a\r\nb\r\n")
    store.track(["data/checkpoints/run_a"], root=repo)
    subprocess.run([sys.executable, "-m", "dvc", "add", "-q", "data/one.txt"], cwd=repo, check=True)
    monkeypatch.chdir(repo)
    code, out, err = _store_cli(capsys, "push", "--no-prune")
    assert code == 0 and "every object in it is intact" in out, err
    outputs = store._cached_outputs(repo)
    assert len(outputs) == 2
    assert store.check_workspace(outputs, repo) == [] and store.corrupt_objects(repo, outputs) == []

    (folder / "curve.csv").write_bytes(b"step,loss\n0,1.5\n")
    (repo / "data" / "one.txt").unlink()
    problems = store.check_workspace(outputs, repo)
    assert len(problems) == 2 and "data/checkpoints/run_a/curve.csv has md5" in problems[0]
    assert "data/one.txt is missing; its store object data/store/files/md5/" in problems[1]
    assert store.check_workspace(outputs, repo, excused={"data/one.txt.dvc", "data/checkpoints/run_a.dvc"}) == []

    text = next(o for o in outputs if o.path == "data/one.txt")
    obj = store.object_path(text.md5, repo)
    obj.write_bytes(b"a\nb\n")
    (obj.parent / "stray.tmp").write_text("")
    run = next(o for o in outputs if o.path.endswith("run_a"))
    state = next(e["md5"] for e in json.loads(store.object_path(run.md5, repo).read_text())
                 if e["relpath"] == "state.bin")
    store.object_path(state, repo).unlink()
    problems = store.corrupt_objects(repo, outputs)
    assert len(problems) == 3, problems
    assert any(f"{obj.relative_to(repo).as_posix()} is corrupt" in p and "data/one.txt" in p for p in problems)
    assert any("stray.tmp is not a DVC object" in p for p in problems)
    assert any(f"lists state.bin as {state}, which the store lacks" in p for p in problems)
    problems = store.check_workspace(outputs, repo)
    assert any("data/one.txt is missing" in p and "is corrupt" in p for p in problems)
    code, _, err = _store_cli(capsys, "push", "--no-prune")
    assert code == 1 and f"error: {obj.relative_to(repo).as_posix()} is corrupt" in err, err


def test_the_store_remote_verifies_what_it_pulls():
    """With `verify = true` DVC re-hashes what it pulls from the store and leaves out an object that does not
    match its name, rather than writing it into the workspace."""
    r = subprocess.run([sys.executable, "-m", "dvc", "config", "remote.store.verify"], cwd=ROOT,
                       capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "true"


def test_from_history_reads_a_pruned_file_from_an_old_commit_and_checks_it(tmp_path):
    """A folder output's file comes back from the store of the commit that held it, after the store
    dropped it; a file the folder never held, or an object whose bytes changed, is an error naming it."""
    repo = tmp_path / "repo"
    repo.mkdir()
    _git("init", "-q", cwd=repo)
    blob = b"snapshot bytes"
    md5 = hashlib.md5(blob).hexdigest()
    listing = json.dumps([{"md5": md5, "relpath": "model_60000.pt"}]).encode()
    dir_md5 = hashlib.md5(listing).hexdigest() + ".dir"
    for name, content in ((md5, blob), (dir_md5, listing)):
        obj = store.object_path(name, repo)
        obj.parent.mkdir(parents=True, exist_ok=True)
        obj.write_bytes(content)
    (repo / "run.dvc").write_text(yaml.safe_dump({"outs": [{"md5": dir_md5, "path": "run"}]}))
    _git("add", "-A", cwd=repo)
    _git("commit", "-qm", "held", cwd=repo)
    old = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    store.object_path(md5, repo).unlink()  # a later push pruned it
    _git("add", "-A", cwd=repo)
    _git("commit", "-qm", "pruned", cwd=repo)
    assert store.from_history(old, "run.dvc", "model_60000.pt", repo) == blob
    with pytest.raises(FileNotFoundError, match="model_30000.pt"):
        store.from_history(old, "run.dvc", "model_30000.pt", repo)
    with pytest.raises(FileNotFoundError, match="not in commit"):
        store.from_history("HEAD", "run.dvc", "model_60000.pt", repo)  # the object is gone from HEAD's store
    store.object_path(md5, repo).write_bytes(b"snapshot bytez")
    _git("add", "-A", cwd=repo)
    _git("commit", "-qm", "corrupt", cwd=repo)
    with pytest.raises(ValueError, match="corrupt"):
        store.from_history("HEAD", "run.dvc", "model_60000.pt", repo)
