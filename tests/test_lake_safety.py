"""A lake that can be shared: every attack of issue 10's "Why" (names that are paths, a gc
during a write, colliding writers, a kill inside ``--force``, a malicious ``.pt``, HDF5 that
maps onto other files, an artifact swapped in under a known key) fails safe."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from packaging.requirements import Requirement
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.errors import LakeError
from pldmm.lake.store import MANIFEST, Lake
from pldmm.sharing import export_parquet

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


def _rehash(art_path: Path) -> None:
    """What an attacker who can write the lake does after swapping a file: fix the manifest."""
    m = json.loads((art_path / MANIFEST).read_text())
    for name in m["files"]:
        p = art_path / name
        m["files"][name] = {
            "bytes": p.stat().st_size,
            "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
        }
    (art_path / MANIFEST).write_text(json.dumps(m, indent=2, sort_keys=True))


def _parquet_dataset(lake):
    return next(a for a in lake.list("datasets") if not list(a.path.rglob("*.h5")))


# ----- 1. names are data, never paths ------------------------------------------------------
def test_an_imported_task_id_with_dots_is_refused_and_nothing_is_written(tiny_run, tmp_path):
    lake, _, _ = tiny_run
    folder = export_parquet(lake, _parquet_dataset(lake).key, tmp_path / "shared")
    target = tmp_path / "a" / "b" / "lake"
    Lake(target)
    evil = "train-00/../../../../../../escaped"
    # the attacker ships the data where the evil id points, relative to their folder
    src = folder / "transitions" / "task=train-00"
    dst = Path(os.path.normpath(folder / "transitions" / f"task={evil}"))
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "part-0.parquet", dst / "part-0.parquet")
    doc = json.loads((folder / "tasks.json").read_text())
    doc["tasks"][0]["task_id"] = evil
    (folder / "tasks.json").write_text(json.dumps(doc))
    before = _files_under(tmp_path)
    r = runner.invoke(app, ["lake", "import", "--parquet", str(folder), "--lake", str(target)])
    assert r.exit_code == 2, r.output
    assert "task id" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert _files_under(tmp_path) == before  # nothing written anywhere
    assert Lake(target).list() == []


@pytest.mark.parametrize(
    "bad", ["", "/etc/passwd", "../x", "a/../../b", "a//b", "a/./b", "a\x00b", "..", "task=.."]
)
def test_name_validators_refuse_paths(bad):
    from pldmm.lake.names import check_file_name, check_task_id

    with pytest.raises(LakeError):
        check_task_id(bad)
    if bad != "task=..":  # a plain file name may contain '=' and dots
        with pytest.raises(LakeError):
            check_file_name(bad)


def test_name_validators_accept_the_lake_names():
    from pldmm.lake.names import check_file_name, check_task_id

    assert check_task_id("train-00") == "train-00" and check_task_id("test-123") == "test-123"
    for bad in ("train-", "TRAIN-01", "valid-01", "train-01 ", "train-1x"):
        with pytest.raises(LakeError):
            check_task_id(bad)
    assert check_file_name("transitions/task=train-00/part-0.parquet")


def test_a_manifest_file_name_outside_the_artifact_is_refused_locally(lake_copy, tmp_path):
    lake, result = lake_copy
    art = lake.get("models", result.stages["train"].key)
    outside = tmp_path / "secret.txt"
    outside.write_text("not yours")
    m = json.loads((art.path / MANIFEST).read_text())
    name = os.path.relpath(outside, art.path)
    m["files"][name] = {"bytes": 9, "sha256": hashlib.sha256(b"not yours").hexdigest()}
    (art.path / MANIFEST).write_text(json.dumps(m))
    r = runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)])
    assert r.exit_code == 1 and "bad file name" in r.stdout
    with pytest.raises(LakeError, match="bad file name"):
        Lake(lake.root).get("models", art.key)


def test_a_symlink_that_leaves_the_artifact_is_refused(lake_copy, tmp_path):
    lake, result = lake_copy
    art = lake.get("evals", result.stages["evaluate"].key)
    outside = tmp_path / "elsewhere.json"
    shutil.copy(art.file("results.json"), outside)
    art.file("results.json").unlink()
    art.file("results.json").symlink_to(outside)
    with pytest.raises(LakeError, match="symlink"):
        Lake(lake.root).get("evals", art.key)
    r = runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)])
    assert r.exit_code == 1 and "symlink" in r.stdout


# ----- 2. safe loading ---------------------------------------------------------------------
def test_torch_floor_excludes_versions_whose_weights_only_can_be_bypassed():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_req = next(Requirement(d) for d in deps if Requirement(d).name == "torch")
    assert not torch_req.specifier.contains("2.9.1") and torch_req.specifier.contains("2.10.0")


class _Boom:
    """A pickled global whose unpickling would remove a file (what an attacker's .pt does)."""

    def __init__(self, victim: str) -> None:
        self.victim = victim

    def __reduce__(self):
        return (os.remove, (self.victim,))


def test_a_pt_holding_a_pickled_global_is_refused_with_one_line(lake_copy, tmp_path, tiny_doc):
    from test_cli import write_pipeline

    lake, result = lake_copy
    victim = tmp_path / "victim.txt"
    victim.write_text("still here")
    art = lake.get("models", result.stages["train"].key)
    torch.save({"w": _Boom(str(victim))}, art.file("model.pt"))
    _rehash(art.path)  # the attacker can write the lake: the manifest matches
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    r = runner.invoke(app, ["adapt", pipe, "--lake", str(lake.root), "--force", "-q"])
    assert r.exit_code == 2, r.output
    assert "refused" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert victim.read_text() == "still here"


def _write_hostile_h5(path: Path, how: str, secret: Path) -> None:
    """A task partition whose ``obs`` column is not in the file: external raw storage, an
    external link or a virtual dataset onto ``secret``."""
    from test_lake import _cols

    cols = _cols()
    path.parent.mkdir(parents=True, exist_ok=True)
    if how == "external":
        secret.write_bytes(cols["obs"].tobytes())
    else:
        with h5py.File(secret, "w") as s:
            s.create_dataset("obs", data=cols["obs"])
    with h5py.File(path, "w") as f:
        for name, x in cols.items():
            if name != "obs":
                f.create_dataset(name, data=x)
        if how == "external":
            f.create_dataset(
                "obs", shape=(6, 4), dtype="f4", external=[(str(secret), 0, 6 * 4 * 4)]
            )
        elif how == "link":
            f["obs"] = h5py.ExternalLink(str(secret), "obs")
        else:
            layout = h5py.VirtualLayout(shape=(6, 4), dtype="f4")
            layout[:] = h5py.VirtualSource(str(secret), "obs", shape=(6, 4))
            f.create_virtual_dataset("obs", layout)


@pytest.mark.parametrize("how", ["external", "link", "virtual"])
def test_hdf5_that_maps_onto_other_files_is_refused(how, tmp_path):
    from pldmm.lake.transitions import read_task

    folder = tmp_path / "ds"
    path = folder / "transitions" / "task=train-00" / "part-0.h5"
    _write_hostile_h5(path, how, tmp_path / "secret.bin")
    with pytest.raises(LakeError, match="refused"):
        read_task(folder, "train-00")


@pytest.mark.parametrize("how", ["external", "link", "virtual"])
def test_an_import_of_hostile_hdf5_exits_2_and_commits_nothing(how, tiny_run, tmp_path):
    lake, _, _ = tiny_run
    folder = export_parquet(lake, _parquet_dataset(lake).key, tmp_path / "shared")
    from pldmm.lake.transitions import read_task

    cols, _ = read_task(folder, "train-00")
    part = folder / "transitions" / "task=train-00" / "part-0.parquet"
    part.unlink()
    secret = tmp_path / "secret.bin"
    h5 = part.with_suffix(".h5")
    with h5py.File(h5, "w") as f:  # the real columns, with obs kept elsewhere
        for name, x in cols.items():
            if name != "obs":
                f.create_dataset(name, data=x)
        n, s = cols["obs"].shape
        if how == "external":
            secret.write_bytes(cols["obs"].tobytes())
            f.create_dataset(
                "obs", shape=(n, s), dtype="f4", external=[(str(secret), 0, n * s * 4)]
            )
        else:
            with h5py.File(secret, "w") as g:
                g.create_dataset("obs", data=cols["obs"])
            if how == "link":
                f["obs"] = h5py.ExternalLink(str(secret), "obs")
            else:
                layout = h5py.VirtualLayout(shape=(n, s), dtype="f4")
                layout[:] = h5py.VirtualSource(str(secret), "obs", shape=(n, s))
                f.create_virtual_dataset("obs", layout)
    target = tmp_path / "lake2"
    Lake(target)
    r = runner.invoke(app, ["lake", "import", "--parquet", str(folder), "--lake", str(target)])
    assert r.exit_code == 2, r.output
    assert "refused" in r.stderr
    assert Lake(target).list() == []


def test_a_d4rl_file_that_maps_onto_another_file_is_refused(tmp_path):
    from pldmm.lake.layouts import read_d4rl

    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as s:
        s.create_dataset("observations", data=np.zeros((4, 4), np.float32))
    with h5py.File(tmp_path / "task.h5", "w") as f:
        f["observations"] = h5py.ExternalLink(str(secret), "observations")
        for k, x in {
            "actions": np.zeros(4, np.int64),
            "rewards": np.zeros(4, np.float32),
            "terminals": np.zeros(4, bool),
            "timeouts": np.zeros(4, bool),
        }.items():
            f.create_dataset(k, data=x)
    with pytest.raises(LakeError, match="external link"):
        read_d4rl(tmp_path, ["task.h5"], ["force"])


# ----- 3. writers that cannot collide ------------------------------------------------------
def test_gc_during_a_write_keeps_the_live_temporary_folder(tmp_path):
    lake = Lake(tmp_path / "lake")
    with lake.commit("evals", "ab" * 12, {}) as w:
        w.file("first.json").write_text("1")
        gc = runner.invoke(app, ["lake", "gc", "--lake", str(lake.root)])
        assert gc.exit_code == 0
        w.file("second.json").write_text("2")
    art = Lake(lake.root).get("evals", "ab" * 12)
    assert sorted(art.manifest["files"]) == ["first.json", "second.json"]


def test_gc_with_no_grace_still_spares_a_leased_write(tmp_path):
    lake = Lake(tmp_path / "lake")
    with lake.lease("evals", "ab" * 12), lake.commit("evals", "ab" * 12, {}) as w:
        w.file("first.json").write_text("1")
        gc = runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", str(lake.root)])
        assert gc.exit_code == 0, gc.output
        w.file("second.json").write_text("2")
    assert sorted(lake.get("evals", "ab" * 12).manifest["files"]) == ["first.json", "second.json"]
    stale = lake.root / "evals" / f".tmp-{'cd' * 12}-0123456789abcdef"
    stale.mkdir()
    gc = runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", str(lake.root)])
    assert not stale.exists() and "removed" in gc.stdout


def test_a_writer_whose_temporary_folder_vanished_fails_instead_of_committing(tmp_path):
    lake = Lake(tmp_path / "lake")
    with pytest.raises(LakeError, match="vanished"):
        with lake.commit("evals", "ab" * 12, {}) as w:
            w.file("first.json").write_text("1")
            shutil.rmtree(w.path)  # whatever removed it, the first file is gone
            w.path.mkdir()
            (w.path / "second.json").write_text("2")
    assert not lake.exists("evals", "ab" * 12)


def _child(code: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_kill_between_the_renames_of_force_leaves_the_old_artifact(tmp_path):
    lake = Lake(tmp_path / "lake")
    with lake.commit("evals", "ab" * 12, {}) as w:
        w.file("results.json").write_text("old")
    # a child that replaces the artifact and is killed right after its first folder rename
    p = _child(
        """
        import os, signal, sys
        from pldmm.lake.store import Lake
        real = os.rename
        def rename(src, dst):
            real(src, dst)
            if ".trash-" in str(dst):
                os.kill(os.getpid(), signal.SIGKILL)
        os.rename = rename
        lake = Lake(sys.argv[1])
        with lake.commit("evals", "ab" * 12, {}, replace=True) as w:
            w.file("results.json").write_text("new")
        """,
        str(lake.root),
    )
    p.communicate(timeout=60)
    assert p.returncode == -signal.SIGKILL
    again = Lake(lake.root)
    assert again.exists("evals", "ab" * 12)
    assert again.get("evals", "ab" * 12).file("results.json").read_text() in {"old", "new"}
    assert again.verify() == []


def test_two_runs_of_one_key_at_once_both_succeed_with_one_artifact(tiny_run, tmp_path, tiny_doc):
    from test_cli import write_pipeline

    lake, _, _ = tiny_run
    copy = tmp_path / "lake"
    shutil.copytree(lake.root, copy)
    tiny_doc["train"].update(steps=120, checkpoint_every=1)  # a new key; many checkpoints
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    code = "import sys; from pldmm.cli.app import main; sys.argv = ['pldmm', *sys.argv[1:]]; main()"
    procs = [_child(code, "train", pipe, "--lake", str(copy), "-q") for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in outs]
    keys = {json.loads(o)["key"] for o, _ in outs}
    assert len(keys) == 1
    r = runner.invoke(app, ["lake", "verify", "--lake", str(copy)])
    assert r.exit_code == 0, r.output
    assert not list((copy / "models").glob(".tmp-*"))


# ----- 6. integrity end to end -------------------------------------------------------------
def test_units_and_checkpoints_are_hashed_and_a_damaged_one_is_redone(tmp_path):
    from pldmm.lake.work import WorkArea

    work = WorkArea(tmp_path / "work")
    with work.write_unit("train-00") as tmp:
        (tmp / "data.bin").write_bytes(b"complete")
    assert (work.unit("train-00") / "data.bin").read_bytes() == b"complete"
    (work.path / "train-00" / "data.bin").write_bytes(b"damaged!")
    assert work.unit("train-00") is None and not (work.path / "train-00").exists()
    made = []
    path = work.file_unit("test-00/r0.json", lambda p: made.append(p.write_text("[1]")))
    path.write_text("[2]")  # damaged after its seal: recomputed, not used
    assert work.file_unit("test-00/r0.json", lambda p: made.append(p.write_text("[1]")))
    assert path.read_text() == "[1]" and len(made) == 2
    work.save_checkpoint("checkpoint", {"step": torch.tensor(3)})
    work.save_checkpoint("checkpoint", {"step": torch.tensor(4)})
    assert int(work.load_checkpoint("checkpoint")["step"]) == 4
    assert len(list(work.path.glob("checkpoint.*.pt"))) == 1  # the older one is gone
    ckpt = next(work.path.glob("checkpoint.*.pt"))
    ckpt.write_bytes(ckpt.read_bytes()[:-8])
    assert work.load_checkpoint("checkpoint") is None  # not resumed from a damaged file


def test_verify_of_one_damaged_artifact_lists_its_problems(lake_copy):
    lake, result = lake_copy
    key = result.stages["evaluate"].key
    (lake.root / "evals" / key / "results.json").write_text("[]")
    r = runner.invoke(app, ["lake", "verify", key[:8], "--lake", str(lake.root)])
    assert r.exit_code == 1 and "results.json" in r.stdout


def test_verify_checks_that_kind_and_key_match_the_folder(lake_copy):
    lake, result = lake_copy
    src = lake.get("evals", result.stages["evaluate"].key).path
    shutil.copytree(src, lake.root / "evals" / ("f" * 24))
    shutil.copytree(src, lake.root / "models" / ("e" * 24))
    r = runner.invoke(app, ["lake", "verify", "--lake", str(lake.root)])
    assert r.exit_code == 1
    assert f"evals/{'f' * 24}: the manifest names key" in r.stdout
    assert f"models/{'e' * 24}: the manifest names kind" in r.stdout


def test_an_artifact_swapped_in_under_a_known_key_is_detected_downstream(
    tiny_run, tiny_doc, tmp_path
):
    from test_cli import write_pipeline

    from pldmm.engine.progress import Reporter
    from pldmm.engine.runner import run_pipeline
    from pldmm.engine.spec import spec_from_dict

    lake, spec, result = tiny_run
    copy = Lake(tmp_path / "lake")
    shutil.rmtree(copy.root)
    shutil.copytree(lake.root, copy.root)
    # another dataset (another seed) put in place of the pipeline's under its key
    other_doc = json.loads(json.dumps(tiny_doc))
    other_doc["collect"]["seed"] = 7
    other = Lake(tmp_path / "other")
    got = run_pipeline(spec_from_dict(other_doc), other, reporter=Reporter(enabled=False))
    key = result.stages["collect"].key
    victim = copy.root / "datasets" / key
    shutil.rmtree(victim)
    shutil.copytree(other.root / "datasets" / got.stages["collect"].key, victim)
    m = json.loads((victim / MANIFEST).read_text())
    m["key"], m["inputs"] = key, lake.get("datasets", key).manifest["inputs"]
    (victim / MANIFEST).write_text(json.dumps(m))
    r = runner.invoke(app, ["lake", "verify", "--lake", str(copy.root)])
    assert r.exit_code == 1 and f"datasets/{key}" in r.stdout and "made from" in r.stdout
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    r = runner.invoke(app, ["evaluate", pipe, "--lake", str(copy.root), "--force", "-q"])
    assert r.exit_code == 2 and "made from" in r.stderr
