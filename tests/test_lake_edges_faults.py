"""The lake's edges, round three (issue 26), under faults: a Minari export killed halfway, a
remote manifest whose version is a path, stray entries under ``_work/``, an artifact folder
that is a symlink out of the lake, a file system that refuses a write (a process file-size
limit, ``RLIMIT_FSIZE``: the kernel's EFBIG, as a full disk gives ENOSPC)."""

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import minari
import pyarrow.fs as pafs
import pytest
from test_lake_edges import episodes, refused, snapshot, write_exported  # noqa: F401
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.errors import LakeError
from pldmm.lake.remote import RemoteLake
from pldmm.lake.store import Lake
from pldmm.lake.transitions import read_task

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from pldmm.cli.app import main; sys.argv = ['pldmm', *sys.argv[1:]]; main()"


def _child(code: str, *args: str, fsize: int | None = None) -> subprocess.CompletedProcess:
    """``python -c code args`` in a fresh process; with ``fsize``, every file it writes is
    capped at that many bytes (writes beyond fail with EFBIG instead of a signal)."""

    def limit() -> None:
        if fsize is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )


@pytest.fixture
def imported(tmp_path, episodes):  # noqa: F811
    """A lake holding one imported CartPole(force) dataset of three tasks: (lake root, key)."""
    folder = write_exported(tmp_path / "shared", episodes)
    lake = tmp_path / "lake"
    r = runner.invoke(app, ["lake", "import", "--parquet", str(folder), "--lake", str(lake)])
    assert r.exit_code == 0, r.output
    return lake, r.stdout.strip()


# ----- Minari export: all or nothing for the set ------------------------------------------
def test_a_minari_export_killed_between_its_renames_is_completed_by_the_rerun(imported, tmp_path):
    lake, key = imported
    out = tmp_path / "minari"
    kill_after_two = """
        import os, signal, sys
        real, moved = os.rename, []
        def rename(src, dst):
            real(src, dst)
            if os.path.basename(os.path.dirname(dst)) == "pldmm":  # a dataset into place
                moved.append(dst)
                if len(moved) == 2:
                    os.kill(os.getpid(), signal.SIGKILL)
        os.rename = rename
    """
    p = _child(
        textwrap.dedent(kill_after_two) + CLI,
        "lake",
        "export",
        key,
        "--out",
        str(out),
        "--lake",
        str(lake),
    )
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert len([d for d in (out / "pldmm").iterdir() if d.is_dir()]) == 2  # one is missing
    r = runner.invoke(app, ["lake", "export", key, "--out", str(out), "--lake", str(lake)])
    assert r.exit_code == 0, r.output
    ids = r.stdout.split()
    assert len(ids) == 3 and not [p for p in out.iterdir() if p.name.startswith(".pldmm-st")]
    store = Lake(lake)
    for task_id, dataset_id in zip(("train-00", "train-01", "test-02"), ids, strict=True):
        data = minari.MinariDataset(out / dataset_id / "data")
        want, _ = read_task(store.get("datasets", key).path, task_id)
        assert sum(len(e.rewards) for e in data.iterate_episodes()) == len(want["obs"])
    again = runner.invoke(app, ["lake", "export", key, "--out", str(out), "--lake", str(lake)])
    assert again.exit_code == 0 and again.stdout.split() == ids  # whole already: nothing to do


def test_a_minari_export_refuses_a_dataset_id_that_another_export_wrote(imported, tmp_path):
    lake, key = imported
    out = tmp_path / "minari"
    (out / "pldmm" / "cartpole_force-data-test-02-v0" / "data").mkdir(parents=True)
    before = snapshot(out)
    r = runner.invoke(app, ["lake", "export", key, "--out", str(out), "--lake", str(lake)])
    assert r.exit_code == 2 and "already exists" in r.stderr, r.output
    assert snapshot(out) == before and sorted(os.listdir(out / "pldmm")) == [
        "cartpole_force-data-test-02-v0"
    ]


def test_a_dataset_with_an_unknown_parameter_exports_nothing(tmp_path, episodes):  # noqa: F811
    """A dataset committed before parameters were checked on import (here: written through the
    lake's own commit) names a parameter the family lacks: the export refuses it before any
    Minari dataset is written, instead of crashing at that task."""
    from test_lake_edges import FORCES, columns

    from pldmm.lake.transitions import write_task

    store = Lake(tmp_path / "lake")
    tasks = [{"task_id": t, "split": t.split("-")[0], "params": {"force": f}}
             for t, f in FORCES.items()]  # fmt: skip
    tasks[2]["params"]["gravity"] = 9.8
    with store.commit("datasets", "ab" * 12, {"stage": "import"}) as w:
        for t, d in episodes.items():
            write_task(w.path, t, columns(d), {})
        doc = {"provenance": {"family": "cartpole_force"}, "tasks": tasks}
        w.file("tasks.json").write_text(json.dumps(doc))
    out = tmp_path / "minari"
    r = runner.invoke(app, ["lake", "export", "abab", "--out", str(out), "--lake", str(store.root)])
    assert r.exit_code == 2 and "has no parameter 'gravity'" in r.stderr, r.output
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_dir()]


