"""Re-encode dataset files in the compact encoding (`cfb_lib.codec`, `data.COMPACT_FORMAT`), checked and timed.

    python benchmarks/data/compact_sample.py data/study/train_run/k2/train.npz [--dry-run]

For each file: load it, write it compact beside itself, load that back and check every array against the
original bit for bit, then (without `--dry-run`) replace the original atomically. Prints the sizes, the time
to encode and to decode, and each entry's compressed size (`--json`: the same as JSON). Used on the long
runs' sub-samples written before the compact encoding existed; `long_run` writes compact ones itself.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import common, data  # noqa: E402


def compact(path: Path, dry_run: bool) -> dict:
    t0 = time.perf_counter()
    ds = data.load_dataset(path)
    t1 = time.perf_counter()
    tmp = path.with_name(path.stem + ".compact.npz")
    data.save_dataset(tmp, ds, compact=True)
    t2 = time.perf_counter()
    back = data.load_dataset(tmp)
    t3 = time.perf_counter()
    for k in data.SCHEMA:
        a, b = getattr(ds, k), getattr(back, k)
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            tmp.unlink()
            raise SystemExit(f"{path}: {k} differs after the round trip; the original is left as it was")
    if back.meta != ds.meta:
        tmp.unlink()
        raise SystemExit(f"{path}: the metadata differs after the round trip; the original is left as it was")
    with zipfile.ZipFile(tmp) as zf:
        entries = {i.filename: i.compress_size for i in zf.infolist()}
    record = {"file": str(path), "rows": len(ds), "bytes_before": path.stat().st_size,
              "bytes_after": tmp.stat().st_size, "load_before_s": round(t1 - t0, 2),
              "encode_s": round(t2 - t1, 2), "decode_s": round(t3 - t2, 2), "entries": entries,
              **common.machine_info()}
    if dry_run:
        tmp.unlink()
    else:
        os.replace(tmp, path)
    return record


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument("--dry-run", action="store_true", help="measure only; leave the files as they are")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    for path in a.files:
        r = compact(path, a.dry_run)
        if a.json:
            print(json.dumps(r))
            continue
        print(f"{path}: {r['rows']} rows, {r['bytes_before'] / 1e6:.2f} MB -> {r['bytes_after'] / 1e6:.2f} MB "
              f"(encode {r['encode_s']} s, decode {r['decode_s']} s, {r['cpu']})")
        for name, size in r["entries"].items():
            print(f"    {name:34s} {size / 1e6:8.3f} MB")


if __name__ == "__main__":
    main()
