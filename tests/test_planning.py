"""Planners on systems whose optimum is known, with the true dynamics as the 'model'."""

import math

import numpy as np
import torch

from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.planning import CEMConfig, CEMPlanner, RandomShootingConfig, RandomShootingMPC


class LinearModel:
    """A stand-in MetaModel for s' = s + B a: the planners only call ``next_obs``."""

    def __init__(self, b: torch.Tensor):
        self.b = b

    def next_obs(self, z, obs, action):
        if action.dtype == torch.int64:  # discrete: action 0 -> -1, 1 -> +1 on every dim
            action = (2 * action - 1).to(obs.dtype)[..., None].expand_as(obs)
        return obs + action @ self.b.T


def personalized(b, k=3, s=2):
    return PersonalizedModel(LinearModel(b), torch.zeros(k, 1), torch.zeros(k, s))


def never(obs, action, nxt):
    return torch.zeros(nxt.shape[0], dtype=torch.bool)


def test_cem_finds_the_optimum_of_a_quadratic():
    target = torch.tensor([0.3, -0.6])

    def reward(obs, action, nxt):  # one-step problem: best action is the target
        return -((action - target) ** 2).sum(-1)

    cfg = CEMConfig(candidates=200, horizon=1, elites=20, iterations=8, smoothing=0.1)
    pm = personalized(torch.eye(2))
    planner = CEMPlanner(
        pm, reward, never, -torch.ones(2), torch.ones(2), cfg, torch.Generator().manual_seed(0)
    )
    actions = planner.act(torch.zeros(4, 2))  # 4 episodes at once
    torch.testing.assert_close(actions, target.expand(4, 2), atol=0.03, rtol=0)


def test_cem_steers_a_linear_system_to_its_goal():
    goal = torch.tensor([1.0, -1.0])
    b = torch.tensor([[0.2, 0.0], [0.0, 0.2]])

    def reward(obs, action, nxt):
        return -((nxt - goal) ** 2).sum(-1)

    pm = personalized(b)
    planner = CEMPlanner(
        pm,
        reward,
        never,
        -torch.ones(2),
        torch.ones(2),
        CEMConfig(horizon=8),
        torch.Generator().manual_seed(0),
    )
    state = torch.zeros(3, 2)
    for _ in range(12):
        state = state + planner.act(state) @ b.T
    assert float((state - goal).norm(dim=1).max()) < 0.1


def test_random_shooting_avoids_termination():
    def alive(obs, action, nxt):
        return torch.ones(nxt.shape[0])

    def falls_right(obs, action, nxt):  # terminates once x > 0.5
        return nxt[:, 0] > 0.5

    pm = personalized(torch.eye(2) * 0.3)
    planner = RandomShootingMPC(
        pm, alive, falls_right, 2, RandomShootingConfig(64, 4), torch.Generator().manual_seed(0)
    )
    first = planner.act(torch.tensor([[0.4, 0.0], [-2.0, 0.0]]))
    assert int(first[0]) == 0  # pushing right ends the episode at once


def test_bf16_planning_copy_predicts_like_fp32_and_leaves_the_model_alone():
    from pldmm_offline.model import MetaModel, MetaModelConfig

    cfg = MetaModelConfig(latent_dim=4, decoder_width=64, encoder_width=16, encoder_ff_width=32)
    model = MetaModel(3, 2, False, cfg).eval()
    pm = PersonalizedModel(model, torch.randn(5, 4), torch.zeros(5, 3))
    fast = pm.for_planning("bf16")
    obs, act = torch.randn(7, 5, 3), torch.rand(7, 5, 2) * 2 - 1
    exact, approx = pm.members_step(obs, act), fast.members_step(obs, act)
    assert approx.dtype == torch.float32
    torch.testing.assert_close(approx, exact, rtol=0.05, atol=0.05)
    assert model.decoder.net[0].weight.dtype == torch.float32
    assert pm.for_planning("fp32") is pm


