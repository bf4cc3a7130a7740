"""The evaluate stage: stored per-step errors, the ceiling row, resuming per task and repeat."""

import json
import shutil

import numpy as np
import pytest
from conftest import StopAfter

from pldmm.engine.cache import plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.durable import file_entry
from pldmm.lake.store import Lake
from pldmm.report.metrics import artifact_readings, fit_to_paper, paper_rows
from pldmm.stages import make_context, run_stage
from pldmm_offline.metrics import READINGS


def _evaluate_artifact(lake, spec):
    k = plan(spec)["evaluate"]
    return lake.get(k.kind, k.key)


def test_stored_per_step_errors_reproduce_the_reported_summaries(tiny_run):
    lake, spec, _ = tiny_run
    art = _evaluate_artifact(lake, spec)
    rows = {r["task_id"]: r for r in json.loads(art.file("results.json").read_text())}
    entries = artifact_readings(art)
    assert sorted(e["task_id"] for e in entries) == sorted(rows)
    for e in entries:
        row = rows[e["task_id"]]
        for reported, reading in (
            ("prediction_error", "raw-mse-accumulated-full"),
            ("prediction_error_per_step", "raw-mse-per_step-full"),
        ):
            got, want = e["readings"][reading], row[reported]
            np.testing.assert_allclose(
                [got["mean"], got["std"]], [want["mean"], want["std"]], rtol=1e-5
            )
        assert e["episodes"] == spec.evaluate.prediction_repeats
    with np.load(art.file("errors/test-00-pldmm-random.npz")) as z:
        sq, lengths, std = z["squared"], z["lengths"], z["obs_std"]
    assert sq.shape == (3, int(lengths.max()), 4) and (sq >= 0).all()
    assert all((sq[i, n:] == 0).all() for i, n in enumerate(lengths))  # zero past the end
    # normalized readings divide each dimension by the training data's variance
    norm = READINGS["normalized-mse-accumulated-full"].values(sq, lengths, std)
    np.testing.assert_allclose(norm, (sq / std**2).mean(axis=2).sum(axis=1), rtol=1e-6)
    first = READINGS["raw-rmse-per_step-first50"].values(sq, lengths, std)
    by_hand = [np.sqrt(sq[i, : min(n, 50)].mean(axis=1)).mean() for i, n in enumerate(lengths)]
    np.testing.assert_allclose(first, by_hand, rtol=1e-6)


def test_fit_to_the_papers_rows(tmp_path):
    csv = tmp_path / "pe.csv"
    csv.write_text(
        "setting,data,method,dynamic_index,param,mean,std\n"
        "cartpole_force,eps20,pldmm,1,3.0,1.0,0.1\n"
        "cartpole_force,eps20,pldmm,2,7.0,10.0,0.1\n"
        "cartpole_force,random,pldmm,1,3.0,5.0,0.1\n"
    )
    rows = paper_rows("cartpole_force", "eps20", "pldmm", csv)
    assert [r["index"] for r in rows] == [1, 2]
    flat = {"mean": 100.0, "std": 0.0, "nonfinite": 0}
    entries = [{"task_id": f"test-0{i}", "readings": {n: flat for n in READINGS}} for i in range(2)]
    fit = fit_to_paper(entries, rows)["raw-mse-accumulated-full"]
    assert fit == {"log10_ratio": 1.5, "abs_log10_ratio": 1.5, "tasks": 2}
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(PipelineError, match="lacks the columns"):
        paper_rows("cartpole_force", "eps20", "pldmm", tmp_path / "bad.csv")
    packaged = paper_rows("cartpole_force", "eps20", "pldmm")  # Table 10, as printed
    assert [r["index"] for r in packaged] == [1, 2, 3, 4, 5] and packaged[0]["param"] == 3.0


