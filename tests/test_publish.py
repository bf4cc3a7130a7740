"""The published results lake: publish, verify, restore, provenance, the report from it alone."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from conftest import InterruptTraining
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.cli.publish_cmds import folder_bytes
from pldmm.engine.cache import plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.lake.publish import BUDGET_BYTES, PublishRule, is_published, open_published, publish
from pldmm.lake.store import MANIFEST, Lake, not_published
from pldmm.stages import make_context, run_stage

runner = CliRunner()
REPO = Path(__file__).resolve().parent.parent


def _cli(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture
def source(tiny_run, tmp_path) -> Path:
    """A private copy of the tiny pipeline's lake (the session's stays untouched)."""
    lake, _, _ = tiny_run
    shutil.copytree(lake.root, tmp_path / "work")
    return tmp_path / "work"


def _pipeline_file(tmp_path: Path, doc: dict) -> Path:
    lines = []
    for section, table in doc.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    path = tmp_path / "tiny.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _parquet_rows(folder: Path) -> list[tuple]:
    t = pq.read_table(folder / "results.parquet").to_pylist()
    return sorted((r["key"], r["method"], r["metric"], r["task_id"], r["mean"]) for r in t)


def test_the_report_from_the_published_lake_alone_has_the_same_numbers(source, tmp_path, tiny_doc):
    toml = _pipeline_file(tmp_path, tiny_doc)  # the session lake holds other tests' runs too
    before = _cli("report", str(toml), "--lake", str(source), "--out", str(tmp_path / "r0"))
    assert before.exit_code == 0, before.output
    # a rule that leaves the datasets' transitions and the model out (files over 4 KB)
    res = _cli("lake", "publish", str(toml), "--lake", str(source), "--to",
               str(tmp_path / "results"), "--max-file-mb", "0.004")  # fmt: skip
    assert res.exit_code == 0, res.output
    shutil.rmtree(source)
    after = _cli("report", str(toml), "--lake", str(tmp_path / "results"), "--out",
                 str(tmp_path / "r1"))  # fmt: skip
    assert after.exit_code == 0, after.output
    assert _parquet_rows(tmp_path / "r1") == _parquet_rows(tmp_path / "r0")
    assert (tmp_path / "r1" / "claims.md").read_text() == (
        tmp_path / "r0" / "claims.md"
    ).read_text()


def test_verify_passes_reports_what_was_left_out_and_flags_a_flipped_byte(source, tmp_path):
    src, dst = Lake(source), open_published(tmp_path / "results")
    done = publish(src, dst, src.list("evals"), PublishRule(max_file_bytes=4096))
    assert {c.status for c in done} == {"copied"}
    partial = [a for a in dst.list() if not_published(a.manifest)]
    assert partial, "the 4 KB rule leaves the datasets' transitions out"
    for a in partial:  # the same manifest as the source's, so the same digest
        assert a.digest == src.get(a.kind, a.key).digest
        assert all(not (a.path / n).exists() for n in not_published(a.manifest))
    res = _cli("lake", "verify", "--lake", str(dst.root))
    assert res.exit_code == 0, res.output
    assert "not published in full" in res.output and "problems" in res.output
    # every file the report reads was kept
    ev = dst.list("evals")[0]
    assert not not_published(ev.manifest)
    target = ev.path / "results.json"
    data = bytearray(target.read_bytes())
    data[3] ^= 0x01
    target.write_bytes(bytes(data))
    res = _cli("lake", "verify", "--lake", str(dst.root))
    assert res.exit_code == 1
    assert f"evals/{ev.key}/results.json: sha256 mismatch" in res.output


def test_a_published_lake_runs_no_stage_and_restore_resumes_in_a_working_lake(
    source, tmp_path, tiny_doc
):
    from pldmm.engine.spec import spec_from_dict

    src, dst = Lake(source), open_published(tmp_path / "results")
    publish(src, dst, src.list(), PublishRule(max_file_bytes=4096))
    spec = spec_from_dict(tiny_doc)
    with pytest.raises(PipelineError, match="published lake"):
        make_context(dst, spec, Reporter(enabled=False))
    # a working lake is refused as a publishing target once it holds artifacts
    with pytest.raises(Exception, match="working lake"):
        open_published(source)
    res = _cli("lake", "restore", "--from", str(dst.root), "--lake", str(tmp_path / "w"))
    assert res.exit_code == 0, res.output
    assert "skipped (payload not published)" in res.output
    work = Lake(tmp_path / "w")
    assert not is_published(work)
    restored = {(a.kind, a.key) for a in work.list()}
    complete = {(a.kind, a.key) for a in dst.list() if not not_published(a.manifest)}
    assert restored == complete and restored
    # the rerun finds every stage cached but those not published in full, which it does not
    # remake: every stage that reads them is cached (not needed), and the results agree
    result = run_pipeline(spec, work, reporter=Reporter(enabled=False))
    keys = plan(spec)
    missing = {s for s, k in keys.items() if (k.kind, k.key) not in restored}
    assert missing and {s for s, o in result.stages.items() if not o.needed} == missing
    assert all(o.cached for s, o in result.stages.items() if s not in missing)
    assert result.results == run_pipeline(spec, src, reporter=Reporter(enabled=False)).results
    assert work.verify() == []


def test_every_artifact_records_its_provenance(tiny_run):
    lake, _, _ = tiny_run
    for a in lake.list():
        prov = a.manifest["provenance"]
        assert len(prov["project"]["source_digest"]) == 64
        if (REPO / ".git").exists():
            assert len(prov["project"]["commit"]) == 40
        assert prov["machine"]["cpus"] >= 1 and prov["machine"]["torch"]
        assert prov["machine"]["device_name"] == "cpu"
        assert prov["pipeline"] == "tiny" and prov["started"].endswith("Z")
        assert "/" not in prov["command"].split(" ")[0]  # the program by its basename
        assert a.manifest["timing"]["seconds"] >= 0


def test_the_report_on_two_lakes_counts_a_key_once_and_shows_provenance(source, tmp_path, tiny_doc):
    from pldmm.engine.spec import spec_from_dict

    src, toml = Lake(source), str(_pipeline_file(tmp_path, tiny_doc))
    key = plan(spec_from_dict(tiny_doc))["evaluate"].key
    publish(src, open_published(tmp_path / "results"), [src.get("evals", key)])
    one = _cli("report", toml, "--lake", str(source), "--out", str(tmp_path / "a"))
    two = _cli("report", toml, "--lake", str(tmp_path / "results"), "--lake", str(source),
               "--out", str(tmp_path / "b"))  # fmt: skip
    assert one.exit_code == 0 and two.exit_code == 0, two.output
    assert _parquet_rows(tmp_path / "a") == _parquet_rows(tmp_path / "b")
    page = (tmp_path / "b" / "index.html").read_text()
    assert f"title='seed 0: evals/{key} · created" in page
    assert "command: " in page
    assert f"* evals/{key} · created" in (tmp_path / "b" / "report.md").read_text()


def test_publish_refuses_a_different_artifact_under_a_published_key(source, tmp_path):
    src, dst = Lake(source), open_published(tmp_path / "results")
    ev = src.list("evals")[0]
    publish(src, dst, [ev])
    again = publish(src, dst, [ev])
    assert {c.status for c in again} == {"present"}
    manifest = json.loads((ev.path / MANIFEST).read_text())
    manifest["metrics"]["results"][0]["param"] = 99.0  # not identity: the same digest
    manifest["inputs"]["config"]["seed"] = 99  # identity: another artifact under the key
    (ev.path / MANIFEST).write_text(json.dumps(manifest))
    res = _cli("lake", "publish", ev.key, "--lake", str(source), "--to", str(dst.root))
    assert res.exit_code == 2
    assert "already in" in res.output and "different artifact" in res.output


def test_the_size_budget_of_the_committed_results_lake():
    """results/ (the published evidence in the repository) stays within its budget."""
    results = REPO / "results"
    if not results.is_dir():
        pytest.skip("no results/ in this checkout")
    assert is_published(Lake(results, create=False))
    assert folder_bytes(results) <= BUDGET_BYTES


def test_publish_warns_when_the_budget_is_exceeded(source, tmp_path, monkeypatch):
    import pldmm.cli.publish_cmds as cmds

    monkeypatch.setattr(cmds, "BUDGET_BYTES", 1000)  # a budget the tiny lake exceeds
    res = _cli("lake", "publish", Lake(source).list("evals")[0].key, "--lake", str(source),
               "--to", str(tmp_path / "results"))  # fmt: skip
    assert res.exit_code == 0
    assert "over its budget" in res.output


def test_a_working_lake_refuses_a_copied_partial_artifact_and_nothing_is_made_in_results(
    source, tmp_path
):
    from pldmm.lake.errors import LakeError

    src, dst = Lake(source), open_published(tmp_path / "results")
    publish(src, dst, src.list("evals"), PublishRule(max_file_bytes=4096))
    partial = next(a for a in dst.list() if not_published(a.manifest))
    work = Lake(tmp_path / "by-hand")  # copied by hand, not restored: its payload is missing
    shutil.copytree(partial.path, work.path(partial.kind, partial.key))
    with pytest.raises(LakeError, match="a working lake holds complete artifacts only"):
        work.get(partial.kind, partial.key)
    res = _cli("lake", "verify", "--lake", str(work.root))
    assert res.exit_code == 1 and "left out when it was published" in res.output
    with pytest.raises(LakeError, match="is a published lake: nothing is made in it"):
        with dst.commit("evals", "ab" * 12, {"stage": "x"}):
            pass
    assert not dst.exists("evals", "ab" * 12)
    # a malformed published note is a manifest problem, not a crash
    manifest = json.loads((partial.path / MANIFEST).read_text())
    manifest["published"] = True
    (partial.path / MANIFEST).write_text(json.dumps(manifest))
    res = _cli("lake", "verify", "--lake", str(dst.root))
    assert res.exit_code == 1 and "published note is malformed" in res.output


def test_a_published_manifest_names_no_path_of_the_publishing_machine(source, tmp_path):
    """An absolute path in a manifest's provenance command (here the lake's) is written
    relative to the folder of the published lake; the digest is the source's."""
    src = Lake(source)
    ev = src.list("evals")[0]
    manifest = json.loads((ev.path / MANIFEST).read_text())
    manifest["provenance"]["command"] = f"pldmm run /elsewhere/p.toml --lake {source} -q"
    (ev.path / MANIFEST).write_text(json.dumps(manifest))
    dst = open_published(tmp_path / "results")  # beside source: tmp_path/work
    publish(src, dst, [src.get("evals", ev.key)])
    got = dst.get("evals", ev.key)
    assert got.manifest["provenance"]["command"] == "pldmm run p.toml --lake work -q"
    assert got.digest == src.get("evals", ev.key).digest
    assert str(tmp_path) not in (got.path / MANIFEST).read_text()


