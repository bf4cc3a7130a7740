"""What a sweep will cost, per method: evaluate's work split by what it evaluates, PPO's runs
counted, and `sweep plan --by-method` summing a paper-budget run's seeds per method."""

import json

import pytest
from test_sweep import write_sweep
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.estimate import DEFAULT_RATES, evaluate_parts, method_of, work_of
from pldmm.engine.spec import spec_from_dict

runner = CliRunner()


def test_evaluate_work_counts_members_and_each_planning_model(tiny_doc):
    tiny_doc["oracle"] = {"mpc": True}
    tiny_doc["ppo"] = {"timesteps": 100, "repeats": 3}
    spec = spec_from_dict(tiny_doc)
    parts = evaluate_parts(spec)
    ev, k = spec.evaluate, spec.collect.test_trajectories
    # CartPole plans by random shooting: no iterations multiply its candidates
    size = spec.model.decoder_depth * spec.model.decoder_width**2  # a row's FLOPs, about
    per_member = 5 * ev.mpc_episodes * ev.mpc_repeats * 200 * ev.candidates * ev.horizon * size
    assert parts["mpc"] == k * per_member and parts["mpc:oracle"] == per_member
    assert parts["prediction_error"] == 5 * ev.prediction_repeats * 200 * (k + 1) * size
    assert work_of("evaluate", spec) == sum(parts.values())
    assert work_of("ppo", spec) == 5 * 3 * 100  # test tasks x runs x timesteps
    assert {method_of(p) for p in parts} == {"MPC (§5.4)", "oracle", "§5.3"}
    assert method_of("train:cadm") == method_of("mpc:cadm") == "baselines"
    assert method_of("collect:cadm") == "data"


def test_plan_by_method_sums_the_seeds_of_each_group_once_per_unit(tmp_path, tiny_doc):
    tiny_doc["oracle"] = {"mpc": True}
    grid = '[axes]\n"collect.quality" = ["eps20", "random"]\nseed = [0, 1]\n'
    path = write_sweep(tmp_path, tiny_doc, grid)
    lake = ["--lake", str(tmp_path / "l")]
    plan = json.loads(runner.invoke(app, ["sweep", "plan", str(path), *lake, "--json"]).stdout)
    res = runner.invoke(app, ["sweep", "plan", str(path), *lake, "--by-method", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [g["group"] for g in doc["groups"]] == [
        "collect.quality=eps20",
        "collect.quality=random",
    ]
    total = sum(g["total_cpu_hours"] for g in doc["groups"])
    assert total == pytest.approx(plan["estimated_cpu_seconds"] / 3600, abs=0.05)
    eps20 = doc["groups"][0]["cpu_hours"]
    assert {"data", "PLDMM train", "oracle", "MPC (§5.4)", "§5.3"} <= set(eps20)
    # the reference rate of evaluate splits it by work: K members against the oracle's one
    cell = plan["cells"][0]["stages"]["evaluate"]
    k = tiny_doc["collect"]["test_trajectories"]
    assert cell["parts"]["mpc"] == k * cell["parts"]["mpc:oracle"]
    assert doc["gpu_hours"] == "not measured"
    assert DEFAULT_RATES["evaluate"] > 0
