"""The lake on object storage, against a real S3-compatible server (moto) on loopback."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.fs as pafs
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.remote import RemoteLake

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def test_pipeline_on_s3_then_cached_from_a_fresh_machine(s3_uri, tiny_doc, tmp_path):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/run1?")
    first = run_pipeline(
        spec_from_dict(tiny_doc),
        RemoteLake(uri, cache_dir=tmp_path / "c1"),
        reporter=Reporter(enabled=False),
    )
    assert not any(o.cached for o in first.stages.values())
    names = {i.path for i in fs.get_file_info(pafs.FileSelector("lakes/run1", recursive=True))}
    key = first.stages["train"].key
    assert f"lakes/run1/models/{key}/_manifest.json" in names
    # another machine (an empty cache) finds everything cached in the bucket
    other = RemoteLake(uri, cache_dir=tmp_path / "c2")
    second = run_pipeline(spec_from_dict(tiny_doc), other, reporter=Reporter(enabled=False))
    assert all(o.cached for o in second.stages.values())
    assert second.results == first.results
    assert (tmp_path / "c2" / "evals" / first.stages["evaluate"].key / "results.json").is_file()


def _version(fs, prefix, key):
    with fs.open_input_stream(f"{prefix}/evals/{key}/_manifest.json") as f:
        return json.loads(f.read())["version"]


def test_cli_verify_catches_a_damaged_object(s3_uri, tmp_path, monkeypatch):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/run2?")
    monkeypatch.setenv("PLDMM_CACHE", str(tmp_path / "cache"))
    lake = RemoteLake(uri)
    with lake.commit("evals", "ab" * 12, {"x": 1}) as w:
        w.file("results.json").write_text("[1, 2, 3]")
    listing = json.loads(runner.invoke(app, ["lake", "ls", "--lake", uri, "--json"]).stdout)
    assert [r["key"] for r in listing] == ["ab" * 12]
    assert runner.invoke(app, ["lake", "verify", "--lake", uri]).exit_code == 0
    version = _version(fs, "lakes/run2", "ab" * 12)
    with fs.open_output_stream(f"lakes/run2/evals/{'ab' * 12}/{version}/results.json") as f:
        f.write(b"[1, 2, 4]")
    bad = runner.invoke(app, ["lake", "verify", "--lake", uri])
    assert bad.exit_code == 1 and "results.json: sha256 mismatch" in bad.stdout
    # a stage that failed before its upload leaves nothing in the bucket
    with pytest.raises(RuntimeError):
        with lake.commit("evals", "cd" * 12, {}) as w:
            w.file("x").write_text("partial")
            raise RuntimeError("failed")
    assert fs.get_file_info(f"lakes/run2/evals/{'cd' * 12}").type == pafs.FileType.NotFound


_UPLOADER = """
import sys
from pldmm.lake.remote import RemoteLake
lake = RemoteLake(sys.argv[1], cache_dir=sys.argv[2])
replace = sys.argv[4] == "replace"
with lake.lease("evals", sys.argv[3]), lake.commit("evals", sys.argv[3], {}, replace=replace) as w:
    for i in range(400):
        w.file(f"part-{i:03d}.bin").write_bytes(bytes([i % 251]) * 65536)
