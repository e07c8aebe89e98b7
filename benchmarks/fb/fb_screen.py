"""Screening of FB's structural levers, side by side on the same data (docs/fb_study.md, "Lever screening").

    python benchmarks/fb/fb_screen.py collect --action-repeat 4          # the train data of the time-scale arms
    python benchmarks/fb/fb_screen.py train default --seed 0             # one arm, one seed, to --steps (60k)
    python benchmarks/fb/fb_screen.py train lr_actor --seed 1 --steps 150000   # continue an arm further
    python benchmarks/fb/fb_screen.py train my_pair --seed 0 --set fb.actor_every=2 --set env.action_repeat=4
    python benchmarks/fb/fb_screen.py report                              # table + figure at 60k updates
    python benchmarks/fb/fb_screen.py report --update 150000              # the continued runs' table (_150k files)
    python benchmarks/fb/fb_screen.py status                              # where each run stands (updates, minutes)
    python benchmarks/fb/fb_screen.py import-stage --seed 0              # the default arm from fb@0's run in git history

An *arm* is the default profile's `env` and `fb` sections with some settings changed (`ARMS`, or any name
with `--set section.key=value`, dotted keys reach `fb.arch`). Every arm also keeps a Polyak-averaged actor
(`SCREEN_FB["actor_ema"]`), which never enters training, so the averaged-actor lever is measured inside
every run, and the critic-greedy action (`fb.ACTIONS`) is an evaluation option of every run. An arm with
`env.action_repeat` k > 1 trains on its own train dataset, collected by the same RND agent deciding every
k physics steps (`collect`), and is evaluated with the same k.

Runs live in `data/study/fb_screen/<arm>_seed<s>/` (resumable checkpoint every 5k updates, learning curve
with 5-episode evaluations of the three actions every 10k, snapshots every 30k); `arm.json` records the
settings. The store keeps a run's curve, settings, pieces and last snapshot; its checkpoint only while the
run is unfinished or among the candidates to continue (`.dvcignore` lists the dropped ones). `report`
evaluates each run's snapshot at 60k updates (or `--update`): the four train tasks with
`evaluation.rollouts` episodes per action, the value maps' ascent share and Spearman ρ, and the true-Δr
ceiling in `top_left` (penalties 0.1 / 0.3 / 1 / 10) against FB there. Each such point (every episode's
return) is kept in `results/fb_screen/points/` and each run's curve in `results/fb_screen/curves/`, both
committed, so the table and figure need no model files and a re-run evaluates only new snapshots. It writes
`screen.csv` (one row per run), `summary.csv` (IQM over seeds' pooled episodes with 95 % CIs per arm),
`ranking.md`, `effects.md` (how far each arm moved each task against the default's actor, and how far it
stays below the train bar), `figures/fb_screen.{png,pdf}` (curves per arm and task; the default arm, imported from the
fb@<s> stage runs, has no averaged-actor or critic-greedy curve) and `figures/fb_screen_bars{,_150k}.{png,pdf}` (each
arm's IQM per task with its CI at its best way of acting, against the train bar).
"""

from __future__ import annotations

import argparse
import io
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import cfb, common, config, data, envs, evaluation as ev, long_run  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

