"""The policy stages' evaluation episodes as one batch: episodes of several test tasks (a vector
of true envs) and of several policies run together, each with its own seed, and return what
they return run apart (the old one-run-at-a-time path)."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import TINY_COMBO
from stable_baselines3 import PPO
from test_combo import make as make_combo

from pldmm.engine.context import seed_for
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm_offline.combo import actors_act, train_combo, train_combos
from pldmm_offline.ensemble import member_rows, stack_mlps
from pldmm_offline.evaluation import episode_returns, episode_seeds, mpc_return, stateless
from pldmm_offline.families import get_family, register_family
from pldmm_offline.model import mlp
from pldmm_offline.offpolicy import Actor
from pldmm_offline.ppo import policy_act


def lean_back(obs: torch.Tensor) -> torch.Tensor:
    """CartPole: push the way the pole leans (a deterministic policy that survives a while)."""
    return (obs[:, 2] > 0).long()


def test_episodes_of_several_tasks_run_as_one_batch_as_they_run_alone():
    fam = get_family("cartpole_force")
    tasks = [{"force": 3.0}, {"force": 18.0}]
    alone = [
        episode_returns(fam, t, stateless(lean_back), 4, seed=10 + i) for i, t in enumerate(tasks)
    ]
    seeds = np.concatenate([episode_seeds(10 + i, 4) for i in range(2)])
    together = episode_returns(
        fam, [t for t in tasks for _ in range(4)], stateless(lean_back), 8, seeds
    )
    np.testing.assert_array_equal(together, np.concatenate(alone))
    assert not np.array_equal(alone[0], alone[1])  # the forces differ, so must the episodes


def test_stacked_networks_give_each_row_its_own_networks_output():
    nets = [mlp(5, 16, 2, 3) for _ in range(3)]  # three differently initialized networks
    g = torch.Generator().manual_seed(0)
    x = torch.randn(12, 5, generator=g)
    group = torch.tensor([2, 0, 1, 0, 2, 2, 1, 0, 0, 2, 1, 1])
    rng = torch.get_rng_state()
    out = member_rows(stack_mlps(nets), x, group)
    assert torch.equal(rng, torch.get_rng_state())  # stacking draws nothing
    with torch.no_grad():
        for k, net in enumerate(nets):  # to float rounding: another matmul kernel
            torch.testing.assert_close(out[group == k], net(x[group == k]), rtol=1e-6, atol=1e-7)
        alone = torch.cat([net(x) for net in nets])
    assert not torch.allclose(alone[:12], alone[12:24])  # the networks differ
    with pytest.raises(ValueError, match="different layouts"):
        stack_mlps([mlp(5, 16, 2, 3), mlp(5, 16, 1, 3)])


def _lockstep_combos():
    return [make_combo(steps=40, rollout_every=10, eval_every=10, seed=s) for s in (1, 2)]


def test_combos_in_lockstep_train_and_evaluate_as_they_would_alone():
    probe = torch.linspace(-1, 1, 7)[:, None]
    alone = _lockstep_combos()
    alone_curves = [train_combo(c, lambda c: c.act(probe)[:, 0].numpy()) for c in alone]
    together = _lockstep_combos()
    owner = np.array([0] * 7 + [1] * 7)

    def evaluate(due):
        act = actors_act([together[j] for j in due], owner[: 7 * len(due)])
        out = act(probe.repeat(len(due), 1), torch.arange(7 * len(due)))[:, 0].numpy()
        return np.split(out, len(due))

    curves = train_combos(together, evaluate)
    for a, b, c, d in zip(alone, together, alone_curves, curves, strict=True):
        assert [r["gradient_steps"] for r in d] == [0, 10, 20, 30, 40]
        for r, q in zip(c, d, strict=True):  # same updates, same losses, the same returns
            assert r.keys() == q.keys()
            assert {k: r[k] for k in r if "return" not in k} == {
                k: q[k] for k in q if "return" not in k
            }
            assert q["return"] == pytest.approx(r["return"], rel=1e-6, abs=1e-7)  # stacked
        for k, v in a.actor.state_dict().items():
            assert torch.equal(v, b.actor.state_dict()[k])
    assert curves[0] != curves[1]  # two seeds, two runs


def test_ppo_stage_returns_are_each_run_evaluated_alone(tmp_path, tiny_doc):
    tiny_doc["tasks"] = {"test": [{"force": 7.0}, {"force": 13.0}]}
    tiny_doc["ppo"] = {
        "timesteps": 128,
        "num_envs": 4,
        "n_steps": 32,
        "batch_size": 64,
        "n_epochs": 1,
        "eval_episodes": 3,
        "eval_repeats": 2,
        "repeats": 2,
    }
    spec = spec_from_dict(tiny_doc)
    lake = Lake(tmp_path / "lake")
    result = run_pipeline(spec, lake, reporter=Reporter(False))
    art = lake.find(result.stages["ppo"].key)
    fam, cfg = get_family(spec.family), spec.ppo
    for i, row in enumerate(json.loads(art.file("results.json").read_text())):
        alone = []
        for r in range(cfg.repeats):  # the old path: one run's episodes at a time
            agent = PPO("MlpPolicy", fam.env(row["params"]), device="cpu")
            state = art.file(f"ppo-{row['task_id']}{'' if r == 0 else f'-run{r}'}.pt")
            agent.policy.load_state_dict(torch.load(state, weights_only=True))
            _, returns = mpc_return(
                fam,
                row["params"],
                stateless(policy_act(agent)),
                cfg.eval_episodes,
                cfg.eval_repeats,
                seed_for(cfg.seed, i, 2, r),
            )
            alone.append(returns)
        np.testing.assert_allclose(row["ppo_returns"], np.concatenate(alone), rtol=1e-6)
    rows = json.loads(art.file("results.json").read_text())
    assert rows[0]["ppo_returns"] != rows[1]["ppo_returns"]


def test_combo_stage_returns_are_each_actor_evaluated_alone(tmp_path, tiny_doc):
    full = get_family("point_robot")  # the same env, 2 training tasks and 2 test tasks
    register_family(
        dataclasses.replace(
            full,
            name="point_robot_two",
            gym_id=None,
            train_tasks=full.train_tasks[:2],
            test_tasks=full.test_tasks[:2],
        ),
        replace=True,
    )
    tiny_doc["pipeline"]["family"] = "point_robot_two"
    tiny_doc["behavior"] = {"timesteps": 200, "hyperparams": {"learning_starts": 10_000}}
    tiny_doc["collect"] = {"train_trajectories": 2, "test_trajectories": 2}
    tiny_doc["evaluate"].update(
        elites=4, iterations=1, prediction_repeats=1, mpc_episodes=2, mpc_repeats=2
    )
    tiny_doc["combo"] = {**TINY_COMBO, "eval_episodes": 2}
    spec = spec_from_dict(tiny_doc)
    lake = Lake(tmp_path / "lake")
    result = run_pipeline(spec, lake, reporter=Reporter(False))
    art = lake.find(result.stages["combo"].key)
    fam, cfg, ev = get_family(spec.family), spec.combo, spec.evaluate
    env = fam.env(fam.nominal)
    space, obs_dim = env.action_space, env.observation_space.shape[0]
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    rows = json.loads(art.file("results.json").read_text())
    for i, row in enumerate(rows):  # the old path: one test task's episodes at a time
        actor = Actor(obs_dim, space.shape[0], cfg.hidden, cfg.layers)
        actor.load_state_dict(torch.load(art.file(f"combo-{row['task_id']}.pt"), weights_only=True))

        def act(obs, actor=actor):
            with torch.no_grad():
                return low + (actor(obs, deterministic=True)[0] + 1) * (high - low) / 2

        _, alone = mpc_return(
            fam,
            row["params"],
            stateless(act),
            ev.mpc_episodes,
            ev.mpc_repeats,
            seed_for(cfg.seed, i, 2),
            ev.max_episode_steps or None,
        )
        np.testing.assert_allclose(row["combo_returns"], alone, rtol=1e-5, atol=1e-6)
        assert [p[0] for p in row["combo_curve"]] == [0, 10, 20]
    assert rows[0]["combo_returns"] != rows[1]["combo_returns"]


def test_bench_policy_eval_and_combo_report_their_rates():
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    runner = CliRunner()
    args = ["bench", "policy-eval", "--setting", "point_robot", "--tasks", "2", "--runs", "2"]
    r = runner.invoke(app, [*args, "--episodes", "3", "--steps", "5", "--rounds", "1", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    for name, policies, episodes in (("ppo", 4, 12), ("combo", 2, 2 * 5)):
        side = doc[name]
        assert (side["policies"], side["episodes"]) == (policies, episodes)
        assert side["speedup"] == pytest.approx(side["alone_s"] / side["together_s"])
        assert side["max_return_difference"] < 1e-4  # the same episodes, batched or not
    r = runner.invoke(app, [*args, "--episodes", "0"])
    assert r.exit_code == 2 and "--episodes" in r.stderr
    combo = ["bench", "combo", "--setting", "point_robot", "--updates", "3"]
    r = runner.invoke(app, [*combo, "--rollout-batch", "64", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["gflop_per_update"] > 0 and doc["rollout_gflop"] > 0
    assert doc["gflops"] == pytest.approx(doc["updates_per_s"] * doc["gflop_per_update"])
    assert doc["peak_fraction"] == pytest.approx(doc["gflops"] / doc["matmul_gflops"])
    assert doc["seconds_per_update_with_rollouts"] > 1 / doc["updates_per_s"]
    # a pipeline's [combo] is what is benchmarked, with --set on top of it
    claims = ["--pipeline", "pipelines/claims/point_robot.toml", "--set", "combo.layers=3"]
    r = runner.invoke(app, [*combo, *claims, "--rollout-batch", "64", "--json"])
    assert r.exit_code == 0, r.output
    assert (json.loads(r.stdout)["hidden"], json.loads(r.stdout)["layers"]) == (64, 3)


def test_bench_ppo_and_omrl_report_steps_per_cpu_second():
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    runner = CliRunner()
    r = runner.invoke(
        app, ["bench", "ppo", "--setting", "point_robot", "--timesteps", "1", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["timesteps"] == doc["num_envs"] * 128  # SB3 finishes its first rollout
    assert doc["steps_per_cpu_s"] > 0 and doc["steps_per_s"] > 0
    args = ["bench", "omrl", "--setting", "point_robot", "--steps", "2", "--json"]
    for method in ("focal", "macaw"):
        r = runner.invoke(app, [*args, "--method", method])
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["steps_per_cpu_s"] > 0
    r = runner.invoke(app, [*args, "--method", "merpo-not-yet"])
    assert r.exit_code == 2 and "--method" in r.stderr
    # MerPO at a pipeline's table: its first step holds a rollout round, timed apart from the
    # later steps and charged to a step by its share (one round every rollout_every steps)
    small = ["merpo.rollout_batch=200", "merpo.model_hidden=16", "merpo.latent_steps=1"]
    claims = ["--pipeline", "pipelines/claims/point_robot.toml", "--method", "merpo"]
    r = runner.invoke(app, [*args, *claims, *(f"--set={s}" for s in small)])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert (doc["hidden"], doc["layers"], doc["steps"]) == (64, 2, 2)  # the file's networks
    per_step = 1 / doc["steps_per_cpu_s"]
    share = max(doc["first_step_cpu_s"] - per_step, 0.0) / 250  # MerPO's rollout_every
    assert doc["cpu_s_per_step_with_rollouts"] == pytest.approx(per_step + share)
    assert doc["pretrain_cpu_s"] > 0 and doc["adapt_cpu_s"] > 0
    r = runner.invoke(app, [*args, "--method", "merpo", "--set", "merpo.hiden=64"])
    assert r.exit_code == 2 and "hiden" in r.stderr


def test_a_killed_ppo_stage_resumes_at_the_first_untrained_run(tmp_path, tiny_doc):
    import contextlib
    import shutil

    from pldmm.engine.cache import plan
    from pldmm.engine.progress import Bar
    from pldmm.lake.work import USERS
    from pldmm.stages import make_context, run_stage

    tiny_doc["tasks"] = {"test": [{"force": 7.0}, {"force": 13.0}]}
    tiny_doc["ppo"] = {"timesteps": 64, "num_envs": 2, "n_steps": 32, "batch_size": 32,
                       "n_epochs": 1, "eval_episodes": 2, "repeats": 2}  # fmt: skip
    spec = spec_from_dict(tiny_doc)
    whole = Lake(tmp_path / "whole")
    result = run_pipeline(spec, whole, reporter=Reporter(False))
    k = plan(spec)["ppo"]
    fresh = Lake(tmp_path / "fresh")
    for stage in ("behavior", "collect", "train", "adapt"):
        up = plan(spec)[stage]
        shutil.copytree(whole.get(up.kind, up.key).path, fresh.root / up.kind / up.key)

    class Killed(Reporter):  # killed in the middle of the third run's training
        runs = 0

        @contextlib.contextmanager
        def bar(self, description, total):
            Killed.runs += 1
            third = Killed.runs == 3

            class _Bar(Bar):
                def update(self, completed):
                    if third:
                        raise KeyboardInterrupt

            yield _Bar()

    with pytest.raises(KeyboardInterrupt):
        run_stage(make_context(fresh, spec, Killed(enabled=False)), "ppo")
    (work,) = (fresh.root / "_units" / k.kind).iterdir()  # the shelf of the trained runs
    assert sorted(p.name for p in work.iterdir() if not p.name.startswith(".")) == [
        USERS,  # the key of the stage that filled it: `lake publish --work` carries the shelf
        "test-00",
        "test-00-run1",
    ]  # the two finished runs, sealed
    assert sorted(p.name for p in (work / USERS).iterdir()) == [k.key, f"{k.key}.seal"]
    log: list[str] = []

    class Logged(Reporter):
        def log(self, message):
            log.append(message)

    run_stage(make_context(fresh, spec, Logged(enabled=False)), "ppo")
    assert sum("trained by an earlier run" in m for m in log) == 2  # not trained again
    done, again = whole.get(k.kind, k.key), fresh.get(k.kind, k.key)
    assert again.file("results.json").read_text() == done.file("results.json").read_text()
    for name in ("ppo-test-00.pt", "ppo-test-00-run1.pt", "ppo-test-01-run1.pt"):
        assert again.file(name).read_bytes() == done.file(name).read_bytes()
    assert result.stages["ppo"].key == k.key and not (fresh.root / "_work" / k.kind).exists()
    # a third run per task and more evaluation episodes: another key, the four runs reused
    tiny_doc["ppo"] |= {"repeats": 3, "eval_episodes": 3}
    grown = spec_from_dict(tiny_doc)
    log.clear()
    run_stage(make_context(fresh, grown, Logged(enabled=False)), "ppo")
    assert sum("trained by an earlier run" in m for m in log) == 4
    g = plan(grown)["ppo"]
    assert g.key != k.key
    more = fresh.get(g.kind, g.key)
    for name in ("ppo-test-00.pt", "ppo-test-01-run1.pt"):
        assert more.file(name).read_bytes() == done.file(name).read_bytes()
    assert more.file("ppo-test-01-run2.pt").is_file()