@pytest.fixture
def interrupted(tiny_run, tiny_doc, tmp_path):
    """A training killed after its step-10 checkpoint, published with --work:
    (pipeline file, results folder, the train key)."""
    lake, spec, _ = tiny_run
    first = Lake(tmp_path / "first")
    for stage in ("behavior", "collect"):
        k = plan(spec)[stage]
        shutil.copytree(lake.get(k.kind, k.key).path, first.path(k.kind, k.key))
    with pytest.raises(KeyboardInterrupt):
        run_stage(make_context(first, spec, InterruptTraining(at=15)), "train")
    toml, results = _pipeline_file(tmp_path, tiny_doc), tmp_path / "results"
    res = _cli("lake", "publish", str(toml), "--lake", str(first.root), "--to", str(results),
               "--work")  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "1 unfinished stages' resumable state" in res.output
    shutil.rmtree(first.root)  # the machine that ran it is gone
    return toml, results, plan(spec)["train"]


def test_an_interrupted_stage_published_with_work_resumes_on_the_next_machine(
    interrupted, tiny_run, tmp_path
):
    toml, results, k = interrupted
    lake, spec, _ = tiny_run
    published = results / "_work" / "models" / k.key
    assert sorted(p.suffix for p in published.iterdir()) == [".json", ".pt"]  # pointer, state
    assert _cli("lake", "verify", "--lake", str(results)).exit_code == 0
    res = _cli("lake", "restore", "--from", str(results), "--lake", str(tmp_path / "second"))
    assert res.exit_code == 0, res.output
    assert "1 unfinished stages' resumable state" in res.output
    second = Lake(tmp_path / "second")
    resumed = InterruptTraining(at=None)
    run_stage(make_context(second, spec, resumed), "train")
    assert resumed.first_update == 10  # from the published checkpoint, not from step 0
    a = torch.load(second.get(k.kind, k.key).file("model.pt"), weights_only=True)
    b = torch.load(lake.get(k.kind, k.key).file("model.pt"), weights_only=True)
    for name in a:
        torch.testing.assert_close(a[name], b[name])
    # once the artifact is published, its published work goes (with or without --work)
    res = _cli("lake", "publish", str(toml), "--lake", str(second.root), "--to", str(results))
    assert res.exit_code == 0, res.output
    assert Lake(results).exists(k.kind, k.key) and not published.exists()