def test_evaluate_resumes_per_task_and_repeat_with_the_ceiling(tiny_run, tiny_doc, tmp_path):
    lake, spec, _ = tiny_run
    batched = json.loads(_evaluate_artifact(lake, spec).file("results.json").read_text())
    tiny_doc["evaluate"]["ceiling"] = True
    spec = spec_from_dict(tiny_doc)
    fresh = Lake(tmp_path / "lake")
    for stage in ("behavior", "collect", "train", "adapt"):
        k = plan(spec)[stage]
        shutil.copytree(lake.get(k.kind, k.key).path, fresh.root / k.kind / k.key)
    k = plan(spec)["evaluate"]
    with pytest.raises(KeyboardInterrupt):  # killed after PLDMM's batch, before the ceiling's
        run_stage(make_context(fresh, spec, StopAfter(after=1)), "evaluate")
    shelves = fresh.root / "_units" / k.kind  # each method's units, by what decides them
    tasks = [f"test-0{i}" for i in range(5)]
    for tid in tasks:  # every test task's units of the first batch, none of the ceiling's
        units = shelves.glob(f"*/{tid}/*")
        assert sorted(p.name for p in units if p.suffix != ".seal") == [
            "pldmm-errors-random.npz",
            "pldmm-mpc-r0.json",
            "pldmm-mpc-r1.json",
        ]
    # a finished unit is used as it is: mark one repeat and find the mark in the results
    _mark(_unit(shelves, "test-00/pldmm-mpc-r1.json"))
    # units lost to the kill are redone alone, and give what they gave in the whole batch
    for lost in ("test-01/pldmm-mpc-r1.json", "test-03/pldmm-errors-random.npz"):
        unit = _unit(shelves, lost)
        unit.unlink()
        unit.with_name(unit.name + ".seal").unlink()
    run_stage(make_context(fresh, spec, StopAfter(after=None)), "evaluate")
    assert not (fresh.root / "_work" / k.kind / k.key).exists()
    assert _unit(shelves, "test-04/ceiling-mpc-r1.json").is_file()  # kept for the next run
    rows = json.loads(fresh.get(k.kind, k.key).file("results.json").read_text())
    assert rows[0]["mpc_returns"][1] == [123.0, 123.0]
    assert rows[1]["mpc_returns"] == batched[1]["mpc_returns"]  # random shooting: exactly
    for row, whole in zip(rows, batched):
        for field in ("prediction_error", "prediction_error_per_step"):
            np.testing.assert_allclose(row[field]["mean"], whole[field]["mean"], rtol=1e-5)
    for r in rows:  # the ceiling row has the fields of mpc_return; true CartPole dynamics
        assert set(r["ceiling_return"]) == set(r["mpc_return"])
        assert r["ceiling_nonfinite_candidates"] == 0
        assert np.array(r["ceiling_returns"]).shape == (2, 2)
    speed = fresh.get(k.kind, k.key).metrics["planning_speed"]
    assert speed["test-00-ceiling"]["actions"] > 0


def _kind_key(spec):
    k = plan(spec)["evaluate"]
    return k.kind, k.key


def _unit(shelves, name):
    """The one shelved unit file ``name`` (``task/unit``) under ``shelves``."""
    (path,) = shelves.glob(f"*/{name}")
    return path


def _mark(unit, returns=(123.0, 123.0)):
    """Overwrite an MPC unit's returns (resealed: units are sealed by their hash,
    pldmm.lake.work)."""
    unit.write_text(json.dumps(json.loads(unit.read_text()) | {"returns": list(returns)}))
    unit.with_name(unit.name + ".seal").write_text(json.dumps(file_entry(unit)))


