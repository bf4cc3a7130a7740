"""The pldmm CLI through Typer's CliRunner: help, a tiny run, and bad input (exit code 2)."""

import json
import math
import tomllib

import numpy as np
import pytest
import torch
from conftest import TINY_COMBO
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.cli.common import out
from pldmm.lake.store import Lake

runner = CliRunner()


def toml_value(v):
    if isinstance(v, dict):  # an inline table
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


def write_pipeline(path, doc):
    lines = []
    for section, table in doc.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n")
    tomllib.loads(path.read_text())  # the helper itself must write valid TOML
    return str(path)


def test_help_lists_every_stage():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("run", "behavior", "collect", "train", "adapt", "evaluate", "families"):
        assert command in result.output


def test_tiny_run_end_to_end_json_then_cached(tmp_path, tiny_doc):
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    lake = str(tmp_path / "lake")
    first = runner.invoke(app, ["run", pipe, "--lake", lake, "--json", "-q"])
    assert first.exit_code == 0, first.output
    doc = json.loads(first.stdout)
    assert len(doc["results"]) == 5
    assert all(math.isfinite(r["prediction_error"]["mean"]) for r in doc["results"])
    assert not any(s["cached"] for s in doc["stages"].values())
    second = json.loads(runner.invoke(app, ["run", pipe, "--lake", lake, "--json", "-q"]).stdout)
    assert all(s["cached"] for s in second["stages"].values())
    assert second["results"] == doc["results"]
    forced = runner.invoke(app, ["run", pipe, "--lake", lake, "--json", "-q", "--force", "adapt"])
    stages = json.loads(forced.stdout)["stages"]
    assert not stages["adapt"]["cached"] and stages["evaluate"]["cached"]
    table = runner.invoke(app, ["run", pipe, "--lake", lake, "-q"])
    assert table.exit_code == 0 and "outside" in table.stdout
    listing = json.loads(runner.invoke(app, ["lake", "ls", "--lake", lake, "--json"]).stdout)
    assert {r["kind"] for r in listing} == {"policies", "datasets", "models", "adapted", "evals"}


def test_stage_subcommand_runs_one_stage(tmp_path, tiny_doc):
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    result = runner.invoke(app, ["behavior", pipe, "--lake", str(tmp_path / "lake"), "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["stage"] == "behavior"


def test_families_json():
    result = runner.invoke(app, ["families", "--json"])
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    assert rows["cartpole_force"]["test_tasks"][4] == {"force": 18.0}
    cp = rows["cartpole_force"]
    assert cp["gym_id"] == "pldmm/CartPoleForce-v0" and cp["max_episode_steps"] == 200
    assert cp["train_range"] == {"force": [5.0, 15.0]} and cp["nominal"] == {"force": 10.0}
    assert set(rows["point_robot"]["nominal"]) == {"goal_x", "goal_y"}


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["pipeline"].update(family="nope"), "unknown family 'nope'"),
        (lambda d: d["train"].update(stepz=3), "unknown keys ['stepz']"),
        (lambda d: d["train"].update(steps="many"), "expected int"),
        (lambda d: d.update(bogus={"a": 1}), "unknown sections ['bogus']"),
        (lambda d: d["collect"].update(quality="great"), "quality 'great'"),
    ],
)
def test_bad_pipeline_exits_2_and_writes_nothing(tmp_path, tiny_doc, mutate, message):
    mutate(tiny_doc)
    pipe = write_pipeline(tmp_path / "bad.toml", tiny_doc)
    result = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake")])
    assert result.exit_code == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "lake").exists()


def test_malformed_toml_unknown_stage_and_missing_upstream(tmp_path, tiny_doc):
    bad = tmp_path / "bad.toml"
    bad.write_text("[pipeline\nfamily = 1\n")
    lake = str(tmp_path / "lake")
    r = runner.invoke(app, ["run", str(bad), "--lake", lake])
    assert r.exit_code == 2 and "malformed pipeline file" in r.stderr
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    r = runner.invoke(app, ["run", pipe, "--lake", lake, "--force", "fly"])
    assert r.exit_code == 2 and "unknown stage 'fly'" in r.stderr
    r = runner.invoke(app, ["train", pipe, "--lake", lake, "-q"])
    assert r.exit_code == 2 and "missing upstream artifact" in r.stderr
    assert not (tmp_path / "lake" / "models").exists()
    r = runner.invoke(app, ["run", str(tmp_path / "absent.toml"), "--lake", lake])
    assert r.exit_code == 2 and "not found" in r.stderr


