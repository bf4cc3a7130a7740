"""Offline meta-RL baselines on a two-task toy problem: a point on a line, s' = s + 0.5 a,
reward -(s' - g)^2 with the goal g = -1 in one task and +1 in the other (reward-varying, as
Point-Robot)."""

import json
import math

import pytest
import torch

from pldmm.engine.progress import Reporter
from pldmm_offline.offpolicy import Batch
from pldmm_offline.omrl.focal import FOCAL, FOCALConfig
from pldmm_offline.omrl.protocol import OfflineMetaPolicy

GOALS = (-1.0, 1.0)


def toy_task(goal: float, n: int = 512, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 1, generator=g) * 4 - 2
    action = torch.rand(n, 1, generator=g) * 2 - 1
    nxt = obs + 0.5 * action
    return Batch(obs, action, -((nxt[:, 0] - goal) ** 2), nxt, torch.zeros(n))


def toy_return(act, goal: float, steps: int = 10) -> float:
    obs = torch.linspace(-1.5, 1.5, 7)[:, None]
    total = torch.zeros(7)
    for _ in range(steps):
        obs = obs + 0.5 * act(obs)
        total += -((obs[:, 0] - goal) ** 2)
    return float(total.mean())


CFG = {
    "hidden": 32,
    "layers": 2,
    "batch_size": 64,
    "latent_dim": 2,
    "encoder_steps": 300,
    "encoder_lr": 1e-3,
}


def test_focal_embeddings_separate_the_tasks_and_its_policy_beats_a_task_blind_one():
    tasks = [toy_task(g, seed=i) for i, g in enumerate(GOALS)]
    focal = FOCAL(tasks, FOCALConfig(**CFG, steps=400, gamma=0.5, alpha=0.1))
    assert isinstance(focal, OfflineMetaPolicy)
    focal.pretrain()
    z = [focal.adapt(toy_task(g, n=64, seed=10 + i)) for i, g in enumerate(GOALS)]
    held_out = [
        [focal.infer(toy_task(g, 32, 100 * i + k)) for k in range(8)] for i, g in enumerate(GOALS)
    ]
    within = max(float(torch.stack(zs).std(0).norm()) for zs in held_out)
    assert float((z[0] - z[1]).norm()) > 2 * within  # held-out contexts, far apart
    blind = FOCAL([Batch(*(torch.cat(p) for p in zip(*tasks)))], focal.cfg)  # one label
    blind.fit_encoder()
    for f in (focal, blind):
        for _ in range(f.cfg.steps):
            f.train_step()

    def score(f: FOCAL) -> float:
        return sum(
            toy_return(lambda o, f=f, g=g, i=i: f.act(o, f.infer(toy_task(g, 64, 10 + i))), g)
            for i, g in enumerate(GOALS)
        )

    assert score(focal) > score(blind) + 1.0, (score(focal), score(blind))


def test_macaw_adapted_policy_beats_its_unadapted_meta_policy_on_the_test_task():
    from pldmm_offline.omrl.macaw import MACAW, MACAWConfig

    tasks = [toy_task(g, seed=i) for i, g in enumerate(GOALS)]
    cfg = MACAWConfig(
        hidden=32, layers=2, batch_size=64, steps=150, gamma=0.5, inner_steps=2, inner_lr=0.05
    )
    macaw = MACAW(tasks, cfg)
    assert isinstance(macaw, OfflineMetaPolicy)
    for _ in range(cfg.steps):
        macaw.train_step()
    context = toy_task(GOALS[1], n=64, seed=20)  # the test task's few trajectories
    adapted = macaw.adapt(context)
    before = toy_return(macaw.act, GOALS[1])
    after = toy_return(lambda o: macaw.act(o, adapted), GOALS[1])
    assert after > before + 0.5, (before, after)


MERPO = {
    "latent_dim": 2,
    "members": 2,
    "model_hidden": 32,
    "model_layers": 2,
    "model_steps": 400,
    "model_batch": 64,
    "context_size": 32,
    "latent_steps": 5,
    "hidden": 32,
    "layers": 2,
    "batch_size": 64,
    "gamma": 0.5,
    "reg_weight": 0.1,
    "real_ratio": 0.05,  # mostly model data, whose rewards come from the inferred task
    "rollout_batch": 64,
    "rollout_every": 25,
    "model_buffer": 1000,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "meta_lr": 1e-3,
}