def test_a_run_that_adds_a_method_or_repeats_reuses_the_shelved_units(tiny_run, tiny_doc, tmp_path):
    lake, spec, _ = tiny_run
    fresh = Lake(tmp_path / "lake")
    for stage in ("behavior", "collect", "train", "adapt"):
        k = plan(spec)[stage]
        shutil.copytree(lake.get(k.kind, k.key).path, fresh.root / k.kind / k.key)
    run_stage(make_context(fresh, spec, Reporter(enabled=False)), "evaluate")  # the first run
    first = json.loads(_evaluate_artifact(fresh, spec).file("results.json").read_text())
    assert fresh.get(*_kind_key(spec)).manifest["timing"]["partial"] is False
    shelves = fresh.root / "_units" / plan(spec)["evaluate"].kind
    _mark(_unit(shelves, "test-02/pldmm-mpc-r1.json"))
    # one more repeat, the ceiling and the oracle: a new evaluate key, PLDMM's units reused
    tiny_doc["evaluate"] |= {"mpc_repeats": 3, "ceiling": True}
    tiny_doc["oracle"] = {"mpc": True}
    grown = spec_from_dict(tiny_doc)
    k = plan(grown)["evaluate"]
    assert k.key != plan(spec)["evaluate"].key
    run = make_context(fresh, grown, Reporter(enabled=False))
    run_stage(run, "oracle")
    run_stage(run, "evaluate")
    rows = json.loads(fresh.get(k.kind, k.key).file("results.json").read_text())
    assert rows[2]["mpc_returns"][1] == [123.0, 123.0]  # the marked unit, not recomputed
    assert fresh.get(k.kind, k.key).manifest["timing"]["partial"] is True  # fed by the shelves
    for row, old in zip(rows, first):
        assert len(row["mpc_returns"]) == 3 and row["mpc_returns"][0] == old["mpc_returns"][0]
        assert row["prediction_error"] == old["prediction_error"]
        assert set(row["oracle"]) >= {"mpc_return", "prediction_error"}
        assert len(row["ceiling_returns"]) == 3
    # --force redoes the units instead of reusing them: the mark is gone
    run_stage(make_context(fresh, grown, Reporter(enabled=False)), "evaluate", force=True)
    rows = json.loads(fresh.get(k.kind, k.key).file("results.json").read_text())
    assert rows[2]["mpc_returns"][1] == first[2]["mpc_returns"][1]
    # gc keeps the shelves unless asked: they are reusable, not garbage
    assert not [p for p in fresh.garbage(grace=0) if "_units" in p.parts]
    removed = fresh.collect_garbage(grace=0, units=True)
    assert {p.parent for p in removed} == {shelves} and not any(shelves.iterdir())


def test_ceiling_and_behavior_errors_are_checked_when_the_pipeline_loads(tiny_doc):
    doc = {**tiny_doc, "pipeline": {"name": "h", "family": "halfcheetah_mass", "seed": 0}}
    doc["evaluate"] = {"ceiling": True}
    with pytest.raises(PipelineError, match="true dynamics"):
        spec_from_dict(doc)
    tiny_doc["collect"]["quality"] = "random"
    tiny_doc["evaluate"]["behavior_errors"] = True
    with pytest.raises(PipelineError, match="behavior policy"):
        spec_from_dict(tiny_doc)


def test_behavior_errors_use_the_behavior_policys_actions(tiny_run, tiny_doc, tmp_path):
    lake, spec, _ = tiny_run
    tiny_doc["evaluate"] |= {"behavior_errors": True, "mpc_episodes": 0}
    spec = spec_from_dict(tiny_doc)
    assert "behavior" in plan(spec)["evaluate"].inputs["upstream"]
    run_stage(make_context(lake, spec, Reporter(enabled=False)), "evaluate")
    art = _evaluate_artifact(lake, spec)
    row = json.loads(art.file("results.json").read_text())[0]
    assert set(row) >= {"prediction_error_behavior", "prediction_error_per_step_behavior"}
    assert "mpc_return" not in row
    kinds = {(e["model"], e["actions"]) for e in artifact_readings(art)}
    assert kinds == {("pldmm", "random"), ("pldmm", "behavior")}


