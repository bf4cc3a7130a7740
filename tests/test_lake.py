"""The lake's catalog: ls, show, verify (a flipped byte is caught), gc; Parquet readable
without our code; bad files rejected at the boundary with one clear line."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.errors import LakeError
from pldmm.lake.store import Lake
from pldmm.lake.transitions import read_task, to_table

runner = CliRunner()


def _dataset(lake):
    """The tiny pipeline's Parquet dataset (other tests add more datasets to the lake)."""
    return next(a for a in lake.list("datasets") if not list(a.path.rglob("*.h5")))


def test_verify_catches_a_flipped_byte(lake_copy):
    lake, _ = lake_copy
    ok = runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)])
    assert ok.exit_code == 0 and "0 problems" in ok.stderr
    part = _dataset(lake).path / "transitions" / "task=train-00" / "part-0.parquet"
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    bad = runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)])
    assert bad.exit_code == 1
    assert "task=train-00/part-0.parquet: sha256 mismatch" in bad.stdout


def test_show_and_ls(lake_copy):
    lake, result = lake_copy
    key = result.stages["collect"].key
    shown = runner.invoke(app, ["lake", "show", key[:8], "--lake", str(lake.root)])
    manifest = json.loads(shown.stdout)
    assert manifest["kind"] == "datasets" and manifest["row_counts"]["test-00"] > 0
    assert manifest["inputs"]["upstream"]["behavior"] == result.stages["behavior"].key
    rows = json.loads(runner.invoke(app, ["lake", "ls", "--lake", str(lake.root), "--json"]).stdout)
    ds_row = next(r for r in rows if r["kind"] == "datasets")
    assert ds_row["family"] == "cartpole_force" and len(ds_row["tasks"]) == 10
    missing = runner.invoke(app, ["lake", "show", "ffffffff", "--lake", str(lake.root)])
    assert missing.exit_code == 2 and "no artifact" in missing.stderr


def test_gc_removes_leftovers_but_keeps_resumable_checkpoints(lake_copy):
    lake, result = lake_copy
    stale = lake.root / "models" / ".tmp-deadbeefdeadbeef-1234"
    stale.mkdir()
    orphan = lake.work_dir("models", result.stages["train"].key)  # its artifact is committed
    resumable = lake.work_dir("models", "ab" * 12)  # an unfinished stage
    r = runner.invoke(app, ["lake", "gc", "--dry-run", "--grace", "0", "--lake", str(lake.root)])
    assert stale.exists() and "would remove models/.tmp-deadbeef" in r.stdout
    runner.invoke(app, ["lake", "gc", "--lake", str(lake.root)])  # the stale entry is young
    assert stale.exists() and not orphan.exists() and resumable.exists()
    runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", str(lake.root)])
    assert not stale.exists() and resumable.exists()
    assert runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)]).exit_code == 0


def test_parquet_reads_with_plain_pyarrow_dataset(tiny_run):
    lake, _, _ = tiny_run
    root = _dataset(lake).path / "transitions"
    table = ds.dataset(root, format="parquet", partitioning="hive").to_table()
    assert set(table.column("task").unique().to_pylist()) >= {"train-00", "test-04"}
    assert table.schema.field("obs").type == pa.list_(pa.float32(), 4)
    meta = json.loads(pq.read_schema(next(root.rglob("*.parquet"))).metadata[b"pldmm"])
    assert meta["family"] == "cartpole_force" and meta["epsilon"] == 0.2


def _write(tmp_path, cols, meta=None):
    folder = tmp_path / "ds"
    path = folder / "transitions" / "task=train-00" / "part-0.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(to_table(cols, meta or {}), path)
    return folder, path


def _cols(n=6):
    obs = np.arange(n * 4, dtype=np.float32).reshape(n, 4)
    return {
        "episode": np.zeros(n, np.int64),
        "step": np.arange(n, dtype=np.int32),
        "obs": obs,
        "action": np.zeros(n, np.int64),
        "next_obs": obs + 1,
        "reward": np.ones(n, np.float32),
        "terminated": np.zeros(n, bool),
        "truncated": np.zeros(n, bool),
    }


