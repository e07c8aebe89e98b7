"""Small shared plumbing: devices, seeding, atomic file writes, checkpoints and cache keys.

Outputs are written to a temporary file in the same folder and renamed into place, so an interrupted run
never leaves a half-written dataset, checkpoint or metrics file behind.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import io
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch


def machine_info() -> dict:
    """CPU model and torch thread count: every reported time says where it was measured."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def get_device(name: str = "auto") -> torch.device:
    """'auto' picks CUDA when available, else CPU; 'cpu' or 'cuda' force one."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but torch.cuda.is_available() is False")
    return torch.device(name)


def config_hash(obj) -> str:
    """Short stable hash of a JSON-able description (names resumable caches and checkpoint folders)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def data_fingerprint(arrays: dict[str, np.ndarray]) -> str:
    """Short sha256 of the content of named arrays (keys, dtypes, shapes and bytes, in key order).

    Keys training runs and saved models on the data they were trained on: other data, other fingerprint.
    """
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(json.dumps([key, a.dtype.str, a.shape]).encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()[:16]


LIB_DIR = Path(__file__).resolve().parent
"""The cfb_lib package folder, whose modules `code_digest` reads (a test points it at a scratch copy)."""


def _resolve(dotted: str, lib: Path) -> str | None:
    """The module id ("data", "fb/model", "td7/__init__") of `cfb_lib.<dotted>` in `lib`, None if no such file."""
    path = dotted.replace(".", "/")
    if (lib / f"{path}.py").exists():
        return path
    if (lib / path / "__init__.py").exists():
        return f"{path}/__init__"
    return None


def imported_modules(source: str, lib: str | os.PathLike | None = None) -> set[str]:
    """cfb_lib modules (ids of files in `lib`, default `LIB_DIR`: "data", "fb/model", a package "td7/__init__")
    that Python `source` imports anywhere, function-level imports included; `import cfb_lib` counts as
    "__init__". An import of a package's module (`cfb_lib.td7.nets`) names that module only: a package's
    `__init__` is a facade that re-exports its modules (tests/test_dvc_deps.py), never imported by them."""
    lib = Path(lib or LIB_DIR)
    found: set[str | None] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split(".")[0] == "cfb_lib":
            sub = node.module.partition(".")[2]
            found.add("__init__")
            if not sub:  # from cfb_lib import a, b
                found |= {_resolve(a.name, lib) for a in node.names}
            else:  # from cfb_lib.a import x (x may be a module of package a)
                found.add(_resolve(sub, lib))
                if _resolve(sub, lib) == f"{sub.replace('.', '/')}/__init__":
                    found |= {m for a in node.names if (m := _resolve(f"{sub}.{a.name}", lib)) and "/" in m
                              and not m.endswith("/__init__")}
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "cfb_lib":
                    found |= {"__init__", _resolve(a.name.partition(".")[2], lib) if "." in a.name else None}
    return {m for m in found if m is not None}


def module_closure(entries: Iterable[str], lib: str | os.PathLike | None = None) -> list[str]:
    """The cfb_lib modules `entries` (module ids, or dotted names: "td7", "fb.model") are and import, directly
    or through each other, sorted. The same modules are each dvc.yaml stage's code dependencies
    (`cfb_lib/<id>.py`; tests/test_dvc_deps.py)."""
    lib = Path(lib or LIB_DIR)
    todo, seen = [_resolve(e, lib) or e for e in entries], set()
    while todo:
        m = todo.pop()
        if m not in seen:
            path = lib / f"{m}.py"
            if not path.exists():
                raise FileNotFoundError(f"no cfb_lib module {m!r} in {lib}")
            seen.add(m)
            todo += imported_modules(path.read_text(), lib)
    return sorted(seen)


def _flat_name(module_id: str) -> str:
    """The name a module had in the flat layout ("td7/agent" -> "td7_agent", "td7/__init__" -> "td7"), which the
    digest uses, so that moving a module into a package leaves the digest of unchanged code unchanged."""
    return module_id.removesuffix("/__init__").replace("/", "_")


def _code_only(source: str) -> str:
    """The AST of `source` without docstrings, as text: comments, docstrings and layout do not count, nor
    whether a cfb_lib module is imported from its package or by its flat name (`_flat_name`)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cfb_lib."):
            node.module = "cfb_lib." + node.module.removeprefix("cfb_lib.").replace(".", "_")
    return ast.dump(tree, include_attributes=False)


def code_digest(entries: Iterable[str], lib: str | os.PathLike | None = None) -> str:
    """Short sha256 of the code of `module_closure(entries)`: part of a cache key, so that a cached result is
    recomputed once the code that computes it changes. Comments, docstrings, formatting and the package layout
    are left out; the versions of installed packages (environment.lock) are not part of it."""
    lib = Path(lib or LIB_DIR)
    h = hashlib.sha256()
    for m in sorted(module_closure(entries, lib), key=_flat_name):
        h.update(json.dumps([_flat_name(m), _code_only((lib / f"{m}.py").read_text())]).encode())
    return h.hexdigest()[:16]


def file_digest(path: str | os.PathLike) -> str:
    """Short sha256 of a file's bytes (keys cached results on the files they were computed from)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _threaded_call(args: tuple) -> Any:
    fn, threads, x = args
    torch.set_num_threads(threads)
    return fn(x)


def map_processes(fn: Callable[[Any], Any], items: list, workers: int = 1, desc: str = "jobs",
                  progress: bool = True) -> list:
    """[fn(x) for x in items], `workers` spawned processes side by side when workers > 1, results in order.

    Each worker runs one item at a time with one torch thread, so an item's result does not depend on how
    many run at once (equal to `workers: 1` under `runtime.threads: 1`). `fn` must be a module-level function.
    """
    from tqdm.auto import tqdm

    if workers <= 1:
        return [fn(x) for x in tqdm(items, desc=desc, disable=not progress)]
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_threaded_call, (fn, 1, x)) for x in items]
        with tqdm(total=len(futures), desc=f"{desc} ({workers} workers)", disable=not progress) as bar:
            for _ in cf.as_completed(futures):
                bar.update(1)
        return [f.result() for f in futures]


