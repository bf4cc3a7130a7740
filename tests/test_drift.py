"""Dynamics that change while the system runs: the schedule, online task inference, the stage."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.cache import plan
from pldmm.engine.context import load_personalized
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm.stages import make_context
from pldmm_offline.drift import (
    DriftingEnv,
    DriftSchedule,
    FixedLatents,
    TrackedModel,
    WindowLatents,
    drift_metrics,
)
from pldmm_offline.families import get_family

runner = CliRunner()


def _drift_doc(tiny: dict, **drift) -> dict:
    doc = copy.deepcopy(tiny)
    doc["oracle"] = {"mpc": False}
    doc["evaluate"] |= {"mpc_episodes": 0, "max_episode_steps": 40}
    doc["drift"] = {"to": {"force": 3.0}, "at": 8, "episodes": 2, "tasks": ["test-02"],
                    "window": 6, **drift}  # fmt: skip
    return doc


def test_a_switch_changes_the_dynamics_at_the_scheduled_step():
    fam = get_family("cartpole_force")
    schedule = DriftSchedule({"force": 3.0}, at=5)
    env = DriftingEnv(fam.env({"force": 10.0}), fam, {"force": 10.0}, schedule)
    obs, _ = env.reset(seed=0)
    for t in range(10):
        action = t % 2
        nxt, *_ = env.step(action)
        o, a = torch.tensor(obs[None], dtype=torch.float32), torch.tensor([action])
        true = fam.true_step(schedule.params_at({"force": 10.0}, t), o, a)[0].numpy()
        old = fam.true_step({"force": 10.0}, o, a)[0].numpy()
        np.testing.assert_allclose(nxt, true, rtol=1e-5, atol=1e-5)  # the family's own step
        assert (t >= 5) == (not np.allclose(nxt, old, rtol=1e-5, atol=1e-6)), t
        obs = nxt
    assert env.params == {"force": 3.0}


def test_a_ramp_moves_linearly_and_mujoco_fields_follow():
    schedule = DriftSchedule({"mass": 1.5}, at=2, ramp=4)
    assert [schedule.params_at({"mass": 1.0}, t)["mass"] for t in (0, 2, 4, 6, 9)] == [
        1.0, 1.0, 1.25, 1.5, 1.5,
    ]  # fmt: skip
    fam = get_family("halfcheetah_mass")
    env = DriftingEnv(fam.env({"mass": 1.0}), fam, {"mass": 1.0}, schedule)
    env.reset(seed=0)
    model = env.unwrapped.model
    nominal = model.body_mass.copy()
    for _ in range(7):
        env.step(env.action_space.sample())
    np.testing.assert_allclose(model.body_mass, nominal * 1.5)
    env.reset(seed=0)  # a new episode starts at the task's own values
    np.testing.assert_allclose(model.body_mass, nominal)


def test_a_family_that_cannot_drift_is_refused_with_one_line(tmp_path):
    path = tmp_path / "walker.toml"
    path.write_text('[pipeline]\nfamily = "walker_param"\n[drift]\nto = {body_mass = 1.0}\n')
    res = runner.invoke(app, ["run", str(path), "--lake", str(tmp_path / "lake")])
    assert res.exit_code == 2
    assert "cannot drift" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "lake").exists()
    with pytest.raises(PipelineError, match="not a parameter"):
        spec_from_dict({"pipeline": {"family": "cartpole_force"},
                        "drift": {"to": {"mass": 2.0}}})  # fmt: skip
    with pytest.raises(PipelineError, match="shorter than the encoder's context length L = 5"):
        spec_from_dict({"pipeline": {"family": "cartpole_force"},
                        "drift": {"to": {"force": 2.0}, "window": 3}})  # fmt: skip


def test_a_reward_varying_family_is_refused_even_with_a_drifter(monkeypatch):
    import pldmm_offline.drift as drift

    monkeypatch.setitem(drift._DRIFTERS, "point_robot", lambda env, params: None)
    with pytest.raises(PipelineError, match="varies its reward"):
        spec_from_dict({"pipeline": {"family": "point_robot"},
                        "drift": {"to": {"goal_x": 0.5}}})  # fmt: skip


def test_drift_metrics_before_after_and_recovery():
    schedule = DriftSchedule({"force": 3.0}, at=4)
    errors = [1.0] * 4 + [10.0] * 3 + [1.5] * 8
    m = drift_metrics(errors, schedule)
    assert m["error_before"] == 1.0 and m["error_after"] == pytest.approx(sum(errors[4:]) / 11)
    # the first span of 5 whose mean is within 2 x 1.0 starts at transition 3 after the switch
    assert m["recovery_steps"] == 3
    assert drift_metrics([1.0] * 4 + [10.0] * 8, schedule)["recovery_steps"] is None
    assert drift_metrics([1.0] * 12, schedule)["recovery_steps"] == 0  # never left: at once
    assert drift_metrics([1.0] * 4 + [2.0, 1.0], schedule)["recovery_steps"] == 0  # one span


def test_online_latents_are_the_encoders_on_the_windows_own_transitions(tiny_doc, tmp_path):
    lake = Lake(tmp_path / "lake")
    spec = spec_from_dict(_drift_doc(tiny_doc))
    run_pipeline(spec, lake, until="adapt", reporter=Reporter(enabled=False))
    ctx = make_context(lake, spec, Reporter(enabled=False))
    base = load_personalized(ctx)["test-02"]
    length = base.model.cfg.context_length
    model = TrackedModel(base, WindowLatents(window=length, every=1))
    model.begin(1)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(length, 4)).astype(np.float32) * 0.05
    action = rng.integers(0, 2, size=length)
    nxt = obs + 0.01
    for t in range(length):
        assert torch.equal(model.latents[0], base.z)  # the fixed ones until L transitions
        model.observe([0], obs[t : t + 1], action[t : t + 1], nxt[t : t + 1], [False])
    with torch.no_grad():
        want = base.model.encode(torch.as_tensor(obs), torch.as_tensor(action),
                                 torch.as_tensor(nxt))  # fmt: skip
    for k in range(base.num_members):  # window = L: every member reads the same context
        torch.testing.assert_close(model.latents[0, k], want)
    fixed = TrackedModel(base, FixedLatents())
    fixed.begin(1)
    for t in range(length):
        fixed.observe([0], obs[t : t + 1], action[t : t + 1], nxt[t : t + 1], [False])
    assert torch.equal(fixed.latents[0], base.z)
    assert model.errors.per_episode[0] == pytest.approx(fixed.errors.per_episode[0])
    # a controller outside the framework: one batch of episodes in step, another size refused
    from pldmm.stages.common import planner_for
    from pldmm_offline.drift import DriftError, OnlineController
    from pldmm_offline.evaluation import EvaluateConfig

    fam, small = get_family("cartpole_force"), EvaluateConfig(candidates=4, horizon=2)
    tracked = TrackedModel(base, WindowLatents(window=length))
    controller = OnlineController(tracked, lambda m: planner_for(small, fam, m, fam.reward_fn, 0))
    for t in range(length + 1):
        controller(torch.as_tensor(obs[t % length : t % length + 1]))
    assert not torch.equal(controller.latents[0], base.z)  # it re-inferred from what it saw
    with pytest.raises(DriftError, match="runs 1 episodes in step; got 2"):
        controller(torch.as_tensor(obs[:2]))
    controller.reset()
    controller(torch.as_tensor(obs[:2]))  # a new batch after reset()
    assert controller.latents.shape[0] == 2


def test_the_drift_stage_runs_every_method_on_the_same_episodes_deterministically(
    tiny_doc, tmp_path
):
    doc = _drift_doc(tiny_doc, prior=1.0)  # the fixed latents as the whole prior: no change
    spec = spec_from_dict(doc)
    first = run_pipeline(spec, Lake(tmp_path / "a"), reporter=Reporter(enabled=False))
    again = run_pipeline(spec, Lake(tmp_path / "b"), reporter=Reporter(enabled=False))
    rows = [r for r in first.results if "drift" in r]
    assert [r["params"] for r in rows] == [{"force": 10.0}]
    methods = rows[0]["drift"]["methods"]
    assert set(methods) == {"fixed", "online", "oracle"}
    for m in methods.values():
        assert len(m["returns"]) == 2
        assert {"error_before", "error_after", "recovery_steps", "recovered"} <= set(m)
    # prior = 1: the online members keep the fixed latents, so the same plans and errors
    assert methods["online"]["returns"] == methods["fixed"]["returns"]
    assert methods["online"]["error_before"] == methods["fixed"]["error_before"]
    k = plan(spec)["drift"].key
    a = json.loads((tmp_path / "a" / "evals" / k / "results.json").read_text())
    b = json.loads((tmp_path / "b" / "evals" / k / "results.json").read_text())
    assert a == b  # deterministic for a seed, on a fresh lake
    assert [r for r in again.results if "drift" in r] == rows
