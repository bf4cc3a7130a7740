"""PPO inside the personalized model ("OURS + PPO", paper §4.3 and Tables 16-22).

PPO (stable-baselines3) learns from rollouts of the K personalized models only; the true test
env is used for evaluation, with the reward protocol of §5.4.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import (
    CategoricalDistribution,
    DiagGaussianDistribution,
)
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from .adaptation import Personalized
from .ensemble import member_rows, stack_mlps
from .evaluation import Policy
from .families import Params, TaskFamily
from .families.base import RewardFn
from .ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig
from .vec_env import PersonalizedVecEnv


@dataclass(frozen=True)
class PPOConfig(RangedConfig):
    """PPO in the model. The paper trains "400 epochs" without defining one; we count
    environment steps in the model (``timesteps``). The paper-budget pipeline files read an
    epoch as one PPO iteration, one rollout of ``num_envs * n_steps`` = 2048 model steps (SB3's
    default rollout size) followed by its ``n_epochs`` passes of updates, the outer loop that
    Spinning Up's PPO calls an epoch: 400 epochs = 819,200 model steps. Other defaults are
    SB3's, except the rollout width.

    ``repeats``: independent PPO runs per test task (seeds), each evaluated on
    ``eval_repeats`` x ``eval_episodes`` episodes; the reported return is the mean and std over
    all runs' per-repeat averages. §5.4: "we train for 400 epochs each time and repeat five
    times": ``repeats = 5``, ``eval_repeats = 1``, ``eval_episodes = 20``.
    """

    timesteps: Annotated[int, COUNT] = 200_000  # model steps of PPO training
    num_envs: Annotated[int, COUNT] = 16  # parallel model rollouts per PPO step
    n_steps: Annotated[int, COUNT] = 128  # rollout length per env between updates
    batch_size: Annotated[int, COUNT] = 256
    n_epochs: Annotated[int, COUNT] = 10
    learning_rate: Annotated[float, POSITIVE] = 3e-4
    gamma: Annotated[float, FRACTION] = 0.99
    member: Literal["mean", "sample"] = "mean"
    eval_episodes: Annotated[int, COUNT] = 20  # §5.4
    eval_repeats: Annotated[int, COUNT] = 5  # §5.4
    # independent PPO runs per test task; §5.4 repeats five times
    repeats: Annotated[int, COUNT] = 1
    seed: Annotated[int, NONNEGATIVE] = 0


class _Curve(BaseCallback):
    """Records (model steps, gradient steps, mean model return, episodes ended and those cut
    by the model's divergence, both cumulative) after every rollout."""

    def __init__(
        self,
        env: PersonalizedVecEnv,
        cfg: PPOConfig,
        progress: Callable[[int], object] | None = None,
    ) -> None:
        super().__init__()
        self.env, self.cfg, self.progress = env, cfg, progress
        self.rows: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.progress is not None:
            self.progress(self.num_timesteps)
        return True

    def _on_rollout_end(self) -> None:
        env, done = self.env, self.env.finished_returns
        per_update = self.cfg.n_steps * self.cfg.num_envs // self.cfg.batch_size
        self.rows.append(
            {
                "timesteps": int(self.num_timesteps),
                "gradient_steps": int(len(self.rows) * self.cfg.n_epochs * max(per_update, 1)),
                "model_return": float(np.mean(done)) if done else None,
                "episodes": env.episodes,  # so far, all causes
                "diverged": env.diverged,  # so far, cut short by the model's divergence
            }
        )
        env.finished_returns = []


def train_ppo_in_model(
    personalized: Personalized,
    family: TaskFamily,
    task: Params,
    cfg: PPOConfig,
    progress: Callable[[int], object] | None = None,
    reward_fn: RewardFn | None = None,
) -> tuple[PPO, list[dict[str, Any]]]:
    """PPO trained in the personalized model of ``task``: with the task's known reward, or with
    the model's inferred reward when the reward is what varies (§5.1.2); ``reward_fn``, when
    given, replaces both (a user's own objective). The model's rollouts and SB3's networks
    run on the model's device (SB3 warns that PPO's small MLP gains little from a GPU; the
    model env does)."""
    agent, env = ppo_in_model(personalized, family, task, cfg, reward_fn)
    curve = _Curve(env, cfg, progress)
    agent.learn(total_timesteps=cfg.timesteps, callback=curve)
    return agent, curve.rows


def ppo_in_model(
    personalized: Personalized,
    family: TaskFamily,
    task: Params,
    cfg: PPOConfig,
    reward_fn: RewardFn | None = None,
) -> tuple[PPO, PersonalizedVecEnv]:
    """The untrained PPO agent of :func:`train_ppo_in_model` and its model env (a trained run's
    weights load into it: ``agent.policy.load_state_dict``, which is how a resumed stage gets
    back the runs it had finished)."""
    real = family.env(task)
    if reward_fn is None and personalized.learns_reward:
        reward_fn = personalized.reward_fn()
    env = PersonalizedVecEnv(
        personalized,
        reward_fn or family.reward_fn_for(task),
        family.termination_fn,
        real.observation_space,
        real.action_space,
        cfg.num_envs,
        family.max_episode_steps,
        cfg.member,
        seed=cfg.seed,
    )
    real.close()
    agent = PPO(
        "MlpPolicy",
        env,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        learning_rate=cfg.learning_rate,
        gamma=cfg.gamma,
        seed=cfg.seed,
        device=env.device,
        verbose=0,
    )
    return agent, env


def policy_act(agent: PPO) -> Callable[[torch.Tensor], torch.Tensor]:
    """A batched deterministic policy ``obs (E, S) tensor -> actions tensor`` for evaluation."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        actions, _ = agent.predict(obs.cpu().numpy(), deterministic=True)
        return torch.as_tensor(actions, device=obs.device)

    return act


def _actor_net(policy: ActorCriticPolicy) -> nn.Sequential:
    """The layers from a vector observation to SB3's deterministic action statistics (the
    Gaussian's mean, or the logits): the actor MLP and ``action_net``. Only the layouts that
    :func:`train_ppo_in_model` builds (flat Box observations, Gaussian or categorical
    actions) are accepted; anything else is refused rather than evaluated differently."""
    if not isinstance(policy.pi_features_extractor, FlattenExtractor) or not isinstance(
        policy.observation_space, gym.spaces.Box
    ):
        raise ValueError("batched PPO evaluation needs flat Box observations")
    if len(policy.observation_space.shape) != 1:
        raise ValueError("batched PPO evaluation needs 1-D observations")
    if not isinstance(policy.action_dist, (DiagGaussianDistribution, CategoricalDistribution)):
        raise ValueError(f"batched PPO evaluation cannot read {type(policy.action_dist).__name__}")
    return nn.Sequential(*policy.mlp_extractor.policy_net, policy.action_net)


def policies_act(agents: Sequence[PPO], owner: np.ndarray) -> Policy:
    """The deterministic actions of several PPO agents as one batched :data:`Policy`: episode
    ``e`` of the batch is run by ``agents[owner[e]]``, and every time step is one stacked
    forward pass over all running episodes
    (:func:`~pldmm_offline.ensemble.stack_mlps`).

    Per row it is SB3's ``predict(obs, deterministic=True)``: the Gaussian's mean clipped to
    the action box, or the most probable action of the softmax over the logits."""
    net = stack_mlps([_actor_net(a.policy) for a in agents])
    space = agents[0].action_space
    # indexed by the episodes' rows, which episode_returns keeps on the CPU
    owners = torch.as_tensor(np.asarray(owner), dtype=torch.int64, device="cpu")

    def act(obs: torch.Tensor, episodes: torch.Tensor) -> torch.Tensor:
        out = member_rows(net, obs.float(), owners[episodes])
        if isinstance(space, gym.spaces.Discrete):
            return torch.distributions.Categorical(logits=out).probs.argmax(dim=1).cpu()
        assert isinstance(space, gym.spaces.Box)
        low, high = (torch.as_tensor(b, device=out.device) for b in (space.low, space.high))
        return torch.clamp(out, low, high).cpu()

    return act