def test_damaged_or_symlinked_published_work_is_not_restored(interrupted, tiny_run, tmp_path):
    """Published work is untrusted: a checkpoint whose bytes no longer match its pointer,
    and complete entries reached through symlinks (a unit folder, a unit's seal, a pointer and
    its file), are not copied; the stage starts over, nothing half-made."""
    from pldmm.lake.work import WorkArea

    _, results, k = interrupted
    _, spec, _ = tiny_run
    published = results / "_work" / "models" / k.key
    state = next(published.glob("*.pt"))
    data = bytearray(state.read_bytes())
    data[len(data) // 2] ^= 0xFF
    state.write_bytes(bytes(data))
    outside = WorkArea(tmp_path / "outside")  # complete entries, each valid where it lies
    outside.save_checkpoint("evil", {"x": torch.zeros(2)})
    with outside.write_unit("linked") as tmp:
        (tmp / "a.txt").write_text("a")
    with outside.write_unit("sealed") as tmp:
        (tmp / "a.txt").write_text("a")
    assert outside.load_checkpoint("evil") is not None and outside.unit("linked") is not None
    evil_pt = next(outside.path.glob("evil.*.pt"))
    (published / "linked").symlink_to(outside.path / "linked", target_is_directory=True)
    (published / "evil.json").symlink_to(outside.path / "evil.json")
    (published / evil_pt.name).symlink_to(evil_pt)
    (published / "sealed").mkdir()  # a real folder whose seal is a link
    (published / "sealed" / "a.txt").write_text("a")
    (published / "sealed" / "_unit.json").symlink_to(outside.path / "sealed" / "_unit.json")
    res = _cli("lake", "restore", "--from", str(results), "--lake", str(tmp_path / "second"))
    assert res.exit_code == 0, res.output
    assert "unfinished" not in res.output
    second = Lake(tmp_path / "second")
    assert not second.has_work(k.kind, k.key)
    assert not list((second.root / "_work").rglob(".tmp-*"))
    resumed = InterruptTraining(at=None)
    run_stage(make_context(second, spec, resumed), "train")
    assert resumed.first_update == 0


def test_a_killed_evaluate_published_with_work_keeps_its_shelved_units_on_the_next_machine(
    tiny_run, tiny_doc, tmp_path
):
    """Evaluate's finished units live on shelves (``_units/``), outside the key's ``_work``:
    publishing the killed stage with --work carries the shelves that name its key, restore
    brings them back, and the rerun on the next machine uses them (a marked unit shows in the
    results) and redoes only the rest. A symlinked published shelf is not restored; once the
    artifact is published, its shelves go."""
    from conftest import StopAfter
    from test_evaluate import _mark, _unit

    from pldmm.engine.spec import spec_from_dict
    from pldmm.lake.work import WorkArea, shelf_users

    lake, _, _ = tiny_run
    tiny_doc["evaluate"]["ceiling"] = True  # two batches: PLDMM's, then the ceiling's
    spec = spec_from_dict(tiny_doc)
    first = Lake(tmp_path / "first")
    for stage in ("behavior", "collect", "train", "adapt"):
        k = plan(spec)[stage]
        shutil.copytree(lake.get(k.kind, k.key).path, first.path(k.kind, k.key))
    k = plan(spec)["evaluate"]
    with pytest.raises(KeyboardInterrupt):  # killed after PLDMM's batch
        run_stage(make_context(first, spec, StopAfter(after=1)), "evaluate")
    _mark(_unit(first.root / "_units" / k.kind, "test-00/pldmm-mpc-r1.json"))
    for shelf in (first.root / "_units" / k.kind).iterdir():  # shared with a run not published
        WorkArea(shelf).add_user("ef" * 12)
    toml, results = _pipeline_file(tmp_path, tiny_doc), tmp_path / "results"
    publish = ["lake", "publish", str(toml), "--lake", str(first.root), "--work"]
    res = _cli(*publish, "--to", str(tmp_path / "r0"), "--max-file-mb", "0")
    assert res.exit_code == 0 and "shelves" not in res.output  # the size rule holds for units
    assert not list((tmp_path / "r0" / "_units" / k.kind).glob("[!.]*"))
    res = _cli(*publish, "--to", str(results))
    assert res.exit_code == 0, res.output
    assert "shelves of unfinished stages' finished units" in res.output
    shelves = sorted(p for p in (results / "_units" / k.kind).iterdir())  # errors, episodes
    assert shelves and all(shelf_users(p) == [k.key] for p in shelves)  # not the other run's
    assert _unit(results / "_units" / k.kind, "test-00/pldmm-mpc-r1.json").is_file()
    shutil.rmtree(first.root)  # the machine that ran it is gone
    outside = tmp_path / "outside" / ("cd" * 12)  # a shelf that lies outside the lake
    shutil.copytree(shelves[0], outside)
    (results / "_units" / k.kind / outside.name).symlink_to(outside, target_is_directory=True)
    deep = results / "_units" / k.kind / ("ab" * 12)  # a shelf whose user's seal is a bomb
    shutil.copytree(shelves[0], deep)
    (deep / "_for" / f"{k.key}.seal").write_text("[" * 2000 + "]" * 2000)
    res = _cli("lake", "restore", "--from", str(results), "--lake", str(tmp_path / "second"))
    assert res.exit_code == 0, res.output
    second = Lake(tmp_path / "second")
    restored = sorted(p.name for p in (second.root / "_units" / k.kind).iterdir())
    assert restored == [p.name for p in shelves]
    run_stage(make_context(second, spec, StopAfter(after=None)), "evaluate")
    done = second.get(k.kind, k.key)
    rows = json.loads(done.file("results.json").read_text())
    assert rows[0]["mpc_returns"][1] == [123.0, 123.0]  # the published unit, not redone
    assert done.manifest["timing"]["partial"] is True
    (results / "_units" / k.kind / outside.name).unlink()
    res = _cli("lake", "publish", str(toml), "--lake", str(second.root), "--to", str(results))
    # (the bomb's shelf names no readable user: pruned as a stray)
    assert res.exit_code == 0, res.output
    assert Lake(results).exists(k.kind, k.key)
    assert not [p for p in (results / "_units" / k.kind).iterdir()]


def test_error_files_left_out_are_read_from_the_readings_in_the_published_note(source, tmp_path):
    """Per-step error files over the size rule (HalfCheetah's are ~13 MB a task and model)
    stay out of a published lake; the report and `pldmm metrics` read the §5.3 readings that
    publishing derived into the note, the same as from the files. The note is untrusted: a
    malformed one is refused in one line."""
    from pldmm.engine.evidence import publish_targets
    from pldmm.report.metrics import artifact_readings

    src, dst = Lake(source), open_published(tmp_path / "results")
    ev = src.list("evals")[0]
    publish_targets(src, dst, [ev.key], PublishRule(max_file_bytes=0))
    got = dst.get("evals", ev.key)
    left = [n for n in not_published(got.manifest) if n.startswith("errors/")]
    assert left and all(not (got.path / n).exists() for n in left)
    assert artifact_readings(got) == artifact_readings(src.get("evals", ev.key))
    res = _cli("metrics", ev.key, "--lake", str(dst.root), "--json")
    assert res.exit_code == 0, res.output
    manifest = json.loads((got.path / MANIFEST).read_text())
    manifest["published"]["readings"][left[0]]["readings"] = {"mean": "x"}
    (got.path / MANIFEST).write_text(json.dumps(manifest))
    res = _cli("metrics", ev.key, "--lake", str(dst.root))
    assert res.exit_code == 2 and "readings are not in the published note" in res.output


def test_git_keeps_the_published_work_of_results():
    """What `lake publish --work` writes under results/_work is committed with results/ (the
    next machine restores it from the clone); its temporary entries are not."""
    import subprocess

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")

    def ignored(path: str) -> bool:
        res = subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", path], check=False)
        return res.returncode == 0

    key = "ab" * 12
    assert not ignored(f"results/_work/models/{key}/checkpoint.json")
    assert not ignored(f"results/_work/models/{key}/checkpoint.0123456789ab.pt")
    assert not ignored(f"results/evals/{key}/_manifest.json")
    assert not ignored(f"results/_units/evals/{key}/test-00/pldmm-mpc-r0.json")
    assert not ignored(f"results/_units/evals/{key}/_for/{key}.seal")
    assert ignored(f"results/_units/_leases/evals/{key}.lock")
    assert ignored(f"results/_units/evals/{key}/test-00/.tmp-x-1-abc")
    assert ignored(f"results/_work/models/{key}/.tmp-x-1-abc")
    assert ignored(f"results/_work/models/.tmp-{key}-1-abc/checkpoint.json")


def test_a_lean_publish_leaves_out_what_was_read_and_the_restored_sweep_makes_nothing(
    tmp_path, tiny_doc
):
    """--lean: the behavior policy, dataset and model that every stage of the sweep has read
    go in without their payload; the report reads the published lake whole, and a new machine
    that restores it finds the sweep finished (those units not needed, nothing remade)."""
    from test_sweep import write_sweep

    path, work = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n"), tmp_path / "work"
    assert _cli("sweep", "run", str(path), "--lake", str(work), "-q").exit_code == 0
    results = tmp_path / "results"
    res = _cli("lake", "publish", str(path), "--lake", str(work), "--to", str(results), "--lean")
    assert res.exit_code == 0, res.output
    dst = Lake(results)
    by_stage = {a.manifest["inputs"]["stage"]: a for a in dst.list()}
    assert set(by_stage) == {"behavior", "collect", "train", "adapt", "evaluate"}
    for stage in ("behavior", "collect", "train"):  # the policy, the transitions, the weights
        assert not_published(by_stage[stage].manifest), stage
    for stage in ("adapt", "evaluate"):
        assert not not_published(by_stage[stage].manifest), stage
    report = _cli("report", str(path), "--lake", str(results), "--out", str(tmp_path / "r"))
    assert report.exit_code == 0, report.output
    res = _cli("lake", "restore", "--from", str(results), "--lake", str(tmp_path / "second"))
    assert res.exit_code == 0, res.output

    def spent(lake, *published):
        cmd = ["sweep", "plan", str(path), "--lake", str(lake), *published, "--json"]
        doc = json.loads(_cli(*cmd).stdout)
        return doc["spent_units"]["timed"], doc["spent_cpu_seconds"]

    # the CPU time spent travels in the manifests, payload or not: the plan reads it there
    assert spent(work)[0] == 5
    assert spent(tmp_path / "second", "--published", str(results)) == spent(work)
    assert spent(tmp_path / "second")[0] == 2  # without it: only what was restored
    cmd = ["sweep", "run", str(path), "--lake", str(tmp_path / "second"), "--json", "-q"]
    doc = json.loads(_cli(*cmd).stdout)
    assert doc["units"]["done"] == 0 and doc["units"]["not_needed"] == 3  # behavior, data, model
    assert all(c["state"] == "done" for c in doc["cells"])
    # `pldmm run` of the cell's pipeline follows the same rule: nothing is remade ...
    toml = _pipeline_file(tmp_path, tiny_doc)
    cmd = ["run", str(toml), "--lake", str(tmp_path / "second"), "--json", "-q"]
    ran = _cli(*cmd)
    assert ran.exit_code == 0, ran.output
    stages = json.loads(ran.stdout)["stages"]
    assert {s for s, o in stages.items() if o.get("not_needed")} == {"behavior", "collect", "train"}
    assert all(o["cached"] for s, o in stages.items() if not o.get("not_needed"))
    # ... until a stage that reads the model is redone: then the model is remade first
    ran = _cli(*cmd, "--force", "evaluate")
    assert ran.exit_code == 0, ran.output
    stages = json.loads(ran.stdout)["stages"]
    assert not any(o.get("not_needed") for o in stages.values())
    assert not stages["train"]["cached"] and not stages["evaluate"]["cached"]
    assert stages["adapt"]["cached"]


def test_a_lean_publish_leaves_out_what_is_cheap_to_remake_and_the_next_machine_remakes_it(
    tmp_path, tiny_doc
):
    """--lean also leaves out the payload of a policy or dataset made in minutes
    (LEAN_REMAKE_S) that a cell not run yet still reads; the next machine's sweep remakes it,
    the same artifact byte for byte (its published readers' lineage holds), and finishes,
    remaking nothing else that was published."""
    from test_sweep import write_sweep

    first = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n", name="first")
    both = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0, 1]\n", name="both")
    work, results, second = tmp_path / "work", tmp_path / "results", tmp_path / "second"
    assert _cli("sweep", "run", str(first), "--lake", str(work), "-q").exit_code == 0
    res = _cli("lake", "publish", str(both), "--lake", str(work), "--to", str(results), "--lean")
    assert res.exit_code == 0, res.output
    by_stage = {a.manifest["inputs"]["stage"]: a for a in Lake(results).list()}
    for stage in ("behavior", "collect"):  # seed 1 still reads them, but they take seconds
        assert not_published(by_stage[stage].manifest), stage
    assert _cli("lake", "restore", "--from", str(results), "--lake", str(second)).exit_code == 0
    cmd = ["sweep", "run", str(both), "--lake", str(second), "--published", str(results)]
    ran = _cli(*cmd, "--json", "-q")
    assert ran.exit_code == 0, ran.output
    doc = json.loads(ran.stdout)
    assert all(c["state"] == "done" for c in doc["cells"])
    assert doc["units"]["done"] == 5  # behavior and collect again, seed 1's train, adapt, evaluate
    again = Lake(second)
    for stage in ("behavior", "collect"):
        k = by_stage[stage]
        assert again.get(k.kind, k.key).digest == k.digest, stage  # the same artifact
        assert not not_published(again.get(k.kind, k.key).manifest)  # whole, this time


