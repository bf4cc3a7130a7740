"""Adaptation phase (paper §4.2, Algorithm 2): K personalized models from K test trajectories.

One context of L steps from each of the K test trajectories gives K latents Z_test, held fixed.
:class:`PersonalizedModel` steps all K members in one batched call; :class:`PersonalizedEnv`
wraps it as a gymnasium env that resets to first states of the test trajectories (§4.3).

How the ensemble combines in the env: the next state is the **mean of the K members' mean
predictions**. The K latents are K noisy estimates of one task, so averaging their predictions
reduces the variance of the task estimate, and a deterministic step keeps PPO's returns free of
model-sampling noise. ``member="sample"`` instead follows one random member per step (PETS'
TS-1), which exposes the policy to the ensemble's disagreement. The planners do not use the env:
they roll out each member separately and average returns (§4.3's equation for r^(i)).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch

from .data import Transitions
from .families import TaskFamily
from .families.base import RewardFn
from .model import MetaModel


@dataclass(frozen=True)
class AdaptConfig:
    """Adaptation settings (Algorithm 2). K is the number of test trajectories collected."""

    member: Literal["mean", "sample"] = "mean"  # how the personalized env combines members
    seed: int = 0  # draws the context positions

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PersonalizedModel:
    """The meta-model with K fixed latents.

    Attributes:
        model: the trained meta-model (eval mode).
        z: (K, Z) fixed latents, one per test trajectory.
        initial_states: (K, S) first states of the test trajectories.
    """

    model: MetaModel
    z: torch.Tensor
    initial_states: torch.Tensor

    @property
    def num_members(self) -> int:
        return int(self.z.shape[0])

    def for_planning(self, precision: str) -> PersonalizedModel:
        """This model for a planner: ``"fp32"`` is itself; ``"bf16"`` runs a copy of the decoder
        in bfloat16 (states, rewards and normalizers stay fp32), which the CPU's matrix units
        multiply several times faster; planners only rank candidates, so they tolerate it."""
        if precision == "fp32":
            return self
        if precision != "bf16":
            raise ValueError(f"unknown planning precision {precision!r} (fp32 or bf16)")
        model = copy.deepcopy(self.model)
        model.decoder.to(torch.bfloat16)
        return PersonalizedModel(model, self.z, self.initial_states)

    @torch.no_grad()
    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next-state means of every member: obs (..., K, S), action (..., K[, A]) -> (..., K, S).

        Member k of the K axis is driven by latent z[k].
        """
        z = self.z.expand(*obs.shape[:-1], self.z.shape[-1])
        return self.model.next_obs(z, obs, action)

    @torch.no_grad()
    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted rewards of every member: obs (..., K, S), action (..., K[, A]) -> (..., K).

        With a reward-varying model this is D_d(z_k, s, a), the task's inferred reward (§5.1.2).
        """
        z = self.z.expand(*obs.shape[:-1], self.z.shape[-1])
        return self.model.reward(z, obs, action)

    @property
    def learns_reward(self) -> bool:
        """True when the reward is what the latent explains (a reward-varying family)."""
        return bool(getattr(self.model, "reward_varies", False))

    def reward_fn(self):
        """The member-mean predicted reward as a batched ``reward_fn(obs, action, next_obs)``."""

        def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
            k = self.num_members
            obs_k = obs[:, None].expand(-1, k, -1)
            action_k = action[:, None].expand(-1, k, *action.shape[1:])
            return self.members_reward(obs_k, action_k).mean(dim=1)

        return reward

    @torch.no_grad()
    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean over members: obs (B, S), action (B[, A]) -> next obs (B, S)."""
        k = self.num_members
        obs_k = obs[:, None].expand(-1, k, -1)
        action_k = action[:, None].expand(-1, k, *action.shape[1:])
        return self.members_step(obs_k, action_k).mean(dim=1)


