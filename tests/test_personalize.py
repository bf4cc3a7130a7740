"""`pldmm personalize`: a trained model + K trajectories of a new system, no environment."""

import json
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm.lake.transitions import to_table
from pldmm.stages import make_context, run_stage
from pldmm.stages.personalize import load_personalized_artifact, personalize
from pldmm_offline.collection import collect_task
from pldmm_offline.evaluation import prediction_error
from pldmm_offline.families import get_family

runner = CliRunner()
FAM = get_family("cartpole_force")
UNSEEN = 16.5  # a force the lake never holds: training forces are 2, 6.5, 11, 15.5, 20
OTHER = 3.0

# small, but large enough for the encoder to tell forces apart (about 30 s on one core)
TRAINED = {
    "pipeline": {"name": "personal", "family": "cartpole_force", "seed": 0},
    "tasks": {"train": {"evenly": 5, "low": 2.0, "high": 20.0}, "test": [{"force": 10.0}]},
    "collect": {"quality": "random", "train_trajectories": 20, "test_trajectories": 2},
    "model": {"latent_dim": 8, "context_length": 8},
    "train": {"steps": 800, "batch_size": 64, "checkpoint_every": 1000},
}


def write_parquet(path, force, seed, episodes=5):
    data = collect_task(FAM, {"force": force}, None, episodes, 1.0, seed)
    pq.write_table(to_table(vars(data), {}), path)
    return data


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("personal")
    lake = Lake(root / "lake")
    ctx = make_context(lake, spec_from_dict(json.loads(json.dumps(TRAINED))), Reporter(False))
    for stage in ("collect", "train"):
        run_stage(ctx, stage)
    files = {f: root / f"force-{f}.parquet" for f in (UNSEEN, OTHER)}
    data = {f: write_parquet(p, f, seed=7) for f, p in files.items()}
    return lake, ctx.keys["train"].key, files, data, root


def test_the_right_trajectories_give_a_clearly_better_model(trained):
    lake, model_key, files, _, _ = trained
    errors = {}
    for force, path in files.items():
        key, cached = personalize(lake, model_key, str(path))
        assert not cached and personalize(lake, model_key, str(path)) == (key, True)
        p = load_personalized_artifact(lake, key)
        assert p.info["family"] == "cartpole_force" and p.model.num_members == 5
        pe = prediction_error(FAM, {"force": UNSEEN}, p.model, 20, seed=11, max_episode_steps=10)
        errors[force] = float(pe.accumulated.mean())
    assert errors[UNSEEN] < 0.5 * errors[OTHER], errors


def test_npz_without_episode_columns_is_the_same_data_as_parquet(trained, tmp_path):
    lake, model_key, files, data, _ = trained
    d = data[UNSEEN]
    npz = tmp_path / "logs.npz"  # D4RL's names for the end flags, no episode or step columns
    np.savez(
        npz,
        obs=d.obs,
        action=d.action,
        next_obs=d.next_obs,
        reward=d.reward,
        terminals=d.terminated,
        timeouts=d.truncated,
    )
    assert (
        personalize(lake, model_key, str(npz))[0]
        == personalize(lake, model_key, str(files[UNSEEN]))[0]
    )


def test_a_pipeline_file_names_the_model_too(trained, tmp_path):
    lake, model_key, files, _, root = trained
    from tests.test_cli import write_pipeline

    pipe = write_pipeline(tmp_path / "p.toml", TRAINED)
    r = runner.invoke(app, ["personalize", pipe, str(files[UNSEEN]), "--lake", str(lake.root)])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["key"] == personalize(lake, model_key, str(files[UNSEEN]))[0]


def _bad(lake, model_key, path, message):
    r = runner.invoke(app, ["personalize", model_key, str(path), "--lake", str(lake.root)])
    assert r.exit_code == 2, r.output
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_shapes_and_dtypes_are_checked_against_the_model(trained, tmp_path):
    lake, model_key, _, data, _ = trained
    d = data[UNSEEN]
    before = sorted(p.name for p in (lake.root / "adapted").iterdir())
    cases = {
        "short-states": (dict(obs=d.obs[:, :3], next_obs=d.next_obs[:, :3]), "3 dimensions"),
        "box-actions": (dict(action=np.zeros((len(d), 2), np.float32)), "discrete actions"),
        "big-actions": (dict(action=np.full(len(d), 5)), "must lie in 0..1"),
        "nan": (dict(reward=np.full(len(d), np.nan, np.float32)), "NaN or inf"),
    }
    for name, (change, message) in cases.items():
        cols = dict(obs=d.obs, action=d.action, next_obs=d.next_obs, reward=d.reward) | change
        np.savez(tmp_path / f"{name}.npz", **cols)
        _bad(lake, model_key, tmp_path / f"{name}.npz", message)
    np.savez(tmp_path / "partial.npz", obs=d.obs)
    _bad(lake, model_key, tmp_path / "partial.npz", "missing arrays")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    _bad(lake, model_key, tmp_path / "junk.npz", "not a readable .npz")
    _bad(lake, "f" * 12, tmp_path / "partial.npz", "")  # no such model
    assert sorted(p.name for p in (lake.root / "adapted").iterdir()) == before


