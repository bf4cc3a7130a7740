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
