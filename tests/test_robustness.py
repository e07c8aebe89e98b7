"""Issue 10, "nothing silently wrong": unsafe or inconsistent parameters fail early and clearly, outputs survive
a failed check, the documented commands work without an activated environment, and leftovers are cleaned.

(Items 1 and 9, data fingerprints and byte-identical files, are tested in test_fb, test_td7 and
test_classifiers.)
"""

from __future__ import annotations

import dataclasses
import copy
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from cfb_lib import cfb, check, common, config, envs, run_notebook

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(sys.executable).parent.parent  # the environment running the tests (ROOT/.venv under `make test`)


def params() -> dict:
    return config.load_params(ROOT / "params.yaml")


def check_error(p: dict) -> str:
    with pytest.raises(config.ConfigError) as e:
        check.check_params(p, ROOT)
    return str(e.value)


def copy_repo(dst: Path) -> Path:
    """The repository's files in `dst`, a fresh git repository, with the test environment as `.venv`."""
    return common.copy_worktree(ROOT, dst, VENV)


def user_env() -> dict:
    """A user's shell without an activated environment: PATH has no venv, nothing points into it."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "CFB_PYTHON")}
    return {**env, "PATH": "/usr/bin:/bin", "DVC_NO_ANALYTICS": "1", "MUJOCO_GL": "disable"}


# --------------------------------------------------------------------------------- 2. context names


@pytest.mark.parametrize("name", ["../../../x", "a/b", "Top", "1st", "top left", "", "x" * 41])
def test_unsafe_context_names_are_refused(name):
    with pytest.raises(ValueError, match="is not allowed"):
        envs.context_from_dict(name, {"task": "reach_top_left", "obstacles": []})


def test_context_names_colliding_with_derived_file_names_are_refused():
    p = params()
    p["contexts"]["top_left_inference"] = copy.deepcopy(p["contexts"]["top_left"])
    with pytest.raises(ValueError, match="'_inference' would collide"):
        envs.load_contexts(p)
    assert "would collide" in check_error(p)
    envs.Context("my_context_2", task="reach_top_left")  # a plain identifier is fine


# ----------------------------------------------------------------------------------------- 3. seeds


@pytest.mark.parametrize("seeds, message", [([0, 0], "seed 0 is listed twice"), ([], "non-empty list"),
                                            (None, "non-empty list"), ([0, -1], "must be >= 0"),
                                            ([0, "1"], r"seeds\[1\]: expected an integer")])
def test_duplicate_or_missing_seeds_are_refused(seeds, message):
    with pytest.raises(config.ConfigError, match=message):
        config.parse_seeds(seeds)
    p = params()
    p["seeds"] = seeds
    assert check_error(p)
    assert config.parse_seeds([2, 0, 1]) == [2, 0, 1]


def test_the_notebooks_that_pool_seeds_parse_them():
    for nb in ("04_cfb_evaluation.py", "06_results.py"):
        text = (ROOT / "notebooks" / nb).read_text()
        assert 'config.parse_seeds(P["seeds"])' in text and 'in P["seeds"]' not in text, nb


# ----------------------------------------------------------------------------- 4. ExORL as a DVC dep


def test_exorl_folder_is_a_dependency_of_the_collect_stages():
    collect = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["collect"]["do"]
    assert check.EXORL_DIR in collect["deps"]
    assert (ROOT / check.EXORL_DIR / "README.md").is_file()  # the dependency exists in every clone
    ignored = subprocess.run(["git", "check-ignore", "-q", f"{check.EXORL_DIR}/README.md"], cwd=ROOT)
    assert ignored.returncode == 1, "data/exorl/README.md must be tracked"
    p = params()
    p["data"]["exorl_dir"] = "data/exorl/buffer"
    check.check_params(p, ROOT)
    for outside in ("/tmp/exorl", "data/exorl/../elsewhere", "exorl"):
        p["data"]["exorl_dir"] = outside
        assert "is not inside data/exorl/" in check_error(p)


# ------------------------------------------------------------------------ 5. validate before any stage


def test_every_section_is_validated():
    check.check_params(params(), ROOT)
    for prof in sorted((ROOT / "profiles").glob("*.yaml")):
        check.check_params(config.merge(params(), config.load_yaml(prof)), ROOT)
    cases = [
        (("data", "train_step"), 3, "unknown key data.train_step"),
        (("fb", "lr"), "fast", "fb.lr: expected a number"),
        (("td7", "num_steps"), -1, "td7"),
        (("classifiers", "hiden"), 3, "unknown key classifiers.hiden"),
        (("evaluation", "rollouts"), "ten", "evaluation.rollouts"),
        (("runtime", "threads"), -2, "runtime"),
        (("env", "reward"), "quadratic", "env"),
        (("train_tasks",), ["reach_top_left", "reach_middle"], "unknown task 'reach_middle'"),
        (("surprise",), {}, "unknown section 'surprise'"),
    ]
    for keys, value, message in cases:
        p = params()
        d = p
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
        assert message in check_error(p), (keys, check_error(p))
    p = params()
    del p["td7"]
    assert "no section 'td7'" in check_error(p)


def test_a_profile_may_add_contexts_but_no_other_key():
    merged = config.merge(params(), config.load_yaml(ROOT / "profiles/distance.yaml"))
    assert set(params()["contexts"]) < set(merged["contexts"]) and "cup_10cm" in merged["contexts"]
    assert merged["contexts"]["top_left"] == params()["contexts"]["top_left"]
    with pytest.raises(config.ConfigError, match="profile key fb.lr_bb does not exist"):
        config.merge(params(), {"fb": {"lr_bb": 1.0}})
    p = config.merge(params(), {"contexts": {"mine": {"task": "reach_top_left", "obstcles": []}}})
    assert "unknown key 'obstcles'" in check_error(p)


def test_command_line_sets_change_a_section_and_name_an_unknown_key():
    fb = params()["fb"]
    out = config.apply_sets(fb, ["arch.b_hidden_dim=256", "lr=1e-4", "target_heads=min"], "fb")
    assert out["arch"]["b_hidden_dim"] == 256 and out["arch"]["f_hidden_dim"] == fb["arch"]["f_hidden_dim"]
    assert out["lr"] == "1e-4" and out["target_heads"] == "min"  # YAML values, as in params.yaml
    assert fb["arch"]["b_hidden_dim"] != 256  # the section itself is left alone
    assert config.apply_sets(fb, [], "fb") == fb
    with pytest.raises(config.ConfigError, match="--set key fb.arch.b_hiden does not exist"):
        config.apply_sets(fb, ["arch.b_hiden=3"], "fb")
    with pytest.raises(config.ConfigError, match="expected KEY=VALUE"):
        config.apply_sets(fb, ["lr"], "fb")


def test_exponent_floats_that_yaml_reads_as_strings_are_numbers():
    p = config.merge(params(), yaml.safe_load("fb: {lr_b: 1e-6, lr: 3E-4}"))
    assert p["fb"]["lr_b"] == "1e-6"  # PyYAML (YAML 1.1) leaves these as strings
    check.check_params(p, ROOT)
    from cfb_lib.fb import FBConfig
    cfg = config.from_dict(FBConfig, p["fb"], "fb")
    assert (cfg.lr_b, cfg.lr) == (1e-6, 3e-4)
    for bad in ("1e", "e-6", "1e-6x", "nan"):
        p["fb"]["lr_b"] = bad
        assert "fb.lr_b: expected a number" in check_error(p), bad


def test_check_stage_comes_first_and_keeps_dvc_status_clean():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    chk = stages["check"]
    assert "always_changed" not in chk
    assert chk["params"] == [{"params.yaml": None}]  # the whole file, unknown sections included
    out = next(iter(chk["outs"][0]))
    assert (ROOT / out).read_text() == check.OK_TEXT  # a fixed line: valid changes re-run nothing downstream
    for name, stage in stages.items():
        if name != "check":
            assert out in stage.get("do", stage)["deps"], f"stage {name} does not depend on the check stage"


@pytest.mark.slow
def test_documented_commands_work_without_an_activated_environment_and_a_typo_keeps_outputs(tmp_path):
    """Issue 10.5 and 10.6, as a user runs them: `.venv/bin/dvc repro <stage>` with a PATH that has no venv."""
    repo = copy_repo(tmp_path)
    env = user_env()
    dvc = [str(repo / ".venv" / "bin" / "dvc")]
    proc = subprocess.run(dvc + ["repro", "check"], cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (repo / "reports/params_check.txt").read_text() == check.OK_TEXT
    # a typo: dvc repro stops at the check stage, naming the key; no later stage's outputs are removed
    p = config.load_params(repo / "params.yaml")
    p["data"]["train_step"] = p["data"].pop("train_steps")
    (repo / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    kept = {f: (repo / f).read_bytes() for f in ("metrics/data.json", "figures/fig2_contexts.png",
                                                 "metrics/fb_seed0.json", "results/table1.md")}
    proc = subprocess.run(dvc + ["repro"], cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "unknown key data.train_step" in proc.stdout + proc.stderr
    assert "check" in proc.stdout + proc.stderr and "Running stage 'collect@" not in proc.stdout
    assert {f: (repo / f).read_bytes() for f in kept} == kept
    # make repro STAGE=... is the Makefile's form of the same command
    assert "repro:" in (ROOT / "Makefile").read_text()


def test_stage_commands_do_not_use_the_python_on_path():
    for name, stage in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"].items():
        cmd = stage.get("do", stage)["cmd"]
        assert cmd.startswith("sh tools/python -m cfb_lib."), (name, cmd)
    env = user_env()
    out = subprocess.run(["sh", "tools/python", "-c", "import sys, torch; print(sys.prefix)"], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout.strip()
    assert Path(out).resolve() == (ROOT / ".venv").resolve()


# ------------------------------------------------------------------------------------ 7. clear errors


NOTEBOOK = """# %% tags=["parameters"]
x = 1