def test_summaries_count_diverged_episodes_instead_of_turning_nan():
    from pldmm_offline.evaluation import Summary

    s = Summary.of(np.array([1.0, np.nan, 3.0, np.inf]))
    assert (s.mean, s.std, s.nonfinite) == (2.0, 1.0, 2)
    assert Summary.of(np.array([4.0, 4.0])).to_dict() == {"mean": 4.0, "std": 0.0, "nonfinite": 0}
    none = Summary.of(np.array([np.nan]))
    assert math.isnan(none.mean) and none.nonfinite == 1


class Clock:
    """A one-member model whose state is the time step: s' = s + 1 (the planner's Dynamics)."""

    num_members = 1

    def members_step(self, obs, action):
        return obs + 1


def test_random_shooting_keeps_the_carried_over_plan():
    # reward 1 for matching a fixed pattern of 4 actions at each time step; the plan kept from
    # the previous step, shifted by one, is a candidate, so the chosen plan never scores below
    # it on the h - 1 steps they share; without the carried plan, fresh samples often do
    h, steps = 30, 40
    pattern = torch.randint(4, (steps + h + 1,), generator=torch.Generator().manual_seed(1))

    def match(obs, action, nxt):
        return (action == pattern[obs[:, 0].long()]).float()

    def score(plan, t):  # the planner's objective for a plan made at time t
        return int((plan == pattern[t : t + len(plan)]).sum())

    def drops(warm_start: bool) -> int:
        cfg = RandomShootingConfig(candidates=256, horizon=h, warm_start=warm_start)
        planner = RandomShootingMPC(Clock(), match, never, 4, cfg, torch.Generator().manual_seed(0))
        plan, worse = planner.plan(torch.zeros(1, 1))[0], 0
        for t in range(1, steps):
            new = planner.plan(torch.full((1, 1), float(t)))[0]
            worse += score(new, t) < score(plan[1:], t)
            plan = new
        return worse

    assert drops(warm_start=True) == 0
    assert drops(warm_start=False) >= 5


def test_carried_over_plans_stay_with_their_episodes():
    pattern = torch.zeros(100, dtype=torch.int64)

    def match(obs, action, nxt):
        return (action == pattern[obs[:, 0].long()]).float()

    planner = RandomShootingMPC(
        Clock(), match, never, 5, RandomShootingConfig(8, 6), torch.Generator().manual_seed(0)
    )
    planner.plan(torch.zeros(3, 1))
    memory = planner.memory.clone()
    planner.plan(torch.ones(2, 1), torch.tensor([0, 2]))  # episode 1 has finished
    torch.testing.assert_close(planner.memory[1], memory[1])  # untouched
    assert planner.actions == 5


def test_cem_warm_start_changes_the_first_iterations_mean():
    target = torch.tensor([0.9])

    def reward(obs, action, nxt):
        return -((action - target) ** 2).sum(-1)

    cfg = CEMConfig(candidates=64, horizon=10, elites=8, iterations=2, init_std=0.05)
    box = (-torch.ones(1), torch.ones(1))
    warm = CEMPlanner(
        personalized(torch.eye(1), s=1), reward, never, *box, cfg, torch.Generator().manual_seed(0)
    )
    rows = torch.arange(2)
    torch.testing.assert_close(warm.initial_mean(rows), torch.zeros(2, 10, 1))  # box centre
    plan = warm.plan(torch.zeros(2, 1))
    first = warm.initial_mean(rows)
    torch.testing.assert_close(first[:, :-1], plan[:, 1:])  # the solution shifted by one
    torch.testing.assert_close(first[:, -1], torch.zeros(2, 1))  # the new step at the centre
    assert float(first[:, 0].abs().min()) > 0.01

    # a small sigma moves the mean slowly: starting where the last solution ended gets nearer
    # the target step after step, restarting from the centre never does
    cold = CEMPlanner(
        personalized(torch.eye(1), s=1),
        reward,
        never,
        *box,
        CEMConfig(**{**cfg.to_dict(), "warm_start": False}),
        torch.Generator().manual_seed(0),
    )
    for _ in range(12):
        a_warm, a_cold = warm.act(torch.zeros(2, 1)), cold.act(torch.zeros(2, 1))
    assert float((a_warm - target).abs().max()) < float((a_cold - target).abs().min()) - 0.2