STUDY = ROOT / "data/study/fb_screen"
RESULTS = ROOT / "results/fb_screen"
POINTS = RESULTS / "points"
"""one JSON per run and snapshot with every episode's return (committed: the table needs no model files)"""
CURVES = RESULTS / "curves"
"""each run's learning curve and settings (copied by `report`; the figure is drawn from them)"""
ARMS: dict[str, list[str]] = {
    "default": [],
    "action_repeat4": ["env.action_repeat=4"],
    "action_repeat2": ["env.action_repeat=2"],  # the intermediate time scale: every target within ~240 decisions
    "lr_actor": ["fb.lr_actor=1.0e-4"],
    "actor_every2": ["fb.actor_every=2"],
    "actor_steps2": ["fb.actor_steps=2"],
    "discount995": ["fb.discount=0.995"],
    "z_dim50": ["fb.arch.z_dim=50"],
    "ar4_lr_actor": ["env.action_repeat=4", "fb.lr_actor=1.0e-4"],
    "ar4_actor_every2": ["env.action_repeat=4", "fb.actor_every=2"],
    "ar4_lr_decay": ["env.action_repeat=4", "fb.lr_decay_steps=60000"],  # to lr_decay_to (0.1x) by 60k
    "fourier_low": ["fb.arch.fourier_freqs=[1.25, 2.5, 5.0]"],  # wavelengths 80 / 40 / 20 cm (the probe's 10, 5 cm left out)
    "ar2_zmix08": ["env.action_repeat=2", "fb.z_mix_ratio=0.8"],  # more goal-like training z: reach tasks' z is B of the target
    "ar2_z200": ["env.action_repeat=2", "fb.arch.z_dim=200"],  # a larger rank for F·B: z_dim 50 lost most of the near task
    "ar2_lr_decay": ["env.action_repeat=2", "fb.lr_decay_steps=150000"],  # k = 2 with every lr on a cosine to 0.1x by 150k
    "ar2_batch512": ["env.action_repeat=2", "fb.batch_size=512"],  # k = 2 at the paper's batch (the default halves it)
    # the paper's kind of data: a uniform 1M of one 10M-physics-step RND run (cfb_lib.long_run), at k = 1 and k = 2
    "run_default": ["data.train_run=k1"],
    "run_action_repeat2": ["env.action_repeat=2", "data.train_run=k2"],
    "run_ar2_z200": ["env.action_repeat=2", "fb.arch.z_dim=200", "data.train_run=k2"],
    "run_action_repeat4": ["env.action_repeat=4", "data.train_run=k4"],  # k = 2 left bottom right at 0: the horizon
}
"""the levers of the screen, each alone, and the pairs the first results suggest: k = 4 gains the far targets
and loses the near one (paired with the actor levers), and past 60k its returns and F's greedy policy jump
between evaluations (paired with a learning-rate decay), and k = 2 sits between the two time scales; at k = 2 the
near task is still lost as the far ones are gained, so the rank of F·B (z_dim) and the training z's goal share are tried there,
and for its late jumps a decaying learning rate and the paper's batch (a less noisy FB loss, at 2.7x the cost per update);
other pairs are named with --set"""
ACTION_NAMES = {"actor": "actor", "average": "averaged actor", "greedy": "critic-greedy"}
"""each way of acting that a run is evaluated with, and its name in figures"""
SCREEN_FB = {"num_steps": 60_000, "eval_every": 10_000, "checkpoint_every": 5_000, "snapshot_every": 30_000,
             "actor_ema": 0.001, "device": "cpu"}
"""what every screening run shares: 60k updates, evaluations every 10k, an averaged actor (~1k-update window)"""
PENALTIES = (0.1, 0.3, 1.0, 10.0)
CEILING_CONTEXT = "top_left"
TRAIN_BAR = {"reach_top_left": 850, "reach_top_right": 600, "reach_bottom_left": 500, "reach_bottom_right": 300}
"""the train-context reward-z IQM an adopted default must reach (issue's acceptance), per train task"""


def dataset_path(action_repeat: int, train_run: str | None = None) -> Path:
    """The train dataset of an arm: the committed one, this study's collection at another action repeat, or
    (`data.train_run=<name>`) the uniform 1M sub-sample of a long RND run (`cfb_lib.long_run`, the paper's kind)."""
    if train_run is not None:
        return ROOT / long_run.DATA_DIR / train_run / "train.npz"
    return ROOT / "data/datasets/train.npz" if action_repeat == 1 else STUDY / f"train_ar{action_repeat}.npz"


def train_run_of(sets: list[str]) -> str | None:
    """The long run an arm trains on (`data.train_run=<name>`), None for the first-1M data."""
    runs = [s.split("=", 1)[1] for s in sets if s.startswith("data.train_run=")]
    return runs[-1] if runs else None


def arm_sections(P: dict, sets: list[str]) -> tuple[dict, dict]:
    """(env section, fb section) of params.yaml with `section.key=value` settings applied (`data.train_run`
    picks the data, `train_run_of`)."""
    env, fbs = dict(P["env"]), dict(P["fb"])
    for s in sets:
        section, _, rest = s.partition(".")
        if s.startswith("data.train_run="):
            continue
        if section not in ("env", "fb") or not rest:
            raise SystemExit(f"--set {s!r}: settings are env.KEY=VALUE, fb.KEY=VALUE or data.train_run=NAME")
        if section == "env":
            env = config.apply_sets(env, [rest], "env")
        else:
            fbs = config.apply_sets(fbs, [rest], "fb")
    return env, fbs


def collect(P: dict, action_repeat: int) -> None:
    """Collect the train context with the default profile's RND settings, each decision held k physics steps."""
    cfg = config.from_dict(data.DataConfig, P["data"], "data")
    ctx = envs.get_context("train", P)
    t0 = time.perf_counter()
    ds = data.collect_cached(ctx, cfg.train_steps, cfg, ROOT / "data/cache", progress=True, action_repeat=action_repeat)
    path = dataset_path(action_repeat)
    data.save_dataset(path, ds)
    rec = {"action_repeat": action_repeat, "transitions": len(ds), "collection_seconds": ds.timing.get("seconds"),
           "wall_seconds_this_run": round(time.perf_counter() - t0, 1),
           "coverage": round(float(data.coverage(ds, ctx, cfg.coverage_cell)), 4), "timing": ds.timing}
    common.write_json(RESULTS / f"collect_ar{action_repeat}.json", rec)
    print(rec, flush=True)