def test_merpo_meta_model_tells_the_two_tasks_apart():
    from pldmm_offline.omrl.merpo import MerPO, MerPOConfig, fit_meta_model

    tasks = [toy_task(g, seed=i) for i, g in enumerate(GOALS)]
    merpo = MerPO(tasks, MerPOConfig(**MERPO))
    fit_meta_model(merpo.model, merpo.tasks, merpo.cfg, merpo.generator)
    held_out = [[toy_task(g, 32, 100 * i + k) for k in range(6)] for i, g in enumerate(GOALS)]
    z = [torch.stack([merpo.infer(c) for c in cs]) for cs in held_out]  # (6, Z) per task
    within = max(float(zs.std(0).norm()) for zs in z)
    assert float((z[0].mean(0) - z[1].mean(0)).norm()) > 2 * within
    # the inferred z explains the task's reward: each task's rewards are predicted far better
    # with its own representation than with the other task's
    for i, cs in enumerate(held_out):
        for c in cs:
            own, other = (
                float(
                    (merpo.model.predict(c.obs, c.action, zs.mean(0))[1] - c.reward).pow(2).mean()
                )
                for zs in (z[i], z[1 - i])
            )
            assert own < 0.25 * other, (i, own, other)


def test_merpo_beats_a_task_blind_merpo_on_the_two_tasks():
    from pldmm_offline.omrl.merpo import MerPO, MerPOConfig

    cfg = MerPOConfig(**MERPO, steps=100, inner_steps=5, adapt_steps=200, bc_steps=100)
    tasks = [toy_task(g, seed=i) for i, g in enumerate(GOALS)]
    merpo = MerPO(tasks, cfg)
    assert isinstance(merpo, OfflineMetaPolicy)
    blind = MerPO([Batch(*(torch.cat(p) for p in zip(*tasks)))], cfg)  # one task: no inference
    for m in (merpo, blind):
        m.pretrain()
        for _ in range(cfg.steps):
            losses = m.train_step()
        assert all(math.isfinite(v) for v in losses.values())

    def score(m: MerPO) -> float:
        return sum(
            toy_return(lambda o, a=m.adapt(toy_task(g, 64, 10 + i)): m.act(o, a), g)
            for i, g in enumerate(GOALS)
        )

    assert score(merpo) > score(blind) + 2.0, (score(merpo), score(blind))


def _omrl_quick(tmp_path, eval_every):
    """pipelines/omrl_quick.toml at budgets of seconds (two training goals, one test goal),
    its behavior and collect stages run into the lake ``whole``: (spec, whole)."""
    from pathlib import Path

    from pldmm.engine.runner import run_pipeline
    from pldmm.engine.spec import load_spec
    from pldmm.lake.store import Lake

    text = (Path(__file__).parents[1] / "pipelines" / "omrl_quick.toml").read_text()
    pipe = tmp_path / "omrl.toml"
    pipe.write_text(
        text + "\n[tasks]\ntrain = [{goal_x = 0.5, goal_y = 0.5}, {goal_x = -0.5, goal_y = 0.5}]\n"
        "test = [{goal_x = 0.0, goal_y = 0.8}]\n"
    )
    cut = ["behavior.timesteps=256", "collect.train_trajectories=2", "collect.test_trajectories=2"]
    budget = ("steps=4", f"eval_every={eval_every}")
    cut += [f"{code}.{k}" for code in ("focal", "macaw", "merpo") for k in budget]
    cut += ["focal.encoder_steps=2", "merpo.model_steps=2", "merpo.bc_steps=2"]
    cut += ["merpo.adapt_steps=2", "merpo.rollout_batch=8", "merpo.rollout_every=1"]
    spec = load_spec(pipe, cut)
    whole = Lake(tmp_path / "whole")
    run_pipeline(spec, whole, reporter=Reporter(False), until="collect")
    return spec, whole


def _fresh_lake(tmp_path, name, spec, whole):
    """A new lake holding ``whole``'s behavior policy and data only."""
    import shutil

    from pldmm.engine.cache import plan
    from pldmm.lake.store import Lake

    fresh = Lake(tmp_path / name)
    for stage in ("behavior", "collect"):
        k = plan(spec)[stage]
        shutil.copytree(whole.get(k.kind, k.key).path, fresh.root / k.kind / k.key)
    return fresh


class _Logged(Reporter):
    """A reporter that keeps what the stage logs."""

    def __init__(self):
        super().__init__(False)
        self.lines: list[str] = []

    def log(self, message):
        self.lines.append(message)


def _no_second_pretraining(monkeypatch):
    from pldmm_offline.omrl.merpo import MerPO

    def again(self):
        raise AssertionError("the resumed MerPO pretrained again")

    monkeypatch.setattr(MerPO, "pretrain", again)


def _same_artifact(spec, code, whole, fresh):
    from pldmm.engine.cache import plan

    k = plan(spec)[code]
    done, again = whole.get(k.kind, k.key), fresh.get(k.kind, k.key)
    for name in ("results.json", f"{code}.pt"):
        assert again.file(name).read_bytes() == done.file(name).read_bytes(), (code, name)
    return done


