"""The stage cache, atomic commits and resumable training, on the tiny pipeline."""

import json
import math
import shutil

import pytest
import torch
from conftest import InterruptTraining, StopAfter
from gymnasium.utils.env_checker import check_env

from pldmm.engine.cache import KINDS, plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.errors import MissingArtifactError
from pldmm.lake.store import MANIFEST, Lake
from pldmm.stages import load_model, load_personalized, load_split, make_context, run_stage
from pldmm_offline.adaptation import PersonalizedEnv
from pldmm_offline.families import get_family
from pldmm_offline.methods.ablations import ORACLE


def test_tiny_run_has_five_finite_results(tiny_run):
    _, _, result = tiny_run
    doc = result.to_json()
    assert set(doc["stages"]) == {"behavior", "collect", "train", "adapt", "evaluate"}
    assert [r["param"] for r in doc["results"]] == [3, 7, 10, 13, 18]
    for r in doc["results"]:
        for field in ("prediction_error", "mpc_return"):
            assert math.isfinite(r[field]["mean"]) and math.isfinite(r[field]["std"])
    # that the MPC return is a planner's (beats random actions): tests/test_mpc_return.py
    lake = tiny_run[0]
    for stage, outcome in result.stages.items():  # each stage's manifest records peak memory
        timing = lake.get(KINDS[stage], outcome.key).manifest["timing"]
        assert timing["peak_rss_mib"] > 50  # a Python process with torch holds more than this


def test_rerun_is_all_cached(tiny_run):
    lake, spec, first = tiny_run
    ctx = make_context(lake, spec, Reporter(enabled=False))
    for stage, outcome in first.stages.items():
        again = run_stage(ctx, stage)
        assert again.cached and again.key == outcome.key


def test_key_changes_with_config_and_with_upstream(tiny_doc):
    base = plan(spec_from_dict(tiny_doc))
    tiny_doc["train"]["steps"] = 21
    more_steps = plan(spec_from_dict(tiny_doc))
    assert more_steps["train"].key != base["train"].key
    assert more_steps["collect"].key == base["collect"].key
    # an upstream change (behavior budget) moves every downstream key
    tiny_doc["behavior"]["timesteps"] = 301
    other = plan(spec_from_dict(tiny_doc))
    for stage in ("behavior", "collect", "train", "adapt", "evaluate"):
        assert other[stage].key != more_steps[stage].key


def test_config_change_misses_the_cache(tiny_run, tiny_doc):
    lake, _, first = tiny_run
    tiny_doc["evaluate"]["horizon"] = 2
    ctx = make_context(lake, spec_from_dict(tiny_doc), Reporter(enabled=False))
    assert run_stage(ctx, "adapt").cached
    outcome = run_stage(ctx, "evaluate")
    assert not outcome.cached and outcome.key != first.stages["evaluate"].key


def test_exception_mid_write_commits_nothing(tmp_path):
    lake = Lake(tmp_path / "lake")
    with pytest.raises(RuntimeError):
        with lake.commit("models", "ab" * 12, {"x": 1}) as w:
            w.file("half.bin").write_bytes(b"partial")
            raise RuntimeError("killed")
    assert not lake.exists("models", "ab" * 12)
    assert list((tmp_path / "lake" / "models").iterdir()) == []


def test_second_commit_of_the_same_key_keeps_the_first(tmp_path):
    lake = Lake(tmp_path / "lake")
    for content in (b"first", b"second"):
        with lake.commit("evals", "cd" * 12, {}) as w:
            w.file("x").write_bytes(content)
    assert lake.get("evals", "cd" * 12).file("x").read_bytes() == b"first"


def test_missing_upstream_is_a_clear_error(tmp_path, tiny_doc):
    lake = Lake(tmp_path / "lake")
    ctx = make_context(lake, spec_from_dict(tiny_doc), Reporter(enabled=False))
    with pytest.raises(MissingArtifactError, match="run `pldmm collect`"):
        run_stage(ctx, "train")
    assert not (tmp_path / "lake" / "models").exists()


