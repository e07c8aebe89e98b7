"""The notebooks and the DVC pipeline: parameter plumbing, and the whole pipeline at smoke size.

The end-to-end tests copy the repository into two temporary folders at the smoke profile: the Ray sweep
runs the whole pipeline in one (every notebook executed by papermill, every item recorded in dvc.lock),
`dvc repro` runs one FB item (and the collection it needs) in the other meanwhile, and their common outputs
must be equal;
the committed outputs stay as they are.
"""

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cfb_lib import common, compare, config, run_notebook

ROOT = Path(__file__).resolve().parents[1]


def stages():
    with open(ROOT / "dvc.yaml") as fh:
        return yaml.safe_load(fh)["stages"]


def stage_command(stage: dict) -> list[str]:
    cmd = stage["do"]["cmd"] if "do" in stage else stage["cmd"]
    return shlex.split(cmd if isinstance(cmd, str) else cmd[-1])


def notebook_stages() -> dict[str, dict]:
    """The stages that execute a notebook (all but `check` and `collect`, which run a module)."""
    return {k: v for k, v in stages().items() if "cfb_lib.run_notebook" in stage_command(v)}


def test_every_stage_section_is_a_notebook_parameter_and_tracked():
    import jupytext

    assert set(stages()) - set(notebook_stages()) == {"check", "collect"}
    for name, stage in notebook_stages().items():
        argv = stage_command(stage)
        nb_path = argv[argv.index("cfb_lib.run_notebook") + 1]
        secs = argv[argv.index("--sections") + 1:]
        secs = secs[: next((i for i, a in enumerate(secs) if a.startswith("-")), len(secs))]
        names = run_notebook.parameter_names(jupytext.read(ROOT / nb_path))
        assert set(secs) <= names, (name, set(secs) - names)
        tracked = set((stage.get("do", stage)).get("params", []))
        assert set(secs) <= tracked, f"stage {name}: sections {set(secs) - tracked} are not in params"
        assert nb_path in (stage.get("do", stage))["deps"]


def test_params_key_missing_from_parameters_cell_fails_naming_it(tmp_path):
    params = config.load_params(ROOT / "params.yaml")
    params["surprise"] = {"a": 1}
    p = tmp_path / "params.yaml"
    p.write_text(yaml.safe_dump(params))
    with pytest.raises(config.ConfigError, match="key 'surprise' is not a parameter of notebooks/01_data.py"):
        run_notebook.build_parameters("notebooks/01_data.py", ["data", "surprise"], [], str(p))


def test_profiles_only_override_existing_keys(tmp_path):
    for prof in sorted((ROOT / "profiles").glob("*.yaml")):
        p = tmp_path / "params.yaml"
        shutil.copy(ROOT / "params.yaml", p)
        merged = config.apply_profile(prof, p)  # raises ConfigError on a key params.yaml lacks
        assert config.load_params(p) == merged
    bad = tmp_path / "bad.yaml"
    bad.write_text("data:\n  train_step: 3\n")
    with pytest.raises(config.ConfigError, match="data.train_step does not exist"):
        config.apply_profile(bad, p)


def snapshot(root: Path) -> dict[str, int]:
    """Modification times of the pipeline outputs (metrics, figures, reports, dvc.lock, params.yaml); hidden
    files (the temporary notebooks of a stage running in the checkout meanwhile) do not count."""
    paths = [root / "dvc.lock", root / "params.yaml"]
    for sub in ("metrics", "figures", "reports", "results"):
        if (root / sub).exists():
            paths += sorted(p for p in (root / sub).glob("*") if not p.name.startswith("."))
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in paths if p.exists()}


SERIAL_STAGES = ("fb@1",)
"""what the serial `dvc repro` of the smoke test runs (with the stages it needs: check, collect@train), to
compare with the same items of the Ray sweep's run of the whole pipeline: one trained item and one collection
exercise how the sweep runs an item (its own process, thread count, environment, seed); that the classifiers
and TD7 are deterministic in one process is tested on their own (test_classifiers, test_td7), so they are not
trained a second time here (the serial run shares the two cores with the sweep)"""


