"""Model predictive control over the K personalized models (paper §4.3).

The planner scores C candidate action sequences of length h by their return averaged over the
K members,  r^(i) = 1/K Σ_k Σ_t f(ŝ_t^(k,i), a_t^(i)),  and executes the first action of the
best one. Everything is one batched tensor program over episodes × candidates × members; the
only Python loop runs over the h steps of the horizon, which are sequential by nature.

Returns stop accumulating after a member's predicted trajectory terminates (the family's known
termination function), so a sequence that drops the pole early scores low.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from .adaptation import PersonalizedModel
from .families import TaskFamily


@dataclass(frozen=True)
class RandomShootingConfig:
    """Random shooting for discrete actions (§4.3)."""

    candidates: int = 200  # C
    horizon: int = 30  # h

    def to_dict(self) -> dict:
        return asdict(self)


class RandomShootingMPC:
    """Random-shooting MPC for a discrete action space of ``num_actions`` actions."""

    def __init__(
        self,
        personalized: PersonalizedModel,
        family: TaskFamily,
        num_actions: int,
        cfg: RandomShootingConfig,
        generator: torch.Generator,
    ) -> None:
        self.pm, self.family, self.num_actions, self.cfg = personalized, family, num_actions, cfg
        self.generator = generator

    @torch.no_grad()
    def plan_returns(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Member-averaged returns of candidate sequences.

        obs (E, S), actions (E, C, h) int64 -> returns (E, C).
        """
        e, c, h = actions.shape
        k = self.pm.num_members
        state = obs[:, None, None, :].expand(e, c, k, obs.shape[-1]).reshape(e * c, k, -1)
        alive = torch.ones(e * c, k, dtype=torch.bool)
        total = torch.zeros(e * c, k)
        for t in range(h):
            a = actions[:, :, t].reshape(e * c, 1).expand(e * c, k)  # (E·C, K)
            nxt = self.pm.members_step(state, a)  # (E·C, K, S)
            flat = (
                state.reshape(-1, state.shape[-1]),
                a.reshape(-1),
                nxt.reshape(-1, nxt.shape[-1]),
            )
            r = self.family.reward_fn(*flat).reshape(e * c, k)
            done = self.family.termination_fn(*flat).reshape(e * c, k)
            total += r * alive
            alive &= ~done
            state = nxt
        return total.mean(dim=1).reshape(e, c)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (E, S) -> first actions (E,) of the best candidate per episode."""
        e = obs.shape[0]
        actions = torch.randint(
            self.num_actions,
            (e, self.cfg.candidates, self.cfg.horizon),
            generator=self.generator,
        )
        best = self.plan_returns(obs, actions).argmax(dim=1)  # (E,)
        return actions[torch.arange(e), best, 0]
