"""The artifact store (cfb_lib.store): what dvc.lock names is stored, and training continues in a fresh clone."""

from __future__ import annotations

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
    store.restore(clone)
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