@pytest.fixture(scope="module")
def smoke_repo(tmp_path_factory):
    """Two temporary copies of the repository (tracked and untracked-not-ignored files), smoke profile: in
    the first the Ray sweep runs the whole pipeline (both cores), in the second `dvc repro` runs
    SERIAL_STAGES meanwhile (one stage at a time, one thread), so that the two runs' common items can be
    compared bit for bit. Yields (full, snapshot before, serial, env of full, env of serial)."""
    before = snapshot(ROOT)
    full = tmp_path_factory.mktemp("smoke_repo")
    # as a user runs the README's commands: `.venv/bin/dvc repro` in a clone whose .venv `make setup` made,
    # with no activated environment (PATH has no venv; the copy's cfb_lib comes first for the kernels)
    common.copy_worktree(ROOT, full, Path(sys.executable).parent.parent)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "CFB_PYTHON")}
    env.update({"PATH": "/usr/bin:/bin", "DVC_NO_ANALYTICS": "1", "MUJOCO_GL": "disable", "PYTHONPATH": str(full)})
    subprocess.run([".venv/bin/python", "-m", "cfb_lib.config", "smoke"], cwd=full, check=True, env=env)
    # the stored training and study state of the default run (checkpoint and study folders as .dvc files) is
    # not part of a smoke run: without its objects in this copy's cache, `dvc status` would list it as missing
    for tracked in [*(full / "data/checkpoints").glob("*.dvc"), *(full / "data/study").rglob("*.dvc")]:
        tracked.unlink()
    serial = tmp_path_factory.mktemp("smoke_serial") / "repo"
    shutil.copytree(full, serial, symlinks=True)
    serial_env = {**env, "PYTHONPATH": str(serial)}
    serial_log = serial.parent / "repro.log"
    with open(serial_log, "w") as log:
        repro = subprocess.Popen([".venv/bin/dvc", "repro", *SERIAL_STAGES], cwd=serial, env=serial_env,
                                 stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        proc = subprocess.run([".venv/bin/python", "-m", "cfb_lib.sweep"], cwd=full, env=env, capture_output=True,
                              text=True, timeout=1500)
        if proc.returncode:
            pytest.fail(f"the sweep (smoke) failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
        (full / "sweep.log").write_text(proc.stdout)
        assert repro.wait(timeout=900) == 0, serial_log.read_text()[-4000:]
        yield full, before, serial, env, serial_env
    finally:
        if repro.poll() is None:  # a test that failed early leaves no run behind
            repro.kill()
            repro.wait()


@pytest.mark.slow
def test_smoke_pipeline_executes_every_notebook(smoke_repo):
    smoke_repo, before = smoke_repo[:2]
    seeds = config.load_params(smoke_repo / "params.yaml")["seeds"]
    for name, stage in notebook_stages().items():
        argv = stage_command(stage)
        out = argv[argv.index("cfb_lib.run_notebook") + 2]
        for item in seeds if "${item}" in out else [None]:  # foreach stages: one notebook per seed
            nb = json.loads((smoke_repo / out.replace("${item}", str(item))).read_text())
            errors = [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])
                      if o.get("output_type") == "error"]
            assert not errors, (name, errors[:1])
    table = (smoke_repo / "results/table1.csv").read_text().splitlines()
    assert table[0] == "context,task,method,iqm,ci_low,ci_high,n_runs,n_seeds,iqm_seed_mean"
    assert len(table) == 1 + 6 * 4  # six (context, task) rows x FB, CFB, TD7, planner
    data = json.loads((smoke_repo / "metrics/data.json").read_text())
    smoke = yaml.safe_load((ROOT / "profiles/smoke.yaml").read_text())["data"]
    assert data["transitions"]["train"] >= smoke["train_steps"]
    assert set(data["transitions"]) == {"train", "top_left", "top_middle", "middle_right"}
    for fig in ("fig2_contexts", "fig3_datasets"):
        assert (smoke_repo / "figures" / f"{fig}.png").stat().st_size > 10_000
    # the outputs of this checkout were not touched by the smoke run
    assert snapshot(ROOT) == before