def run_setup(P: dict, arm: str, sets: list[str], seed: int, steps: int):
    """(env config, eval config, FB config, train dataset, run folder) of one arm and seed."""
    env_s, fb_s = arm_sections(P, sets)
    env = config.from_dict(ev.EnvConfig, env_s, "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    cfg = config.from_dict(fb_lib.FBConfig, {**fb_s, **SCREEN_FB, "num_steps": steps, "seed": seed}, "fb")
    run = train_run_of(sets)
    path = dataset_path(env.action_repeat, run)
    if not path.exists():
        how = (f"python -m cfb_lib.long_run {run} --action-repeat {env.action_repeat}" if run else
               f"fb_screen.py collect --action-repeat {env.action_repeat}")
        raise SystemExit(f"{path.relative_to(ROOT)} is missing: run `{how}`, or `make restore` where the store "
                         f"holds it; docs/runs.md names the commit whose store holds a dropped one)")
    ds = data.load_dataset(path)
    if ds.meta.get("action_repeat", 1) != env.action_repeat:
        raise SystemExit(f"{path.relative_to(ROOT)} was collected at action repeat {ds.meta.get('action_repeat', 1)}, "
                         f"arm {arm} acts at {env.action_repeat}")
    return env, evc, cfg, ds, STUDY / f"{arm}_seed{seed}"


def task_returns(model, zs: dict, env, episodes: int, seed: int) -> dict[str, dict[str, np.ndarray]]:
    """{action: {task: returns [episodes]}} in the train context for each way of acting the model has."""
    actions = [a for a in fb_lib.ACTIONS if a != "average" or model.actor_avg is not None]
    return {a: ev.evaluate_tasks(lambda t, a=a: fb_lib.make_policy(model, zs[t], a), "train", envs.TASKS,
                                 episodes, seed, env) for a in actions}


def curve_fn(labels, env, evc, discount: float):
    """Learning-curve evaluation: mean return per action and task (curve spawns), value-map ρ and ascent share."""

    def eval_fn(model, step: int) -> dict:
        zs = {t: cfb.task_z(model, labels, t, env) for t in envs.TASKS}
        curve = task_returns(model, zs, env, evc.curve_rollouts, evc.eval_seed + 1_000_000)
        out = {f"{a}_{t}": float(np.mean(r)) for a, rets in curve.items() for t, r in rets.items()}
        for t in envs.TASKS:
            value_fn = lambda o, t=t: model.value(o, zs[t]).cpu().numpy()  # noqa: E731
            out[f"corr_{t}"] = ev.value_map_correlation(value_fn, "train", t, discount=discount)
            out[f"ascent_{t}"] = ev.value_map_ascent(value_fn, "train", t)
        return out

    return eval_fn


def train(P: dict, arm: str, sets: list[str], seed: int, steps: int) -> None:
    env, evc, cfg, ds, run_dir = run_setup(P, arm, sets, seed, steps)
    meta = run_dir / "arm.json"
    if meta.exists() and common.read_json(meta)["sets"] != sets:
        raise SystemExit(f"{meta.relative_to(ROOT)} records other settings {common.read_json(meta)['sets']}")
    common.write_json(meta, {"arm": arm, "sets": sets, "seed": seed, "screen": SCREEN_FB})
    labels = cfb.inference_labels(ds, cfg.inference_labels, seed)
    t0 = time.perf_counter()
    fb_lib.train(cfg, ds.arrays(), run_dir, eval_fn=curve_fn(labels, env, evc, cfg.discount), progress=True)
    print(f"{arm} seed {seed}: {steps} updates, {(time.perf_counter() - t0) / 60:.1f} min this call "
          f"({common.machine_info()['cpu']})", flush=True)


STAGE_COMMIT = "7613111"
"""the last commit whose store holds the 300k fb@<s> runs' snapshots before 300k (docs/runs.md)"""


def import_stage(P: dict, seed: int, commit: str, update: int) -> None:
    """The default arm of seed `seed` from the fb@<seed> stage's own run, read from the store of `commit`.

    The stage trains the default profile's FB with the same seed and data; the screen's settings
    (`SCREEN_FB`) change only when it evaluates, checkpoints and snapshots, and add an averaged actor that never
    enters training, so the stage's snapshot at `update` is the default arm's (checked on seed 0: the 10k-30k
    curve of a default run trained here repeats the stage's). The stage kept no averaged actor: the imported
    arm is measured with the actor and the critic-greedy action only. Its minutes are those the snapshot
    records, or its share of the stage's first piece, pro rata (recorded as such in pieces.json)."""
    from cfb_lib import store

    _, _, _, ds, run_dir = run_setup(P, "default", [], seed, update)
    stage_cfg = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": seed}, "fb")
    dvc_file = f"{fb_lib.stage_run_dir(stage_cfg, ds.arrays()).as_posix()}.dvc"  # the params' own stage run
    if (run_dir / "arm.json").exists():
        raise SystemExit(f"{run_dir.relative_to(ROOT)} exists: remove it to import the stage run again")
    model = store.from_history(commit, dvc_file, f"model_{update}.pt", ROOT)
    stage_curve = pd.read_csv(io.BytesIO(store.from_history(commit, dvc_file, "curve.csv", ROOT)))
    run_dir.mkdir(parents=True, exist_ok=True)
    common.atomic_write_bytes(run_dir / f"model_{update}.pt", model)
    curve = stage_curve[stage_curve["step"] <= update].rename(
        columns=lambda c: f"actor_{c.removeprefix('return_')}" if c.startswith("return_") else c)
    common.atomic_write_text(run_dir / "curve.csv", curve.to_csv(index=False))
    pieces = fb_lib.train_pieces(run_dir / f"model_{update}.pt")  # the snapshot's record of how it was made
    if max((p["to"] for p in pieces), default=0) != update or any("seconds" not in p for p in pieces):
        # its piece was still running (no wall time yet): its share of the piece, pro rata
        whole = fb_lib.run_pieces(ROOT / dvc_file.removesuffix(".dvc"))[0]  # the stage run as restored
        pieces = [{**whole, "to": update, "seconds": round(whole["seconds"] * update / whole["to"], 1),
                   "prorated_from": {"to": whole["to"], "seconds": whole["seconds"]}}]
    common.write_json(run_dir / fb_lib.PIECES_FILE, pieces)
    common.write_json(run_dir / "arm.json", {"arm": "default", "sets": [], "seed": seed, "screen": SCREEN_FB,
                                             "source": {"stage": f"fb@{seed}", "commit": commit, "run": dvc_file,
                                                        "update": update}})
    print(f"default seed {seed}: fb@{seed}'s model_{update}.pt from the store of {commit} -> "
          f"{run_dir.relative_to(ROOT)}", flush=True)


def snapshots(run_dir: Path) -> dict[int, Path]:
    out = {int(m.group(1)): p for p in run_dir.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))}
    return dict(sorted(out.items()))