class Diverging:
    """Member 0 is fine; for action 1 the model's prediction turns NaN."""

    num_members = 2

    def members_step(self, obs, action):
        bad = (action == 1)[..., None]
        return torch.where(bad, torch.nan, obs + 1)


def test_non_finite_returns_rank_last_and_are_counted():
    from pldmm_offline.planning import rollout_returns

    def reward(obs, action, nxt):  # action 1 would look best if NaN ranked high
        return nxt[:, 0] * 0 + action.float()

    actions = torch.tensor([[[0, 0], [0, 1], [1, 1]]])  # (E=1, C=3, h=2)
    returns = rollout_returns(Diverging(), reward, never, torch.zeros(1, 1), actions)
    assert returns.tolist() == [[0.0, -math.inf, -math.inf]]

    planner = RandomShootingMPC(
        Diverging(),
        reward,
        never,
        2,
        RandomShootingConfig(64, 1),
        torch.Generator().manual_seed(0),
    )
    first = planner.act(torch.zeros(4, 1))
    assert (first == 0).all()  # NaN for action 1: the finite plan wins in every episode
    assert 0 < planner.nonfinite_candidates < planner.scored_candidates == 4 * 64
    assert planner.counters()["nonfinite_candidates"] == planner.nonfinite_candidates


def test_ceiling_planner_keeps_cartpole_up_for_200_steps():
    from pldmm_offline.evaluation import episode_returns
    from pldmm_offline.families import get_family
    from pldmm_offline.planning import KnownDynamics

    fam = get_family("cartpole_force")
    task = {"force": 10.0}
    planner = RandomShootingMPC(
        KnownDynamics.of(fam, task),
        fam.reward_fn,
        fam.termination_fn,
        2,
        RandomShootingConfig(200, 30),
        torch.Generator().manual_seed(0),
    )
    returns = episode_returns(fam, task, planner.act, 2, seed=0)
    assert list(returns) == [200.0, 200.0]
    assert planner.nonfinite_candidates == 0


def test_true_steps_agree_with_the_envs():
    from pldmm_offline.families import get_family

    for name in ("cartpole_force", "cartpole_length", "mountaincar_gravity", "point_robot"):
        fam = get_family(name)
        for task in (fam.test_tasks[0], fam.test_tasks[-1]):
            env = fam.env(task)
            env.action_space.seed(0)
            obs, _ = env.reset(seed=0)
            for _ in range(60):
                a = env.action_space.sample()
                nxt, _, terminated, truncated, _ = env.step(a)
                pred = fam.true_step(
                    task, torch.as_tensor(obs)[None], torch.as_tensor(np.asarray(a))[None]
                )
                torch.testing.assert_close(pred[0], torch.as_tensor(nxt), atol=1e-5, rtol=1e-4)
                obs = nxt
                if terminated or truncated:
                    obs, _ = env.reset()


def test_mountaincar_bonus_prefers_the_highest_climb():
    from pldmm_offline.families import get_family

    fam = get_family("mountaincar_gravity")
    states = torch.tensor(
        [[[-0.5, 0.0], [-0.3, 0.0], [-0.4, 0.0]], [[-0.5, 0.0], [-0.6, 0.0], [-0.2, 0.0]]]
    )
    torch.testing.assert_close(fam.planning_bonus(states), torch.tensor([-0.003, -0.002]))