def test_a_folder_that_is_not_a_lake_is_refused(tmp_path, tiny_doc):
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("precious")
    r = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "home")])
    assert r.exit_code == 2 and "is not a lake" in r.stderr
    assert [p.name for p in (tmp_path / "home").iterdir()] == ["notes.txt"]


def test_behavior_algo_is_resolved_by_the_action_space(tmp_path, tiny_doc):
    from pldmm.engine.spec import spec_from_dict

    assert spec_from_dict(tiny_doc).behavior.algo == "dqn"
    doc = {"pipeline": {"family": "point_robot"}}
    spec = spec_from_dict(doc)
    assert spec.behavior.algo == "sac" and spec.behavior.hyperparams["learning_starts"] == 1000
    doc["behavior"] = {"algo": "dqn"}
    pipe = write_pipeline(tmp_path / "bad.toml", doc)
    r = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake")])
    assert r.exit_code == 2 and "dqn needs discrete actions" in r.stderr


def test_every_pipeline_file_parses():
    from pathlib import Path

    from pldmm.engine.spec import load_spec

    files = sorted(Path(__file__).resolve().parents[1].joinpath("pipelines").glob("*.toml"))
    names = {f.stem for f in files}
    for setting in ("mountaincar_gravity", "cartpole_force", "halfcheetah_mass", "hopper_param"):
        assert {setting, f"{setting}_quick"} <= names
    for f in files:
        spec = load_spec(f)
        # named by their family, but the demo, the baselines side by side (issues 12 and 16)
        # and the drift pipeline
        assert spec.family in f.stem or f.stem in (
            "quickstart",
            "baselines_quick",
            "omrl_quick",
            "drift_cartpole",  # issue 28 names it
        )


