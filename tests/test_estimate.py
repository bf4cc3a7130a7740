"""What a sweep will cost, per method: evaluate's work split by what it evaluates, PPO's runs
counted, and `sweep plan --by-method` summing a paper-budget run's seeds per method."""

import json
import re

import pytest
from test_sweep import write_sweep
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.estimate import (
    DEFAULT_RATES,
    MERPO_MODEL_STEP,
    evaluate_parts,
    method_of,
    work_of,
)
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


def test_plan_reports_what_the_cached_units_took(tmp_path, tiny_doc):
    """`sweep plan` adds up the CPU seconds the committed units' manifests record."""
    path = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n")
    lake = ["--lake", str(tmp_path / "l")]
    res = runner.invoke(app, ["sweep", "run", str(path), *lake])
    assert res.exit_code == 0, res.output
    # the log says what is left before it starts, and each unit's estimate as it starts
    assert "sweep t: 5 of 5 units to make, about " in res.stderr
    assert re.search(r"\[0/5\] behavior started \(seed=0, about [0-9hms]+ of CPU\)", res.stderr)
    plan = json.loads(runner.invoke(app, ["sweep", "plan", str(path), *lake, "--json"]).stdout)
    manifests = list((tmp_path / "l").glob("*/*/_manifest.json"))
    timings = [json.loads(m.read_text())["timing"] for m in manifests]
    assert plan["units"]["missing"] == 0 and plan["estimated_cpu_seconds"] == 0
    assert plan["spent_units"] == {"timed": len(manifests), "resumed": 0}
    recorded = sum(t.get("cpu_seconds") or t["seconds"] for t in timings)
    assert plan["spent_cpu_seconds"] == pytest.approx(recorded, abs=0.051)  # rounded to 0.1 s
    # the rates it learned: one whole train unit, its seconds over its work
    train = next(r for r in plan["rates"] if r["rate_key"] == "train:transformer")
    assert train["units"] == 1 and train["min"] == train["median"] == train["max"] > 0
    assert {r["rate_key"] for r in plan["rates"]} >= {"behavior", "collect", "adapt", "evaluate"}
    doc = json.loads(
        runner.invoke(app, ["sweep", "plan", str(path), *lake, "--by-method", "--json"]).stdout
    )
    assert doc["spent_cpu_hours"] == round(plan["spent_cpu_seconds"] / 3600, 2)
    text = runner.invoke(app, ["sweep", "plan", str(path), *lake]).output
    assert f"over {len(manifests)} timed units" in text
    # each whole unit forecast from the others: here each is the only one of its kind
    assert sum(g["units"] for g in plan["backtest"]) == len(manifests)
    assert all(g["defaults"] == g["units"] for g in plan["backtest"])
    assert f"forecast of the {len(manifests)} whole units" in text


def test_recorded_seconds_are_scaled_to_this_machine_by_the_speed_probe():
    """A unit timed where the probe took p seconds counts its seconds × p_now / p; a probe that
    is missing or not a positive finite number (a manifest is untrusted) leaves them as they
    are."""
    from pldmm.engine.estimate import seconds_here
    from pldmm.engine.provenance import speed_probe

    assert seconds_here(100.0, {"probe_cpu_s": 0.02}, 0.04) == pytest.approx(200.0)
    assert seconds_here(100.0, {"probe_cpu_s": 0.04}, 0.02) == pytest.approx(50.0)
    for bad in (None, 0, -0.02, float("nan"), float("inf"), True, "0.02"):
        assert seconds_here(100.0, {"probe_cpu_s": bad}, 0.04) == 100.0
        assert seconds_here(100.0, {"probe_cpu_s": 0.02}, bad) == 100.0  # type: ignore[arg-type]
    assert seconds_here(100.0, {}, 0.04) == 100.0
    probe = speed_probe()
    assert 0 < probe < 5  # CPU seconds of a fixed workload, one thread