def runs_past(update: int, study: Path = STUDY) -> list[Path]:
    """The run folders under `study` with a curve and a snapshot at `update` updates or later."""
    return sorted(p for p in study.iterdir() if (p / "curve.csv").exists() and (p / "arm.json").exists()
                  and max(snapshots(p), default=0) >= update)


def minutes(run_dir: Path, update: int) -> float:
    """Training minutes of the pieces up to `update` (the snapshot's record), or NaN."""
    try:
        pieces = fb_lib.run_pieces(run_dir)  # the checkpoint's, or pieces.json where it is not kept
    except FileNotFoundError:
        pieces = []
    secs = [p.get("seconds", np.nan) for p in pieces if p["to"] <= update]
    return round(float(np.sum(secs)) / 60, 1) if secs else float("nan")


def point_key(model_path: Path, env, evc) -> dict:
    """What a point is keyed on (the model's bytes, the env and evaluation settings, the penalties), in the
    form it has once written as JSON (lists, not tuples), so that a stored point compares equal to it."""
    return json.loads(json.dumps({"model": common.file_digest(model_path), "env": str(env), "eval": str(evc),
                                  "penalties": PENALTIES}))


def cached_point(path: Path, key: dict, code: str) -> dict | None:
    """The stored point at `path` if it was computed for `key` (kept with a warning when the evaluation code
    has changed since), else None."""
    if not path.exists():
        return None
    old = common.read_json(path)
    if old.get("key") != key:
        return None
    if old.get("code") != code:
        print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: computed under other evaluation "
              f"code ({old.get('code')}, now {code}); kept (--refresh recomputes)", flush=True)
    return old