def test_bench_commands_print_their_json_fields():
    train = runner.invoke(
        app, ["bench", "train", "--setting", "point_robot", "--steps", "5", "--json"]
    )
    assert train.exit_code == 0, train.output
    doc = json.loads(train.stdout)
    assert (
        doc["steps_per_s"] > 0 and doc["ratio"] == doc["steps_per_s"] / doc["reference_steps_per_s"]
    )
    assert doc["gflop_per_step"] > 0 and 0 < doc["peak_fraction"]
    assert doc["gflops"] == pytest.approx(doc["steps_per_s"] * doc["gflop_per_step"])
    r = runner.invoke(app, ["bench", "mpc", "--setting", "cartpole_force"])
    assert r.exit_code == 2 and "continuous actions" in r.stderr
    args = ["bench", "evaluate", "--setting", "point_robot", "--steps", "1", "--rounds", "1"]
    r = runner.invoke(app, [*args, "--episodes", "1", "--episodes", "3", "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["variants"]
    assert [(v["episodes"], v["precision"]) for v in rows] == [(1, "fp32"), (3, "fp32")]
    assert [v["tasks"] for v in rows] == [1, 3]  # in flight across test tasks, as evaluate runs
    assert all(v["actions_per_s"] > 0 and 0 < v["peak_fraction"] for v in rows)
    assert all(v["actions_per_cpu_s"] > 0 for v in rows)
    assert rows[1]["speedup_over_first"] == rows[1]["actions_per_s"] / rows[0]["actions_per_s"]
    r = runner.invoke(app, [*args, "--precision", "fp16"])
    assert r.exit_code == 2 and "fp16" in r.stderr
    r = runner.invoke(
        app, ["bench", "collect", "--setting", "cartpole_force", "--trajectories", "2", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["counterpart"] == "CartPole-v1" and doc["counterpart_random_steps_per_s"] > 0
    assert doc["fraction_of_counterpart"] == pytest.approx(
        doc["collect_steps_per_s"] / doc["counterpart_random_steps_per_s"]
    )


def test_bench_methods_times_every_model_stage_of_a_pipeline_on_its_data(tmp_path, tiny_doc):
    """`bench methods`: PLDMM and each [baselines] method's training step on the pipeline's
    own collected data, side by side; bad input is one line before any work."""
    tiny_doc["baselines"] = {"methods": ["vanilla_cadm"]}
    pipe = write_pipeline(tmp_path / "p.toml", tiny_doc)
    lake = ["--lake", str(tmp_path / "lake")]
    bench = ["bench", "methods", pipe, *lake, "--steps", "2"]
    assert runner.invoke(app, ["run", pipe, *lake, "--until", "behavior", "-q"]).exit_code == 0
    r = runner.invoke(app, bench)
    assert r.exit_code != 0 and "pldmm collect" in r.stderr  # no data yet: run collect first
    assert runner.invoke(app, ["run", pipe, *lake, "--until", "collect", "-q"]).exit_code == 0
    r = runner.invoke(app, [*bench, "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["stages"]
    assert [(x["stage"], x["method"]) for x in rows] == [
        ("train", "transformer"),
        ("train:vanilla_cadm", "vanilla_cadm"),
    ]
    assert all(x["cpu_s_per_step"] > 0 and x["steps"] == 2 for x in rows)
    assert rows[0]["ratio_to_first"] == 1.0
    assert rows[1]["ratio_to_first"] == rows[1]["cpu_s_per_step"] / rows[0]["cpu_s_per_step"]
    r = runner.invoke(app, [*bench, "--stage", "train:persim"])
    assert r.exit_code == 2 and "train:persim" in r.stderr and len(r.stderr.splitlines()) == 1


def test_ppo_stage_adds_ppo_return_to_the_results(tmp_path, tiny_doc):
    tiny_doc["ppo"] = {
        "timesteps": 256,
        "num_envs": 4,
        "n_steps": 32,
        "batch_size": 64,
        "n_epochs": 1,
        "eval_episodes": 2,
        "eval_repeats": 1,
        "repeats": 2,  # §5.4 trains PPO anew five times; two here
    }
    pipe = write_pipeline(tmp_path / "ppo.toml", tiny_doc)
    r = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert "ppo" in doc["stages"]
    assert all(math.isfinite(row["ppo_return"]["mean"]) for row in doc["results"])
    from pldmm.lake.store import Lake

    art = Lake(tmp_path / "lake").find(doc["stages"]["ppo"]["key"])
    row = json.loads(art.file("results.json").read_text())[0]
    returns = np.array(row["ppo_returns"])
    assert returns.shape == (2, 2) and len(row["learning_curves"]) == 2  # a row per run
    assert row["ppo_return"]["mean"] == pytest.approx(returns.mean())
    assert row["ppo_return"]["std"] == pytest.approx(returns.mean(axis=1).std())
    tid = row["task_id"]
    first, second = (
        torch.load(art.file(f"ppo-{tid}{s}.pt"), weights_only=True) for s in ("", "-run1")
    )
    assert any(not torch.equal(first[k], second[k]) for k in first)  # two seeds, two policies
    del tiny_doc["ppo"]
    plain = write_pipeline(tmp_path / "plain.toml", tiny_doc)
    r = runner.invoke(app, ["ppo", plain, "--lake", str(tmp_path / "lake")])
    assert r.exit_code == 2 and "add a [ppo] table" in r.stderr


def test_combo_stage_on_a_continuous_family(tmp_path, tiny_doc):
    import dataclasses

    from pldmm_offline.families import get_family, register_family

    full = get_family("point_robot")  # the same env, 2 training tasks and 1 test task
    small = dataclasses.replace(
        full,
        name="point_robot_small",
        gym_id=None,
        train_tasks=full.train_tasks[:2],
        test_tasks=full.test_tasks[:1],
    )
    register_family(small, replace=True)
    tiny_doc["pipeline"]["family"] = "point_robot_small"
    tiny_doc["behavior"] = {
        "timesteps": 200,
        "eval_episodes": 1,
        "hyperparams": {"learning_starts": 10_000},  # no SAC updates: a smoke test
    }
    tiny_doc["collect"] = {"train_trajectories": 2, "test_trajectories": 2}
    tiny_doc["evaluate"].update(
        elites=4, iterations=1, prediction_repeats=1, mpc_episodes=1, mpc_repeats=1
    )
    tiny_doc["combo"] = {**TINY_COMBO, "use_train_data": True}
    pipe = write_pipeline(tmp_path / "combo.toml", tiny_doc)
    r = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert len(doc["results"]) == 1
    assert all(math.isfinite(row["combo_return"]["mean"]) for row in doc["results"])
    for row in doc["results"]:  # Figs. 3-4's curve: [step, mean, std], zero-shot first
        steps = [p[0] for p in row["combo_curve"]]
        assert steps[0] == 0 and steps == sorted(steps) and steps[-1] == tiny_doc["combo"]["steps"]
        assert all(len(p) == 3 and all(math.isfinite(v) for v in p) for p in row["combo_curve"])
    shown = runner.invoke(
        app, ["lake", "show", doc["stages"]["combo"]["key"], "--lake", str(tmp_path / "lake")]
    )
    assert json.loads(shown.stdout)["kind"] == "policies"


def test_baselines_are_reported_next_to_pldmm_on_the_same_episodes(
    tmp_path, tiny_doc, tiny_run, monkeypatch
):
    """[baselines]: a train and an adapt stage per method on PLDMM's data; evaluate reports
    each on the same episodes, so PLDMM's numbers do not move and a baseline's numbers are
    those of a pipeline that runs that method as its own (whose model it shares)."""
    tiny_doc["baselines"] = {"methods": ["mlp", "oracle"]}
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    lake = str(tmp_path / "lake")
    result = runner.invoke(app, ["run", pipe, "--lake", lake, "--json", "-q"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert {"train:mlp", "adapt:mlp", "train:oracle", "adapt:oracle"} <= set(doc["stages"])
    assert doc["stages"]["collect"]["key"] == tiny_run[2].stages["collect"].key  # one collect
    pldmm = [{k: r[k] for k in ("prediction_error", "mpc_return")} for r in tiny_run[2].results]
    assert [{k: r[k] for k in ("prediction_error", "mpc_return")} for r in doc["results"]] == pldmm
    for r in doc["results"]:
        assert set(r["baselines"]) == {"mlp", "oracle"}
        for b in r["baselines"].values():
            assert math.isfinite(b["prediction_error"]["mean"])
            assert math.isfinite(b["mpc_return"]["mean"])
    monkeypatch.setattr(out, "width", 300)  # one line per row
    table = runner.invoke(app, ["run", pipe, "--lake", lake, "-q"])
    assert "PLDMM-MLP error" in table.stdout and "oracle MPC" in table.stdout
    # PLDMM-MLP as a pipeline's own method: the baseline's model, and the baseline's numbers
    del tiny_doc["baselines"]
    tiny_doc["model"]["encoder"] = "mlp"
    own = runner.invoke(
        app, ["run", write_pipeline(tmp_path / "mlp.toml", tiny_doc), "--lake", lake, "--json"]
    )
    own_doc = json.loads(own.stdout)
    assert own_doc["stages"]["train"]["key"] == doc["stages"]["train:mlp"]["key"]
    assert own_doc["stages"]["train"]["cached"]  # the baseline's model artifact
    for r, o in zip(doc["results"], own_doc["results"]):
        assert r["baselines"]["mlp"]["prediction_error"] == o["prediction_error"]
        assert r["baselines"]["mlp"]["mpc_return"] == o["mpc_return"]


def test_bad_baselines_exit_2(tmp_path, tiny_doc):
    for methods, message in [
        (["no_such_method"], "unknown task-inference method"),
        (["transformer"], "the pipeline's own method"),
        (["mlp", "mlp"], "listed twice"),
        (["onehot"], "latent_dim >= 5"),
    ]:
        tiny_doc["baselines"] = {"methods": methods}
        pipe = write_pipeline(tmp_path / "bad.toml", tiny_doc)
        result = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake")])
        assert result.exit_code == 2 and message in result.output, (methods, result.output)
    assert not (tmp_path / "lake").exists() or not any((tmp_path / "lake").iterdir())


def test_omrl_quick_runs_end_to_end_with_every_method(tmp_path):
    """pipelines/omrl_quick.toml through the CLI (2 training goals, 1 test goal, budgets cut
    with --set): PLDMM + COMBO's combo_return and curve and each baseline's policy_return,
    zero-shot return and curve, finite, the curves [[step, mean, std]] from step 0."""
    from pathlib import Path

    text = (Path(__file__).parents[1] / "pipelines" / "omrl_quick.toml").read_text()
    doc = tomllib.loads(text)
    pipe = tmp_path / "omrl.toml"
    pipe.write_text(
        text
        + "\n[tasks]\ntrain = [{goal_x = 0.5, goal_y = 0.5}, {goal_x = -0.5, goal_y = 0.5}]\n"
        + "test = [{goal_x = 0.0, goal_y = 0.8}]\n"
    )
    cut = {
        "behavior.timesteps": 256,
        "collect.train_trajectories": 2,
        "collect.test_trajectories": 2,
        "train.steps": 5,
        "evaluate.mpc_episodes": 1,
        "evaluate.mpc_repeats": 1,
        "evaluate.prediction_repeats": 1,
        "evaluate.ceiling": "false",
        "combo.steps": 4,
        "combo.eval_every": 2,
        "combo.rollout_batch": 8,
        "focal.steps": 4,
        "focal.eval_every": 2,
        "focal.encoder_steps": 2,
        "macaw.steps": 4,
        "macaw.eval_every": 2,
        "merpo.steps": 4,
        "merpo.eval_every": 2,
        "merpo.model_steps": 2,
        "merpo.bc_steps": 2,
        "merpo.adapt_steps": 2,
        "merpo.rollout_batch": 8,
    }
    sets = [a for k, v in cut.items() for a in ("--set", f"{k}={v}")]
    tb = tmp_path / "tb"
    r = runner.invoke(
        app,
        ["run", str(pipe), "--lake", str(tmp_path / "lake"), "--json", "-q", *sets,
         "--tensorboard", str(tb)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["results"]
    _check_event_files(tb / doc["pipeline"]["name"], rows, Lake(tmp_path / "lake"), r.stdout)
    again = runner.invoke(  # cached: the curves are written again from the artifacts, once
        app, ["run", str(pipe), "--lake", str(tmp_path / "lake"), "--json", "-q", *sets,
              "--tensorboard", str(tb)],
    )  # fmt: skip
    assert again.exit_code == 0, again.output
    folder = tb / doc["pipeline"]["name"]
    assert all(len(list(f.glob("events.out.tfevents.*"))) == 1 for f in folder.iterdir())
    _check_event_files(folder, rows, Lake(tmp_path / "lake"), again.stdout)
    table = runner.invoke(app, ["run", str(pipe), "--lake", str(tmp_path / "lake"), "-q", *sets])
    assert table.exit_code == 0, table.output  # the printed table: each policy's return
    assert all(f"{name} return" in table.stdout for name in ("FOCAL", "MACAW", "MerPO"))
    assert len(rows) == 1 and {"focal", "macaw", "merpo"} <= set(doc)
    for row in rows:
        assert math.isfinite(row["combo_return"]["mean"])
        assert math.isfinite(row["combo_zero_action_return"]["mean"])
        curves = [row["combo_curve"]]
        for code in ("focal", "macaw", "merpo"):
            got = row["baselines"][code]
            assert math.isfinite(got["policy_return"]["mean"])
            assert math.isfinite(got["zero_shot_return"]["mean"])
            assert math.isfinite(got["zero_action_return"]["mean"])  # C6's floor
            curves.append(got["curve"])
        for curve in curves:
            assert [p[0] for p in curve] == [0, 2, 4]
            assert all(len(p) == 3 and all(math.isfinite(v) for v in p) for p in curve)
    _check_report_rows(Lake(tmp_path / "lake"), json.loads(r.stdout))


def test_run_until_runs_only_that_stage_and_what_it_reads(tmp_path, tiny_doc):
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    lake = str(tmp_path / "lake")
    got = runner.invoke(app, ["run", pipe, "--lake", lake, "--json", "-q", "--until", "train"])
    assert got.exit_code == 0, got.output
    doc = json.loads(got.stdout)
    assert list(doc["stages"]) == ["behavior", "collect", "train"] and doc["results"] == []
    kinds = {
        a["kind"]
        for a in json.loads(runner.invoke(app, ["lake", "ls", "--lake", lake, "--json"]).stdout)
    }
    assert kinds == {"policies", "datasets", "models"}
    bad = runner.invoke(app, ["run", pipe, "--lake", lake, "-q", "--until", "ppo"])
    assert bad.exit_code == 2 and "no such stage" in bad.output


def _check_event_files(folder, rows, lake, stdout):
    """``--tensorboard``: each curve of the run, read back from its event files with
    TensorBoard's own reader, equals what the artifacts hold."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(stage, tag):
        acc = EventAccumulator(str(folder / stage))
        acc.Reload()
        return [(e.step, e.value) for e in acc.Scalars(tag)]

    assert sorted(p.name for p in folder.iterdir()) == ["combo", "focal", "macaw", "merpo", "train"]
    keys = {s: v["key"] for s, v in json.loads(stdout)["stages"].items()}
    history = json.loads(lake.find(keys["train"]).file("history.json").read_text())
    got = scalars("train", "loss/total")
    assert [s for s, _ in got] == [h["step"] for h in history]
    assert [v for _, v in got] == pytest.approx([h["total"] for h in history], rel=1e-6)
    (task,) = [
        r["task_id"] for r in json.loads(lake.find(keys["combo"]).file("results.json").read_text())
    ]
    curves = {"combo": rows[0]["combo_curve"]}
    curves |= {c: rows[0]["baselines"][c]["curve"] for c in ("focal", "macaw", "merpo")}
    for stage, curve in curves.items():
        got = scalars(stage, f"return/{task}")
        assert [s for s, _ in got] == [p[0] for p in curve]
        assert [v for _, v in got] == pytest.approx([p[1] for p in curve], rel=1e-6)


def _check_report_rows(lake, doc):
    """The report reads the offline meta-RL baselines beside PLDMM + COMBO, each with the
    zero-action policy's return on its own episodes (C6's floor), as the artifacts hold them."""
    from pldmm.report.gather import gather

    rows = [r for r in gather(lake) if r["metric"] == "return"]
    by = {r["method"]: r for r in rows}
    for code in ("focal", "macaw", "merpo"):
        art = lake.find(doc["stages"][code]["key"])
        (result,) = json.loads(art.file("results.json").read_text())["results"]
        assert by[code]["mean"] == result["policy_return"]["mean"]
        floor = by[f"{code}:zero_action"]
        assert floor["mean"] == result["zero_action_return"]["mean"]
        assert floor["std"] == result["zero_action_return"]["std"]
        assert floor["episodes"] == art.manifest["inputs"]["config"]["eval_episodes"]
    (combo,) = json.loads(lake.find(doc["stages"]["combo"]["key"]).file("results.json").read_text())
    assert by["pldmm_combo"]["mean"] == combo["combo_return"]["mean"]
    assert by["pldmm_combo:zero_action"]["mean"] == combo["zero_action_return"]["mean"]
    assert all(math.isfinite(by[m]["mean"]) for m in by)
    from pldmm.report.claims import decide  # C6 from these rows: one seed decides nothing

    (c6,) = [c for c in decide(gather(lake)) if c.code == "C6"]
    assert c6.verdict in ("floor", "inconclusive")
    assert {c.label.split(" vs ")[1].split(" (")[0] for c in c6.comparisons} == {
        "FOCAL", "MACAW", "MerPO"
    }  # fmt: skip
