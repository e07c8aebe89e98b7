"""The README and the docs: the README stays a five-minute read, shows the committed Table 1, every relative
link of the README, docs/ and benchmarks/README.md points at a file that exists, the two indexes are
complete, and a depth-1 clone restores the committed run."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
README_MAX_BYTES = 15_000

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"""<(?:img|a)\b[^>]*?\b(?:src|href)=["']([^"']+)["']""", re.I)


def markdown_files() -> list[Path]:
    return [README, ROOT / "benchmarks" / "README.md", *sorted(DOCS.glob("*.md"))]


def relative_targets(path: Path) -> list[str]:
    """The relative link and image targets of a Markdown file (code blocks and code spans left out), without
    their #fragment; web links, mail links and in-page anchors are not files."""
    text = INLINE_CODE.sub("", FENCE.sub("", path.read_text()))
    targets = LINK.findall(text) + HTML_SRC.findall(text)
    out = []
    for t in targets:
        if re.match(r"^[a-z][a-z0-9+.-]*:", t, re.I) or t.startswith("#"):
            continue
        out.append(t.split("#", 1)[0])
    return [t for t in out if t]


def test_readme_is_at_most_15_kb():
    size = README.stat().st_size
    assert size <= README_MAX_BYTES, (f"README.md is {size:,} bytes, over {README_MAX_BYTES:,}: move detail to the "
                                      "doc of its study (docs/README.md lists them) and link it")


def test_readme_shows_the_committed_table1():
    table = (ROOT / "results" / "table1.md").read_text().strip()
    assert table, "results/table1.md is empty"
    assert table in README.read_text(), ("README.md does not contain results/table1.md as it is: paste the file's "
                                         "content into the README's Table 1 section")


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_files_that_exist(path):
    assert path.exists(), path
    missing = sorted({t for t in relative_targets(path) if not (path.parent / t).exists()})
    assert not missing, f"{path.relative_to(ROOT)} links to files that do not exist: {missing}"


def test_the_link_check_sees_links_and_images(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("![fig](figures/a.png) [doc](docs/b.md#part) [web](https://example.org) [anchor](#x)\n"
                    "`[code](not/a/link.md)`\n```\n[block](not/a/link.md)\n```\n<img src=\"c.png\">\n")
    assert relative_targets(page) == ["figures/a.png", "docs/b.md", "c.png"]


def test_docs_index_lists_every_doc():
    index = (DOCS / "README.md").read_text()
    listed = set(re.findall(r"\]\(([^)#\s]+\.md)", index))
    missing = sorted(p.name for p in DOCS.glob("*.md") if p.name != "README.md" and p.name not in listed)
    assert not missing, f"docs/README.md does not list {missing}: add one line per doc, the question it answers"


def test_benchmarks_index_names_every_script():
    """benchmarks/ holds one folder per study (no loose scripts), and its index names every script."""
    index = (ROOT / "benchmarks" / "README.md").read_text()
    assert not list((ROOT / "benchmarks").glob("*.py")), "a study script belongs in the folder of its study"
    scripts = sorted(p for p in (ROOT / "benchmarks").glob("*/*") if p.suffix in (".py", ".sh"))
    missing = sorted(str(p.relative_to(ROOT / "benchmarks")) for p in scripts
                     if f"`{p.relative_to(ROOT / 'benchmarks')}`" not in index)
    assert not missing, f"benchmarks/README.md does not name {missing}: add a row (question, doc, result files, command)"


QUOTED_SCRIPT = re.compile(r"(?:python|sh) (benchmarks/[A-Za-z0-9_./-]+\.(?:py|sh))")


def test_quoted_benchmark_commands_name_scripts_that_exist():
    """Every `python benchmarks/...` or `sh benchmarks/...` command quoted in the README, docs/, the
    indexes, data/README.md or a docstring of the library or a script runs from the repository root as
    quoted: its script exists."""
    texts = [*markdown_files(), ROOT / "data" / "README.md", *sorted((ROOT / "cfb_lib").rglob("*.py")),
             *sorted((ROOT / "benchmarks").rglob("*.py")), *sorted((ROOT / "benchmarks").rglob("*.sh")),
             *sorted((ROOT / "notebooks").glob("*.py"))]
    quoted = {(m.group(1), p.relative_to(ROOT).as_posix()) for p in texts for m in QUOTED_SCRIPT.finditer(p.read_text())}
    assert len(quoted) > 20  # the check sees the quotes
    missing = sorted((script, where) for script, where in quoted if not (ROOT / script).exists())
    assert not missing, f"quoted commands name scripts that do not exist: {missing}"


@pytest.mark.slow
def test_a_depth_1_clone_restores_the_committed_run():
    """`git clone --depth 1` of the last commit, then the committed code's restore and `dvc status`: every
    output that dvc.lock names comes out of the clone's own data/store and nothing is out of date. The whole
    restore is checked, not a cheaper proxy (the store objects of each dvc.lock output), because it is fast
    enough: 6 s for the clone, 11 s for the restore and 4 s for `dvc status` on a busy 2-core AMD EPYC
    (2026-12-22). It needs about 550 MB of temporary disk, removed afterwards. What is checked is the last
    commit, as a user's clone gets it, with its own cfb_lib; uncommitted changes do not enter."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    with tempfile.TemporaryDirectory(prefix="cfb_depth1_") as tmp:
        clone = Path(tmp) / "clone"
        t0 = time.perf_counter()
        subprocess.run(["git", "clone", "-q", "--depth", "1", ROOT.as_uri(), str(clone)], check=True)
        assert subprocess.run(["git", "rev-list", "--count", "HEAD"], cwd=clone, capture_output=True, text=True,
                              check=True).stdout.strip() == "1"
        env = {**os.environ, "PYTHONPATH": str(clone), "DVC_NO_ANALYTICS": "1"}
        restore = subprocess.run([sys.executable, "-m", "cfb_lib.store", "restore"], cwd=clone, env=env,
                                 capture_output=True, text=True)
        assert restore.returncode == 0, f"restore failed in a depth-1 clone:\n{restore.stdout}\n{restore.stderr}"
        status = subprocess.run([sys.executable, "-m", "dvc", "status", "--json"], cwd=clone, env=env,
                                capture_output=True, text=True, check=True)
        assert json.loads(status.stdout or "{}") == {}, f"dvc status after restoring a depth-1 clone: {status.stdout}"
        assert time.perf_counter() - t0 < 600