@torch.no_grad()
def adapt(
    model: MetaModel,
    test_data: Transitions,
    rng: np.random.Generator,
    task_params: np.ndarray | None = None,
) -> PersonalizedModel:
    """Algorithm 2: one L-step context from each trajectory of ``test_data`` -> K fixed latents.

    The context's position in its trajectory is drawn uniformly (§4.1: "fixed or randomly
    selected"). ``task_params`` (P,) is used by the oracle only, which takes the true
    parameters as its latent instead of inferring them. The oracle and the one-hot baseline
    have one latent for the whole task, so they get a single member (K identical members would
    give the same predictions at K times the cost); the initial states stay one per trajectory.
    """
    model.eval()
    starts, lengths = test_data.episode_bounds()
    L = model.cfg.context_length
    first = rng.integers(0, np.maximum(lengths - L, 0) + 1)
    rows = starts[:, None] + np.minimum(first[:, None] + np.arange(L), lengths[:, None] - 1)
    cols = {
        k: torch.as_tensor(getattr(test_data, k)) for k in ("obs", "action", "next_obs", "reward")
    }
    if model.cfg.encoder == "oracle":  # the true parameters (P,), one copy per trajectory
        if task_params is None:
            raise ValueError("the oracle adapts from the true task parameters")
        z = model.oracle_latent(torch.as_tensor(task_params, dtype=torch.float32)[None])
    elif model.cfg.encoder == "onehot":  # the training code that predicts the test data best
        codes = model.onehot_latent(torch.arange(int(model.num_codes)))  # (C, Z)
        obs, act, nxt = cols["obs"], cols["action"], cols["next_obs"]
        errors = torch.stack(
            [((model.next_obs(c.expand(len(obs), -1), obs, act) - nxt) ** 2).mean() for c in codes]
        )
        z = codes[int(errors.argmin())][None]
    else:
        ctx = (cols[k][rows] for k in ("obs", "action", "next_obs", "reward"))
        z = model.encode(*ctx)  # (K, Z)
    return PersonalizedModel(model, z, cols["obs"][starts].clone())


class PersonalizedEnv(gym.Env):
    """A gymnasium env over a :class:`PersonalizedModel` with the family's known reward and
    termination functions (paper §4.3, "we encapsulate the model into a gym format").

    ``reward_fn`` defaults to the family's shared reward; pass ``family.reward_fn_for(task)``
    where the task's reward is known (the paper's setting, §5.1), or a learned reward.

    ``reset`` starts from one of the test trajectories' first states, chosen uniformly. The
    spaces are the real env's; predictions are not clipped to the observation bounds.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        personalized: PersonalizedModel,
        family: TaskFamily,
        observation_space: gym.spaces.Box,
        action_space: gym.Space,
        member: Literal["mean", "sample"] = "mean",
        max_episode_steps: int | None = None,
        reward_fn: RewardFn | None = None,
    ) -> None:
        self.pm = personalized
        self.family = family
        self.reward_fn = reward_fn or family.reward_fn
        self.observation_space = observation_space
        self.action_space = action_space
        self.member = member
        self.max_episode_steps = max_episode_steps or family.max_episode_steps
        self._state: torch.Tensor | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        i = int(self.np_random.integers(self.pm.initial_states.shape[0]))
        self._state = self.pm.initial_states[i].clone()
        self._t = 0
        return self._state.numpy().astype(np.float32), {"start_index": i}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        discrete = isinstance(self.action_space, gym.spaces.Discrete)
        a = torch.as_tensor(np.asarray(action), dtype=torch.int64 if discrete else torch.float32)
        obs = self._state[None]
        if self.member == "mean":
            nxt = self.pm.step(obs, a[None])[0]
        else:
            k = int(self.np_random.integers(self.pm.num_members))
            nxt = self.pm.model.next_obs(self.pm.z[k : k + 1], obs, a[None]).detach()[0]
        reward = float(self.reward_fn(obs, a[None], nxt[None])[0])
        terminated = bool(self.family.termination_fn(obs, a[None], nxt[None])[0])
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        self._state = nxt
        return nxt.numpy().astype(np.float32), reward, terminated, truncated, {}
