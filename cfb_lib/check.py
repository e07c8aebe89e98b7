"""Validate the whole params.yaml before any stage runs: the first stage (`check`) of the DVC pipeline.

    python -m cfb_lib.check [params.yaml] [--out reports/params_check.txt]

DVC deletes a stage's outputs before it runs the stage's command, and the notebooks read their sections
only once they run, so a typo found there would already have cost the stage's previous figures and
metrics. The `check` stage builds every section through the typed configs the stages use (and checks the
contexts, seeds and cross-references) first; every other stage depends on its output, so `dvc repro` stops
at `check`, with a message naming the key, before anything is removed. Its output holds a fixed line, so a
valid change of params.yaml re-runs only the stages whose own parameters changed.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cfb_lib import cfb, classifiers, common, data, envs, evaluation, fb, td7
from cfb_lib.config import ConfigError, from_dict, load_params, parse_seeds, section
from cfb_lib.envs import parse_train_tasks

SECTIONS = ("runtime", "contexts", "env", "data", "seeds", "train_tasks", "evaluation", "fb", "classifiers", "cfb",
            "td7")
"""the top-level sections of params.yaml"""
EXORL_DIR = "data/exorl"
"""folder that must hold `data.exorl_dir`: a DVC dependency of the data stage (tracked, with a README)"""
OK_TEXT = "params.yaml: every section is valid\n"
"""content of the check stage's output (fixed, so that it changes no later stage's dependencies)"""


def check_params(params: dict, root: str | os.PathLike = ".") -> None:
    """Validate every section of params.yaml as the stages will read it (typed configs, contexts, seeds,
    tasks, cross-references); the first problem raises ConfigError naming it. `root`: the repository."""
    unknown = [k for k in params if k not in SECTIONS]
    if unknown:
        raise ConfigError(f"params.yaml: unknown section {unknown[0]!r} (sections: {', '.join(SECTIONS)})")
    for name in SECTIONS:
        section(params, name)
    from_dict(common.RuntimeConfig, params["runtime"], "runtime")
    try:
        contexts = envs.load_contexts({"contexts": params["contexts"]})
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"contexts: {e}") from e
    from_dict(evaluation.EnvConfig, params["env"], "env")
    data_cfg = from_dict(data.DataConfig, params["data"], "data")
    if data_cfg.exorl_dir is not None:
        allowed = os.path.normpath(Path(root, EXORL_DIR).absolute())
        given = os.path.normpath(Path(root, data_cfg.exorl_dir).absolute())
        if os.path.commonpath([allowed, given]) != allowed:
            raise ConfigError(f"data.exorl_dir: {data_cfg.exorl_dir!r} is not inside {EXORL_DIR}/; copy the ExORL "
                              f"buffer there (that folder is a DVC dependency of the collect stages, so changing its "
                              f"files re-runs the stage)")
    parse_seeds(params["seeds"])
    parse_train_tasks(params["train_tasks"])
    from_dict(evaluation.EvalConfig, params["evaluation"], "evaluation")
    from_dict(fb.FBConfig, params["fb"], "fb")
    from_dict(classifiers.ClassifierConfig, params["classifiers"], "classifiers")
    cfb.ablation_context(contexts, from_dict(cfb.CFBConfig, params["cfb"], "cfb").ablation_context)
    from_dict(td7.TD7Config, params["td7"], "td7")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cfb_lib.check", description=__doc__.splitlines()[0])
    ap.add_argument("params", nargs="?", default="params.yaml")
    ap.add_argument("--out", help="file written (with a fixed line) when params.yaml is valid")
    a = ap.parse_args(argv)
    path = Path(a.params)
    try:
        check_params(load_params(path), path.absolute().parent)
    except ConfigError as e:
        sys.exit(f"error: {e}")
    if a.out:
        common.atomic_write_text(a.out, OK_TEXT)
    print(f"{path}: every section is valid")


if __name__ == "__main__":
    main()
