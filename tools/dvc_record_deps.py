"""Record the current code and parameter dependencies of DVC stages in dvc.lock, keeping their outputs' hashes.

    sh tools/python tools/dvc_record_deps.py [STAGE ...]     # default: every stage

`dvc commit` for a change that alters no output (a docstring, a cache key, a new option whose default is the
old behaviour), also where the outputs are absent, as in a fresh clone: each stage's source dependencies
(code, notebooks, params.yaml sections) are re-hashed; dependencies that are other stages' outputs (datasets,
models, metrics) and the stage's own outputs keep their recorded hashes, so what is in the workspace of a
later run never enters the lock. Only run it after checking that the change does not alter what the stages
compute; `dvc repro --allow-missing --dry` then lists no stage.
"""

from __future__ import annotations

import sys

from dvc.dependency.base import DependencyDoesNotExistError
from dvc.repo import Repo


def _inside(path: str, outs: set[str]) -> bool:
    """`path` is an upstream output, lies inside one, or is a folder that holds one (data/datasets)."""
    def under(a: str, b: str) -> bool:
        return a == b or a.startswith(b.rstrip("/") + "/")
    return any(under(path, o) or under(o, path) for o in outs)


def main(targets: list[str]) -> None:
    with Repo() as repo, repo.lock:
        stages = [s for s in repo.index.stages if hasattr(s, "cmd") and s.cmd]
        names = {s.addressing for s in stages}
        unknown = sorted(set(targets) - names)
        if unknown:
            raise SystemExit(f"unknown stage(s) {unknown}; known: {sorted(names)}")
        outs = {str(o.def_path) for s in stages for o in s.outs}
        for stage in stages:
            if targets and stage.addressing not in targets:
                continue
            for dep in stage.deps:
                if getattr(dep, "def_path", None) and _inside(str(dep.def_path), outs):
                    continue  # an upstream stage's output: its recorded hash stays
                try:
                    dep.save()
                except DependencyDoesNotExistError:
                    pass
            stage.dump(update_pipeline=False)
            print(f"recorded the dependencies of {stage.addressing}")


if __name__ == "__main__":
    main(sys.argv[1:])
