"""Determinism you can test: the same pipeline twice, into two fresh lakes, gives the same keys
and byte-identical artifacts for every stage (behavior, collect, train, adapt, evaluate, ppo,
combo), whatever the global RNGs did in between; a diverging training run stops with one line
and commits nothing."""

import copy
import dataclasses
import json
import random

import numpy as np
import pytest
import torch
from conftest import TINY_COMBO
from test_cli import write_pipeline
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import MANIFEST, Lake
from pldmm_offline.families import get_family, register_family


def _timing(key: str) -> bool:
    """Wall-clock facts in a manifest: its creation time, timings, durations and speeds, and
    its provenance (when, where and by which command it was made: never identity)."""
    return key in ("created", "seconds", "timing", "provenance") or key.endswith(
        ("_seconds", "_per_s")
    )


PPO = {
    "timesteps": 128,
    "num_envs": 2,
    "n_steps": 32,
    "batch_size": 32,
    "n_epochs": 1,
    "eval_episodes": 1,
    "eval_repeats": 1,
}


def _without_time(doc):
    if isinstance(doc, dict):
        return {k: _without_time(v) for k, v in doc.items() if not _timing(k)}
    if isinstance(doc, list):
        return [_without_time(v) for v in doc]
    return doc


def _run_twice(tmp_path, doc) -> tuple[dict, dict]:
    """Keys and artifact contents ({stage: {file: bytes}}) of two runs into fresh lakes, the
    global RNGs of torch, numpy and random in a different state before each."""
    runs = []
    for i in (1, 2):
        torch.manual_seed(1000 + i)
        np.random.seed(1000 + i)
        random.seed(1000 + i)
        lake = Lake(tmp_path / f"lake{i}")
        result = run_pipeline(spec_from_dict(copy.deepcopy(doc)), lake, reporter=Reporter(False))
        files = {}
        for stage, outcome in result.stages.items():
            assert not outcome.cached
            folder = lake.get(_kind(lake, outcome.key), outcome.key).path
            files[stage] = {
                str(p.relative_to(folder)): p.read_bytes()
                for p in sorted(folder.rglob("*"))
                if p.is_file() and p.name != MANIFEST
            }
            manifest = json.loads((folder / MANIFEST).read_text())
            files[stage][MANIFEST] = _without_time(manifest)
        runs.append(({s: o.key for s, o in result.stages.items()}, files))
    return runs[0], runs[1]


def _kind(lake: Lake, key: str) -> str:
    for kind in ("policies", "datasets", "models", "adapted", "evals"):
        if lake.exists(kind, key):
            return kind
    raise AssertionError(f"no artifact {key}")


def _assert_identical(first, second, stages):
    (keys1, files1), (keys2, files2) = first, second
    assert keys1 == keys2
    assert set(stages) <= set(files1)
    for stage in files1:
        assert files1[stage].keys() == files2[stage].keys(), stage
        for name in files1[stage]:
            assert files1[stage][name] == files2[stage][name], f"{stage}: {name} differs"


def test_tiny_discrete_pipeline_with_ppo_is_byte_identical(tmp_path, tiny_doc):
    tiny_doc["ppo"] = PPO
    first, second = _run_twice(tmp_path, tiny_doc)
    _assert_identical(first, second, ("behavior", "collect", "train", "adapt", "evaluate", "ppo"))
    ppo = json.loads(first[1]["ppo"]["results.json"])
    assert all(r["model_divergence"]["episodes"] > 0 for r in ppo)  # reported per test task


@pytest.fixture
def point_robot_small():
    full = get_family("point_robot")
    small = dataclasses.replace(
        full,
        name="point_robot_det",
        gym_id=None,
        train_tasks=full.train_tasks[:2],
        test_tasks=full.test_tasks[:1],
    )
    register_family(small, replace=True)
    return small.name


def test_tiny_continuous_pipeline_with_combo_is_byte_identical(
    tmp_path, tiny_doc, point_robot_small
):
    tiny_doc["pipeline"]["family"] = point_robot_small
    tiny_doc["behavior"] = {  # SAC that really updates, so its determinism is tested
        "timesteps": 120,
        "eval_episodes": 1,
        "hyperparams": {"learning_starts": 60, "batch_size": 16},
    }
    tiny_doc["collect"] = {"train_trajectories": 2, "test_trajectories": 2}
    tiny_doc["evaluate"].update(
        elites=4, iterations=1, prediction_repeats=1, mpc_episodes=1, mpc_repeats=1
    )
    tiny_doc["combo"] = {**TINY_COMBO, "checkpoint_every": 7}
    first, second = _run_twice(tmp_path, tiny_doc)
    _assert_identical(first, second, ("behavior", "collect", "train", "adapt", "evaluate", "combo"))


runner = CliRunner()


def test_a_diverging_training_run_stops_with_one_line_and_commits_nothing(tmp_path, tiny_doc):
    """lr = 1e38: the first step's update makes the weights non-finite. Today's main commits
    that model; now the run stops naming the step, exit 1, no traceback, no model artifact."""
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    lake = tmp_path / "lake"
    args = ["run", pipe, "--lake", str(lake), "-q", "--set", "train.lr=1e38"]
    r = runner.invoke(app, [*args, "--set", "train.steps=1"])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit), r.output
    line = r.stderr.strip()
    assert "\n" not in line and "training stopped at step 1: non-finite" in line, line
    assert not (lake / "models").exists() or not any(
        (p / MANIFEST).is_file() for p in (lake / "models").iterdir()
    )
    # a longer run: it stops at the step that diverged, and its checkpoint stays finite
    r = runner.invoke(app, [*args, "--set", "train.steps=20", "--set", "train.checkpoint_every=1"])
    assert r.exit_code == 1 and "training stopped at step" in r.stderr, r.output
    for ckpt in lake.rglob("checkpoint*.pt"):
        state = torch.load(ckpt, weights_only=True)
        assert all(
            torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point()
        )
