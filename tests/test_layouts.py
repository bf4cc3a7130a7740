"""`pldmm lake import --layout rlkit|corro|d4rl`: each layout, written here by the test from
real CartPole / Point-Robot episodes, round-trips into the lake's schema."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.store import Lake
from pldmm.lake.transitions import COLUMNS, read_task
from pldmm_offline.collection import collect_task
from pldmm_offline.families import get_family

runner = CliRunner()
FORCES = {"train": [5.0, 12.0], "test": [16.0]}


@pytest.fixture(scope="module")
def episodes():
    """Three random episodes per CartPole(force) task, keyed by force."""
    fam = get_family("cartpole_force")
    return {
        f: collect_task(fam, {"force": f}, None, 3, 1.0, seed=int(f))
        for s in FORCES.values()
        for f in s
    }


def imported(tmp_path, args):
    lake = tmp_path / "lake"
    r = runner.invoke(app, ["lake", "import", *args, "--lake", str(lake)])
    assert r.exit_code == 0, r.output
    store = Lake(lake)
    art = store.get("datasets", r.stdout.strip())
    return art, json.loads(art.file("tasks.json").read_text())["tasks"]


def same(cols, data):
    for name in COLUMNS:
        np.testing.assert_array_equal(cols[name], getattr(data, name), err_msg=name)


def task_args(names):
    out = []
    for split, forces in FORCES.items():
        for f in forces:
            out += [f"--{split}", names(f)]
    return out


def write_rlkit(root, episodes, as_objects=False):
    for f, d in episodes.items():
        folder = root / f"goal_idx{int(f)}"
        folder.mkdir(parents=True)
        starts, lengths = d.episode_bounds()
        for n, (s, k) in enumerate(zip(starts, lengths)):
            rows = slice(s, s + k)
            if as_objects:  # the rlkit writers' list of [obs, action, reward, next_obs, done]
                trj = np.empty((k, 5), dtype=object)
                for t in range(k):
                    i = s + t
                    trj[t] = [d.obs[i], d.action[i], d.reward[i], d.next_obs[i], d.terminated[i]]
            else:
                trj = np.column_stack(
                    [
                        d.obs[rows],
                        d.action[rows],
                        d.reward[rows],
                        d.next_obs[rows],
                        d.terminated[rows],
                    ]
                )
            np.save(folder / f"trj_evalsample{n}_step4800.npy", trj, allow_pickle=as_objects)


def test_rlkit_round_trips(tmp_path, episodes):
    write_rlkit(tmp_path / "focal", episodes)
    args = ["--layout", "rlkit", str(tmp_path / "focal"), "--family", "cartpole_force"]
    art, tasks = imported(tmp_path, args + task_args(lambda f: f"goal_idx{int(f)}:force={f}"))
    assert [t["params"]["force"] for t in tasks] == [5.0, 12.0, 16.0]
    assert [t["in_range"] for t in tasks] == [True, True, False]  # the hull of 5 and 12
    for t in tasks:
        same(read_task(art.path, t["task_id"])[0], episodes[t["params"]["force"]])


def test_rlkit_object_arrays_need_allow_pickle(tmp_path, episodes):
    write_rlkit(tmp_path / "focal", episodes, as_objects=True)
    args = ["--layout", "rlkit", str(tmp_path / "focal"), "--family", "cartpole_force"]
    args += task_args(lambda f: f"goal_idx{int(f)}:force={f}")
    r = runner.invoke(app, ["lake", "import", *args, "--lake", str(tmp_path / "lake")])
    assert r.exit_code == 2 and "--allow-pickle" in r.stderr, r.output
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "lake" / "datasets").exists() or not any(
        (tmp_path / "lake" / "datasets").iterdir()
    )
    art, tasks = imported(tmp_path, [*args, "--allow-pickle"])
    for t in tasks:
        same(read_task(art.path, t["task_id"])[0], episodes[t["params"]["force"]])


def test_corro_round_trips_with_the_goal_in_the_folder_name(tmp_path, episodes):
    for f, d in episodes.items():
        folder = tmp_path / "corro" / f"seed_0_goal_{f}"
        folder.mkdir(parents=True)
        for name, column in (
            ("obs", d.obs), ("actions", d.action), ("rewards", d.reward[:, None]),
            ("next_obs", d.next_obs), ("terminals", d.terminated[:, None]),
        ):  # fmt: skip
            np.save(folder / f"{name}.npy", column)
    args = ["--layout", "corro", str(tmp_path / "corro"), "--family", "cartpole_force"]
    art, tasks = imported(tmp_path, args + task_args(lambda f: f"seed_0_goal_{f}"))
    assert [t["params"] for t in tasks] == [{"force": f} for f in (5.0, 12.0, 16.0)]
    for t in tasks:
        same(read_task(art.path, t["task_id"])[0], episodes[t["params"]["force"]])


@pytest.mark.parametrize("with_next", [True, False])
def test_d4rl_round_trips_with_parameters_from_metadata(tmp_path, with_next):
    fam = get_family("point_robot")
    goals = {"train": [(0.5, 0.5), (-0.5, 0.2)], "test": [(0.9, -0.9)]}
    data = {}
    for gs in goals.values():
        for gx, gy in gs:
            d = collect_task(fam, {"goal_x": gx, "goal_y": gy}, None, 2, 1.0, seed=3)
            data[(gx, gy)] = d
            with h5py.File(tmp_path / f"point-{gx}-{gy}.hdf5", "w") as f:
                f["observations"], f["actions"], f["rewards"] = d.obs, d.action, d.reward
                f["terminals"], f["timeouts"] = d.terminated, d.truncated
                if with_next:
                    f["next_observations"] = d.next_obs
                f["metadata/goal_x"], f["metadata/goal_y"] = gx, gy
    args = ["--layout", "d4rl", str(tmp_path), "--family", "point_robot"]
    for split, gs in goals.items():
        args += [a for gx, gy in gs for a in (f"--{split}", f"point-{gx}-{gy}.hdf5")]
    art, tasks = imported(tmp_path, args)
    for t in tasks:
        d = data[(t["params"]["goal_x"], t["params"]["goal_y"])]
        cols = read_task(art.path, t["task_id"])[0]
        if with_next:
            same(cols, d)
        else:  # each episode's last step has no next state in the file: dropped
            assert len(cols["obs"]) == len(d) - d.num_episodes
            assert len(np.unique(cols["episode"])) == d.num_episodes
            np.testing.assert_array_equal(cols["next_obs"][0], d.next_obs[0])


def test_bad_layout_input_is_one_line(tmp_path, episodes):
    write_rlkit(tmp_path / "focal", episodes)
    base = [
        "lake",
        "import",
        "--layout",
        "rlkit",
        str(tmp_path / "focal"),
        "--lake",
        str(tmp_path / "l"),
    ]
    cp, test = ["--family", "cartpole_force"], ["--test", "goal_idx16:force=16"]
    cases = [
        ([*cp, "--train", "goal_idx5", *test], "does not store its parameters"),
        ([*cp, "--train", "goal_idx5:mass=1", *test], "has no parameter 'mass'"),
        ([*cp, "--train", "goal_idx9:force=9", *test], "no task folder 'goal_idx9'"),
        (
            ["--family", "halfcheetah_mass", "--train", "goal_idx5:mass=1", "--test",
             "goal_idx16:mass=2"],
            "rows must hold obs",
        ),
    ]  # fmt: skip
    for extra, message in cases:
        r = runner.invoke(app, [*base, *extra])
        assert r.exit_code == 2, r.output
        assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