# ----- a remote manifest's version is one exact form --------------------------------------
def test_a_remote_version_that_is_a_path_is_refused(s3_uri, tmp_path):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/edges?")
    lake = RemoteLake(uri, cache_dir=tmp_path / "c1")
    for key, text in (("ab" * 12, "mine"), ("cd" * 12, "someone else's")):
        with lake.commit("evals", key, {"x": key}) as w:
            w.file("results.json").write_text(json.dumps(text))
    path = f"lakes/edges/evals/{'ab' * 12}/_manifest.json"
    with fs.open_input_stream(path) as f:
        mine = json.loads(f.read())
    with fs.open_input_stream(f"lakes/edges/evals/{'cd' * 12}/_manifest.json") as f:
        other = json.loads(f.read())
    mine["version"] = f"v-1/../../{'cd' * 12}/{other['version']}"  # its files: the other's
    mine["files"] = other["files"]
    with fs.open_output_stream(path) as f:
        f.write(json.dumps(mine).encode())
    fresh = RemoteLake(uri, cache_dir=tmp_path / "c2")
    with pytest.raises(LakeError, match="bad version"):
        fresh.get("evals", "ab" * 12)
    assert not (tmp_path / "c2" / "evals" / ("ab" * 12)).exists()
    os.environ["PLDMM_CACHE"] = str(tmp_path / "c3")
    try:
        r = runner.invoke(app, ["lake", "verify", "--lake", uri])
    finally:
        del os.environ["PLDMM_CACHE"]
    assert r.exit_code == 1 and "bad version" in r.stdout, r.output
    assert pafs.FileType.File == fs.get_file_info(path).type


# ----- gc skips what it does not recognise ------------------------------------------------
def test_gc_leaves_stray_entries_under_work_alone_and_says_so(tmp_path):
    lake = Lake(tmp_path / "lake")
    kind = lake.root / "_work" / "evals"
    kind.mkdir(parents=True)
    (kind / ("ab" * 12)).write_text("a file where a key's folder would be")
    (kind / "notes.txt").write_text("somebody's notes")
    (kind / ("cd" * 12)).symlink_to(tmp_path)  # gc must never descend through it
    before = snapshot(lake.root)
    r = runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", str(lake.root)])
    assert r.exit_code == 0, r.output
    for name in ("ab" * 12, "notes.txt", "cd" * 12):
        assert f"left _work/evals/{name} alone" in r.stderr
    assert snapshot(lake.root) == before and (kind / ("cd" * 12)).is_symlink()


# ----- verify refuses an artifact folder that resolves outside the lake -------------------
def test_verify_refuses_an_artifact_folder_that_is_a_symlink_out_of_the_lake(imported, tmp_path):
    lake, key = imported
    folder = lake / "datasets" / key
    shutil.move(folder, tmp_path / "outside")
    folder.symlink_to(tmp_path / "outside")
    r = runner.invoke(app, ["lake", "verify", "--lake", str(lake)])
    assert r.exit_code == 1 and f"datasets/{key}: the artifact folder is a symlink" in r.stdout
    with pytest.raises(LakeError, match="the artifact folder is a symlink or leaves the lake"):
        Lake(lake).get("datasets", key)  # nor does a stage read through it


# ----- a write the file system refuses: one line, exit 1, nothing half-written ------------
def test_an_export_that_cannot_write_is_one_line_and_leaves_nothing(imported, tmp_path):
    lake, key = imported
    out = tmp_path / "out"
    p = _child(CLI, "lake", "export", key, "--format", "parquet", "--out", str(out),
               "--lake", str(lake), fsize=2000)  # fmt: skip
    assert p.returncode == 1, p.stderr
    assert p.stderr.startswith("error: ") and "File too large" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert os.listdir(out) == []  # its staging folder is gone


@pytest.mark.parametrize("fsize", [2000, pytest.param(8, id="sentinel")])
def test_an_import_that_cannot_write_is_one_line_and_commits_nothing(
    tmp_path,
    episodes,  # noqa: F811
    fsize,
):
    """2000 bytes: the first partition fails; 8 bytes: already the writer's sentinel does."""
    folder = write_exported(tmp_path / "shared", episodes)
    lake = tmp_path / "lake"
    Lake(lake)
    before = snapshot(lake)
    p = _child(CLI, "lake", "import", "--parquet", str(folder), "--lake", str(lake), fsize=fsize)
    assert p.returncode == 1, p.stderr
    assert "File too large" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert snapshot(lake) == before
    assert not [p for p in (lake / "datasets").iterdir()]  # no .tmp- folder either


def test_a_checkpoint_that_cannot_be_written_leaves_no_partial_file(tmp_path):
    from pldmm.lake.work import WorkArea

    work = WorkArea(tmp_path / "work")
    save = """
        import sys, torch
        from pathlib import Path
        from pldmm.lake.work import WorkArea
        try:
            WorkArea(Path(sys.argv[1])).save_checkpoint("checkpoint", {"w": torch.zeros(10**5)})
        except OSError as e:
            print("refused:", e)
    """
    p = _child(save, str(work.path), fsize=4096)
    assert "refused:" in p.stdout, p.stderr
    assert list(work.path.iterdir()) == []  # no partial .pt, no pointer
    assert work.load_checkpoint("checkpoint") is None
