"""The lake's edges, round three (issue 26), at the import boundary: symlinks and special files
inside what an import reads, task parameters and actions checked by the family's own rules,
and caps on inputs that exhaust. Each case is refused with one line and exit 2, and the lake
is left as it was."""

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.errors import LakeError
from pldmm.lake.store import Lake
from pldmm.lake.transitions import COLUMNS, write_task
from pldmm.sharing import export_minari
from pldmm_offline.collection import collect_task
from pldmm_offline.families import get_family

runner = CliRunner()
FORCES = {"train-00": 5.0, "train-01": 12.0, "test-02": 16.0}


@pytest.fixture(scope="module")
def episodes():
    """Three random CartPole(force) episodes per task, keyed by task id."""
    fam = get_family("cartpole_force")
    return {t: collect_task(fam, {"force": f}, None, 3, 1.0, seed=i) for i, (t, f) in
            enumerate(FORCES.items())}  # fmt: skip


def columns(data) -> dict[str, np.ndarray]:
    return {c: np.array(getattr(data, c)) for c in COLUMNS}


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` and its bytes (the lock files of leases aside: a lease is
    taken before the input is read, and an empty lock file is no content)."""
    if not root.exists():
        return {}
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and "_leases" not in p.parts
    }


def refused(args: list[str], lake: Path, message: str, code: int = 2):
    """Run ``pldmm ARGS --lake LAKE``: exit ``code``, one line on stderr holding ``message``,
    and the lake as it was."""
    before = snapshot(lake)
    r = runner.invoke(app, [*args, "--lake", str(lake)])
    assert r.exit_code == code, r.output
    assert message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert snapshot(lake) == before
    return r


@pytest.fixture
def lake(tmp_path) -> Path:
    Lake(tmp_path / "lake")
    return tmp_path / "lake"


def write_exported(folder: Path, episodes, params=None, cols=None) -> Path:
    """A folder in the lake's dataset layout, as ``lake export --format parquet`` writes it."""
    tasks = []
    for t, d in episodes.items():
        write_task(folder, t, {**columns(d), **(cols or {}).get(t, {})}, {})
        p = (params or {}).get(t, {"force": FORCES[t]})
        tasks.append({"task_id": t, "split": t.split("-")[0], "params": p})
    doc = {"provenance": {"family": "cartpole_force"}, "tasks": tasks}
    (folder / "tasks.json").write_text(json.dumps(doc))
    return folder


def write_corro(root: Path, episodes, actions=None) -> list[str]:
    """CORRO-style task folders; ``actions`` replaces a task's actions. The task args."""
    args = []
    for t, d in episodes.items():
        folder = root / f"seed_0_goal_{FORCES[t]}"
        folder.mkdir(parents=True)
        action = (actions or {}).get(t, d.action)
        for name, column in (
            ("obs", d.obs), ("actions", action), ("rewards", d.reward[:, None]),
            ("next_obs", d.next_obs), ("terminals", d.terminated[:, None]),
        ):  # fmt: skip
            np.save(folder / f"{name}.npy", column)
        args += [f"--{t.split('-')[0]}", folder.name]
    return args


def corro_args(root: Path, tasks: list[str]) -> list[str]:
    return ["lake", "import", "--layout", "corro", str(root), "--family", "cartpole_force", *tasks]


def write_d4rl(path: Path, d, cycle: bool = False) -> None:
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"], f["rewards"] = d.obs, d.action, d.reward
        f["terminals"], f["timeouts"] = d.terminated, d.truncated
        f["next_observations"] = d.next_obs
        if cycle:  # a group hard-linked into itself: a walk that follows it never ends
            group = f.create_group("metadata")
            group["again"] = group


def d4rl_args(root: Path) -> list[str]:
    return ["lake", "import", "--layout", "d4rl", str(root), "--family", "cartpole_force",
            "--train", "a.hdf5:force=5", "--test", "b.hdf5:force=16"]  # fmt: skip


# ----- 1. no symlink, no special file inside what an import reads ---------------------------
def test_a_corro_file_that_is_a_symlink_out_of_its_folder_is_refused(tmp_path, lake, episodes):
    tasks = write_corro(tmp_path / "corro", episodes)
    rewards = tmp_path / "corro" / "seed_0_goal_5.0" / "rewards.npy"
    outside = tmp_path / "outside.npy"  # bytes the user never meant to share
    shutil.move(rewards, outside)
    rewards.symlink_to(outside)
    refused(corro_args(tmp_path / "corro", tasks), lake, "rewards.npy is a symlink")


def test_a_corro_task_folder_that_is_a_symlink_is_refused(tmp_path, lake, episodes):
    tasks = write_corro(tmp_path / "elsewhere", episodes)
    (tmp_path / "corro").mkdir()
    for name in os.listdir(tmp_path / "elsewhere"):
        (tmp_path / "corro" / name).symlink_to(tmp_path / "elsewhere" / name)
    refused(corro_args(tmp_path / "corro", tasks), lake, "is a symlink")


def test_a_fifo_in_a_corro_folder_is_refused_without_blocking(tmp_path, lake, episodes):
    tasks = write_corro(tmp_path / "corro", episodes)
    obs = tmp_path / "corro" / "seed_0_goal_12.0" / "obs.npy"
    obs.unlink()
    os.mkfifo(obs)  # np.load would wait on it for ever
    refused(corro_args(tmp_path / "corro", tasks), lake, "is not a regular file")


def test_an_rlkit_trajectory_that_is_a_symlink_is_refused(tmp_path, lake, episodes):
    from test_layouts import write_rlkit

    by_force = {FORCES[t]: d for t, d in episodes.items()}
    write_rlkit(tmp_path / "focal", by_force)
    trj = next((tmp_path / "focal" / "goal_idx5").glob("*.npy"))
    shutil.move(trj, tmp_path / "outside.npy")
    trj.symlink_to(tmp_path / "outside.npy")
    args = ["lake", "import", "--layout", "rlkit", str(tmp_path / "focal"), "--family",
            "cartpole_force", "--train", "goal_idx5:force=5", "--train", "goal_idx12:force=12",
            "--test", "goal_idx16:force=16"]  # fmt: skip
    refused(args, lake, "is a symlink")


def test_a_d4rl_file_that_is_a_symlink_is_refused(tmp_path, lake, episodes):
    root = tmp_path / "d4rl"
    root.mkdir()
    write_d4rl(root / "a.hdf5", episodes["train-00"])
    write_d4rl(tmp_path / "outside.hdf5", episodes["test-02"])
    (root / "b.hdf5").symlink_to(tmp_path / "outside.hdf5")
    refused(d4rl_args(root), lake, "b.hdf5 is a symlink")


def test_an_hdf5_hard_link_cycle_is_refused_not_walked_for_ever(tmp_path, lake, episodes):
    root = tmp_path / "d4rl"
    root.mkdir()
    write_d4rl(root / "a.hdf5", episodes["train-00"], cycle=True)
    write_d4rl(root / "b.hdf5", episodes["test-02"])
    refused(d4rl_args(root), lake, "hard-link cycle")


def test_a_parquet_import_whose_tasks_json_is_a_symlink_is_refused(tmp_path, lake, episodes):
    folder = write_exported(tmp_path / "shared", episodes)
    shutil.move(folder / "tasks.json", tmp_path / "tasks.json")
    (folder / "tasks.json").symlink_to(tmp_path / "tasks.json")
    refused(["lake", "import", "--parquet", str(folder)], lake, "tasks.json is a symlink")


def test_trajectories_from_a_folder_with_a_symlinked_file_are_refused(tmp_path, episodes):
    from pldmm.lake.trajectories import read_trajectories

    folder = write_exported(tmp_path / "mine", episodes)
    part = folder / "transitions" / "task=train-00" / "part-0.parquet"
    shutil.move(part, tmp_path / "outside.parquet")
    part.symlink_to(tmp_path / "outside.parquet")
    with pytest.raises(LakeError, match="is a symlink"):
        read_trajectories(str(folder))


@pytest.fixture
def minari_ids(tmp_path, lake, episodes, monkeypatch):
    """The three tasks imported into ``lake`` and exported as Minari datasets under
    ``tmp_path/minari``; their ids. The lake is then emptied of them again."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    folder = write_exported(tmp_path / "shared", episodes)
    r = runner.invoke(app, ["lake", "import", "--parquet", str(folder), "--lake", str(lake)])
    assert r.exit_code == 0, r.output
    ids = export_minari(Lake(lake), r.stdout.strip(), tmp_path / "minari")
    shutil.rmtree(lake)
    Lake(lake)
    return ids


def minari_args(root: Path, ids: list[str]) -> list[str]:
    return ["lake", "import", "--minari-root", str(root), "--train", ids[0], "--train", ids[1],
            "--test", ids[2]]  # fmt: skip


def test_a_minari_data_folder_that_is_a_symlink_is_refused(tmp_path, lake, minari_ids):
    data = tmp_path / "minari" / minari_ids[1] / "data"
    shutil.move(data, tmp_path / "elsewhere")
    data.symlink_to(tmp_path / "elsewhere")
    refused(minari_args(tmp_path / "minari", minari_ids), lake, "data is a symlink")


# ----- 2. values checked where they enter, by the family's own rules ------------------------
@pytest.mark.parametrize(
    "params, message",
    [
        ({"force": float("nan")}, "is not a finite number"),
        ({"force": float("inf")}, "is not a finite number"),
        ({"force": -1e30}, "is outside [0.003, 18000]"),
        ({"force": 5.0, "gravity": 9.8}, "has no parameter 'gravity'"),
        ("strong", "not a table"),
    ],
)
def test_bad_task_parameters_in_tasks_json_are_refused(tmp_path, lake, episodes, params, message):
    folder = write_exported(tmp_path / "shared", episodes, params={"train-01": params})
    refused(["lake", "import", "--parquet", str(folder)], lake, message)


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"provenance": {"family": ["cartpole_force"]}, "tasks": []}, "is not a name"),
        ({"provenance": {"family": "cartpole_force"}, "tasks": 3}, "not an exported"),
        ({"provenance": {"family": "cartpole_force"}, "tasks": ["train-00"]}, "not an exported"),
    ],
)
def test_a_malformed_tasks_json_is_one_line(tmp_path, lake, episodes, doc, message):
    folder = write_exported(tmp_path / "shared", episodes)
    (folder / "tasks.json").write_text(json.dumps(doc))
    refused(["lake", "import", "--parquet", str(folder)], lake, message)


def _set_env_kwargs(root: Path, dataset_id: str, kwargs: dict) -> None:
    """Rewrite a Minari dataset's env spec, as a colleague's recording might carry it."""
    path = root / dataset_id / "data" / "metadata.json"
    info = json.loads(path.read_text())
    for name in ("env_spec", "eval_env_spec"):
        spec = json.loads(info[name])
        spec["kwargs"] = kwargs
        info[name] = json.dumps(spec)
    path.write_text(json.dumps(info))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"force": float("nan")}, "is not a finite number"),
        ({"force": -1e30}, "is outside"),
        ({"force": 5.0, "gravity": 9.8}, "has no parameter 'gravity'"),
    ],
)
def test_bad_task_parameters_in_a_minari_env_spec_are_refused(
    tmp_path, lake, minari_ids, kwargs, message
):
    _set_env_kwargs(tmp_path / "minari", minari_ids[0], kwargs)
    refused(minari_args(tmp_path / "minari", minari_ids), lake, message)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.nan, "must be whole numbers"),
        (0.5, "must be whole numbers"),
        (7.0, "action 7 is outside the family's 2 actions 0..1"),
        (-1.0, "action -1 is outside"),
    ],
)
def test_bad_discrete_actions_in_a_corro_folder_are_refused(tmp_path, lake, episodes, bad, message):
    action = episodes["train-01"].action.astype(np.float64)
    action[3] = bad
    tasks = write_corro(tmp_path / "corro", episodes, actions={"train-01": action})
    refused(corro_args(tmp_path / "corro", tasks), lake, message)


def test_a_parquet_action_outside_the_action_space_is_refused(tmp_path, lake, episodes):
    action = episodes["test-02"].action.copy()
    action[0] = -1
    folder = write_exported(tmp_path / "shared", episodes, cols={"test-02": {"action": action}})
    refused(["lake", "import", "--parquet", str(folder)], lake, "action -1 is outside")


def test_continuous_actions_outside_their_box_are_refused(tmp_path, lake):
    fam = get_family("point_robot")
    tasks = {"train-00": {"goal_x": 0.5, "goal_y": 0.5}, "train-01": {"goal_x": -0.5,
             "goal_y": 0.2}, "test-02": {"goal_x": 0.9, "goal_y": -0.9}}  # fmt: skip
    folder = tmp_path / "shared"
    for i, (t, p) in enumerate(tasks.items()):
        cols = columns(collect_task(fam, p, None, 2, 1.0, seed=i))
        if t == "train-01":
            cols["action"] = cols["action"] * 100.0  # far outside the box
        write_task(folder, t, cols, {})
    entries = [{"task_id": t, "split": t.split("-")[0], "params": p} for t, p in tasks.items()]
    doc = {"provenance": {"family": "point_robot"}, "tasks": entries}
    (folder / "tasks.json").write_text(json.dumps(doc))
    refused(["lake", "import", "--parquet", str(folder)], lake, "is outside the family's box")


def test_a_task_table_outside_the_family_domain_is_refused(tiny_doc):
    from pldmm.engine.errors import PipelineError
    from pldmm.engine.spec import spec_from_dict

    tiny_doc["tasks"] = {"train": [{"force": 5.0}, {"force": -1e30}]}
    with pytest.raises(PipelineError, match="outside"):
        spec_from_dict(tiny_doc)


def test_a_family_may_declare_its_own_domain():
    import dataclasses

    from pldmm_offline.families.tasks import TaskSetError, check_task, param_domain

    fam = dataclasses.replace(get_family("cartpole_force"), domain={"force": (1.0, 30.0)})
    assert param_domain(fam) == {"force": (1.0, 30.0)}
    assert check_task(fam, {"force": 25.0}) == {"force": 25.0}
    with pytest.raises(TaskSetError, match="outside"):
        check_task(fam, {"force": 31.0})
    assert check_task(get_family("point_robot"), {"goal_x": -3.0, "goal_y": 2.0})  # either sign


# ----- 3. caps, checked from what a file says about itself, before reading it ---------------
def test_a_parquet_file_of_eleven_million_rows_is_refused_from_its_footer(tmp_path, lake, episodes):
    """0.5 MB on disk, 11 million constant rows: refused before a column is decoded."""
    folder = write_exported(tmp_path / "shared", episodes)
    n = 1_000_000
    vec = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(4 * n, np.float32)), 4)
    zeros = {"episode": np.int64, "step": np.int32, "action": np.int64, "reward": np.float32,
             "terminated": bool, "truncated": bool}  # fmt: skip
    table = pa.table({
        **{k: pa.array(np.zeros(n, t)) for k, t in zeros.items()}, "obs": vec, "next_obs": vec
    }).select(list(COLUMNS))  # fmt: skip
    part = folder / "transitions" / "task=train-01" / "part-0.parquet"
    with pq.ParquetWriter(part, table.schema, compression="zstd") as w:
        for _ in range(11):
            w.write_table(table)
    assert part.stat().st_size < 2_000_000
    refused(["lake", "import", "--parquet", str(folder)], lake, "11,000,000 is over the cap")


@pytest.mark.parametrize(
    "cap, value, message",
    [
        ("ROWS_PER_TASK", "50", "over the cap of 50 (rows per task"),
        ("ROWS_PER_DATASET", "150", "over the cap of 150 (rows per dataset"),
        ("TASKS_PER_DATASET", "2", "3 is over the cap of 2 (tasks per dataset"),
    ],
)
def test_caps_of_a_parquet_import(tmp_path, lake, episodes, monkeypatch, cap, value, message):
    folder = write_exported(tmp_path / "shared", episodes)
    monkeypatch.setenv(f"PLDMM_LIMIT_{cap}", value)
    refused(["lake", "import", "--parquet", str(folder)], lake, message)


def test_caps_of_layouts_count_rows_from_the_npy_headers(tmp_path, lake, episodes, monkeypatch):
    tasks = write_corro(tmp_path / "corro", episodes)
    monkeypatch.setenv("PLDMM_LIMIT_ROWS_PER_TASK", "50")
    refused(corro_args(tmp_path / "corro", tasks), lake, "over the cap of 50")
    root = tmp_path / "d4rl"
    root.mkdir()
    write_d4rl(root / "a.hdf5", episodes["train-00"])
    write_d4rl(root / "b.hdf5", episodes["test-02"])
    refused(d4rl_args(root), lake, "over the cap of 50")


def test_a_minari_dataset_over_the_row_cap_is_refused_from_its_metadata(
    tmp_path, lake, minari_ids, monkeypatch
):
    monkeypatch.setenv("PLDMM_LIMIT_ROWS_PER_TASK", "50")
    refused(minari_args(tmp_path / "minari", minari_ids), lake, "total_steps: ")


def test_an_npz_over_the_row_cap_is_refused_before_it_is_decompressed(tmp_path, monkeypatch):
    from pldmm.lake.trajectories import read_trajectories

    n = 200
    np.savez_compressed(tmp_path / "mine.npz", obs=np.zeros((n, 4), np.float32),
                        action=np.zeros(n, np.int64), next_obs=np.zeros((n, 4), np.float32),
                        reward=np.zeros(n, np.float32))  # fmt: skip
    monkeypatch.setenv("PLDMM_LIMIT_ROWS_PER_TASK", "50")
    with pytest.raises(LakeError, match="200 is over the cap of 50"):
        read_trajectories(str(tmp_path / "mine.npz"))


def test_a_tasks_json_nested_deeper_than_python_parses_is_refused(tmp_path, lake, episodes):
    folder = write_exported(tmp_path / "shared", episodes)
    (folder / "tasks.json").write_text("[" * 100_000 + "]" * 100_000)
    refused(["lake", "import", "--parquet", str(folder)], lake, "nested too deeply")
    (folder / "tasks.json").write_text("[" * 40 + "]" * 40)
    refused(["lake", "import", "--parquet", str(folder)], lake, "nested more than 32 levels")


def test_deep_toml_and_long_numbers_in_a_pipeline_are_refused(tmp_path, lake, tiny_doc):
    from test_cli import write_pipeline

    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    refused(["run", pipe, "--set", "train.steps=" + "9" * 100_000], lake, "100,000 characters")
    refused(["run", pipe, "--set", "train.steps=" + "[" * 5000 + "]" * 5000], lake, "nested")
    refused(["run", pipe, "--set", "train.steps=" + "[" * 40 + "]" * 40], lake, "nested more")
    deep = tmp_path / "deep.toml"
    deep.write_text(Path(pipe).read_text() + "\n[tasks]\ntrain = " + "[" * 5000 + "]" * 5000)
    refused(["run", str(deep)], lake, "nested too deeply to parse")
    huge = tmp_path / "huge.toml"
    huge.write_text(Path(pipe).read_text().replace("steps = 20", "steps = " + "9" * 5000))
    refused(["run", str(huge)], lake, "malformed pipeline file")


def test_a_sweep_of_a_million_cells_is_refused_before_any_cell_is_built(tmp_path):
    sweep = tmp_path / "big.toml"
    axes = "\n".join(f"'{k}' = {list(range(1, 11))}" for k in
                     ("train.steps", "train.batch_size", "model.latent_dim", "evaluate.horizon",
                      "evaluate.candidates", "collect.train_trajectories"))  # fmt: skip
    sweep.write_text(f'[base.pipeline]\nfamily = "cartpole_force"\n\n[axes]\n{axes}\n')
    r = runner.invoke(app, ["sweep", "plan", str(sweep)])  # a million cells
    assert r.exit_code == 2 and "1,000,000 cells or more, over the cap" in r.stderr, r.output


def test_the_sweep_cell_cap_can_be_lowered(tmp_path, monkeypatch):
    small = tmp_path / "small.toml"
    small.write_text('[base.pipeline]\nfamily = "cartpole_force"\n\n[axes]\nseed = [0, 1, 2]\n')
    monkeypatch.setenv("PLDMM_LIMIT_SWEEP_CELLS", "2")
    r = runner.invoke(app, ["sweep", "plan", str(small)])
    assert r.exit_code == 2 and "over the cap of 2 (sweep cells" in r.stderr, r.output
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_scale_benchmark_runs_at_a_tiny_size():
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    sizes = ["--artifacts", "12,24", "--transitions", "2000,4000", "--cells", "3,6"]
    res = CliRunner().invoke(app, ["bench", "scale", *sizes, "--steps", "2", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [r["artifacts"] for r in doc["lake"]] == [12, 24]
    assert doc["lake"][1]["work_ratio"] == 2.0 and doc["lake"][0]["verify_s_ratio"] == 1.0
    assert [r["transitions"] for r in doc["train"]] == [2000, 4000]
    assert doc["train"][1]["data_mib_ratio"] == pytest.approx(2.0, rel=0.01)
    assert [r["cells"] for r in doc["sweep"]] == [3, 6] and doc["sweep"][1]["units"] > 6
    bad = CliRunner().invoke(app, ["bench", "scale", "--artifacts", "0"])
    assert bad.exit_code == 2 and "counts >= 1" in bad.output
