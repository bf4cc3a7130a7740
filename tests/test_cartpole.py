import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from pldmm_offline.collection import collect_task
from pldmm_offline.families import get_family

FAM = get_family("cartpole_force")


def test_split_matches_table5():
    assert [t["force"] for t in FAM.train_tasks] == [5, 7.5, 10, 12.5, 15]
    assert [t["force"] for t in FAM.test_tasks] == [3, 7, 10, 13, 18]
    assert [FAM.in_range(t) for t in FAM.test_tasks] == [False, True, True, True, False]


def test_force_10_steps_exactly_like_cartpole_v1():
    ours, ref = FAM.env({"force": 10.0}), gym.make("CartPole-v1")
    rng = np.random.default_rng(0)
    for episode in range(3):
        o1, _ = ours.reset(seed=episode)
        o2, _ = ref.reset(seed=episode)
        np.testing.assert_array_equal(o1, o2)
        for _ in range(200):
            a = int(rng.integers(2))
            s1, s2 = ours.step(a), ref.step(a)
            np.testing.assert_array_equal(s1[0], s2[0])
            assert s1[1:3] == s2[1:3]
            if s1[2] or s1[3]:
                break


@pytest.mark.parametrize("force", [3.0, 18.0])
def test_force_changes_the_transition_as_the_equations_say(force):
    env = FAM.env({"force": force})
    obs, _ = env.reset(seed=1)
    x, x_dot, th, th_dot = env.unwrapped.state
    nxt, *_ = env.step(1)  # action 1 pushes with +force
    # gymnasium's cartpole equations, Euler step, written out independently
    mp, mc, half_len, g, tau = 0.1, 1.0, 0.5, 9.8, 0.02
    temp = (force + mp * half_len * th_dot**2 * math.sin(th)) / (mp + mc)
    th_acc = (g * math.sin(th) - math.cos(th) * temp) / (
        half_len * (4.0 / 3.0 - mp * math.cos(th) ** 2 / (mp + mc))
    )
    x_acc = temp - mp * half_len * th_acc * math.cos(th) / (mp + mc)
    expected = [x + tau * x_dot, x_dot + tau * x_acc, th + tau * th_dot, th_dot + tau * th_acc]
    np.testing.assert_allclose(nxt, np.float32(expected), rtol=1e-6)
    nominal = FAM.env({"force": 10.0})
    nominal.reset(seed=1)
    assert not np.allclose(nominal.step(1)[0], nxt)


def test_batched_reward_and_termination_agree_with_env():
    data = collect_task(
        FAM, {"force": 7.0}, lambda o: np.zeros(len(o), int), 20, 1.0, seed=3
    ).validate()
    args = (torch.as_tensor(data.obs), torch.as_tensor(data.action), torch.as_tensor(data.next_obs))
    np.testing.assert_array_equal(FAM.termination_fn(*args).numpy(), data.terminated)
    np.testing.assert_array_equal(FAM.reward_fn(*args).numpy(), data.reward)
    assert data.terminated.any() and not data.terminated.all()


def test_registered_with_gymnasium():
    env = gym.make("pldmm/CartPoleForce-v0", force=5.0)
    assert env.unwrapped.force_mag == 5.0


def test_random_quality_without_a_policy_is_the_data_of_any_policy_at_epsilon_one():
    policy = lambda o: np.zeros(len(o), int)  # noqa: E731
    with_policy = collect_task(FAM, {"force": 7.0}, policy, 6, 1.0, seed=5)
    without = collect_task(FAM, {"force": 7.0}, None, 6, 1.0, seed=5)
    for name in ("obs", "action", "next_obs", "reward", "terminated", "truncated", "episode"):
        np.testing.assert_array_equal(getattr(with_policy, name), getattr(without, name))
    assert len(set(without.action.tolist())) == 2  # both actions: uniform, not the policy's 0
    with pytest.raises(ValueError, match="needs a behavior policy"):
        collect_task(FAM, {"force": 7.0}, None, 2, 0.2, seed=5)
