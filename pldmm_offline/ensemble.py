"""What the baselines share: ensembles of MLPs as one batched matmul, input features, and a
the batched member API of their personalized models.

An ensemble of E networks keeps its weights as (E, in, out) tensors; an input (E, B, in) is
multiplied by all E networks at once (``torch.baddbmm``), so training E bootstrap members or
rolling out E simulators costs one program, not E (mbrl-lib's ensemble layer is the model).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .data import Transitions
from .model import Normalizer


class EnsembleLinear(nn.Module):
    """E independent affine maps: x (E, B, in) -> (E, B, out)."""

    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default initialization, per member
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """E MLPs with hidden widths ``hidden`` and one activation, batched over members.

    ``forward`` takes (E, B, in) and returns (E, B, out).
    """

    def __init__(
        self,
        members: int,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: Callable[[torch.Tensor], torch.Tensor] = F.silu,
    ) -> None:
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in zip(dims[:-1], dims[1:])
        )
        self.activation = activation
        self.members = members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def squared_weights(self) -> list[torch.Tensor]:
        """Σ w² of each layer's weights (biases excluded), for per-layer weight decay."""
        linears = [m for m in self.layers if isinstance(m, EnsembleLinear)]
        return [m.weight.pow(2).sum() for m in linears]


def config_from_dict(cls, config: dict[str, Any]):
    """A frozen config dataclass from its saved ``to_dict()`` (JSON turns tuples into lists)."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()})


class Features(nn.Module):
    """Input and target normalization fitted on training data (kept in the state dict), and
    the action features: one-hot for discrete actions, normalized for boxes."""

    def __init__(self, obs_dim: int, action_dim: int, discrete: bool) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.discrete = obs_dim, action_dim, discrete
        self.obs_norm = Normalizer(obs_dim)
        self.delta_norm = Normalizer(obs_dim)
        self.action_norm = Normalizer(action_dim)

    def fit(self, data: Transitions) -> None:
        self.obs_norm.fit(data.obs)
        self.delta_norm.fit(data.next_obs - data.obs)
        if not self.discrete:
            self.action_norm.fit(data.action)

    def action(self, action: torch.Tensor) -> torch.Tensor:
        """Raw actions (…[, A]) -> features (…, A)."""
        if self.discrete:
            return F.one_hot(action.long(), self.action_dim).to(torch.float32)
        return self.action_norm(action)


def members_by_network(x: torch.Tensor, networks: int) -> torch.Tensor:
    """(…, M, D) with member m on network m % E -> (E, rows, D), the layout of
    :class:`EnsembleMLP`; :func:`members_from_network` inverts it."""
    *lead, m, d = x.shape
    x = x.reshape(-1, m // networks, networks, d)  # (R, M/E, E, D)
    return x.permute(2, 0, 1, 3).reshape(networks, -1, d)


def members_from_network(y: torch.Tensor, lead: Sequence[int], members: int) -> torch.Tensor:
    """(E, rows, D) -> (…lead, M, D), inverse of :func:`members_by_network`."""
    e, _, d = y.shape
    y = y.reshape(e, -1, members // e, d).permute(1, 2, 0, 3)  # (R, M/E, E, D)
    return y.reshape(*lead, members, d)


class EnsemblePersonalized:
    """What a baseline's personalized model shares with
    :class:`~pldmm_offline.adaptation.PersonalizedModel`: the batched member API that the
    planners and the §5.3 protocol call. Subclasses implement :meth:`_predict` and
    :attr:`num_members`; ``initial_states`` (K, S) are the test trajectories' first states.
    """

    initial_states: torch.Tensor
    learns_reward = False  # baselines model transitions; the family's reward is known (§5.1)

    @property
    def num_members(self) -> int:
        raise NotImplementedError

    @property
    def mean_members(self) -> int:
        """Members that :meth:`step` averages (``num_members`` unless a model plans with
        other members than it predicts with, as CaDM online)."""
        return self.num_members

    def _predict(self, obs: torch.Tensor, action: torch.Tensor, sample: bool) -> torch.Tensor:
        """obs (…, M, S), action (…, M[, A]) -> next states (…, M, S)."""
        raise NotImplementedError

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError("a baseline learns no reward: plan with the family's")

    def reward_fn(self):
        raise NotImplementedError("a baseline learns no reward: plan with the family's")

    def for_planning(self, precision: str):
        """Planned in fp32 whatever ``precision`` asks (the bf16 copy is PLDMM's decoder's)."""
        return self

    @torch.no_grad()
    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's next state (sampled where the model propagates particles)."""
        return self._predict(obs, action, sample=True)

    @torch.no_grad()
    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean of the members' mean predictions: obs (B, S), action (B[, A]) -> (B, S)."""
        m = self.mean_members
        obs_m = obs[:, None].expand(-1, m, -1)
        action_m = action[:, None].expand(-1, m, *action.shape[1:])
        return self._predict(obs_m, action_m, sample=False).mean(dim=1)