def test_what_is_cheap_to_remake_counts_its_lineage_and_only_honest_timings(source):
    """A dataset's remake cost includes the behavior policy it is made from (a remake may need
    it first); a manifest that cannot say what a remake costs (resumed, or from before the
    flag; made off the CPU; a lineage that is missing or loops) is never cheap."""
    from pldmm.engine.evidence import LEAN_REMAKE_S, cheap_to_remake, remake_seconds

    lake = Lake(source)
    by_stage = {a.manifest["inputs"]["stage"]: a for a in lake.list()}
    data, policy = by_stage["collect"], by_stage["behavior"]
    own = data.manifest["timing"]["cpu_seconds"]
    total = remake_seconds(lake, data)
    assert total == pytest.approx(own + policy.manifest["timing"]["cpu_seconds"])
    assert cheap_to_remake(lake, data) and not cheap_to_remake(lake, by_stage["evaluate"])

    def edit(artifact, change):
        path = artifact.path / MANIFEST
        manifest = json.loads(path.read_text())
        change(manifest)
        path.write_text(json.dumps(manifest))
        return Lake(source).get(artifact.kind, artifact.key)

    slow = edit(policy, lambda m: m["timing"].update(cpu_seconds=LEAN_REMAKE_S))
    assert not cheap_to_remake(lake, Lake(source).get(data.kind, data.key))  # its policy's cost
    edit(slow, lambda m: m["timing"].update(cpu_seconds=1.0))
    for change in (
        lambda m: m["timing"].pop("partial"),  # before the flag: maybe a resumed run
        lambda m: m["timing"].update(partial=True),
        lambda m: m["provenance"]["machine"].update(device="cuda:0"),
        lambda m: m["upstream_manifests"].update({f"{data.kind}/{data.key}": "x"}),  # a loop
        lambda m: m["upstream_manifests"].update({"policies/" + "0" * 24: "x"}),  # missing
    ):
        original = json.loads((data.path / MANIFEST).read_text())
        assert not cheap_to_remake(lake, edit(data, change))
        (data.path / MANIFEST).write_text(json.dumps(original))
    assert cheap_to_remake(lake, Lake(source).get(data.kind, data.key))


