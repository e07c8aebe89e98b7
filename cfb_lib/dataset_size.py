"""The dataset-size study (the paper's "Next Steps"): CFB's return against the size |d_c| of the test data.

One point of the study is one (seed, test context, size) job: classifiers trained from scratch on a seeded
subsample of `size` transitions of the context's dataset, CFB's z inferred from the seed's labels with their
Δr, `evaluation.rollouts` episodes in the context, and the Δr check against the true dynamics. Jobs are
independent, so they run in worker processes side by side (`run_points`), and each finished point is cached
under a hash of everything it reads (settings, the bytes of its input files, and the code of this module and
of the cfb_lib modules it imports): an interrupted stage resumes with the points it has not done, and changed
inputs or code never reuse an old point.

    python -m cfb_lib.dataset_size [--seeds 1 2] [--workers 2] [--reverse]

computes (and caches) the `dataset_size` stage's points from params.yaml ahead of the stage, e.g. beside
other stages as soon as the seeds' FB models exist; the stage then reads them from the cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import TYPE_CHECKING

from cfb_lib import common

if TYPE_CHECKING:
    from cfb_lib.envs import Context
    from cfb_lib.evaluation import EnvConfig, EvalConfig

POINT_CODE = ("dataset_size",)
"""the modules whose code (with what they import) keys every cached point: see `cache_path`"""


@dataclasses.dataclass(frozen=True)
class Point:
    """One job of the study and the paths it reads."""

    seed: int
    context: "Context"
    """the test context"""
    size: int
    """requested |d_c| (capped at the collected size)"""
    train_path: str
    test_path: str
    model_path: str
    """the seed's FB model"""


@dataclasses.dataclass(frozen=True)
class Settings:
    """What every point shares: the stage's config sections, already parsed."""

    classifiers: dict
    """params.yaml's `classifiers` section (the point's seed is set on top)"""
    env: "EnvConfig"
    evaluation: "EvalConfig"
    labels: int
    """K, `fb.inference_labels`"""
    delta_r_scale: float


def run_point(point: Point, s: Settings) -> dict:
    """Train the classifiers of one point and evaluate CFB with them: {"size", "records", "check"}."""
    from cfb_lib import cfb, classifiers as clf_lib, config, data, evaluation as ev, fb

    train, full = data.load_dataset(point.train_path), data.load_dataset(point.test_path)
    size = min(point.size, len(full))
    subset = data.subsample(full, size, seed=point.seed)
    cfg = config.from_dict(clf_lib.ClassifierConfig, {**s.classifiers, "seed": point.seed}, "classifiers")
    clf, m = clf_lib.train_classifiers(cfg, train.arrays(), subset.arrays(), progress=False)
    lab = cfb.inference_labels(train, s.labels, point.seed)  # the cfb stage's labels of this seed
    dr = clf.delta_r(lab.observation, lab.action, lab.next_observation).cpu().numpy()  # [K]
    impossible = cfb.DynamicsOracle(point.context, action_repeat=s.env.action_repeat).changed(
        lab.observation, lab.action, lab.next_observation)
    model = fb.load_model(point.model_path)
    ctx, env, evc = point.context, s.env, s.evaluation
    r = ev.evaluate(cfb.task_policy(model, lab, ctx.task, env, clf, s.delta_r_scale, evc.fb_action), ctx, ctx.task,
                    evc.rollouts, evc.eval_seed, env.reward, env.dense_margin, env.action_repeat)
    records = [{**rec, "size": size} for rec in ev.return_records("CFB", ctx.name, ctx.task, point.seed, r)]
    check = {"seed": point.seed, "context": ctx.name, "size": size, "heldout_acc_trans": m["heldout_acc_trans"],
             **cfb.delta_r_report(dr, impossible, cfb.starts_inside_obstacle(point.context, lab.observation))}
    return {"size": size, "records": records, "check": check}