def report_point(P: dict, run_dir: Path, update: int, refresh: bool = False) -> dict:
    """The ranking measures of one run's snapshot, kept in `POINTS` and keyed on the model's bytes and the
    evaluation settings. A point computed under other code is kept with a warning (as the stages keep a
    stored TD7 oracle): a refactor must not cost the screen's evaluations; `refresh` recomputes it."""
    arm = common.read_json(run_dir / "arm.json")
    model_path = snapshots(run_dir)[update]
    env, evc, cfg, ds, _ = run_setup(P, arm["arm"], arm["sets"], arm["seed"], update)
    key = point_key(model_path, env, evc)
    code = common.code_digest(["cfb", "fb", "evaluation"])
    path = POINTS / f"{run_dir.name}_{update}.json"
    if not refresh and (old := cached_point(path, key, code)) is not None:
        return old
    t0 = time.perf_counter()
    model = fb_lib.load_model(model_path)
    labels = cfb.inference_labels(ds, cfg.inference_labels, arm["seed"])
    zs = {t: cfb.task_z(model, labels, t, env) for t in envs.TASKS}
    rec = {"run": run_dir.name, "arm": arm["arm"], "sets": arm["sets"], "seed": arm["seed"], "update": update,
           "key": key, "code": code, "returns": {a: {t: r.tolist() for t, r in rets.items()}
                       for a, rets in task_returns(model, zs, env, evc.rollouts, evc.eval_seed).items()}}
    for t in envs.TASKS:
        value_fn = lambda o, t=t: model.value(o, zs[t]).cpu().numpy()  # noqa: E731
        rec[f"ascent_{t}"] = ev.value_map_ascent(value_fn, "train", t)
        rec[f"corr_{t}"] = ev.value_map_correlation(value_fn, "train", t, discount=cfg.discount)
    ctx = envs.get_context(CEILING_CONTEXT, P)
    ceiling = {}
    for action in ("actor", model.default_action):
        def rets(classifier=None):
            z = cfb.task_z(model, labels, ctx.task, env, classifier)
            return ev.evaluate(fb_lib.make_policy(model, z, action), ctx, ctx.task, evc.rollouts, evc.eval_seed,
                               env.reward, env.dense_margin, env.action_repeat).tolist()
        ceiling[action] = {"FB": rets(), **{str(p): rets(cfb.DynamicsOracle(ctx, p, action_repeat=env.action_repeat))
                                            for p in PENALTIES}}
    rec["ceiling"] = ceiling
    rec["eval_seconds"] = round(time.perf_counter() - t0, 1)
    rec["train_minutes"] = minutes(run_dir, update)
    rec["machine"] = common.machine_info()["cpu"]
    common.write_json(path, rec)
    return rec


def report(P: dict, update: int, reps: int, refresh: bool = False) -> None:
    """Evaluate each run's snapshot at `update` where its point is missing, then tabulate every point at
    `update` in `POINTS`: runs whose model files are not kept still count through their committed points.
    The screen's own update (60k) writes screen.csv, summary.csv, ranking.md; another (the 150k continuation)
    writes them with the suffix `_<update/1000>k`."""
    for run_dir in sorted(p for p in STUDY.iterdir() if (p / "arm.json").exists()):
        if update not in snapshots(run_dir):
            print(f"{run_dir.name}: no snapshot at {update}; skipped", flush=True)
            continue
        report_point(P, run_dir, update, refresh)
    for run_dir in runs_past(update):  # a run still short of `update` keeps its committed copy
        common.atomic_copy(run_dir / "curve.csv", CURVES / f"{run_dir.name}.csv")  # committed, as the points
        common.atomic_copy(run_dir / "arm.json", CURVES / f"{run_dir.name}.json")
    points = {rec["run"]: rec for rec in map(common.read_json, sorted(POINTS.glob("*.json"))) if rec["update"] == update}
    rows, pooled = [], {}
    for rec in points.values():
        u = rec["update"]
        row = {"run": rec["run"], "arm": rec["arm"], "seed": rec["seed"], "update": u,
               "train_minutes": rec["train_minutes"], "machine": rec["machine"]}
        for a, rets in rec["returns"].items():
            for t, r in rets.items():
                row[f"{a}:{t}"] = round(ev.iqm(np.asarray(r)), 1)
                pooled.setdefault((rec["arm"], u, a, t), []).append(r)
        row["ascent_mean"] = round(float(np.mean([rec[f"ascent_{t}"] for t in envs.TASKS])), 3)
        row["corr_mean"] = round(float(np.mean([rec[f"corr_{t}"] for t in envs.TASKS])), 3)
        for a, c in rec["ceiling"].items():
            row[f"ceiling_{a}:FB"] = round(ev.iqm(np.asarray(c["FB"])), 1)
            best = max(PENALTIES, key=lambda p: ev.iqm(np.asarray(c[str(p)])))
            row[f"ceiling_{a}:best"] = round(ev.iqm(np.asarray(c[str(best)])), 1)
            row[f"ceiling_{a}:best_penalty"] = best
            pooled.setdefault((rec["arm"], u, f"ceiling_{a}", "FB"), []).append(c["FB"])
            pooled.setdefault((rec["arm"], u, f"ceiling_{a}", "best"), []).append(c[str(best)])
        rows.append(row)
        print(row, flush=True)
    if not rows:
        raise SystemExit(f"no screening run has a point at {update} updates (under {STUDY.relative_to(ROOT)} "
                         f"or {POINTS.relative_to(ROOT)})")
    table = pd.DataFrame(rows)
    RESULTS.mkdir(parents=True, exist_ok=True)
    sfx = "" if update == SCREEN_FB["num_steps"] else f"_{update // 1000}k"
    common.atomic_write_text(RESULTS / f"screen{sfx}.csv", table.to_csv(index=False))
    summ = []
    for (arm, u, a, t), runs in sorted(pooled.items()):
        lo = ev.iqm_ci(np.concatenate(runs), reps=reps, seed=0)  # the seeds' episodes pooled, as Table 1
        summ.append({"arm": arm, "update": u, "action": a, "task": t, "n_seeds": len(runs),
                     "iqm": round(lo[0], 1), "ci_low": round(lo[1], 1), "ci_high": round(lo[2], 1)})
    common.atomic_write_text(RESULTS / f"summary{sfx}.csv", pd.DataFrame(summ).to_csv(index=False))
    rank = ranking(pd.DataFrame(summ), table)
    common.atomic_write_text(RESULTS / f"ranking{sfx}.md", rank.to_markdown(index=False) + "\n")
    effects = lever_effects(pd.DataFrame(summ))
    if len(effects):  # needs the default arm at this update
        common.atomic_write_text(RESULTS / f"effects{sfx}.md", effects.to_markdown(index=False) + "\n")
    pairs = data_pairs(list(points.values()), reps)
    if len(pairs):
        common.atomic_write_text(RESULTS / f"data_pairs{sfx}.md", pairs.to_markdown(index=False) + "\n")
        common.atomic_write_text(RESULTS / f"data_pairs{sfx}.csv", pairs.to_csv(index=False))
    plot_curves(P)
    plot_bars(pd.DataFrame(summ), ROOT / f"figures/fb_screen_bars{sfx}")
    print(table.to_string(index=False))
    print(rank.to_string(index=False))
    print(effects.to_string(index=False))


