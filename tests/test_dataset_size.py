"""The dataset-size study's plumbing: worker processes, the per-point cache and its key, bad settings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cfb_lib import cfb, common, config, dataset_size, envs
from cfb_lib import evaluation as ev

ROOT = Path(__file__).resolve().parents[1]


def test_map_processes_in_workers_equals_serial():
    items = [{"i": i} for i in range(5)]
    serial = common.map_processes(common.config_hash, items, workers=1, progress=False)
    parallel = common.map_processes(common.config_hash, items, workers=2, progress=False)
    assert serial == parallel == [common.config_hash(x) for x in items]  # results in the items' order


@pytest.fixture()
def point_and_settings(tmp_path):
    paths = []
    for name in ("train.npz", "test.npz", "model.pt"):
        (tmp_path / name).write_bytes(name.encode())
        paths.append(str(tmp_path / name))
    point = dataset_size.Point(0, envs.get_context("top_left", config.load_params(ROOT / "params.yaml")), 1000, *paths)
    settings = dataset_size.Settings(classifiers={"num_steps": 10}, env=ev.EnvConfig(), evaluation=ev.EvalConfig(),
                                     labels=100, delta_r_scale=1.0)
    return point, settings


def test_cached_point_reuses_a_finished_point_and_rekeys_on_changed_inputs(point_and_settings, tmp_path,
                                                                           monkeypatch, capsys):
    point, settings = point_and_settings
    calls = []

    def fake_run(p, s):
        calls.append(p.size)
        return {"size": p.size, "records": [{"return": 0.1 + len(calls)}], "check": {"auc": float("nan")}}

    monkeypatch.setattr(dataset_size, "run_point", fake_run)
    cache = tmp_path / "cache"
    first = dataset_size.cached_point(point, settings, cache)
    again = dataset_size.cached_point(point, settings, cache)
    assert len(calls) == 1 and again["records"] == first["records"] == [{"return": 1.1}]

    # another size, another scale, or other bytes in an input file: a new key, computed afresh
    dataset_size.cached_point(dataclasses.replace(point, size=3000), settings, cache)
    dataset_size.cached_point(point, dataclasses.replace(settings, delta_r_scale=0.3), cache)
    assert len(calls) == 3
    old_key = dataset_size.cache_path(point, settings, cache)
    with open(point.model_path, "ab") as fh:
        fh.write(b"retrained")
    assert dataset_size.cache_path(point, settings, cache) != old_key
    assert dataset_size.cached_point(point, settings, cache)["records"] == [{"return": 4.1}]

    # a corrupt entry is recomputed and replaced, never trusted
    path = dataset_size.cache_path(point, settings, cache)
    path.write_text('{"size": 10')
    assert dataset_size.cached_point(point, settings, cache)["records"] == [{"return": 5.1}]
    assert "ignoring cache entry" in capsys.readouterr().out
    assert common.read_json(path)["records"] == [{"return": 5.1}]



def test_cached_point_is_recomputed_after_a_change_to_the_code_it_runs(point_and_settings, tmp_path, monkeypatch,
                                                                       scratch_lib):
    """The key holds the digest of dataset_size.py and what it imports (classifiers, cfb, fb, ...): an edit of a
    function a point runs (in a scratch copy of the package) recomputes it; an edit of td7.py, which no point
    imports, does not."""
    point, settings = point_and_settings
    calls = []
    monkeypatch.setattr(dataset_size, "run_point", lambda p, s: calls.append(p) or {"size": p.size, "records": []})
    cache = tmp_path / "cache"
    dataset_size.cached_point(point, settings, cache)
    scratch_lib.edit("td7/nets", "    return x / x.abs()", "    return 2 * x / x.abs()")
    dataset_size.cached_point(point, settings, cache)
    assert len(calls) == 1
    scratch_lib.edit("classifiers", "\ndef ", "\ndef _new_helper():\n    return 1\n\n\ndef ")
    dataset_size.cached_point(point, settings, cache)
    assert len(calls) == 2 and len(list(cache.glob("*.json"))) == 2

def test_missing_input_file_names_the_file(point_and_settings, tmp_path):
    point, settings = point_and_settings
    with pytest.raises(FileNotFoundError, match="seed7.pt"):
        dataset_size.cache_path(dataclasses.replace(point, model_path=str(tmp_path / "seed7.pt")), settings, tmp_path)


def test_workers_must_be_positive():
    with pytest.raises(config.ConfigError, match="cfb.workers must be >= 1"):
        config.from_dict(cfb.CFBConfig, {"workers": 0}, "cfb")
    assert config.from_dict(cfb.CFBConfig, {"workers": 2}, "cfb").workers == 2


def test_stage_points_follow_params(tmp_path):
    P = config.load_params(ROOT / "params.yaml")
    P["cfb"]["dataset_sizes"] = [1000, 3000]
    points, settings = dataset_size.stage_points(P, [2, 0], tmp_path)
    tests = [n for n in P["contexts"] if n != "train"]
    assert [(p.seed, p.context.name, p.size) for p in points] == [
        (s, c, n) for s in (2, 0) for c in tests for n in (1000, 3000)]
    assert points[0].model_path == str(tmp_path / "data/models/fb/seed2.pt")
    assert points[0].test_path == str(tmp_path / f"data/datasets/{tests[0]}.npz")
    assert settings.labels == P["fb"]["inference_labels"] and settings.delta_r_scale == P["cfb"]["delta_r_scale"]