# %%
print("x is", x)
assert x == 1, "x must be 1"
"""


@pytest.fixture
def tiny_notebook(tmp_path, monkeypatch):
    """A two-cell jupytext notebook in a scratch 'repository' (the working directory)."""
    repo = tmp_path / "repo"
    repo.mkdir()
    (repo / "nb.py").write_text(NOTEBOOK)
    (repo / "params.yaml").write_text("seeds: [0]\n")
    monkeypatch.chdir(repo)
    return repo


def run_main(*argv) -> str:
    with pytest.raises(SystemExit) as e:
        run_notebook.main(list(argv))
    return str(e.value.code)


@pytest.mark.slow
def test_run_notebook_writes_outside_the_repository_and_reports_real_errors(tiny_notebook, tmp_path):
    out = tmp_path / "elsewhere" / "out.ipynb"
    run_notebook.main(["nb.py", str(out)])
    text = out.read_text()
    assert "x is 1" in text and str(tiny_notebook) not in text
    # a failing cell: one message naming the error, the executed notebook kept, nothing hides it
    msg = run_main("nb.py", str(out), "-p", "x", "2")
    assert "failed in cell" in msg and "AssertionError: x must be 1" in msg and str(out) in msg
    assert "x must be 1" in out.read_text()
    assert "not found" in run_main("missing.py", str(out))
    msg = run_main("nb.py", str(out), "--kernel", "no_such_kernel")
    assert "Jupyter kernel 'no_such_kernel' is not installed" in msg and "make setup" in msg


def test_unknown_ablation_context_is_a_config_error():
    contexts = envs.load_contexts(params())
    assert cfb.ablation_context(contexts, "top_left").name == "top_left"
    for name in ("nope", "train"):
        with pytest.raises(config.ConfigError, match=f"cfb.ablation_context: '{name}' is not a test context"):
            cfb.ablation_context(contexts, name)
    p = params()
    p["cfb"]["ablation_context"] = "nope"
    assert "is not a test context" in check_error(p)
    text = (ROOT / "notebooks/04_cfb_evaluation.py").read_text()
    assert "cfb_lib.ablation_context(CONTEXTS, CFB.ablation_context)" in text


def test_obstacle_that_seals_the_target_room_says_the_target_cannot_be_reached():
    seal = [{"center": [0.0, 0.24], "half_size": [0.02, 0.06]}, {"center": [0.24, 0.0], "half_size": [0.06, 0.02]}]
    with pytest.raises(ValueError, match="target of reach_top_right at .* cannot be reached"):
        envs.context_from_dict("sealed", {"task": "reach_top_right", "obstacles": seal})
    envs.context_from_dict("detour", {"task": "reach_top_right", "obstacles": seal[:1]})  # one doorway: fine
    cover = [{"center": [0.15, 0.15], "half_size": [0.03, 0.03]}]
    with pytest.raises(ValueError, match="cannot be reached"):
        envs.context_from_dict("covered", {"task": "reach_top_right", "obstacles": cover})


def test_empty_or_incomplete_contexts_section_says_so():
    for spec, message in (({}, "needs a `train` context and at least one test context"),
                          ({"train": {"task": None, "obstacles": []}}, "at least one test context"),
                          ({"train": {}, "x": {"obstacles": []}}, "a test context needs a task")):
        with pytest.raises(ValueError, match=message):
            envs.load_contexts({"contexts": spec})
    with pytest.raises(ValueError, match="no `contexts` section"):
        envs.load_contexts({"env": {}})


def test_duplicate_yaml_keys_fail_also_in_a_notebook_run_by_hand(tmp_path, monkeypatch):
    text = (ROOT / "params.yaml").read_text().replace("  seed: 0\n", "  seed: 0\n  seed: 1\n", 1)
    assert text.count("  seed: 1\n") == 1
    (tmp_path / "params.yaml").write_text(text)
    with pytest.raises(config.ConfigError, match="duplicate key 'seed' at line"):
        config.load_params(tmp_path / "params.yaml")
    monkeypatch.chdir(tmp_path)  # a notebook run by hand reads params.yaml through config.fill
    with pytest.raises(config.ConfigError, match="duplicate key 'seed'"):
        config.fill(data=None)
    shutil.copy(ROOT / "params.yaml", tmp_path / "params.yaml")
    (tmp_path / "profile.yaml").write_text("fb: {lr: 0.1}\nfb: {lr: 0.2}\n")
    with pytest.raises(config.ConfigError, match="duplicate key 'fb'"):
        config.apply_profile(tmp_path / "profile.yaml", tmp_path / "params.yaml")


# ------------------------------------------------------------------------------- 8. Makefile stamp


def test_make_reinstalls_when_the_lock_content_changes_not_on_dates(tmp_path):
    if not shutil.which("make"):
        pytest.skip("make is not installed")
    for f in ("Makefile", "environment.lock", "pyproject.toml"):
        shutil.copy2(ROOT / f, tmp_path / f)
    make = ["make", "-s", f"PYTHON={sys.executable}"]

    def up_to_date() -> bool:
        return subprocess.run(make + ["-q", "setup"], cwd=tmp_path).returncode == 0

    dry = subprocess.run(make + ["-n", "setup"], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert "pip install -q -r environment.lock" in dry
    stamp_cmd = next(line for line in dry.splitlines() if line.startswith("echo ") and ".installed-" in line)
    (tmp_path / ".venv").mkdir()
    subprocess.run(stamp_cmd, shell=True, cwd=tmp_path, check=True)  # as if the install had just finished
    assert up_to_date()
    lock = tmp_path / "environment.lock"
    original = lock.read_text()
    lock.write_text(original.replace("torch==", "torch>=", 1))
    os.utime(lock, (946684800, 946684800))  # edited, but dated 2000: older than the stamp
    assert not up_to_date(), "a changed environment.lock must reinstall, whatever its date"
    lock.write_text(original)  # same content, new date: nothing to do
    assert up_to_date()


# ------------------------------------------------------------------ 10. leftovers of killed runs


def test_leftovers_of_a_killed_run_are_ignored_and_cleaned(tmp_path):
    for name in ("reports/.01_data.src.k3j_x1.ipynb", "reports/.01_data.running.ipynb", "figures/.x.png.ab12.tmp"):
        ignored = subprocess.run(["git", "check-ignore", "-q", name], cwd=ROOT)
        assert ignored.returncode == 0, f"{name} is not ignored by git"
    out = tmp_path / "reports" / "01_data.ipynb"
    out.parent.mkdir()
    stale = [out.parent / ".01_data.src.k3j_x1.ipynb", out.parent / ".01_data.running.ipynb"]
    keep = [out.parent / ".02_fb_seed0.running.ipynb", out.parent / "01_data.ipynb"]
    for p in stale + keep:
        p.write_text("{}")
    assert sorted(run_notebook.clean_stale(out)) == sorted(stale)
    assert not any(p.exists() for p in stale) and all(p.exists() for p in keep)
    assert "clean_stale(out)" in Path(run_notebook.__file__).read_text()  # called by every run


# ------------------------------------------------------------------------------ 11. data/README.md


def test_data_readme_is_tracked_and_names_every_folder_and_stage():
    import re

    readme = ROOT / "data" / "README.md"
    assert readme.is_file()
    assert subprocess.run(["git", "check-ignore", "-q", "data/README.md"], cwd=ROOT).returncode == 1
    text = readme.read_text()
    sources = "".join(p.read_text() for p in [*(ROOT / "notebooks").glob("*.py"), ROOT / "dvc.yaml"])
    folders = set()
    for first, second in re.findall(r"\bdata/([a-z]+)\b(?:/([a-z0-9]+)\b)?", sources):
        folders.add(f"{first}/{second}/" if first == "models" and second else f"{first}/")
    assert {"datasets/", "cache/", "checkpoints/", "models/fb/", "models/clf/", "models/td7/"} <= folders
    for folder in folders:
        assert f"`{folder}`" in text, f"data/README.md does not describe data/{folder}"
    for stage in ("`data`", "`fb@<seed>`", "`classifiers@<seed>`", "`td7@<seed>`"):
        assert stage in text


def test_readme_table1_is_the_committed_results_table():
    """The README's Table 1 is copied from `results/table1.md`, never typed: its rows must be that file's rows."""
    table = [line for line in (ROOT / "results" / "table1.md").read_text().splitlines() if line.startswith("|")]
    readme = (ROOT / "README.md").read_text().splitlines()
    start = next((i for i, line in enumerate(readme) if line.lstrip("#").strip() == "Table 1"), None)
    assert start is not None, "README.md has no 'Table 1' section"
    rows = []
    for line in readme[start + 1:]:
        if line.startswith("|"):
            rows.append(line)
        elif rows:
            break
    assert rows == table, "README.md's Table 1 differs from results/table1.md: copy the file's rows"
    note = next(line for line in (ROOT / "results" / "table1.md").read_text().splitlines() if line.startswith("IQM"))
    assert note in readme, "README.md lacks results/table1.md's note line under Table 1"


# ------------------------------------------------------------------------------- 9. common helpers


def test_save_checkpoint_is_byte_identical_whatever_the_file_name(tmp_path):
    state = {"w": torch.arange(6.0).reshape(2, 3), "step": 3, "curve": [{"step": 1, "loss": 0.5}]}
    common.save_checkpoint(tmp_path / "a.pt", state)
    common.save_checkpoint(tmp_path / "sub" / "a_much_longer_name.pt", state)
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "sub" / "a_much_longer_name.pt").read_bytes()
    assert torch.equal(common.load_checkpoint(tmp_path / "a.pt")["w"], state["w"])


def test_data_fingerprint_follows_content():
    import numpy as np

    a = {"observation": np.zeros((3, 4), np.float32), "action": np.ones((3, 2), np.float32)}
    b = {"action": np.ones((3, 2), np.float32), "observation": np.zeros((3, 4), np.float32)}
    assert common.data_fingerprint(a) == common.data_fingerprint(b)  # key order does not matter
    c = {**a, "action": a["action"].copy()}
    c["action"][2, 1] = 0.5
    assert common.data_fingerprint(c) != common.data_fingerprint(a)
    assert common.data_fingerprint({"x": np.zeros(4, np.float32)}) != common.data_fingerprint({"x": np.zeros(4)})
    # the notebooks and the probes' --stage-run key their runs with stage_run_dir, which folds the data in
    # (tests/test_fb.py and tests/test_td7.py check that other data gets another folder)
    for path in ("notebooks/02_fb_pretraining.py", "notebooks/05_td7_oracle.py", "benchmarks/fb/fb_probe.py",
                 "benchmarks/td7/td7_probe.py"):
        assert "stage_run_dir(" in (ROOT / path).read_text(), path


def test_the_paper_profile_keeps_the_papers_fb_and_td7_settings():
    """Whatever the default profile changes, profiles/paper.yaml gives Tables 3 and 4 (the dataclass defaults)."""
    from cfb_lib.fb import FBConfig
    from cfb_lib.td7 import TD7Config

    merged = config.merge(params(), config.load_yaml(ROOT / "profiles/paper.yaml"))
    fb_cfg = config.from_dict(FBConfig, merged["fb"], "fb")
    td7_cfg = config.from_dict(TD7Config, merged["td7"], "td7")
    skip = {"log_every", "eval_every", "checkpoint_every", "snapshot_every", "device", "num_steps", "inference_labels"}
    for cfg, ref in ((fb_cfg, FBConfig()), (td7_cfg, TD7Config())):
        for f in dataclasses.fields(ref):
            if f.name not in skip:
                assert getattr(cfg, f.name) == getattr(ref, f.name), (type(ref).__name__, f.name)


def test_the_collect_stages_follow_the_action_repeat(tmp_path):
    """env.action_repeat is a parameter of every collect stage and reaches the collection; 3 is refused."""
    from cfb_lib import collect, data

    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert "env.action_repeat" in stages["collect"]["do"]["params"]
    p = params()
    p["env"]["action_repeat"] = 3
    assert "action_repeat" in check_error(p)  # not a divisor of the episode
    p["env"]["action_repeat"] = 2
    p["data"].update(train_steps=1000, agent="random", random_baseline_steps=0, workers=1, n_envs=2,
                     inference_size=100)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(p))
    collect.run("train", tmp_path / "params.yaml", tmp_path, progress=False)
    ds = data.load_dataset(tmp_path / "data/datasets/train.npz")
    assert ds.meta["action_repeat"] == 2 and ds.step.max() == 499


def test_fb_action_reaches_the_fb_and_cfb_policies():
    """evaluation.fb_action is what the cfb stage's policies act with (a typo is refused)."""
    import numpy as np
    import torch

    from cfb_lib import data, evaluation as ev, fb

    model = fb.FBModel(fb.FBArch(z_dim=8, preprocessor_hidden_dim=16, preprocessor_output_dim=16, f_hidden_dim=16,
                                 b_hidden_dim=16, actor_hidden_dim=16))
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.3, 0.3, (64, 4)).astype(np.float32)
    labels = data.Dataset(obs, rng.uniform(-1, 1, (64, 2)).astype(np.float32), obs, np.zeros(64, np.int32),
                          np.zeros(64, np.int32))
    env = ev.EnvConfig()
    acts = {a: cfb.task_policy(model, labels, "reach_top_left", env, action=a)(obs[:8]) for a in ("actor", "greedy")}
    z = cfb.task_z(model, labels, "reach_top_left", env)
    np.testing.assert_allclose(acts["greedy"], model.act(torch.as_tensor(obs[:8]), z, "greedy").numpy())
    assert not np.allclose(acts["actor"], acts["greedy"])
    p = params()
    p["evaluation"]["fb_action"] = "greedyy"
    assert "fb_action" in check_error(p)