DATA_PAIRS = {"run_default": "default", "run_action_repeat2": "action_repeat2", "run_ar2_z200": "ar2_z200",
              "run_action_repeat4": "action_repeat4"}
"""each arm on a long run's uniform sub-sample, and the same arm on the committed first-1M data"""


def data_pairs(points: list[dict], reps: int) -> pd.DataFrame:
    """Each arm of `DATA_PAIRS` on both kinds of data, restricted to the seeds both have: per way of acting,
    the pooled IQM [95 % CI] of each train task and the mean of the four (the issue's side-by-side table)."""
    rows = []
    for new, old in DATA_PAIRS.items():
        by = {arm: {r["seed"]: r for r in points if r["arm"] == arm} for arm in (new, old)}
        seeds = sorted(set(by[new]) & set(by[old]))
        if not seeds:
            continue
        for action in ACTION_NAMES:
            if any(action not in by[a][s]["returns"] for a in (new, old) for s in seeds):
                continue
            for arm, data_name in ((old, "first 1M of one run"), (new, "uniform 1M of a 10M-step run")):
                cells = {t: ev.iqm_ci(np.concatenate([by[arm][s]["returns"][action][t] for s in seeds]), reps=reps, seed=0)
                         for t in envs.TASKS}
                rows.append({"arm": old, "data": data_name, "run arm": arm, "action": action,
                             "seeds": " ".join(map(str, seeds)),
                             **{t.removeprefix("reach_").replace("_", " "): f"{c[0]:.0f} [{c[1]:.0f}, {c[2]:.0f}]"
                                for t, c in cells.items()},
                             "mean of 4": round(float(np.mean([c[0] for c in cells.values()])), 1)})
    return pd.DataFrame(rows)


def lever_effects(summary: pd.DataFrame, baseline: tuple[str, str] = ("default", "actor")) -> pd.DataFrame:
    """How far each arm moved each train task: per arm, its best way of acting (highest mean of the four
    pooled IQMs), the IQM difference per task against `baseline` (arm, action) at the same update, and how
    far the arm stays below `TRAIN_BAR` on each task (0 where it passes). Rows best first."""
    s = summary[summary["task"].isin(envs.TASKS)]
    rows = []
    for u, su in s.groupby("update"):
        iqm = {k: g.set_index("task")["iqm"].reindex(list(envs.TASKS)) for k, g in su.groupby(["arm", "action"])}
        seeds = su.groupby(["arm", "action"])["n_seeds"].max()
        if baseline not in iqm:
            continue
        base = iqm[baseline]
        for arm, action in sorted(best_actions(su).items()):
            v = iqm[(arm, action)]
            short = lambda t: f"{max(TRAIN_BAR[t] - v[t], 0.0):.0f}"  # noqa: E731
            rows.append({"arm": arm, "action": action, "update": u, "seeds": int(seeds[(arm, action)]),
                         **{f"Δ {t.removeprefix('reach_').replace('_', ' ')}": round(float(v[t] - base[t]), 1)
                            for t in envs.TASKS},
                         "Δ mean of 4": round(float(v.mean() - base.mean()), 1),
                         "short of the bar (TL / TR / BL / BR)": " / ".join(short(t) for t in envs.TASKS)})
    return pd.DataFrame(rows).sort_values("Δ mean of 4", ascending=False) if rows else pd.DataFrame(rows)