def _grouped_against_alone(family_name, task, discrete, planner_of, groups=3, per=2, steps=12):
    """Returns of ``groups`` seeds' episodes planned as one batch and one seed at a time."""
    from pldmm_offline.evaluation import episode_returns, episode_seeds
    from pldmm_offline.families import get_family
    from pldmm_offline.model import MetaModel, MetaModelConfig

    fam = get_family(family_name)
    env = fam.env(task)
    s = env.observation_space.shape[0]
    a = int(env.action_space.n) if discrete else env.action_space.shape[0]
    cfg = MetaModelConfig(latent_dim=2, decoder_width=32, encoder_width=8, encoder_ff_width=16)
    torch.manual_seed(0)
    model = MetaModel(s, a, discrete, cfg).eval()
    pm = PersonalizedModel(model, torch.randn(3, 2), torch.zeros(3, s))
    reward = fam.reward_fn_for(task)
    alone, counted = [], []
    for g in range(groups):
        planner = planner_of(fam, pm, reward, torch.Generator().manual_seed(100 + g), 0)
        alone.append(
            episode_returns(fam, task, planner.act, per, seed=7 + g, max_episode_steps=steps)
        )
        counted.append(planner.counters())
    gens = [torch.Generator().manual_seed(100 + g) for g in range(groups)]
    batched = planner_of(fam, pm, reward, gens, per)
    seeds = np.concatenate([episode_seeds(7 + g, per) for g in range(groups)])
    together = episode_returns(fam, task, batched.act, groups * per, seeds, steps)
    return np.concatenate(alone), together, counted, [batched.counters(g) for g in range(groups)]


def test_grouped_cem_plans_each_seed_as_it_would_alone():
    def cem(fam, pm, reward, gen, size):
        space = fam.env(fam.nominal).action_space
        low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
        cfg = CEMConfig(candidates=24, horizon=5, elites=6, iterations=2)
        return CEMPlanner(pm, reward, fam.termination_fn, low, high, cfg, gen, group_size=size)

    alone, together, counted, grouped = _grouped_against_alone(
        "point_robot", {"goal_x": 0.3, "goal_y": -0.4}, False, cem
    )
    np.testing.assert_allclose(together, alone, rtol=1e-5, atol=1e-5)
    assert len(set(np.round(alone, 6))) > 1  # the seeds differ, so must their episodes
    assert grouped == counted


def test_grouped_random_shooting_plans_each_seed_as_it_would_alone():
    def rs(fam, pm, reward, gen, size):
        cfg = RandomShootingConfig(candidates=32, horizon=6)
        return RandomShootingMPC(pm, reward, fam.termination_fn, 2, cfg, gen, group_size=size)

    alone, together, counted, grouped = _grouped_against_alone(
        "cartpole_force", {"force": 10.0}, True, rs, steps=20
    )
    np.testing.assert_array_equal(together, alone)
    assert grouped == counted