def test_metrics_command_prints_every_reading(tiny_run, tmp_path):
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    lake, spec, _ = tiny_run
    art = _evaluate_artifact(lake, spec)
    csv = tmp_path / "pe.csv"
    csv.write_text(
        "setting,data,method,dynamic_index,param,mean,std\n"
        + "".join(f"cartpole_force,eps20,pldmm,{i},{p},0.5,0.1\n" for i, p in enumerate([3, 7], 1))
    )
    runner = CliRunner()
    r = runner.invoke(
        app, ["metrics", art.key[:10], "--lake", str(lake.root), "--paper", str(csv), "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["family"] == "cartpole_force" and doc["quality"] == "eps20"
    assert len(doc["entries"]) == 5 and set(doc["entries"][0]["readings"]) == set(READINGS)
    assert doc["fit"]["raw-mse-per_step-full"]["tasks"] == 2
    table = runner.invoke(app, ["metrics", art.key, "--lake", str(lake.root)])
    assert table.exit_code == 0 and "normalized-rmse-accumulated-first50" in table.stdout
    assert "paper (pldmm)" in table.stdout  # the packaged Table 10 beside ours
    bad = runner.invoke(app, ["metrics", "f" * 24, "--lake", str(lake.root)])
    assert bad.exit_code == 2 and "error:" in bad.stderr


class KillAtLog(Reporter):
    """Raises KeyboardInterrupt (a killed job) at the first log line containing ``text``."""

    def __init__(self, text):
        super().__init__(enabled=False)
        self.text = text

    def log(self, message):
        if self.text in message:
            raise KeyboardInterrupt


def test_mpc_batches_commit_as_they_end_and_batch_units_is_no_part_of_the_key(
    tiny_run, tiny_doc, tmp_path
):
    lake, spec, _ = tiny_run
    whole = json.loads(_evaluate_artifact(lake, spec).file("results.json").read_text())
    tiny_doc["evaluate"]["batch_units"] = 3
    small = spec_from_dict(tiny_doc)
    assert plan(small) == plan(spec)  # an execution setting: the same keys, the same artifact
    fresh = Lake(tmp_path / "lake")
    for stage in ("behavior", "collect", "train", "adapt"):
        k = plan(spec)[stage]
        shutil.copytree(lake.get(k.kind, k.key).path, fresh.root / k.kind / k.key)
    with pytest.raises(KeyboardInterrupt):  # killed as the first MPC batch is committed
        run_stage(make_context(fresh, small, KillAtLog("MPC batch 1/")), "evaluate")
    k = plan(spec)["evaluate"]
    shelves = fresh.root / "_units" / k.kind
    mpc = sorted(str(p.relative_to(p.parents[1])) for p in shelves.glob("*/*/pldmm-mpc-r*.json"))
    # 5 tasks x 2 repeats in batches of 3, repeat-major: the first batch is repeat 0 of tasks 0-2
    assert mpc == [f"test-0{j}/pldmm-mpc-r0.json" for j in range(3)]
    tiny_doc["evaluate"]["batch_units"] = 1  # the rest one unit at a time
    run_stage(make_context(fresh, spec_from_dict(tiny_doc), Reporter(enabled=False)), "evaluate")
    rows = json.loads(fresh.get(k.kind, k.key).file("results.json").read_text())
    assert [r["mpc_returns"] for r in rows] == [r["mpc_returns"] for r in whole]


def test_bench_plan_times_a_pipelines_trained_model_with_and_without_compaction(
    tiny_run, tiny_doc, tmp_path
):
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    lake, _, _ = tiny_run
    toml = "".join(  # the tiny pipeline as a file (its values are TOML as JSON writes them)
        f"[{section}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items())
        for section, table in tiny_doc.items()
    )
    (tmp_path / "tiny.toml").write_text(toml)
    args = ["bench", "plan", "--pipeline", str(tmp_path / "tiny.toml"), "--lake", str(lake.root)]
    r = CliRunner().invoke(app, [*args, "--episodes", "2", "--calls", "1", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["setting"] == "cartpole_force" and doc["candidates"] == 8
    assert doc["members"] == tiny_doc["collect"]["test_trajectories"]  # the adapted model's K
    assert doc["model_cpu_s_per_action"] > 0 and doc["model_uncompacted_cpu_s_per_action"] > 0
    assert doc["compaction_speedup"] > 0
    empty = CliRunner().invoke(app, [*args[:4], "--lake", str(tmp_path / "none"), "--json"])
    assert empty.exit_code == 2 and "error:" in empty.stderr  # no lake there: one line


def test_lake_gc_lists_the_shelves_only_when_asked(tiny_run):
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    lake, _, _ = tiny_run
    shelves = sorted((lake.root / "_units" / "evals").iterdir())
    assert shelves  # the tiny run's evaluate shelved its units
    args = ["lake", "gc", "--lake", str(lake.root), "--dry-run", "--grace", "0"]
    plain = CliRunner().invoke(app, args)
    assert plain.exit_code == 0 and "_units" not in plain.stdout
    asked = CliRunner().invoke(app, [*args, "--units"])
    assert asked.exit_code == 0
    assert all(f"would remove _units/evals/{p.name}" in asked.stdout for p in shelves)
    assert all(p.is_dir() for p in shelves)  # a dry run removes nothing