def ranking(summary: pd.DataFrame, table: pd.DataFrame) -> pd.DataFrame:
    """One row per arm and way of acting, best first: the mean over the four train tasks of the pooled IQM
    (then the arm's mean ascent share, then the `top_left` ceiling's margin over FB for that action), with
    each task's IQM [95 % CI]. The issue's order of criteria: train tasks, ascent share, ceiling."""
    rows = []
    for (arm, u, a), g in summary[summary["task"].isin(envs.TASKS)].groupby(["arm", "update", "action"]):
        g = g.set_index("task").loc[list(envs.TASKS)]
        runs = table[(table["arm"] == arm) & (table["update"] == u)]
        c = summary[(summary["arm"] == arm) & (summary["update"] == u) & (summary["action"] == f"ceiling_{a}")]
        margin = (c.loc[c["task"] == "best", "iqm"].item() - c.loc[c["task"] == "FB", "iqm"].item()) if len(c) else np.nan
        rows.append({"arm": arm, "action": a, "update": u, "seeds": int(g["n_seeds"].max()),
                     "mean of 4": round(float(g["iqm"].mean()), 1),
                     **{t.removeprefix("reach_").replace("_", " "): f"{r.iqm:.0f} [{r.ci_low:.0f}, {r.ci_high:.0f}]"
                        for t, r in g.iterrows()},
                     "ascent": round(float(runs["ascent_mean"].mean()), 3), "rho": round(float(runs["corr_mean"].mean()), 3),
                     "ceiling margin": round(float(margin), 1),
                     "minutes per run": round(float(runs["train_minutes"].mean()), 1),
                     "machine": ", ".join(sorted(set(runs["machine"])))})
    return pd.DataFrame(rows).sort_values(["mean of 4", "ascent", "ceiling margin"], ascending=False)


def plot_curves(P: dict) -> None:
    """figures/fb_screen.{png,pdf}: each arm's learning curve (mean over seeds of the 5-episode evaluations),
    one row per way of acting (actor, averaged actor, critic-greedy) and one column per train task."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves, repeat = {}, {}  # arm -> its seeds' curves; arm -> whether it changes the time scale
    for path in sorted(CURVES.glob("*.csv")):
        c = pd.read_csv(path)
        if "actor_reach_top_left" not in c:
            continue
        info = common.read_json(path.with_suffix(".json"))
        curves.setdefault(info["arm"], []).append(c.dropna(subset=["actor_reach_top_left"]))
        repeat[info["arm"]] = arm_sections(P, info.get("sets", []))[0].get("action_repeat", 1) > 1
    actions = tuple(ACTION_NAMES.items())
    fig, axes = plt.subplots(len(actions), 4, figsize=(16, 9.5), sharex=True, sharey=True)
    tab20 = plt.get_cmap("tab20").colors
    colors = tab20[::2] + tab20[1::2]  # ten strong colours, then their light twins: no two arms share one
    for i, (arm, cs) in enumerate(sorted(curves.items())):
        g = pd.concat(cs).groupby("step")
        c = g.mean(numeric_only=True)[g.size() == len(cs)].reset_index()  # steps every seed has reached
        for row, (a, _) in enumerate(actions):
            for ax, t in zip(axes[row], envs.TASKS):
                if f"{a}_{t}" in c:
                    ax.plot(c["step"] / 1e3, c[f"{a}_{t}"], "-o" if repeat[arm] or arm == "default" else "--o",
                            ms=3, lw=2.2 if arm == "default" else 1.4,
                            color="black" if arm == "default" else colors[i % len(colors)],
                            label=f"{arm} (seeds: {len(cs)})")
    for row, (_, name) in enumerate(actions):
        axes[row, 0].set_ylabel(f"{name}\nreturn (5 episodes)")
        for ax, t in zip(axes[row], envs.TASKS):
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_title(t.replace("_", " "))
            if row == len(actions) - 1:
                ax.set_xlabel("updates (k)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    ncol = min(len(labels), 5)
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=9, frameon=False)
    fig.suptitle("FB lever screen, train context (mean over seeds of the learning-curve evaluations; "
                 "solid: time-scale arms, dashed: k = 1)")
    fig.tight_layout(rect=(0, 0.015 + 0.022 * -(-len(labels) // ncol), 1, 1))  # room for the legend's rows
    for ext in ("png", "pdf"):
        fig.savefig(ROOT / f"figures/fb_screen.{ext}", dpi=130)
    plt.close(fig)


def best_actions(summary: pd.DataFrame) -> dict[str, str]:
    """Each arm's best way of acting at one update: the action with the highest mean of the four pooled IQMs."""
    s = summary[summary["task"].isin(envs.TASKS)]
    mean = s.groupby(["arm", "action"])["iqm"].mean()  # [arm x action] mean of the four tasks
    return {arm: g.idxmax()[1] for arm, g in mean.groupby(level="arm")}