def test_executed_notebooks_carry_no_machine_paths(tmp_path):
    nb = {"cells": [{"cell_type": "code", "outputs": [{"text": f"{tmp_path}/.venv/lib/x.py:1: warning"}]}],
          "metadata": {"papermill": {"input_path": f"{tmp_path}/reports/.tmp.ipynb", "output_path": "x"}}}
    out = tmp_path / "reports" / "nb.ipynb"
    out.parent.mkdir()
    out.write_text(json.dumps(nb))
    run_notebook.scrub_paths(out, tmp_path, "notebooks/01_data.py")
    text = out.read_text()
    assert str(tmp_path) not in text and ".venv/lib/x.py" in text
    assert json.loads(text)["metadata"]["papermill"]["input_path"] == "notebooks/01_data.py"
    for committed in (ROOT / "reports").glob("*.ipynb"):
        if not committed.name.startswith("."):  # not the temporary copy of a stage running meanwhile
            assert str(ROOT) not in committed.read_text(), committed


@pytest.mark.slow
def test_ray_sweep_gives_what_serial_dvc_repro_gives(smoke_repo):
    """Items run side by side by the sweep (separate processes, one thread each) equal the serial run's."""
    full, _, serial, env, serial_env = smoke_repo
    seeds = config.load_params(full / "params.yaml")["seeds"]
    assert len(seeds) >= 2  # several independent items ran side by side
    out = (full / "sweep.log").read_text()
    assert "fb@1 finished" in out and "collect@top_left finished" in out and "results finished" in out
    ran = subprocess.run([".venv/bin/dvc", "status", *SERIAL_STAGES, "--with-deps"], cwd=serial, env=serial_env,
                         capture_output=True, text=True)
    assert ran.returncode == 0 and "changed" not in ran.stdout, ran.stdout  # the serial items are in its dvc.lock
    for f in ["metrics/fb_seed1.json", "metrics/collect/train.json"]:
        mine, ref = (json.loads((r / f).read_text()) for r in (full, serial))
        assert compare.without_timings(mine) == compare.without_timings(ref), f
    for f in ["metrics/fb_seed1_curve.csv", "data/models/fb/seed1.pt", "data/datasets/train.npz"]:
        assert (full / f).read_bytes() == (serial / f).read_bytes(), f
    status = subprocess.run([".venv/bin/dvc", "status"], cwd=full, env=env, capture_output=True, text=True)
    assert status.returncode == 0 and "changed" not in status.stdout, status.stdout
    # a second sweep finds nothing to do
    again = subprocess.run([".venv/bin/python", "-m", "cfb_lib.sweep"], cwd=full, env=env, capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 0 and "started" not in again.stdout, again.stdout


@pytest.mark.slow
def test_td7_stage_reuses_the_oracles_it_has(smoke_repo):
    """A re-run of td7@0 with unchanged settings, data and code (what adding a context does to the existing
    oracles) loads every stored oracle instead of training it, and reports the same returns."""
    serial, _, _, env = smoke_repo[:4]  # the sweep's whole run
    before = (serial / "metrics/td7/seed0.json").read_bytes()
    proc = subprocess.run([".venv/bin/dvc", "repro", "-f", "-s", "td7@0"], cwd=serial, env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    seconds = json.loads((serial / "metrics/td7_seconds_seed0.json").read_text())
    cells = json.loads(before)["returns"]
    assert seconds["train_seconds_this_call"] == {} and len(seconds["reused"]) == len({(r["context"], r["task"]) for r in cells})
    assert (serial / "metrics/td7/seed0.json").read_bytes() == before