print("done", flush=True)
"""


def _cut_upload(uri, fs, prefix, key, cache, replace=False):
    """Run an upload of 400 objects in a child process and SIGKILL it once some, but not
    all, of them are in the bucket; returns the objects it left."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PLDMM_LEASE_TTL": "4"}
    child = subprocess.Popen(
        [sys.executable, "-c", _UPLOADER, uri, str(cache), key, "replace" if replace else "new"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    t0 = time.time()
    try:
        while time.time() - t0 < 120:
            infos = fs.get_file_info(
                pafs.FileSelector(f"{prefix}/evals/{key}", recursive=True, allow_not_found=True)
            )
            new = [i for i in infos if i.type == pafs.FileType.File and "part-" in i.path]
            if len(new) >= 20:
                break
            assert child.poll() is None, child.stderr.read().decode()
            time.sleep(0.01)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    return new


def test_an_upload_cut_short_by_a_kill_is_no_artifact_and_gc_waits_for_its_lease(
    s3_uri, tmp_path, monkeypatch
):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/run3?")
    monkeypatch.setenv("PLDMM_CACHE", str(tmp_path / "cache"))
    RemoteLake(uri)
    key = "ef" * 12
    left = _cut_upload(uri, fs, "lakes/run3", key, tmp_path / "child")
    assert 20 <= len(left) < 400  # the upload really was cut in the middle
    lake = RemoteLake(uri)
    assert not lake.exists("evals", key)
    listing = json.loads(runner.invoke(app, ["lake", "ls", "--lake", uri, "--json"]).stdout)
    assert listing == []
    # the writer's lease is still live: gc leaves its upload alone even with no grace
    gc = runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", uri])
    assert gc.exit_code == 0 and key not in gc.stdout
    time.sleep(4.5)  # the lease of the killed writer expires
    gc = runner.invoke(app, ["lake", "gc", "--grace", "0", "--lake", uri])
    assert f"lakes/run3/evals/{key}" in gc.stdout
    assert lake.garbage(grace=0) == []
    assert runner.invoke(app, ["lake", "verify", "--lake", uri]).exit_code == 0


def test_force_on_s3_never_mixes_versions_even_when_killed(s3_uri, tmp_path, monkeypatch):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/run5?")
    monkeypatch.setenv("PLDMM_CACHE", str(tmp_path / "cache"))
    lake = RemoteLake(uri)
    key = "ab" * 12
    with lake.commit("evals", key, {}) as w:
        w.file("a.json").write_text("old a")
        w.file("b.json").write_text("old b")
    old_version = _version(fs, "lakes/run5", key)
    # a replace killed in the middle of its upload: readers still get the old artifact whole
    _cut_upload(uri, fs, "lakes/run5", key, tmp_path / "child", replace=True)
    fresh = RemoteLake(uri, cache_dir=tmp_path / "c2")
    art = fresh.get("evals", key)
    assert sorted(art.manifest["files"]) == ["a.json", "b.json"]
    assert art.file("a.json").read_text() == "old a"
    assert fresh.verify() == []
    # a replace that completes: the new files only, the old version gone from the bucket
    with lake.commit("evals", key, {}, replace=True) as w:
        w.file("a.json").write_text("new a")
        w.file("c.json").write_text("new c")
    art = RemoteLake(uri, cache_dir=tmp_path / "c2").get("evals", key)  # a mirror of the old
    assert sorted(art.manifest["files"]) == ["a.json", "c.json"]
    assert sorted(p.name for p in art.path.iterdir()) == ["_manifest.json", "a.json", "c.json"]
    assert art.file("a.json").read_text() == "new a"
    names = {
        i.path
        for i in fs.get_file_info(pafs.FileSelector(f"lakes/run5/evals/{key}", recursive=True))
    }
    assert not any(old_version in n for n in names)
    assert lake.verify() == []


def test_a_remote_manifest_naming_a_path_outside_the_mirror_is_refused(
    s3_uri, tmp_path, monkeypatch
):
    uri, fs = s3_uri
    uri = uri.replace("/team?", "/run4?")
    cache = tmp_path / "deep" / "cache"
    monkeypatch.setenv("PLDMM_CACHE", str(cache))
    lake = RemoteLake(uri, cache_dir=tmp_path / "writer")
    key = "ab" * 12
    with lake.commit("evals", key, {}) as w:
        w.file("results.json").write_text("[]")
    m_path = f"lakes/run4/evals/{key}/_manifest.json"
    with fs.open_input_stream(m_path) as f:
        manifest = json.loads(f.read())
    evil = "../../../escape.txt"  # from <kind>/<key>/ up to the mirror's parent
    payload = b"written where it should not be"
    manifest["files"][evil] = {"bytes": len(payload), "sha256": hashlib.sha256(payload).hexdigest()}
    with fs.open_output_stream("lakes/escape.txt") as f:  # where the client's URL lands
        f.write(payload)
    with fs.open_output_stream(m_path) as f:
        f.write(json.dumps(manifest).encode())
    before = {p for p in tmp_path.rglob("*") if p.is_file()}
    r = runner.invoke(app, ["lake", "show", key, "--lake", uri])
    assert r.exit_code == 2 and "bad file name" in r.stderr
    written = {p for p in tmp_path.rglob("*") if p.is_file()} - before
    assert not any(p.name == "escape.txt" for p in written)


def test_a_bucket_prefix_that_is_not_a_lake_is_refused(s3_uri, tmp_path):
    uri, fs = s3_uri
    with fs.open_output_stream("lakes/notes/readme.txt") as f:
        f.write(b"precious")
    r = runner.invoke(app, ["lake", "ls", "--lake", uri.replace("/team?", "/notes?")])
    assert r.exit_code == 2 and "is not a lake" in r.stderr