def to_networks(x: torch.Tensor, networks: int, discrete_action: bool = False) -> torch.Tensor:
    """:func:`members_by_network` for a member-axis tensor; a discrete action (…, M) keeps no
    feature axis."""
    if discrete_action:
        return members_by_network(x[..., None], networks)[..., 0]
    return members_by_network(x, networks)


_ACTIVATIONS: dict[type[nn.Module], Callable[[torch.Tensor], torch.Tensor]] = {
    nn.SiLU: F.silu,
    nn.Tanh: torch.tanh,
    nn.ReLU: F.relu,
}


def stack_mlps(nets: Sequence[nn.Sequential]) -> EnsembleMLP:
    """Separately trained MLPs of one layout (``Linear``, activation, …, ``Linear``, one
    activation throughout) as one :class:`EnsembleMLP`, member ``m`` a copy of ``nets[m]``:
    evaluating several policies (the policy stages' PPO agents, COMBO actors) is then one
    batched program per call instead of one small-matmul chain each.

    A row's output equals its own network's, to float rounding: the batched matmul may take
    another kernel than ``nn.Linear`` on that network's rows alone (a one-row call is a
    matrix-vector product), which changes the last bit of a few outputs (measured: at most
    one ulp, none from ~20 rows per network at 64 units and wider).
    """
    layouts = {tuple(type(m) for m in net) for net in nets}
    if len(layouts) != 1:
        raise ValueError(f"networks of different layouts cannot be stacked: {layouts}")
    layout = layouts.pop()
    linears, acts = layout[::2], set(layout[1::2])
    if any(t is not nn.Linear for t in linears) or len(acts) > 1 or not acts <= set(_ACTIVATIONS):
        raise ValueError(f"not an MLP of Linear layers and one known activation: {layout}")
    first = [m for m in nets[0] if isinstance(m, nn.Linear)]
    hidden = [m.out_features for m in first[:-1]]
    activation = _ACTIVATIONS[acts.pop()] if acts else F.silu
    with torch.random.fork_rng(devices=[]):  # the initialization is overwritten
        out = EnsembleMLP(
            len(nets), first[0].in_features, hidden, first[-1].out_features, activation
        )
    out = out.to(first[0].weight.device)
    with torch.no_grad():
        for layer, mine in zip(out.layers, zip(*(net[::2] for net in nets)), strict=True):
            assert isinstance(layer, EnsembleLinear)
            layer.weight.copy_(torch.stack([m.weight.detach().T for m in mine]))
            layer.bias.copy_(torch.stack([m.bias.detach()[None] for m in mine]))
    return out.requires_grad_(False)


def member_rows(ensemble: EnsembleMLP, x: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """Each row of ``x`` (B, in) through its own member ``member`` (B,) -> (B, out), as one
    batched call: the rows are gathered into a (members, most rows of a member, in) block,
    zero rows padding the members with fewer, and scattered back in their order."""
    device = ensemble.device
    x, member = x.to(device), member.to(device, torch.int64)
    counts = torch.bincount(member, minlength=ensemble.members)
    order = torch.argsort(member, stable=True)
    slot = torch.empty_like(member)
    slot[order] = (
        torch.arange(member.shape[0], device=device) - (counts.cumsum(0) - counts)[member[order]]
    )
    block = x.new_zeros(ensemble.members, int(counts.max()), x.shape[-1])
    block[member, slot] = x
    with torch.no_grad():
        return ensemble(block)[member, slot]