@pytest.mark.parametrize(
    "eval_every,between", [(2, False), (4, True)], ids=["at-a-curve-point", "between-points"]
)
def test_a_killed_meta_training_resumes_from_its_last_checkpoint(
    tmp_path, monkeypatch, eval_every, between
):
    """FOCAL, MACAW and MerPO on pipelines/omrl_quick.toml's data at budgets of seconds: a run
    killed at step 3 resumes from its checkpoint at step 2 and commits what the uninterrupted
    run commits, byte for byte. The checkpoint is the curve point at step 2, or, with no point
    there, the one the stage takes between points (every OMRL_CHECKPOINT_S; here every step)."""
    import contextlib

    import pldmm.stages.policies as policies
    from pldmm.engine.progress import Bar
    from pldmm.stages import make_context, run_stage

    every = policies.OMRL_CHECKPOINT_S
    spec, whole = _omrl_quick(tmp_path, eval_every)

    class KilledAtStep3(Reporter):
        @contextlib.contextmanager
        def bar(self, description, total):
            class _Bar(Bar):
                def update(self, completed):
                    if "meta-training" in description and completed == 3:
                        raise KeyboardInterrupt

            yield _Bar()

    for code in ("focal", "macaw", "merpo"):
        monkeypatch.setattr(policies, "OMRL_CHECKPOINT_S", every)  # the reference: as shipped
        run_stage(make_context(whole, spec, Reporter(False)), code)
        if between:  # the killed run checkpoints after every step, between the curve's points
            monkeypatch.setattr(policies, "OMRL_CHECKPOINT_S", 0.0)
        fresh = _fresh_lake(tmp_path, f"fresh-{code}", spec, whole)
        with pytest.raises(KeyboardInterrupt):
            run_stage(make_context(fresh, spec, KilledAtStep3(False)), code)
        logged = _Logged()
        if code == "merpo":  # its checkpoint holds what pretraining made: no second pretraining
            _no_second_pretraining(monkeypatch)
        run_stage(make_context(fresh, spec, logged), code)
        assert f"{code}: resuming meta-training at step 2" in logged.lines
        restored = f"{code}: pretraining restored from the checkpoint" in logged.lines
        assert restored == (code == "merpo")
        done = _same_artifact(spec, code, whole, fresh)
        steps = [
            p[0] for p in json.loads(done.file("results.json").read_text())["results"][0]["curve"]
        ]
        assert steps == ([0, 4] if between else [0, 2, 4])


def test_merpo_killed_in_its_first_curve_point_keeps_its_pretraining(tmp_path, monkeypatch):
    """The checkpoint is taken as soon as pretraining ends: a MerPO killed while it adapts to
    the test tasks for the step-0 point resumes without pretraining, takes that point, and
    commits the uninterrupted run's bytes."""
    import pldmm.stages.policies as policies
    from pldmm.stages import make_context, run_stage

    spec, whole = _omrl_quick(tmp_path, 2)
    run_stage(make_context(whole, spec, Reporter(False)), "merpo")
    fresh = _fresh_lake(tmp_path, "fresh", spec, whole)
    real = policies.episode_returns

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(policies, "episode_returns", killed)  # the first curve point's episodes
    with pytest.raises(KeyboardInterrupt):
        run_stage(make_context(fresh, spec, Reporter(False)), "merpo")
    monkeypatch.setattr(policies, "episode_returns", real)
    _no_second_pretraining(monkeypatch)
    logged = _Logged()
    run_stage(make_context(fresh, spec, logged), "merpo")
    assert "merpo: resuming meta-training at step 0" in logged.lines
    assert "merpo: pretraining restored from the checkpoint" in logged.lines
    _same_artifact(spec, "merpo", whole, fresh)


def test_a_stop_request_checkpoints_the_meta_training_where_it_is_and_it_resumes(
    tmp_path, monkeypatch
):
    """A stop requested at step 3 (no curve point, no checkpoint due): FOCAL, MACAW and MerPO
    save their state there and raise Stopped, with nothing committed; the rerun resumes at
    step 3 and commits what the uninterrupted run commits, byte for byte."""
    import contextlib

    from pldmm.engine import stopping
    from pldmm.engine.cache import plan
    from pldmm.engine.progress import Bar
    from pldmm.stages import make_context, run_stage

    spec, whole = _omrl_quick(tmp_path, eval_every=2)

    class StopAtStep3(Reporter):
        @contextlib.contextmanager
        def bar(self, description, total):
            class _Bar(Bar):
                def update(self, completed):
                    if "meta-training" in description and completed == 3:
                        stopping.request("a test's request")

            yield _Bar()

    for code in ("focal", "macaw", "merpo"):
        run_stage(make_context(whole, spec, Reporter(False)), code)
        fresh = _fresh_lake(tmp_path, f"fresh-{code}", spec, whole)
        try:
            with pytest.raises(stopping.Stopped, match=rf"{code}: stopped at meta-training step 3"):
                run_stage(make_context(fresh, spec, StopAtStep3(False)), code)
        finally:
            stopping.reset()
        k = plan(spec)[code]
        assert not fresh.exists(k.kind, k.key)
        logged = _Logged()
        if code == "merpo":
            _no_second_pretraining(monkeypatch)
        run_stage(make_context(fresh, spec, logged), code)
        assert f"{code}: resuming meta-training at step 3" in logged.lines
        _same_artifact(spec, code, whole, fresh)