def test_a_sweep_restored_from_a_partial_publish_remakes_nothing_with_published(tmp_path, tiny_doc):
    """Where the size rule left even the products' payload out (HalfCheetah's evaluate error
    files), restore skips those artifacts; `sweep run --published results` counts them as
    made, and remakes nothing, while without it the sweep makes them again."""
    from test_sweep import write_sweep

    path, work = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n"), tmp_path / "work"
    assert _cli("sweep", "run", str(path), "--lake", str(work), "-q").exit_code == 0
    results = tmp_path / "results"
    args = ["--lake", str(work), "--to", str(results), "--max-file-mb", "0"]
    assert _cli("lake", "publish", str(path), *args).exit_code == 0
    assert any(not_published(a.manifest) for a in Lake(results).list("evals"))
    assert (
        _cli("lake", "restore", "--from", str(results), "--lake", str(tmp_path / "w")).exit_code
        == 0
    )
    held = ["--lake", str(tmp_path / "w"), "--published", str(results)]
    plan = json.loads(_cli("sweep", "plan", str(path), *held, "--json").stdout)
    assert plan["units"]["missing"] == 0 and plan["units"]["published"] >= 1, plan["units"]
    doc = json.loads(_cli("sweep", "run", str(path), *held, "--json", "-q").stdout)
    assert doc["units"]["done"] == 0 and all(c["state"] == "done" for c in doc["cells"])
    status = json.loads(_cli("sweep", "status", str(path), *held, "--json").stdout)
    assert status["counts"]["done"] == 1
    bad = _cli("sweep", "plan", str(path), "--lake", str(tmp_path / "w"), "--published", str(work))
    assert bad.exit_code == 2 and "is not a published lake" in bad.output
    doc = json.loads(_cli("sweep", "run", str(path), "--lake", str(tmp_path / "w"), "--json",
                          "-q").stdout)  # fmt: skip
    assert doc["units"]["done"] >= 1  # without it, the sweep makes them again
