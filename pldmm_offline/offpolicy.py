"""The off-policy parts that COMBO and the offline meta-RL baselines share: transition
batches and a FIFO buffer, the tanh-Gaussian SAC actor, twin Q critics and CQL(H)'s
importance-sampled log-sum-exp (Kumar et al., 2020; as COMBO's reference code). Networks are
sized by width and depth, so no algorithm's config is needed to build them; this module imports
no algorithm (``tests/test_layers.py``)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch import nn

from .ensemble import EnsembleMLP
from .model import mlp


class Batch(NamedTuple):
    obs: torch.Tensor  # (B, S)
    action: torch.Tensor  # (B, A), in [-1, 1] (the actor's scale)
    reward: torch.Tensor  # (B,)
    next_obs: torch.Tensor  # (B, S)
    done: torch.Tensor  # (B,) float: 1 where the transition terminated


class Buffer:
    """A FIFO column buffer sampled by vectorized indexing."""

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, device: torch.device | str = "cpu"
    ) -> None:
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.action = torch.zeros(capacity, action_dim, device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.next_obs = torch.zeros(capacity, obs_dim, device=device)
        self.done = torch.zeros(capacity, device=device)

    def add(self, b: Batch) -> None:
        n = b.obs.shape[0]
        if n == 0:
            return
        idx = (self.pos + torch.arange(n, device=self.obs.device)) % self.capacity
        for name in Batch._fields:
            getattr(self, name)[idx] = getattr(b, name)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, generator: torch.Generator) -> Batch:
        idx = torch.randint(self.size, (n,), generator=generator, device=generator.device)
        return Batch(*(getattr(self, name)[idx] for name in Batch._fields))

    def state_dict(self) -> dict[str, Any]:
        """The filled rows and the write position (a checkpoint holds no empty capacity)."""
        rows = {name: getattr(self, name)[: self.size].clone() for name in Batch._fields}
        return {**rows, "pos": self.pos}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        size = state["obs"].shape[0]
        if size > self.capacity:
            raise ValueError(f"a buffer of {size} rows does not fit a capacity of {self.capacity}")
        for name in Batch._fields:
            getattr(self, name)[:size] = state[name]
        self.size, self.pos = size, int(state["pos"])


def tanh_gaussian_log_prob(
    u: torch.Tensor, action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """log-density (…,) of ``action = tanh(u)`` under the tanh-squashed N(mean, exp(log_std)²)."""
    logp = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    return (logp - torch.log(1 - action.pow(2) + 1e-6)).sum(-1)


class Actor(nn.Module):
    """Tanh-Gaussian policy on [-1, 1]^A; with ``members``, that many independent policies
    batched as one program (:class:`~pldmm_offline.ensemble.EnsembleMLP`: obs
    (members, B, S)), as MerPO's per-task policies."""

    def __init__(
        self, obs_dim: int, action_dim: int, hidden: int, layers: int, members: int | None = None
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        out = 2 * action_dim
        self.net: nn.Module = (
            mlp(obs_dim, hidden, layers, out)
            if members is None
            else EnsembleMLP(members, obs_dim, [hidden] * layers, out)
        )

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-squash Gaussian's mean and clamped log std, (…, A) each."""
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(-5.0, 2.0)

    def forward(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, S) -> actions (B, A) in [-1, 1] and their log-probabilities (B,); the
        exploration noise is drawn from ``generator``."""
        mean, log_std = self.distribution(obs)
        if deterministic:
            u = mean
        else:
            noise = torch.randn(
                mean.shape, generator=generator, dtype=mean.dtype, device=mean.device
            )
            u = mean + noise * log_std.exp()
        a = torch.tanh(u)
        return a, tanh_gaussian_log_prob(u, a, mean, log_std)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | obs) (…,) of given actions in [-1, 1] (clamped off the bounds)."""
        mean, log_std = self.distribution(obs)
        a = action.clamp(-0.999, 0.999)
        return tanh_gaussian_log_prob(torch.atanh(a), a, mean, log_std)


class TwinQ(nn.Module):
    """Twin Q critics on (s, a) (clipped double Q); with ``members``, that many pairs batched."""

    def __init__(
        self, obs_dim: int, action_dim: int, hidden: int, layers: int, members: int | None = None
    ) -> None:
        super().__init__()

        def net() -> nn.Module:
            if members is None:
                return mlp(obs_dim + action_dim, hidden, layers, 1)
            return EnsembleMLP(members, obs_dim + action_dim, [hidden] * layers, 1)

        self.q1, self.q2 = net(), net()

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x)[..., 0], self.q2(x)[..., 0]


def conservative_lse(
    critic: TwinQ,
    actor: Actor,
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    n: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """Importance-sampled log Σ_a exp Q(s, a) per critic, (2, …, B) for states (…, B, S): ``n``
    uniform actions, ``n`` policy actions at s and ``n`` at s' (CQL(H), as COMBO's code)."""
    *lead, b, _ = obs.shape
    a_dim = actor.action_dim
    rep = obs.repeat_interleave(n, dim=-2)
    rep_next = next_obs.repeat_interleave(n, dim=-2)
    uniform = torch.rand(*lead, b * n, a_dim, generator=generator, device=obs.device) * 2 - 1
    with torch.no_grad():
        pi_s, logp_s = actor(rep, generator=generator)
        pi_next, logp_next = actor(rep_next, generator=generator)
    log_uniform = a_dim * math.log(0.5)
    terms = []
    for act, logp in (
        (uniform, torch.full((*lead, b * n), log_uniform, device=obs.device)),
        (pi_s, logp_s),
        (pi_next, logp_next),
    ):
        q1, q2 = critic(rep, act)
        terms.append(torch.stack([q1 - logp, q2 - logp]).reshape(2, *lead, b, n))
    return torch.logsumexp(torch.cat(terms, dim=-1), dim=-1)