def test_bad_files_are_rejected_with_one_line(tmp_path):
    cols = _cols()
    cols["reward"][2] = np.nan
    folder, path = _write(tmp_path, cols)
    with pytest.raises(LakeError, match="'reward' contains NaN"):
        read_task(folder, "train-00")
    pq.write_table(to_table(_cols(), {}).drop(["next_obs"]), path)
    with pytest.raises(LakeError, match=r"missing columns \['next_obs'\]"):
        read_task(folder, "train-00")
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(LakeError, match="unreadable"):
        read_task(folder, "train-00")


def test_hdf5_holds_the_same_content_as_parquet(tiny_run, tiny_doc, tmp_path):
    from pldmm.engine.progress import Reporter
    from pldmm.engine.spec import spec_from_dict
    from pldmm.stages import load_split, make_context, run_stage

    lake, spec, result = tiny_run
    tiny_doc["collect"]["format"] = "hdf5"
    h5_spec = spec_from_dict(tiny_doc)
    ctx = make_context(lake, h5_spec, Reporter(enabled=False))
    run_stage(ctx, "collect")
    assert list(lake.get("datasets", ctx.keys["collect"].key).path.rglob("*.h5"))
    parquet = load_split(make_context(lake, spec, Reporter(enabled=False)), "train")
    hdf5 = load_split(ctx, "train")
    for (_, a), (_, b) in zip(parquet, hdf5, strict=True):
        for name in ("obs", "action", "next_obs", "reward", "terminated", "episode", "step"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def _commit_slowly(root, tag, barrier):
    import time

    lake = Lake(root)
    with lake.commit("evals", "ef" * 12, {}) as w:
        w.file("who").write_text(tag)
        barrier.wait()  # both processes hold a finished temporary folder
        time.sleep(0.05)


def test_two_processes_commit_one_key_one_wins(tmp_path):
    import multiprocessing as mp

    Lake(tmp_path / "lake")
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_commit_slowly, args=(tmp_path / "lake", t, barrier)) for t in "ab"]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    lake = Lake(tmp_path / "lake")
    assert lake.get("evals", "ef" * 12).file("who").read_text() in {"a", "b"}
    assert lake.verify() == [] and lake.garbage() == []


def test_keys_cannot_escape_the_lake(tiny_run):
    lake, _, _ = tiny_run
    r = runner.invoke(app, ["lake", "show", "../../etc", "--lake", str(lake.root)])
    assert r.exit_code == 2 and "bad artifact key" in r.stderr
    with pytest.raises(LakeError, match="bad artifact key"):
        lake.path("models", "../x")


def test_pandas_and_duckdb_read_the_lake_without_our_code(tiny_run):
    import duckdb
    import pandas as pd

    lake, _, _ = tiny_run
    art = _dataset(lake)
    root = art.path / "transitions"
    frame = pd.read_parquet(root)
    assert len(frame) == sum(art.manifest["row_counts"].values())
    assert set(frame["task"].astype(str)) >= {"train-00", "test-04"}
    assert len(frame["obs"].iloc[0]) == 4
    con = duckdb.connect()
    rows = con.execute(
        f"SELECT task, count(*) FROM read_parquet('{root}/*/*.parquet', hive_partitioning=true) "
        "GROUP BY task ORDER BY task"
    ).fetchall()
    assert dict(rows) == art.manifest["row_counts"]


def test_a_damaged_upstream_artifact_stops_the_next_stage(tiny_run, tmp_path):
    from pldmm.engine.progress import Reporter
    from pldmm.lake.errors import LakeError as Damaged
    from pldmm.stages import make_context, run_stage

    lake, spec, result = tiny_run
    shutil.copytree(lake.root, tmp_path / "lake")
    copy = Lake(tmp_path / "lake")
    part = copy.get("datasets", result.stages["collect"].key).path / "transitions"
    victim = next(part.rglob("*.parquet"))
    data = bytearray(victim.read_bytes())
    data[100] ^= 0x01
    victim.write_bytes(bytes(data))
    ctx = make_context(copy, spec, Reporter(enabled=False))
    with pytest.raises(Damaged, match="is damaged"):
        run_stage(ctx, "train", force=True)


def test_truncated_hdf5_is_rejected(tmp_path):
    from pldmm.lake.transitions import write_task_hdf5

    folder = tmp_path / "ds"
    path = write_task_hdf5(folder, "train-00", _cols(), {})
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(LakeError, match="unreadable"):
        read_task(folder, "train-00")
