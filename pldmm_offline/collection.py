"""ε-mixed offline data (paper Appendix B.1.5).

In every task, each action is uniformly random with probability ε and the behavior policy's
otherwise. Data qualities: pure (ε = 0), eps20 (0.2), eps40 (0.4), random (1.0), named as in
the paper's tables (``../shared/paper/README.md`` notes the paper's own ambiguity about ε).

All trajectories of a task run as parallel envs with one batched policy call per step.
Collection is deterministic for a seed: env resets, random-action coins and random actions
come from generators derived from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from .behavior import BehaviorConfig, train_behavior
from .data import EpisodeBuilder, Transitions
from .families import Params, TaskFamily
from .ranges import COUNT, NONNEGATIVE, RangedConfig

QUALITIES: dict[str, float] = {"pure": 0.0, "eps20": 0.2, "eps40": 0.4, "random": 1.0}


@dataclass(frozen=True)
class CollectConfig(RangedConfig):
    """What the collect stage gathers (B.1.5)."""

    quality: str = "eps20"  # pure | eps20 | eps40 | random
    train_trajectories: Annotated[int, COUNT] = 100  # per training task; B.1.5
    test_trajectories: Annotated[int, COUNT] = 5  # per test task, used for adaptation (K); B.1.5
    format: Literal["parquet", "hdf5"] = "parquet"  # storage format of the lake partitions
    # epsilon: one behavior policy (trained on the nominal task) mixed with random actions
    # (B.1.5); replay: a policy trained on each task, its training experience kept as the data,
    # a mixture of behavior policies (B.2.2)
    mode: Literal["epsilon", "replay"] = "epsilon"
    seed: Annotated[int, NONNEGATIVE] = 0


def epsilon_of(quality: str) -> float:
    try:
        return QUALITIES[quality]
    except KeyError:
        raise ValueError(f"unknown data quality {quality!r} (known: {sorted(QUALITIES)})") from None


def collect_task(
    family: TaskFamily,
    task: Params,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    trajectories: int,
    epsilon: float,
    seed: int,
    first_episode_id: int = 0,
) -> Transitions:
    """``trajectories`` ε-mixed episodes in ``task``; episode ids start at ``first_episode_id``.

    ``policy=None`` takes uniformly random actions (ε = 1, the "random" quality) without a
    behavior policy; it draws the same random numbers as any policy at ε = 1, so the data are
    the same."""
    if policy is None and epsilon < 1.0:
        raise ValueError(f"epsilon = {epsilon} < 1 needs a behavior policy")
    ss = np.random.SeedSequence(seed)
    reset_seeds = ss.spawn(1)[0].generate_state(trajectories)
    rng = np.random.default_rng(ss.spawn(2)[1])
    envs = [family.env(task) for _ in range(trajectories)]
    space = envs[0].action_space
    discrete = hasattr(space, "n")
    obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(envs, reset_seeds)]).astype(np.float32)
    steps = np.zeros(trajectories, np.int32)
    active = np.ones(trajectories, bool)
    out = EpisodeBuilder()
    while active.any():
        idx = np.flatnonzero(active)
        coin = rng.random(len(idx)) < epsilon
        random_actions: np.ndarray
        if isinstance(space, gym.spaces.Discrete):
            random_actions = rng.integers(0, int(space.n), size=len(idx))
        else:
            assert isinstance(space, gym.spaces.Box)
            random_actions = rng.uniform(space.low, space.high, size=(len(idx), *space.shape))
        actions = random_actions if policy is None else np.asarray(policy(obs[idx]))
        actions = np.where(coin.reshape(-1, *([1] * (actions.ndim - 1))), random_actions, actions)
        nxt = np.empty((len(idx), obs.shape[1]), np.float32)
        rew = np.empty(len(idx), np.float32)
        term = np.empty(len(idx), bool)
        trunc = np.empty(len(idx), bool)
        for j, i in enumerate(idx):
            o, r, te, tr, _ = envs[i].step(actions[j].item() if discrete else actions[j])
            nxt[j], rew[j], term[j], trunc[j] = o, r, te, tr
        out.add(first_episode_id + idx, steps[idx], obs[idx], actions, nxt, rew, term, trunc)
        obs[idx] = nxt
        steps[idx] += 1
        active[idx] = ~(term | trunc)
    for e in envs:
        e.close()
    return out.build(discrete)


class ReplayRecorder(BaseCallback):
    """Records every environment step an SB3 agent takes while it learns (its experience)."""

    def __init__(self, discrete: bool) -> None:
        super().__init__()
        self.discrete = discrete
        self.out = EpisodeBuilder()
        self.episode = np.zeros(0, np.int64)  # per env; sized at the first step
        self.step_index = np.zeros(0, np.int32)
        self.next_episode = 0

    def _on_step(self) -> bool:
        loc = self.locals
        n = self.training_env.num_envs
        if len(self.episode) == 0:
            self.episode = np.arange(n)
            self.step_index = np.zeros(n, np.int32)
            self.next_episode = n
        obs = np.asarray(self.model._last_obs, np.float32)  # the state the action was taken in
        new_obs = np.array(loc["new_obs"], np.float32)
        actions = np.asarray(loc.get("clipped_actions", loc["actions"]))
        infos, dones = loc["infos"], np.asarray(loc["dones"])
        truncated = np.array([bool(i.get("TimeLimit.truncated", False)) for i in infos])
        for i in np.flatnonzero(dones):
            new_obs[i] = infos[i]["terminal_observation"]  # the real next state, before reset
        self.out.add(
            self.episode.copy(),
            self.step_index.copy(),
            obs,
            actions.reshape(n) if self.discrete else actions.reshape(n, -1),
            new_obs,
            np.asarray(loc["rewards"]),
            dones & ~truncated,
            truncated,
        )
        self.step_index += 1
        for i in np.flatnonzero(dones):
            self.episode[i] = self.next_episode
            self.next_episode += 1
            self.step_index[i] = 0
        return True

    def episodes(self) -> Transitions:
        """The complete episodes recorded (an episode cut off by the end of training is
        dropped)."""
        data = self.out.build(self.discrete)
        starts, lengths = data.episode_bounds()
        last = data.terminated | data.truncated
        complete = np.flatnonzero(last[starts + lengths - 1])
        return data.select_episodes(complete)


def collect_replay(
    family: TaskFamily,
    task: Params,
    behavior: BehaviorConfig,
    trajectories: int,
    seed: int,
    first_episode_id: int = 0,
) -> Transitions:
    """B.2.2: train a policy on ``task`` and keep ``trajectories`` episodes of its experience,
    evenly spaced over training, so early (poor) and late (good) behavior are both in the data.
    """
    env = family.env(task)
    discrete = hasattr(env.action_space, "n")
    recorder = ReplayRecorder(discrete)
    train_behavior(env, replace(behavior, seed=seed), callback=recorder, eval_env=family.env(task))
    data = recorder.episodes()
    count = data.num_episodes
    if count < trajectories:
        raise ValueError(
            f"training for {behavior.timesteps} steps gave {count} complete episodes in task "
            f"{dict(task)}, fewer than the {trajectories} asked for; raise behavior.timesteps"
        )
    pick = np.linspace(0, count - 1, trajectories).round().astype(int)
    data = data.select_episodes(pick)
    _, lengths = data.episode_bounds()
    ids = np.repeat(first_episode_id + np.arange(trajectories), lengths)
    return Transitions(**{**vars(data), "episode": ids.astype(np.int64)})