REWARD = """
import torch

def upright(obs, action, next_obs):
    return 1.0 - next_obs[..., 2].abs()
"""


def test_plan_and_ppo_run_on_the_personalized_model(trained, tmp_path, monkeypatch):
    lake, model_key, files, _, _ = trained
    key, _ = personalize(lake, model_key, str(files[UNSEEN]))
    small = ["--set", "evaluate.mpc_episodes=2", "--set", "evaluate.candidates=16"]
    small += ["--set", "evaluate.max_episode_steps=30"]
    r = runner.invoke(
        app,
        ["plan", key, "--lake", str(lake.root), "--task", f"force={UNSEEN}", *small],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["model_return"]["mean"] >= 1 and doc["env_return"]["mean"] >= 1
    (tmp_path / "my_reward_mod.py").write_text(REWARD)
    monkeypatch.syspath_prepend(str(tmp_path))
    r = runner.invoke(
        app, ["plan", key, "--lake", str(lake.root), "--reward", "my_reward_mod:upright", *small]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plan", key, "--lake", str(lake.root), "--reward", "my_reward_mod:x"])
    assert r.exit_code == 2 and "cannot load the reward" in r.stderr
    ppo = ["--set", "ppo.timesteps=256", "--set", "ppo.n_steps=16", "--set", "ppo.batch_size=64"]
    r = runner.invoke(app, ["ppo", key, "--lake", str(lake.root), *ppo])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert (lake.root / "policies" / doc["key"] / "ppo.pt").is_file()
    divergence = doc["metrics"]["model_divergence"]  # how often the model diverged under PPO
    assert divergence["episodes"] > 0 and 0 <= divergence["diverged"] <= divergence["episodes"]
    out = tmp_path / "shared"
    r = runner.invoke(
        app,
        [
            "lake",
            "export",
            key,
            "--format",
            "artifact",
            "--out",
            str(out),
            "--lake",
            str(lake.root),
        ],
    )
    assert r.exit_code == 0, r.output
    assert (out / f"adapted-{key}" / "model.pt").is_file()
    sys.modules.pop("my_reward_mod", None)


def test_a_minari_dataset_id_is_a_source_too(trained, tmp_path):
    from pldmm.sharing import export_minari

    lake, model_key, _, _, _ = trained
    collect = lake.get("models", model_key).manifest["inputs"]["upstream"]["collect"]
    ids = export_minari(lake, collect, tmp_path / "minari")
    test_id = [i for i in ids if "test-00" in i][0]
    key, _ = personalize(lake, model_key, test_id, minari_root=tmp_path / "minari")
    p = load_personalized_artifact(lake, key)
    assert p.info["episodes"] == 2 and p.model.num_members == 2
    r = runner.invoke(app, ["personalize", model_key, "pldmm/nothing-v0", "--lake", str(lake.root),
                            "--minari-root", str(tmp_path / "minari")])  # fmt: skip
    assert r.exit_code == 2 and "no Minari dataset" in r.stderr


def test_a_folder_of_parquet_files_is_one_system(trained, tmp_path):
    lake, model_key, _, _, _ = trained
    folder = tmp_path / "logs"
    folder.mkdir()
    write_parquet(folder / "monday.parquet", UNSEEN, seed=21, episodes=2)
    write_parquet(folder / "tuesday.parquet", UNSEEN, seed=22, episodes=3)
    key, _ = personalize(lake, model_key, str(folder))
    p = load_personalized_artifact(lake, key)
    assert p.info["episodes"] == 5 and p.model.num_members == 5


def test_plan_online_re_infers_the_latents_in_the_real_episodes(trained):
    lake, model_key, files, _, _ = trained
    key, _ = personalize(lake, model_key, str(files[UNSEEN]))
    small = ["--set", "evaluate.mpc_episodes=2", "--set", "evaluate.candidates=16"]
    small += ["--set", "evaluate.max_episode_steps=30", "--set", "evaluate.mpc_repeats=1"]
    r = runner.invoke(app, ["plan", key, "--lake", str(lake.root), "--online"])
    assert r.exit_code == 2 and "--online needs --task" in r.output
    r = runner.invoke(app, ["plan", key, "--lake", str(lake.root), "--task", f"force={UNSEEN}",
                            "--online", "--window", "4", *small])  # fmt: skip
    assert r.exit_code == 2 and "shorter than the encoder's context length L = 8" in r.output
    r = runner.invoke(app, ["plan", key, "--lake", str(lake.root), "--task", f"force={UNSEEN}",
                            "--online", "--window", "12", "--every", "2", *small])  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["online"]["window"] == 12 and doc["online"]["every"] == 2
    assert doc["online"]["updates"] > 0 and doc["env_return"]["mean"] >= 1
