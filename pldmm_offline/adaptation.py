"""Adaptation phase (paper §4.2, Algorithm 2): K personalized models from K test trajectories.

One context of L steps from each of the K test trajectories gives K latents Z_test, held fixed
(each method's ``adapt`` is in :mod:`pldmm_offline.methods`; :func:`context_rows` draws the
contexts). Everything downstream runs the :class:`Personalized` API.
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
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Protocol

import gymnasium as gym
import numpy as np
import torch

from .data import Transitions
from .families import TaskFamily
from .families.base import RewardFn
from .model import MetaModel
from .ranges import NONNEGATIVE, POSITIVE, Range, RangedConfig


@dataclass(frozen=True)
class AdaptConfig(RangedConfig):
    """Adaptation settings (Algorithm 2). K is the number of test trajectories collected."""

    member: Literal["mean", "sample"] = "mean"  # how the personalized env combines members
    seed: Annotated[int, NONNEGATIVE] = 0  # draws the context positions
    # test-time refinement of the latents (:mod:`.refine`; not in the paper): Adam steps on z
    # alone over the decoder's NLL of each member's test transitions; 0 = Algorithm 2 as is
    refine_steps: Annotated[int, NONNEGATIVE] = 0
    refine_lr: Annotated[float, POSITIVE] = 0.05  # Adam's step size on z
    # weight of ||z - z_encoder||^2, the pull toward the encoder
    refine_prior: Annotated[float, NONNEGATIVE] = 0.3
    # the task-inference diagnostic refines on the first part of each test trajectory and
    # scores one-step errors on this last share of it (the stored latents use all of it)
    refine_holdout: Annotated[float, Range(0, 1, low_open=True)] = 0.5
    # evaluate also reports the encoder's (unrefined) latents on the same episodes
    compare_unrefined: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.refine_holdout == 1:  # nothing would be left to refine on
            raise ValueError("refine_holdout must be below 1")


class Personalized(Protocol):
    """What the planners, the prediction-error protocol, PPO and COMBO run: K members that
    step batched states. PLDMM's :class:`PersonalizedModel` is one; a baseline brings its own
    (:mod:`pldmm_offline.methods`)."""

    initial_states: torch.Tensor  # (K', S) first states of the test trajectories

    @property
    def num_members(self) -> int: ...

    @property
    def learns_reward(self) -> bool:
        """True when the members predict the task's reward (a reward-varying family)."""
        ...

    def for_planning(self, precision: str) -> Personalized:
        """A copy for a planner in ``precision`` (``"fp32"``: itself)."""
        ...

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """obs (..., K, S), action (..., K[, A]) -> next-state means (..., K, S)."""
        ...

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """obs (..., K, S), action (..., K[, A]) -> predicted rewards (..., K)."""
        ...

    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The env's step: obs (B, S), action (B[, A]) -> next obs (B, S)."""
        ...

    def reward_fn(self) -> RewardFn:
        """The member-mean predicted reward as a batched ``reward_fn(obs, action, next_obs)``."""
        ...


_BF16_COPIES: weakref.WeakKeyDictionary[MetaModel, tuple[tuple[int, ...], MetaModel]] = (
    weakref.WeakKeyDictionary()
)  # a meta-model's bf16 planning copy, with the weights' versions it was made at