def plot_bars(summary: pd.DataFrame, stem: Path) -> None:
    """`stem`.{png,pdf}: per train task, each arm's pooled IQM with its 95 % CI at its best way of acting,
    best arm on top, against the train bar (dashed). One update per figure (the report's)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    best = best_actions(summary)
    s = summary[summary["task"].isin(envs.TASKS)]
    rows = {arm: s[(s["arm"] == arm) & (s["action"] == a)].set_index("task").loc[list(envs.TASKS)]
            for arm, a in best.items()}
    order = sorted(rows, key=lambda arm: rows[arm]["iqm"].mean())  # bottom to top: best arm on top
    names = [f"{arm} ({ACTION_NAMES[best[arm]]}, "
             f"{(n := int(rows[arm]['n_seeds'].max()))} seed{'s' if n > 1 else ''})" for arm in order]
    y = np.arange(len(order))
    fig, axes = plt.subplots(1, 5, figsize=(17, 0.42 * len(order) + 1.9), sharey=True)
    for ax, t in zip(axes, (*envs.TASKS, None)):  # the four tasks, then their mean (no CI)
        if t is None:
            v, err, bar = np.array([rows[arm]["iqm"].mean() for arm in order]), None, np.mean(list(TRAIN_BAR.values()))
        else:
            v, bar = np.array([rows[arm].loc[t, "iqm"] for arm in order]), TRAIN_BAR[t]
            err = np.array([[v[i] - rows[arm].loc[t, "ci_low"], rows[arm].loc[t, "ci_high"] - v[i]]
                            for i, arm in enumerate(order)]).T  # [2, arms]
        ax.barh(y, v, xerr=err, alpha=0.8, capsize=2,
                color=["black" if arm == "default" else "tab:gray" if t is None else "tab:blue" for arm in order])
        ax.axvline(bar, color="tab:red", ls="--", lw=1.5)
        ax.set_title("mean of the four" if t is None else t.replace("_", " "))
        ax.set_xlim(0, 1000)
        ax.set_xlabel("IQM return" if t is None else "IQM return [95 % CI]")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, names, fontsize=9)
    update = int(summary["update"].max())
    fig.suptitle(f"FB lever screen at {update // 1000}k updates, train context: 10 episodes per seed, "
                 "seeds pooled; each arm at its best way of acting; dashed: the train bar")
    fig.tight_layout()
    for ext in ("png", "pdf"):
        fig.savefig(stem.with_suffix(f".{ext}"), dpi=130)
    plt.close(fig)


def status() -> pd.DataFrame:
    """One row per run folder: updates done, whether its checkpoint is here, training minutes and CPUs."""
    rows = []
    for run_dir in sorted(p for p in STUDY.iterdir() if (p / "arm.json").exists()):
        try:
            pieces = fb_lib.run_pieces(run_dir)
        except FileNotFoundError:
            pieces = []
        rows.append({"run": run_dir.name, "updates": max((p["to"] for p in pieces), default=0),
                     "checkpoint": (run_dir / "checkpoint.pt").exists(),
                     "last_snapshot": max(snapshots(run_dir), default=None),
                     "minutes": round(sum(p.get("seconds", 0.0) for p in pieces) / 60, 1),
                     "cpus": ", ".join(sorted({p.get("cpu", "?") for p in pieces}))})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--action-repeat", type=int, required=True)
    t = sub.add_parser("train")
    t.add_argument("arm")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=int, default=SCREEN_FB["num_steps"])
    t.add_argument("--set", action="append", default=None, metavar="SECTION.KEY=VALUE")
    r = sub.add_parser("report")
    r.add_argument("--update", type=int, default=SCREEN_FB["num_steps"],
                   help="the snapshot of every run (default: the screen's 60k; 150000 for the continuation)")
    r.add_argument("--bootstrap-reps", type=int, default=2000)
    r.add_argument("--refresh", action="store_true", help="recompute points made under other evaluation code")
    st = sub.add_parser("status")
    im = sub.add_parser("import-stage", help="the default arm from the fb@<seed> stage's own run in git history")
    im.add_argument("--seed", type=int, required=True)
    im.add_argument("--commit", default=STAGE_COMMIT)
    im.add_argument("--update", type=int, default=SCREEN_FB["num_steps"])
    for p in (c, t, r, st, im):
        p.add_argument("--params", default=str(ROOT / "params.yaml"))
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    if a.cmd == "collect":
        collect(P, a.action_repeat)
    elif a.cmd == "train":
        if a.set is None and a.arm not in ARMS:
            raise SystemExit(f"unknown arm {a.arm!r} (arms: {', '.join(ARMS)}; or give --set)")
        train(P, a.arm, a.set if a.set is not None else ARMS[a.arm], a.seed, a.steps)
    elif a.cmd == "import-stage":
        import_stage(P, a.seed, a.commit, a.update)
    elif a.cmd == "status":
        print(status().to_string(index=False))
    else:
        report(P, a.update, a.bootstrap_reps, a.refresh)


if __name__ == "__main__":
    main()
