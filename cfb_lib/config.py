"""Typed configuration: dataclasses with one-line field docs, filled from `params.yaml`.

Every stage section of `params.yaml` maps onto one dataclass. Unknown keys and values of the wrong type
fail with a message that names the key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A params.yaml section or key is missing, unknown or has an invalid value."""


_YAML11_EXP_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def check_type(value: Any, tp: Any, where: str) -> Any:
    """Return `value` converted to `tp` where that is lossless (int -> float), else raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_type(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(check_type(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [check_type(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return {k: check_type(v, args[1] if args else Any, f"{where}.{k}") for k, v in value.items()}
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_EXP_FLOAT.match(value):
            return float(value)  # YAML 1.1 (PyYAML) reads 1e-6 as a string; it is a number to any reader
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            # YAML reads 1e6 as a string or float: accept integral floats.
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict | None, where: str = "") -> T:
    """Build dataclass `cls` from a mapping; unknown keys or bad values raise ConfigError naming the key."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown key {where + '.' if where else ''}{unknown[0]} "
            f"(valid keys of {where or cls.__name__}: {', '.join(sorted(names))})"
        )
    kwargs = {k: check_type(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from e
    return obj


def to_dict(obj: Any) -> dict:
    """Plain-dict view of a (nested) config dataclass, for metadata and JSON."""
    return dataclasses.asdict(obj)


def repo_root(start: str | os.PathLike | None = None) -> Path:
    """The folder holding params.yaml, searched upwards from `start` (default: the working directory)."""
    p = Path(start or os.getcwd()).resolve()
    for q in [p, *p.parents]:
        if (q / "params.yaml").exists():
            return q
    raise ConfigError(f"no params.yaml found in {p} or any parent folder")


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a mapping holding the same key twice (PyYAML keeps the last one)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: set = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise ConfigError(f"duplicate key {key!r} at line {key_node.start_mark.line + 1}")
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def load_yaml(path: str | os.PathLike) -> Any:
    """Parse a YAML file safely; a syntax error or a duplicate key raises ConfigError naming the file."""
    try:
        with open(path) as fh:
            return yaml.load(fh, Loader=_UniqueKeyLoader)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e


def load_params(path: str | os.PathLike | None = None) -> dict:
    """Read params.yaml (default: the one in the repository root) as a dict; duplicate keys are refused."""
    path = Path(path) if path is not None else repo_root() / "params.yaml"
    if not path.exists():
        raise ConfigError(f"{path}: parameters file not found")
    params = load_yaml(path) or {}
    if not isinstance(params, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return params


def merge(base: dict, overlay: dict, where: str = "", source: str = "profile key") -> dict:
    """Recursive dict merge: `overlay` wins; a key absent from `base` is an error (catches typos in profiles;
    `source` names the overlay in the message), except a new context under `contexts` (a profile may add
    contexts, as profiles/distance.yaml does)."""
    out = copy.deepcopy(base)
    for k, v in overlay.items():
        key = f"{where}.{k}" if where else k
        if k not in out and where != "contexts":
            raise ConfigError(f"{source} {key} does not exist in params.yaml")
        if k not in out:
            out[k] = copy.deepcopy(v)
            continue
        if isinstance(v, dict) and isinstance(out[k], dict) and v:
            out[k] = merge(out[k], v, key, source)
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_sets(section_dict: dict, sets: list[str], name: str) -> dict:
    """A params.yaml section with command-line `KEY=VALUE` changes applied (a study's `--set`): dotted keys
    reach nested sections (`arch.b_hidden_dim=256`), values are read as YAML, and a key the section lacks is
    a ConfigError naming it."""
    overlay: dict = {}
    for kv in sets:
        key, eq, value = kv.partition("=")
        if not eq or not key:
            raise ConfigError(f"--set {kv!r}: expected KEY=VALUE")
        *path, last = key.split(".")
        node = overlay
        for k in path:
            node = node.setdefault(k, {})
        node[last] = yaml.safe_load(value)
    return merge(section_dict, overlay, name, source="--set key")


def section(params: dict, name: str) -> dict:
    """One top-level section of params.yaml, with a clear error where it is missing."""
    if name not in params:
        raise ConfigError(f"params.yaml has no section {name!r} (sections: {', '.join(params)})")
    return params[name]


def fill(**sections: dict | None) -> dict[str, dict]:
    """Sections injected by papermill, with any left at None read from the repository's params.yaml."""
    missing = [k for k, v in sections.items() if v is None]
    params = load_params() if missing else {}
    return {k: (section(params, k) if v is None else v) for k, v in sections.items()}


def apply_profile(profile: str | os.PathLike, params_path: str | os.PathLike = "params.yaml") -> dict:
    """Write params.yaml = params.yaml merged with a profile overlay (profiles/<name>.yaml), atomically."""
    from cfb_lib.common import atomic_write_text

    prof = Path(profile)
    if not prof.exists():
        prof = Path(params_path).parent / "profiles" / f"{profile}.yaml"
    if not prof.exists():
        raise ConfigError(f"profile {profile!r} not found (looked for {profile} and {prof})")
    base = load_params(params_path)
    overlay = load_yaml(prof) or {}
    merged = merge(base, overlay)
    header = (f"# Parameters of every stage, profile `{prof.stem}` (written by `python -m cfb_lib.config "
              f"{prof.stem}`;\n# `git checkout params.yaml` restores the default profile).\n")
    atomic_write_text(params_path, header + yaml.safe_dump(merged, sort_keys=False, width=110))
    return merged


def parse_seeds(value: Any) -> list[int]:
    """The `seeds` section: a non-empty list of distinct integers >= 0 (a repeated seed would count one
    run twice in the statistics)."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"seeds: expected a non-empty list of integer seeds, got {value!r}")
    seeds = [check_type(v, int, f"seeds[{i}]") for i, v in enumerate(value)]
    for i, s in enumerate(seeds):
        if s < 0:
            raise ConfigError(f"seeds[{i}]: seeds must be >= 0, got {s}")
        if s in seeds[:i]:
            raise ConfigError(f"seeds: seed {s} is listed twice; each seed is one run, and a repeat would count "
                              "the same run twice in the statistics")
    return seeds


def main(argv: list[str] | None = None) -> None:
    """python -m cfb_lib.config <profile> [params.yaml]: write params.yaml for a profile."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (1, 2):
        sys.exit("usage: python -m cfb_lib.config <smoke|paper|path/to/profile.yaml> [params.yaml]\n"
                 "(validate params.yaml: python -m cfb_lib.check)")
    try:
        apply_profile(*argv)
    except ConfigError as e:
        sys.exit(f"error: {e}")
    print(f"params.yaml now holds profile {argv[0]}")


if __name__ == "__main__":
    main()