EXTENDABLE_KEYS = ("num_steps", "compile")
"""config keys a resumed training run may change, left out of run-folder names: a longer run continues a
shorter one's checkpoint, and a compiled update continues an eager one (TD7's `compile`)"""


def run_dir(root: str | os.PathLike, name: str, cfg_dict: dict, *extra) -> Path:
    """Checkpoint folder of a training run: root/<name>_<hash of the config without num_steps, and extra>.

    num_steps is left out of the hash (and of the trainers' config checks), so raising it continues the
    finished shorter run instead of starting afresh; the update sequence does not depend on it. Pass the
    `data_fingerprint` of the training data in `extra`: a run on other data then gets a new folder (the old
    one is left alone) instead of resuming a checkpoint made for other data.
    """
    key = {k: v for k, v in cfg_dict.items() if k not in EXTENDABLE_KEYS}
    return Path(root) / f"{name}_{config_hash([key, *extra])}"


def check_not_longer(ckpt_path, step: int, num_steps: int) -> None:
    """Refuse a checkpoint that holds more updates than `num_steps`: a shorter run never reuses a longer one."""
    if step > num_steps:
        raise ValueError(f"{ckpt_path} holds {step} updates, more than num_steps = {num_steps}; "
                         "raise num_steps or delete the checkpoint folder to train a shorter run")


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA). numpy code takes explicit Generators, never the global RNG."""
    torch.manual_seed(seed)


def _atomic(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write text to `path` atomically."""

    def w(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)

    return _atomic(path, w)


def write_curve(path: str | os.PathLike, curve: list[dict], leading: Sequence[str]) -> Path:
    """A learning curve as CSV, atomically: `leading` columns (step, losses) first, then the other keys in
    first-seen order; missing cells empty, floats as repr (exact round trip)."""
    import csv
    import io

    cols = list(leading)
    for row in curve:
        cols += [k for k in row if k not in cols]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()} for row in curve)
    return atomic_write_text(path, buf.getvalue())


def atomic_write_bytes(path: str | os.PathLike, blob: bytes) -> Path:
    """Write bytes to `path` atomically."""
    return _atomic(path, lambda tmp: Path(tmp).write_bytes(blob))


def atomic_copy(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Copy the file `src` to `dst` atomically, byte for byte (so DVC stores the two as one object)."""
    return _atomic(dst, lambda tmp: shutil.copyfile(src, tmp))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write `obj` (numpy values allowed) as indented, key-sorted JSON, atomically."""
    return atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    with open(path) as fh:
        return json.load(fh)


def atomic_savez(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """A compressed .npz (np.load-compatible) written atomically and byte-for-byte deterministically.

    Entries carry a fixed timestamp, so the same arrays give the same file (and the same DVC hash).
    """
    return atomic_npz(path, arrays)


def atomic_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], lzma: bool = False) -> Path:
    """`atomic_savez` with a choice of zip compression: deflate, or LZMA (smaller, slower; np.load reads it)."""
    import zipfile

    method = zipfile.ZIP_LZMA if lzma else zipfile.ZIP_DEFLATED

    def w(tmp: str) -> None:
        with zipfile.ZipFile(tmp, "w", compression=method) as zf:
            for key, value in arrays.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = method
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)

    return _atomic(path, w)


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """torch.save a dict of tensors / plain Python values atomically and byte-for-byte deterministically.

    torch.save names the records inside its zip after the file it writes (here a random temporary name),
    so the state is serialised to memory first: the same state gives the same bytes (and DVC hash).
    """
    buf = io.BytesIO()
    torch.save(state, buf)

    def w(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(buf.getbuffer())

    return _atomic(path, w)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """torch.load with weights_only=True; a missing or corrupt file raises an error naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file name
        raise RuntimeError(f"{path}: cannot load checkpoint ({type(e).__name__}: {e})") from e


@dataclasses.dataclass
class RuntimeConfig:
    """Process settings shared by every stage."""

    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""

    def __post_init__(self) -> None:
        if self.threads < 0:
            raise ValueError(f"runtime.threads must be >= 0, got {self.threads}")


def setup_torch(cfg: RuntimeConfig) -> None:
    """Apply the runtime settings to torch."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)


def copy_worktree(src: str | os.PathLike, dst: str | os.PathLike, venv: str | os.PathLike | None = None) -> Path:
    """Copy the tracked and untracked-not-ignored files of the git checkout `src` into `dst`, make it a fresh
    git repository and link `venv` there as `.venv`: a clone as a user has it after `make setup` (tests and
    benchmarks run the pipeline in such a copy, leaving the checkout's outputs alone)."""
    import subprocess

    src, dst = Path(src), Path(dst)
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=src,
                           capture_output=True, text=True, check=True).stdout.split("\0")
    for f in filter(None, files):
        if (src / f).is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / f, dst / f)
    if venv is not None:
        (dst / ".venv").symlink_to(Path(venv))
    subprocess.run(["git", "init", "-q"], cwd=dst, check=True)
    return dst