def test_a_stage_records_the_speed_probe_and_the_plan_scales_by_it(tmp_path, tiny_doc, monkeypatch):
    """Stages long enough record the probe beside their timing; the rates learned from them
    scale with this machine's probe (twice as slow here: twice the seconds)."""
    import pldmm.stages
    from pldmm.engine.estimate import RateBook
    from pldmm.engine.progress import Reporter
    from pldmm.engine.sweep import load_sweep, units_of
    from pldmm.lake.store import Lake
    from pldmm.stages import make_context, run_stage

    spec = spec_from_dict(tiny_doc)
    lake = Lake(tmp_path / "l")
    run_stage(make_context(lake, spec, Reporter(enabled=False)), "behavior")  # 0.x CPU-s
    monkeypatch.setattr(pldmm.stages, "PROBE_MIN_CPU_S", 0.0)  # the rest record it
    for stage in ("collect", "train"):
        run_stage(make_context(lake, spec, Reporter(enabled=False)), stage)
    timings = {m.parent.parent.name: json.loads(m.read_text())["timing"]
               for m in (tmp_path / "l").glob("*/*/_manifest.json")}  # fmt: skip
    assert "probe_cpu_s" not in timings["policies"]  # under PROBE_MIN_CPU_S
    assert timings["models"]["probe_cpu_s"] > 0 and timings["datasets"]["probe_cpu_s"] > 0
    path = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n")
    sweep = load_sweep(path)
    units = {k: (u.stage, u.kind, sweep.cells[u.cell].spec) for k, u in units_of(sweep).items()}
    model = timings["models"]["probe_cpu_s"]
    same, slower = (RateBook.from_lake(lake, units, probe=p * model) for p in (1.0, 2.0))
    assert same.probe == model
    rate = {k: r for k, _, r in same.samples}
    assert {"behavior", "collect", "train:transformer"} <= set(rate)
    for key, _, r in slower.samples:  # the behavior stage recorded no probe: unscaled
        assert r == pytest.approx(rate[key] * (1.0 if key == "behavior" else 2.0), rel=1e-6)


def test_the_backtest_prices_each_unit_by_the_others():
    """Leave one out: a unit's forecast is the median rate of the other units of its kind (in
    its family), or the default for the first of its kind."""
    from pldmm.engine.estimate import RateBook

    whole = [("train:x", "f", s, 10.0) for s in (10.0, 20.0, 40.0)] + [("adapt", "f", 3.0, 2.0)]
    book = RateBook([(k, f, s / w) for k, f, s, w in whole], whole=whole)
    x, adapt = book.backtest()[1], book.backtest()[0]
    # medians of the others' rates 2 and 4, 1 and 4, 1 and 2: forecasts 30, 25 and 15
    assert (x["units"], x["defaults"], x["predicted_s"], x["recorded_s"]) == (3, 0, 70.0, 70.0)
    assert x["ratio_range"] == [round(10 / 30, 3), round(40 / 15, 3)]
    assert adapt["defaults"] == 1
    assert adapt["predicted_s"] == pytest.approx(DEFAULT_RATES["adapt"] * 2.0, abs=0.05)


def test_policy_stages_are_sized_by_their_networks_and_replay_data_by_its_training(tiny_doc):
    from pldmm.engine.estimate import FIXED_SHARES

    doc = {**tiny_doc, "pipeline": {**tiny_doc["pipeline"], "family": "point_robot"}}
    doc["evaluate"] = {"prediction_repeats": 1, "mpc_episodes": 0}
    doc["combo"] = {"steps": 10}
    default = work_of("combo", spec_from_dict(doc))
    assert default == 20 * 10  # test tasks x steps at the default networks: the rate's unit
    doc["combo"] = {"steps": 10, "hidden": 64, "layers": 2}
    small = work_of("combo", spec_from_dict(doc))
    share = FIXED_SHARES["combo"]
    assert small == pytest.approx(default * (share + (1 - share) / 24))
    doc["collect"] = {**doc["collect"], "mode": "replay"}
    replay, mixed = spec_from_dict(doc), spec_from_dict({**doc, "collect": tiny_doc["collect"]})
    ppo_steps = 40 * replay.behavior.timesteps  # a policy trained on each of the 40 tasks
    extra = work_of("collect", replay) - work_of("collect", mixed)
    assert extra * DEFAULT_RATES["collect"] == pytest.approx(ppo_steps * DEFAULT_RATES["behavior"])


def test_merpo_is_priced_with_its_test_time_rac_and_its_model(tiny_doc):
    """MerPO's work counts its meta-training's RAC steps on every training task, the test-time
    RAC of each curve point on every test task, and the meta-model's pretraining, which does
    not shrink with the policy networks (session 12: the plan had counted the first alone)."""
    doc = {**tiny_doc, "pipeline": {**tiny_doc["pipeline"], "family": "point_robot"}}
    doc["evaluate"] = {"prediction_repeats": 1, "mpc_episodes": 0}

    def work(**merpo) -> float:
        return work_of("merpo", spec_from_dict({**doc, "merpo": merpo}))

    base = {"steps": 100, "eval_every": 100, "adapt_steps": 10, "model_steps": 50}
    point = work(**{**base, "eval_every": 50}) - work(**base)  # a third point: 0, 50, 100
    assert point == pytest.approx(20 * 10 * 256)  # test tasks x adapt steps x rows
    step = work(**{**base, "steps": 101, "eval_every": 101}) - work(**{**base, "eval_every": 101})
    assert step == pytest.approx(20 * 256)  # one RAC step on each of the 20 training tasks
    for size in ({}, {"hidden": 64, "layers": 2}):
        model = work(**base, **size) - work(**{**base, "model_steps": 1}, **size)
        assert model == pytest.approx(49 * MERPO_MODEL_STEP)  # the policy's size aside
    assert work(**base, hidden=64, layers=2) < work(**base) / 5


