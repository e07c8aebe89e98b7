"""Wall time of each executed stage notebook (papermill's record in reports/*.ipynb), as a Markdown table.

    python benchmarks/runs/stage_times.py [--reports reports]

papermill stores each notebook's start time and duration in its metadata; a resumed or cached run counts
only the last execution, so the table says what the committed notebooks took, not the sum of the pieces.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def stage_times(folder: str | Path = "reports") -> list[dict]:
    rows = []
    for nb in sorted(Path(folder).glob("*.ipynb")):
        meta = json.loads(nb.read_text())["metadata"].get("papermill", {})
        if meta.get("duration") is not None:
            rows.append({"notebook": nb.name, "start": meta.get("start_time", "")[:16].replace("T", " "),
                         "minutes": round(meta["duration"] / 60, 1)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reports", default="reports")
    a = ap.parse_args()
    rows = stage_times(a.reports)
    print("| notebook | started (UTC) | minutes |\n|---|---|---|")
    for r in rows:
        print(f"| `{r['notebook']}` | {r['start']} | {r['minutes']} |")
    print(f"| total | | {sum(r['minutes'] for r in rows):.1f} |")


if __name__ == "__main__":
    main()