@dataclass
class PersonalizedModel:
    """The meta-model with K fixed latents.

    Attributes:
        model: the trained meta-model (eval mode).
        z: (K, Z) fixed latents, one per test trajectory; or (E, K, Z), one set per episode of
            a batch (a stacked view, :meth:`stack`).
        initial_states: (K, S) first states of the test trajectories.
    """

    model: MetaModel
    z: torch.Tensor
    initial_states: torch.Tensor
    _share: tuple[tuple[int, ...], torch.Tensor] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    @property
    def num_members(self) -> int:
        return int(self.z.shape[-2])

    def for_planning(self, precision: str) -> PersonalizedModel:
        """This model for a planner: ``"fp32"`` is itself; ``"bf16"`` runs a copy of the decoder
        in bfloat16 (states, rewards and normalizers stay fp32), which the CPU's matrix units
        multiply several times faster; planners only rank candidates, so they tolerate it.
        The copy is made once per meta-model (while its weights are unchanged), so every test
        task's planning model shares it and the tasks stack (:meth:`stack`)."""
        if precision == "fp32":
            return self
        if precision != "bf16":
            raise ValueError(f"unknown planning precision {precision!r} (fp32 or bf16)")
        versions = tuple(p._version for p in self.model.parameters())
        kept = _BF16_COPIES.get(self.model)
        if kept is None or kept[0] != versions:
            model = copy.deepcopy(self.model)
            model.decoder.to(torch.bfloat16)
            kept = _BF16_COPIES[self.model] = (versions, model)
        return PersonalizedModel(kept[1], self.z, self.initial_states)

    @staticmethod
    def stack(models: Sequence[Any]) -> Callable[[torch.Tensor], PersonalizedModel] | None:
        """Several test tasks' models of one meta-model as one (the fast path of
        :class:`~pldmm_offline.planning.EpisodeModels`): the function of the (E,) part index
        of each episode gives a model whose latents are (E, K, Z), episode e's being
        ``models[owner[e]].z``, with the latents' share of the first layer gathered from one
        (parts, K, width) table. None unless all are PersonalizedModels of the same meta-model
        with latents of one shape."""
        first = models[0]
        if not all(
            isinstance(m, PersonalizedModel)
            and m.model is first.model
            and m.z.shape == first.z.shape
            and m.z.dim() == 2
            for m in models
        ):
            return None
        z = torch.stack([m.z for m in models])  # (parts, K, Z)
        table = PersonalizedModel(first.model, z, first.initial_states)._latent_share()

        def rows(owner: torch.Tensor) -> PersonalizedModel:
            view = PersonalizedModel(first.model, z[owner], first.initial_states)
            if table is not None:
                view._share = (view._share_key(), table[owner])
            return view

        return rows

    def _latents_for(self, x: torch.Tensor, lead: int) -> torch.Tensor:
        """Per-member latent-side tensor ``x`` (K, d) or per-episode (E, K, d) shaped to
        broadcast against inputs with ``lead`` leading axes before K."""
        if x.dim() == 2:
            return x
        return x.reshape(x.shape[0], *([1] * (lead - 1)), *x.shape[1:])

    @torch.no_grad()
    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next-state means of every member: obs (..., K, S), action (..., K[, A]) -> (..., K, S).

        Member k of the K axis is driven by latent z[k]; per-episode latents z (E, K, Z) drive
        member k of episode e (the leading axis of obs) with z[e, k].
        """
        lead = obs.dim() - 2
        share = self._latent_share()
        if share is not None:  # W_z z once per member, not once per candidate and step
            return self.model.next_obs_shared(self._latents_for(share, lead), obs, action)
        z = self._latents_for(self.z, lead).expand(*obs.shape[:-1], self.z.shape[-1])
        return self.model.next_obs(z, obs, action)

    def _share_key(self) -> tuple[int, ...]:
        weight = self.model.decoder.net[0].weight
        return (id(self.z), self.z._version, id(weight), weight._version)

    def _latent_share(self) -> torch.Tensor | None:
        """([E,] K, width) latents' share of the decoder's first layer, cached while z and the
        decoder's weights stay the same tensors at the same version; None for a model without
        one (a reward-varying model's dynamics take no z)."""
        if getattr(self.model, "reward_varies", True) or not hasattr(self.model, "latent_share"):
            return None
        key = self._share_key()
        if self._share is None or self._share[0] != key:
            self._share = (key, self.model.latent_share(self.z))
        return self._share[1]

    @torch.no_grad()
    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted rewards of every member: obs (..., K, S), action (..., K[, A]) -> (..., K).

        With a reward-varying model this is D_d(z_k, s, a), the task's inferred reward (§5.1.2).
        """
        z = self._latents_for(self.z, obs.dim() - 2).expand(*obs.shape[:-1], self.z.shape[-1])
        return self.model.reward(z, obs, action)

    @property
    def learns_reward(self) -> bool:
        """True when the reward is what the latent explains (a reward-varying family)."""
        return bool(getattr(self.model, "reward_varies", False))

    def reward_fn(self) -> RewardFn:
        """The member-mean predicted reward as a batched ``reward_fn(obs, action, next_obs)``."""

        def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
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


def context_rows(
    data: Transitions, length: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Rows (K, L) of one L-step context per trajectory of ``data``, at a uniformly drawn
    position (§4.1: "fixed or randomly selected"), and the K first rows. Trajectories shorter
    than L repeat their last step."""
    starts, lengths = data.episode_bounds()
    first = rng.integers(0, np.maximum(lengths - length, 0) + 1)
    rows = starts[:, None] + np.minimum(first[:, None] + np.arange(length), lengths[:, None] - 1)
    return rows, starts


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
        personalized: Personalized,
        family: TaskFamily,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        member: Literal["mean", "sample"] = "mean",
        max_episode_steps: int | None = None,
        reward_fn: RewardFn | None = None,
    ) -> None:
        self.pm = personalized
        self.family = family
        reward = reward_fn or family.reward_fn
        if reward is None:
            raise ValueError(f"{family.name}'s reward varies: pass the task's reward_fn")
        self.reward_fn: RewardFn = reward
        self.observation_space = observation_space
        self.action_space = action_space
        self.member = member
        self.max_episode_steps = max_episode_steps or family.max_episode_steps
        self.render_mode = None
        self._state: torch.Tensor | None = None
        self._t = 0

    def _obs(self, state: torch.Tensor) -> np.ndarray:
        """A state as the observation space's dtype (the checkers of gymnasium and SB3 ask)."""
        return state.cpu().numpy().astype(self.observation_space.dtype or np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        i = int(self.np_random.integers(self.pm.initial_states.shape[0]))
        self._state = self.pm.initial_states[i].clone()
        self._t = 0
        return self._obs(self._state), {"start_index": i}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        discrete = isinstance(self.action_space, gym.spaces.Discrete)
        dtype = torch.int64 if discrete else torch.float32
        a = torch.as_tensor(np.asarray(action), dtype=dtype, device=self._state.device)
        obs = self._state[None]
        if self.member == "mean":
            nxt = self.pm.step(obs, a[None])[0]
        else:
            k = int(self.np_random.integers(self.pm.num_members))
            obs_k = obs.expand(self.pm.num_members, -1)
            a_k = a[None].expand(self.pm.num_members, *a.shape)
            nxt = self.pm.members_step(obs_k, a_k)[k].detach()
        reward = float(self.reward_fn(obs, a[None], nxt[None])[0])
        terminated = bool(self.family.termination_fn(obs, a[None], nxt[None])[0])
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        self._state = nxt
        return self._obs(nxt), reward, terminated, truncated, {}