def test_each_model_stage_is_priced_by_its_own_method(tiny_doc):
    """A training run's work is its steps × its method's MACs per step; each baseline has its
    own rate per MAC (PerSim's is 3× CaDM's, `pldmm bench methods`). Its own samples, once the
    lake has them, replace its default; a method with no samples or default of its own (an
    ablation) shares PLDMM's."""
    from pldmm.engine.estimate import RateBook, rate_key, step_macs

    doc = {**tiny_doc, "baselines": {"methods": ["pets_cadm", "mlp"]}}
    spec = spec_from_dict(doc)
    run = spec.model_stage("train:pets_cadm")
    assert rate_key("train:pets_cadm", spec) == "train:pets_cadm"
    assert rate_key("adapt:pets_cadm", spec) == "adapt"
    assert work_of("train:pets_cadm", spec) == run.train.steps * step_macs(run, spec.family)
    pldmm = rate_key("train", spec)
    book = RateBook([(pldmm, spec.family, 1e-9)])  # PLDMM's runs only
    pets = book.estimate("train:pets_cadm", spec)
    assert pets.source == "default"
    assert pets.seconds == pytest.approx(
        DEFAULT_RATES["train:pets_cadm"] * work_of(pets.stage, spec)
    )
    assert book.estimate("train:mlp", spec).seconds == pytest.approx(
        1e-9 * work_of("train:mlp", spec)
    )  # the ablation: PLDMM's rate on its own work
    assert book.estimate("train:mlp", spec).source == f"lake:{spec.family}"
    measured = RateBook([(pldmm, spec.family, 1e-9), ("train:pets_cadm", "halfcheetah_mass", 2e-3)])
    pets = measured.estimate("train:pets_cadm", spec)
    assert pets.source == "lake" and pets.seconds == pytest.approx(2e-3 * work_of(pets.stage, spec))


def test_a_training_step_costs_what_its_method_computes(tiny_doc):
    """step_macs follows what a step runs: the transformer encodes each of the L points of
    every context (its work grows with L), the MLP encoder one flattened row per context
    (only its first layer grows), the one-hot code reads no context (L changes nothing);
    PE-TS CaDM is 5 networks of Vanilla's size (its forward model outputs a log std too),
    each running M future steps; a plug-in without the hook counts every weight once per
    batch row."""
    from pldmm.engine.estimate import step_macs
    from pldmm_offline.methods.registry import get_method
    from pldmm_offline.model import weight_macs

    def work(stage, **sections):
        doc = {
            **tiny_doc,
            "model": {**tiny_doc["model"], "latent_dim": 8},  # one-hot: a code per task
            "baselines": {"methods": ["mlp", "onehot", "vanilla_cadm", "pets_cadm"]},
        }
        for section, values in sections.items():
            doc = {**doc, section: {**doc.get(section, {}), **values}}
        return work_of(stage, spec_from_dict(doc))

    short, long = {"context_length": 5}, {"context_length": 20}
    grow = work("train", model=long) - work("train", model=short)
    grow_mlp = work("train:mlp", model=long) - work("train:mlp", model=short)
    assert grow > 0 and 0 < grow_mlp < grow
    assert work("train:onehot", model=long) == work("train:onehot", model=short)
    pets, vanilla = work("train:pets_cadm"), work("train:vanilla_cadm")
    assert 5 < pets / vanilla < 5.5
    spec = spec_from_dict({**tiny_doc, "baselines": {"methods": ["vanilla_cadm"]}})
    cadm = spec.model_stage("train:vanilla_cadm")
    future = cadm.model.future_length

    class NoHook:  # a plug-in written before step_macs: restore only
        code, restore = "plugin", get_method("vanilla_cadm").restore

    plugin = step_macs(type(cadm)(NoHook(), cadm.model, cadm.train), spec.family)  # type: ignore[arg-type]
    model = NoHook.restore(4, 2, True, cadm.model.to_dict())
    assert plugin == cadm.train.batch_size * weight_macs(model)
    assert step_macs(cadm, spec.family) > plugin * future / 2  # M future steps, not one
