"""Shared fixtures."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from cfb_lib import common


class ScratchLib:
    """A scratch copy of the cfb_lib sources, made the folder `common.code_digest` reads; `edit` changes one
    module's source text there (the imported modules stay the real ones: only cache keys read the copy)."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def edit(self, module: str, old: str, new: str) -> None:
        path = self.root / f"{module}.py"
        text = path.read_text()
        assert old in text, f"{old!r} not in {module}.py"
        path.write_text(text.replace(old, new, 1))


@pytest.fixture()
def scratch_lib(tmp_path, monkeypatch) -> ScratchLib:
    root = tmp_path / "cfb_lib_copy"
    shutil.copytree(common.LIB_DIR, root, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(common, "LIB_DIR", root)
    return ScratchLib(root)


SLOW_FIRST = ("test_pipeline.py",)
"""files whose tests start first: with `pytest -n 2 --dist loadfile` (make test) the smoke pipeline (the
longest file by far) then runs on one worker while the other worker takes every other file"""


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in SLOW_FIRST)  # stable: the order within a file is kept
