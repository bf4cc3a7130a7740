"""Datasets shared as Minari and Parquet, with the real minari library, and training on an
imported dataset."""

import gymnasium as gym
import minari
import numpy as np
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.errors import LakeError, MissingArtifactError
from pldmm.lake.minari_io import read_dataset
from pldmm.lake.store import Lake
from pldmm.lake.transitions import read_task
from pldmm.sharing import export_minari, export_parquet, import_minari, import_parquet

runner = CliRunner()


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))  # where minari.load_dataset looks
    return root


def _dataset(lake):
    """The tiny pipeline's Parquet dataset (other tests add more datasets to the lake)."""
    return next(a for a in lake.list("datasets") if not list(a.path.rglob("*.h5")))


def test_minari_round_trip_value_for_value(tiny_run, minari_root):
    lake, _, _ = tiny_run
    art = _dataset(lake)
    ids = export_minari(lake, art.key, minari_root)
    assert len(ids) == 10 and ids[0] == "pldmm/cartpole_force-eps20-train-00-v0"
    cols, _ = read_task(art.path, "test-04")
    loaded = minari.load_dataset("pldmm/cartpole_force-eps20-test-04-v0")
    episodes = list(loaded.iterate_episodes())
    assert sum(len(e.rewards) for e in episodes) == len(cols["obs"])
    first = episodes[0]
    n = len(first.rewards)
    assert first.observations.shape == (n + 1, 4)  # minari's N+1 observations
    np.testing.assert_array_equal(first.observations[:-1], cols["obs"][:n])
    np.testing.assert_array_equal(first.observations[1:], cols["next_obs"][:n])
    np.testing.assert_array_equal(first.actions, cols["action"][:n])
    assert loaded.recover_environment().unwrapped.force_mag == 18.0
    # and back into a lake: the same values
    fresh = Lake(minari_root.parent / "lake2")
    key = import_minari(fresh, minari_root, ids[:5], ids[5:])
    back, _ = read_task(fresh.get("datasets", key).path, "test-04")
    for name in back:
        if name != "episode":  # episode ids are renumbered per task on import
            np.testing.assert_array_equal(back[name], cols[name])
    np.testing.assert_array_equal(np.diff(back["episode"]) != 0, np.diff(cols["episode"]) != 0)
    assert import_minari(fresh, minari_root, ids[:5], ids[5:]) == key  # content-keyed: a hit


def test_arrow_minari_format(tiny_run, minari_root):
    lake, _, _ = tiny_run
    ids = export_minari(lake, _dataset(lake).key, minari_root, data_format="arrow")
    cols, _, spec = read_dataset(ids[0], minari_root)
    assert spec.kwargs == {"force": 5.0} and cols["obs"].shape[1] == 4


def test_datacollector_recording_imports_and_trains(tiny_doc, minari_root, tmp_path):
    """A dataset recorded by minari's own DataCollector around one of our family envs."""
    ids = {"train": [], "test": []}
    for split, forces in (("train", (5.0, 15.0)), ("test", (10.0,))):
        for f in forces:
            env = minari.DataCollector(gym.make("pldmm/CartPoleForce-v0", force=f))
            env.action_space.seed(0)
            for ep in range(3):
                env.reset(seed=ep)
                done = False
                while not done:
                    _, _, term, trunc, _ = env.step(env.action_space.sample())
                    done = term or trunc
            dataset_id = f"user/cartpole-force{int(f)}-v0"
            env.create_dataset(dataset_id=dataset_id, algorithm_name="random")
            ids[split].append(dataset_id)
    lake = Lake(tmp_path / "lake")
    key = import_minari(lake, minari_root, ids["train"], ids["test"])
    tiny_doc["pipeline"]["dataset"] = key
    tiny_doc["collect"]["test_trajectories"] = 3
    result = run_pipeline(spec_from_dict(tiny_doc), lake, reporter=Reporter(enabled=False))
    assert set(result.stages) == {"collect", "train", "adapt", "evaluate"}
    assert result.stages["collect"].cached and not result.stages["train"].cached
    assert [r["param"] for r in result.results] == [10.0]
    assert np.isfinite(result.results[0]["prediction_error"]["mean"])


def test_parquet_export_import(tiny_run, tmp_path):
    lake, _, _ = tiny_run
    folder = export_parquet(lake, _dataset(lake).key, tmp_path / "shared")
    fresh = Lake(tmp_path / "lake2")
    key = import_parquet(fresh, folder)
    a, _ = read_task(_dataset(lake).path, "train-02")
    b, _ = read_task(fresh.get("datasets", key).path, "train-02")
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_bad_minari_ids_and_missing_datasets(tiny_run, minari_root, tmp_path):
    with pytest.raises(LakeError, match="expected \\(namespace/\\)name-vN"):
        read_dataset("pldmm/no-version", minari_root)
    r = runner.invoke(
        app,
        [
            "lake",
            "import",
            "--minari-root",
            str(minari_root),
            "--train",
            "pldmm/x",
            "--test",
            "pldmm/y-v0",
            "--lake",
            str(tmp_path / "l"),
        ],
    )
    assert r.exit_code == 2 and "with a version such as -v0" in r.stderr
    lake, _, _ = tiny_run
    r = runner.invoke(
        app, ["lake", "export", "ffff", "--out", str(minari_root), "--lake", str(lake.root)]
    )
    assert r.exit_code == 2 and "no artifact" in r.stderr


def test_imported_key_missing_from_the_lake(tiny_doc, tmp_path):
    tiny_doc["pipeline"]["dataset"] = "abcdef0123456789abcdef01"
    with pytest.raises(MissingArtifactError, match="bring it in with `pldmm lake import`"):
        run_pipeline(spec_from_dict(tiny_doc), Lake(tmp_path / "l"), reporter=Reporter(False))


def test_import_of_a_broken_episode_exits_2_and_leaves_the_lake_as_it_was(tiny_run, tmp_path):
    import pyarrow.parquet as pq

    from pldmm.lake.transitions import to_table

    lake, _, _ = tiny_run
    folder = export_parquet(lake, _dataset(lake).key, tmp_path / "shared")
    part = folder / "transitions" / "task=train-01" / "part-0.parquet"
    cols, meta = read_task(folder, "train-01")
    cols["obs"][3] += 1.0  # obs[3] no longer equals next_obs[2]
    pq.write_table(to_table(cols, meta), part)
    target = tmp_path / "lake2"
    Lake(target)
    r = runner.invoke(app, ["lake", "import", "--parquet", str(folder), "--lake", str(target)])
    assert r.exit_code == 2 and "does not chain at step 2" in r.stderr
    assert Lake(target).list() == [] and not (target / "datasets").exists()