def test_bench_plan_times_the_model_and_the_ceiling():
    import json

    from typer.testing import CliRunner

    from pldmm.cli.app import app

    args = ["bench", "plan", "--setting", "point_robot", "--episodes", "2", "--calls", "1"]
    args += ["--set", "evaluate.candidates=20", "--set", "evaluate.horizon=3"]
    args += ["--set", "evaluate.elites=5", "--ceiling-episodes", "1", "--json"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["candidates"] == 20 and doc["model_cpu_s_per_action"] > 0
    assert doc["ceiling_cpu_s_per_action"] > 0
    returns = [v for k, v in doc.items() if k.startswith("ceiling_return_test-")]
    assert len(returns) == 20 and all(len(v) == 1 and v[0] < 0 for v in returns)


class Unshared:
    """The personalized model's members without the latent precompute (z concatenated)."""

    def __init__(self, pm):
        self.pm, self.num_members = pm, pm.num_members

    def members_step(self, obs, action):
        z = self.pm.z.expand(*obs.shape[:-1], self.pm.z.shape[-1])
        return self.pm.model.next_obs(z, obs, action)


def test_latent_precompute_leaves_predictions_and_plans_unchanged():
    from pldmm_offline.model import MetaModel, MetaModelConfig

    cfg = MetaModelConfig(latent_dim=4, decoder_width=64, encoder_width=16, encoder_ff_width=32)
    torch.manual_seed(1)
    model = MetaModel(3, 2, False, cfg).eval()
    pm = PersonalizedModel(model, torch.randn(5, 4), torch.zeros(5, 3))
    obs, act = torch.randn(7, 5, 3), torch.rand(7, 5, 2) * 2 - 1
    torch.testing.assert_close(pm.members_step(obs, act), Unshared(pm).members_step(obs, act))
    assert pm._share is not None  # the share was computed and kept for the next call
    plans, start = [], torch.randn(4, 3)
    for m in (pm, Unshared(pm)):
        cem = CEMConfig(candidates=40, horizon=6, elites=8, iterations=3)
        planner = CEMPlanner(
            m,
            lambda o, a, n: -n.square().sum(-1),
            never,
            -torch.ones(2),
            torch.ones(2),
            cem,
            torch.Generator().manual_seed(3),
        )
        plans.append(torch.stack([planner.plan(start) for _ in range(3)]))
    torch.testing.assert_close(plans[0], plans[1], rtol=1e-5, atol=1e-5)
    pm.z.add_(1.0)  # new latents in place: the cached share is recomputed, not reused
    torch.testing.assert_close(pm.members_step(obs, act), Unshared(pm).members_step(obs, act))


class CountingRows:
    """The true dynamics of a task, counting the model rows each call steps."""

    def __init__(self, known):
        self.known, self.num_members, self.rows = known, known.num_members, 0

    def members_step(self, obs, action):
        self.rows += obs.shape[:-1].numel()
        return self.known.members_step(obs, action)


def test_compaction_drops_finished_candidates_and_keeps_every_score():
    from pldmm_offline.families import get_family
    from pldmm_offline.planning import KnownDynamics, rollout_returns

    fam = get_family("cartpole_force")
    gen = torch.Generator().manual_seed(0)
    obs = torch.tensor([[0.5, 0.3, 0.05, -0.2]])
    actions = torch.randint(0, 2, (1, 1000, 50), generator=gen)  # random shooting's candidates
    counted = {}
    scores = {}
    for compact in (False, True):
        model = CountingRows(KnownDynamics.of(fam, {"force": 10.0}))
        scores[compact] = rollout_returns(
            model, fam.reward_fn, fam.termination_fn, obs, actions, compact=compact
        )
        counted[compact] = model.rows
    assert torch.equal(scores[True], scores[False])  # row-wise dynamics: bit for bit
    assert scores[False].min() < 50 and scores[False].max() == 50  # some fall, some survive
    assert counted[False] == 1000 * 50
    assert counted[True] < 0.6 * counted[False]  # the fallen candidates were not stepped on
    # K = 3 members, each driven by its own latent (a random walk that drifts with z): members
    # of one candidate fall at different steps, and the scores are still the same
    pm = PersonalizedModel(DriftModel(), torch.tensor([[-1.0], [0.0], [1.0]]), obs)
    on, off = (
        rollout_returns(pm, fam.reward_fn, fam.termination_fn, obs, actions, compact=c)
        for c in (True, False)
    )
    assert torch.equal(on, off)
    assert len(set(on.flatten().tolist())) > 10  # member-averaged scores of many kinds


class DriftModel:
    """A stand-in MetaModel: each push moves x and theta by ±0.02, plus 0.01·z of drift."""

    def next_obs(self, z, obs, action):
        push = (2 * action - 1).to(obs.dtype)[..., None]
        return obs + 0.02 * push * torch.tensor([5.0, 0.0, 1.0, 0.0]) + 0.01 * z