def cache_path(point: Point, s: Settings, cache_dir: str | os.PathLike) -> Path:
    """Where the point's result is kept: a hash of its settings, of its three input files' bytes and of the
    code that computes it (`common.code_digest`: comments and docstrings do not count)."""
    key = {"code": common.code_digest(POINT_CODE), "seed": point.seed, "context": point.context.key(),
           "size": point.size, "classifiers": s.classifiers, "env": dataclasses.asdict(s.env),
           "evaluation": dataclasses.asdict(s.evaluation), "labels": s.labels, "delta_r_scale": s.delta_r_scale,
           "files": [common.file_digest(p) for p in (point.train_path, point.test_path, point.model_path)]}
    return Path(cache_dir) / f"{point.context.name}_n{point.size}_seed{point.seed}_{common.config_hash(key)}.json"


def cached_point(point: Point, s: Settings, cache_dir: str | os.PathLike) -> dict:
    """`run_point`, or its cached result when the same point was finished before (atomic JSON)."""
    path = cache_path(point, s, cache_dir)
    if path.exists():
        try:
            return common.read_json(path)
        except ValueError as e:  # a corrupt entry is recomputed, never trusted
            print(f"ignoring cache entry {path.name}: {e}")
    out = run_point(point, s)
    common.write_json(path, out)
    return out


def _cached_job(args: tuple) -> dict:
    return cached_point(*args)


def run_points(points: list[Point], s: Settings, cache_dir: str | os.PathLike, workers: int = 1,
               progress: bool = True) -> list[dict]:
    """`cached_point` for every point, in order, `workers` processes side by side (one torch thread each)."""
    return common.map_processes(_cached_job, [(p, s, cache_dir) for p in points], workers,
                                desc="dataset sizes", progress=progress)


def stage_points(P: dict, seeds: list[int], root: str | os.PathLike = ".") -> tuple[list[Point], Settings]:
    """The `dataset_size` stage's points (seed, test context, size, in that order) and settings, from the
    filled params `P` (sections env, contexts, evaluation, cfb, classifiers, fb)."""
    from cfb_lib import cfb, config, envs, evaluation as ev, fb

    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    cfb_cfg = config.from_dict(cfb.CFBConfig, P["cfb"], "cfb")
    labels = config.from_dict(fb.FBConfig, P["fb"], "fb").inference_labels
    settings = Settings(classifiers=P["classifiers"], env=env, evaluation=evc, labels=labels,
                        delta_r_scale=cfb_cfg.delta_r_scale)
    tests = [c for c in envs.load_contexts({"contexts": P["contexts"]}).values() if c.name != "train"]
    d = Path(root) / "data"
    points = [Point(s, ctx, n, str(d / "datasets/train.npz"), str(d / f"datasets/{ctx.name}.npz"),
                    str(d / f"models/fb/seed{s}.pt")) for s in seeds for ctx in tests for n in cfb_cfg.dataset_sizes]
    return points, settings


def main() -> None:
    from cfb_lib import cfb, config

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="default: params.yaml's seeds")
    ap.add_argument("--workers", type=int, default=None, help="default: cfb.workers")
    ap.add_argument("--reverse", action="store_true",
                    help="from the last point to the first: a second process beside a first meets it in the middle")
    a = ap.parse_args()
    P = config.fill(runtime=None, env=None, contexts=None, evaluation=None, cfb=None, classifiers=None, fb=None,
                    seeds=None)
    seeds = config.parse_seeds(a.seeds if a.seeds is not None else P["seeds"])
    points, settings = stage_points(P, seeds)
    missing = sorted({p.model_path for p in points if not Path(p.model_path).exists()})
    if missing:
        raise SystemExit(f"no FB model at {', '.join(missing)}: run its fb stage first (dvc repro fb@<seed>)")
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    workers = a.workers or config.from_dict(cfb.CFBConfig, P["cfb"], "cfb").workers
    run_points(points[::-1] if a.reverse else points, settings, "data/cache/dataset_size", workers)
    print(f"{len(points)} points in data/cache/dataset_size", flush=True)


if __name__ == "__main__":
    main()