def test_train_resumes_from_its_checkpoint(tiny_run, tiny_doc, tmp_path):
    lake, spec, first = tiny_run
    # an identical pipeline in a fresh lake that shares the upstream artifacts
    fresh = Lake(tmp_path / "lake")
    for stage in ("behavior", "collect"):
        k = plan(spec)[stage]
        src = lake.get(k.kind, k.key).path
        (fresh.root / k.kind).mkdir(exist_ok=True)
        shutil.copytree(src, fresh.root / k.kind / k.key)
    interrupted = InterruptTraining(at=15)  # after the checkpoint at step 10
    ctx = make_context(fresh, spec, interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_stage(ctx, "train")
    k = ctx.keys["train"]
    assert not fresh.exists(k.kind, k.key)
    assert not any(p.name.startswith(".tmp") for p in (fresh.root / "models").iterdir())
    assert (fresh.root / "_work" / "models" / k.key / "checkpoint.json").is_file()  # lake.work
    resumed = InterruptTraining(at=None)
    outcome = run_stage(make_context(fresh, spec, resumed), "train")
    assert resumed.first_update == 10 and not outcome.cached
    assert (fresh.root / "models" / k.key / MANIFEST).is_file()
    assert not (fresh.root / "_work" / "models" / k.key).exists()
    # the resumed run's time is not the whole training's: the estimator learns nothing from it
    assert fresh.get(k.kind, k.key).manifest["timing"]["partial"] is True
    assert lake.get(k.kind, k.key).manifest["timing"]["partial"] is False
    from pldmm.engine.estimate import RateBook

    units = {k.key: ("train", k.kind, spec)}
    assert RateBook.from_lake(fresh, units).samples == []
    assert len(RateBook.from_lake(lake, units).samples) == 1
    # resuming reproduces the uninterrupted run's weights
    a = torch.load(fresh.get(k.kind, k.key).file("model.pt"), weights_only=True)
    b = torch.load(lake.get(k.kind, k.key).file("model.pt"), weights_only=True)
    for name in a:
        torch.testing.assert_close(a[name], b[name])


def test_personalized_env_passes_the_gymnasium_checker(tiny_run):
    lake, spec, _ = tiny_run
    ctx = make_context(lake, spec, Reporter(enabled=False))
    pm = load_personalized(ctx)["test-01"]
    fam = get_family("cartpole_force")
    real = fam.env(fam.test_tasks[1])
    env = PersonalizedEnv(pm, fam, real.observation_space, real.action_space)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert any((obs == s.numpy()).all() for s in pm.initial_states)
    assert load_model(ctx)[1].cfg.latent_dim == 4


def test_collect_resumes_at_the_first_missing_task(tiny_run, tmp_path):
    lake, spec, first = tiny_run
    fresh = Lake(tmp_path / "lake")
    k = plan(spec)["behavior"]
    shutil.copytree(lake.get(k.kind, k.key).path, fresh.root / k.kind / k.key)
    with pytest.raises(KeyboardInterrupt):
        run_stage(make_context(fresh, spec, StopAfter(after=3)), "collect")
    key = plan(spec)["collect"].key
    units = sorted(p.name for p in (fresh.root / "_work" / "datasets" / key).iterdir())
    assert units == ["train-00", "train-01", "train-02"]
    run_stage(make_context(fresh, spec, StopAfter(after=None)), "collect")
    assert not (fresh.root / "_work" / "datasets" / key).exists()
    # the resumed dataset is the uninterrupted one, file for file
    a = fresh.get("datasets", key).manifest["files"]
    b = lake.get("datasets", key).manifest["files"]
    assert a == b


def test_replay_mode_keeps_each_tasks_own_training_experience(tmp_path, tiny_doc):
    """B.2.2: a policy per task, its experience as the data; no nominal behavior stage."""
    tiny_doc["collect"]["mode"] = "replay"
    spec = spec_from_dict(tiny_doc)
    keys = plan(spec)
    assert "behavior" not in keys and keys["collect"].inputs["upstream"] == {}
    lake = Lake(tmp_path / "lake")
    ctx = make_context(lake, spec, Reporter(enabled=False))
    run_stage(ctx, "collect")
    art = lake.get("datasets", keys["collect"].key)
    doc = json.loads(art.file("tasks.json").read_text())
    assert doc["provenance"]["quality"] == "replay"
    train = [t for t in doc["tasks"] if t["split"] == "train"]
    assert len(train) == 5 and all(t["episodes"] == 4 for t in train)
    for _, data in load_split(ctx, "test"):
        assert data.num_episodes == 2  # validated: every episode chains


@pytest.mark.parametrize("encoder", ["mlp", "oracle", "onehot", "supervised"])
def test_task_inference_switches_run_from_a_pipeline(tmp_path, tiny_doc, encoder):
    from pldmm.engine.runner import run_pipeline

    tiny_doc["model"]["encoder"] = encoder
    if encoder == "onehot":
        with pytest.raises(PipelineError, match="needs latent_dim >= 5"):
            spec_from_dict(tiny_doc)
        tiny_doc["model"]["latent_dim"] = 5
    spec = spec_from_dict(tiny_doc)
    if encoder == "oracle":
        assert spec.model.latent_dim == 1  # the one parameter, force
    result = run_pipeline(spec, Lake(tmp_path / "lake"), reporter=Reporter(enabled=False))
    assert all(math.isfinite(r["prediction_error"]["mean"]) for r in result.results)


def test_oracle_is_reported_next_to_pldmm_by_evaluate(tmp_path, tiny_doc):
    """[oracle]: its own model artifact, and evaluate's rows gain the oracle's errors."""
    from pldmm.engine.runner import run_pipeline

    tiny_doc["oracle"] = {"steps": 15, "mpc": False}
    spec = spec_from_dict(tiny_doc)
    keys = plan(spec)
    assert keys["evaluate"].inputs["upstream"]["oracle"] == keys["oracle"].key
    assert keys["train"].key == plan(spec_from_dict({**tiny_doc, "oracle": {}}))["train"].key
    lake = Lake(tmp_path / "lake")
    result = run_pipeline(spec, lake, reporter=Reporter(enabled=False))
    ctx = make_context(lake, spec, Reporter(enabled=False))
    method, oracle = load_model(ctx, "oracle")
    assert method is ORACLE and oracle.cfg.latent_dim == 1
    assert json.loads(lake.get("models", keys["oracle"].key).file("history.json").read_text())
    for row in result.to_json()["results"]:
        o = row["oracle"]
        assert math.isfinite(o["prediction_error"]["mean"]) and "mpc_return" not in o
    # a stage without its table is refused with the way to enable it
    del tiny_doc["oracle"]
    ctx = make_context(lake, spec_from_dict(tiny_doc), Reporter(enabled=False))
    with pytest.raises(PipelineError, match=r"add a \[oracle\] table"):
        run_stage(ctx, "oracle")


def test_random_data_needs_no_behavior_policy(tmp_path, tiny_doc):
    tiny_doc["collect"]["quality"] = "random"
    spec = spec_from_dict(tiny_doc)
    keys = plan(spec)
    assert "behavior" not in keys and keys["collect"].inputs["upstream"] == {}
    lake = Lake(tmp_path / "lake")
    ctx = make_context(lake, spec, Reporter(enabled=False))
    run_stage(ctx, "collect")  # no behavior artifact in the lake
    doc = json.loads(lake.get("datasets", keys["collect"].key).file("tasks.json").read_text())
    assert doc["provenance"]["epsilon"] == 1.0
    assert doc["provenance"]["behavior"] == {"mode": "uniform random"}
    with pytest.raises(PipelineError, match="random data needs no behavior policy"):
        run_stage(ctx, "behavior")


def test_a_baseline_that_needs_its_own_data_gets_its_own_collect(tmp_path, tiny_doc):
    """PerSim (§5.2) trains on 100 tasks evenly spaced over the training range, one trajectory
    each: a collect stage of its own; PerSim-M shares the pipeline's collect; both adapt to and
    are evaluated on the pipeline's test tasks."""
    from pldmm.engine.runner import run_pipeline

    tiny_doc["baselines"] = {"methods": ["persim", "persim_m"], "steps": 10, "mpc": False}
    spec = spec_from_dict(tiny_doc)
    keys = plan(spec)
    assert keys["train:persim"].inputs["upstream"] == {"collect:persim": keys["collect:persim"].key}
    assert keys["train:persim_m"].inputs["upstream"] == {"collect": keys["collect"].key}
    assert keys["adapt:persim"].inputs["upstream"]["collect"] == keys["collect"].key
    lake = Lake(tmp_path / "lake")
    result = run_pipeline(spec, lake, reporter=Reporter(enabled=False))
    own = lake.get("datasets", keys["collect:persim"].key)
    tasks = json.loads(own.file("tasks.json").read_text())["tasks"]
    lo, hi = get_family("cartpole_force").train_range["force"]
    forces = [t["params"]["force"] for t in tasks]
    assert len(tasks) == 100 and {t["split"] for t in tasks} == {"train"}
    assert forces[0] == lo and forces[-1] == hi and all(t["episodes"] == 1 for t in tasks)
    for row in result.results:
        for b in row["baselines"].values():
            assert math.isfinite(b["prediction_error"]["mean"]) and "mpc_return" not in b


def test_a_long_log_line_stays_one_line(capsys):
    """A batch job's log is read with grep: the reporter never wraps a message (rich would at
    80 columns on a non-terminal), nor a progress line."""
    message = "[12/233] train:mlp started (" + "setting=cartpole_force," * 8 + "seed=4)"
    Reporter().log(message)
    assert capsys.readouterr().err == message + "\n"
    with Reporter(log_interval=0.0).bar("train: " + "x" * 120, 10) as bar:
        bar.update(5)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("train: " + "x" * 120 + ": 5/10 (50%) ")
    with Reporter(log_interval=3600.0).bar("collect", 4) as bar:  # no line before the end
        bar.update(4)
    assert capsys.readouterr().err.startswith("collect: 4/4 (100%) ")
