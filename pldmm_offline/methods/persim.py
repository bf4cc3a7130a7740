r"""PerSim (Agarwal et al., 2021, "PerSim: Data-Efficient Offline Reinforcement Learning with
Heterogeneous Agents via Personalized Simulators"), and PerSim-M, as the PLDMM paper compares
with them (§5.2).

PerSim's model is a low-rank tensor over agents n, states s and actions a: the normalized next-
state change of agent n in dimension d is

    Δ̂_{n,d}(s, a) = Σ_{r=1}^{R} u_{n,r} · v_r(a) · w_{d,r}(s),

with a learned factor u_n per agent, an action factor v(a) (a linear map of the one-hot action
for discrete spaces, an MLP for boxes) and a state factor w(s) ∈ R^{S×R} (an MLP), fitted by
MSE. An ensemble of independently trained simulators (PerSim's ``num_simulators = 5``) plans
together (PerSim's ``run.py``; architecture per environment from its ``state_layers``,
``action_layers``, ``batch_size`` tables).

The two data regimes of §5.2 differ only in what an "agent" is (the pipelines build them):
**PerSim** trains on 100 tasks at equal intervals within the training range with one trajectory
each, agent id = the task's index; **PerSim-M** on the 5 training tasks with all their
trajectories, agent id = the training task's index.

Test tasks. PerSim knows each agent from the one trajectory it has of it: the agent's factor is
what fits that trajectory under the model. We do exactly that for a test task, with each of its
K test trajectories taken as one such agent, **with the state and action factors held fixed**:
the model is linear in u_n, so the agent's factor is the least-squares fit (with a small ridge
term, ``fold_in_ridge``) of its trajectory's state changes, solved in closed form per simulator.
PerSim instead trains the test agents' trajectories jointly with everyone else's (its test
agents are units of its training tensor), which would also move the shared factors with test
data; the fold-in keeps training independent of the test tasks, as PLDMM's is. The personalized
model then has simulators × K members, averaged in the §5.3 protocol and scored member by member
by the planners (PLDMM's K members likewise).

Choices: lag 1 (PerSim's default: the state factor sees s_t only); inputs normalized with
training statistics; a fixed number of Adam steps on uniformly drawn transitions at a constant
learning rate (PerSim: 300 epochs with the rate halved every 150).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..data import Transitions
from ..device import device_of, seeded
from ..ensemble import (
    EnsembleLinear,
    EnsembleMLP,
    EnsemblePersonalized,
    Features,
    config_from_dict,
    members_from_network,
    to_networks,
)
from ..model import weight_macs
from ..presets import baseline_model
from ..ranges import COUNT, NONNEGATIVE, RangedConfig
from .protocol import OwnData, TaskInfo, TaskLabels, TaskSetting

if TYPE_CHECKING:
    from ..model import MetaModelConfig
    from ..training import TrainConfig


@dataclass(frozen=True)
class PerSimConfig(RangedConfig):
    r"""PerSim's model and training (defaults: its CartPole settings in ``run.py`` and README,
    which are also MountainCar's but for rank 3; its HalfCheetah settings, rank 15, state layers
    4 × 512, action layers 2 × 512, batch 1024, are not chosen per setting yet).

    Over the dataset D of (agent n, s, a, s') and each simulator separately,

    .. math::

        \mathcal{L} = \frac{1}{|D|\,S} \sum_{(n,s,a,s') \in D} \sum_{d=1}^{S}
            \Big( \sum_{r=1}^{R} u_{n,r}\, v_r(a)\, w_{d,r}(s) - \Delta_d \Big)^2,
        \qquad \Delta = \mathrm{norm}(s' - s).

    A test trajectory's factor: :math:`u^\star = \arg\min_u \lVert \Phi u - y \rVert^2 +
    \lambda\, T S\, \lVert u \rVert^2` with :math:`\Phi_{(t,d),r} = v_r(a_t) w_{d,r}(s_t)`.
    """

    rank: Annotated[int, COUNT] = 5  # R; PerSim README: 3 MountainCar, 5 CartPole, 15 HalfCheetah
    simulators: Annotated[int, COUNT] = 5  # PerSim run.py: num_simulators
    state_hidden: tuple[int, ...] = (256,)  # PerSim: state_layers (CartPole, MountainCar)
    action_hidden: tuple[int, ...] = (50,)  # PerSim: action_layers (boxes only)
    # lambda of a test trajectory's least-squares factor (ours)
    fold_in_ridge: Annotated[float, NONNEGATIVE] = 1e-4
    # N, agents of the training tensor (set from the data regime)
    agents: Annotated[int, NONNEGATIVE] = 0


class PerSimBatch(NamedTuple):
    """B transitions per simulator (each simulator draws its own, as PerSim trains them in
    separate runs)."""

    agent: torch.Tensor  # (E, B) int64 agent ids
    obs: torch.Tensor  # (E, B, S)
    action: torch.Tensor  # (E, B[, A])
    next_obs: torch.Tensor  # (E, B, S)


class PerSimLosses(NamedTuple):
    total: torch.Tensor  # minimized: the MSE summed over simulators
    mse: torch.Tensor


class PerSim(nn.Module):
    """E simulators of the tensor model: agent factors u (E, N, R), action factor v, state
    factor w."""

    def __init__(self, obs_dim: int, action_dim: int, discrete: bool, cfg: PerSimConfig) -> None:
        super().__init__()
        if cfg.agents < 1:
            raise ValueError("PerSim needs agents >= 1 (the training tensor's agents)")
        self.cfg, agents = cfg, cfg.agents
        self.features = Features(obs_dim, action_dim, discrete)
        e, r = cfg.simulators, cfg.rank
        bound = 1.0 / math.sqrt(agents)  # PerSim's u is a linear map of the one-hot agent
        self.agent_factors = nn.Parameter(torch.empty(e, agents, r).uniform_(-bound, bound))
        self.action_factor: nn.Module = (
            EnsembleLinear(e, action_dim, r)
            if discrete
            else EnsembleMLP(e, action_dim, cfg.action_hidden, r, F.relu)
        )
        self.state_factor = EnsembleMLP(e, obs_dim, cfg.state_hidden, obs_dim * r, F.relu)

    def design(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Φ = v(a) ⊙ w(s): obs (E, B, S), action (E, B[, A]) -> (E, B, S, R); the prediction
        of an agent with factor u is Φ u."""
        f = self.features
        v = self.action_factor(f.action(action))  # (E, B, R)
        w = self.state_factor(f.obs_norm(obs))  # (E, B, S·R)
        w = w.reshape(*w.shape[:-1], f.obs_dim, self.cfg.rank)
        phi: torch.Tensor = v[:, :, None, :] * w
        return phi

    def predict(self, u: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalized Δs (E, B, S) of agents with factors u (E, B, R)."""
        return (self.design(obs, action) * u[:, :, None, :]).sum(-1)

    def loss(self, batch: PerSimBatch) -> PerSimLosses:
        """The MSE of :class:`PerSimConfig`, summed over simulators: inputs (E, B, ·), agent
        (E, B) int64."""
        agent = batch.agent
        u = torch.gather(
            self.agent_factors, 1, agent[..., None].expand(*agent.shape, self.cfg.rank)
        )
        pred = self.predict(u, batch.obs, batch.action)
        target = self.features.delta_norm(batch.next_obs - batch.obs)
        mse = ((pred - target) ** 2).mean(dim=(1, 2)).sum()
        return PerSimLosses(mse, mse)

    @torch.no_grad()
    def fold_in(self, data: Transitions) -> torch.Tensor:
        """The factor of each trajectory of ``data`` as a new agent, state and action factors
        fixed (least squares with ridge, see :class:`PerSimConfig`): (E, K, R)."""
        e, device = self.cfg.simulators, device_of(self)
        obs = torch.as_tensor(data.obs, device=device)[None].expand(e, *data.obs.shape)
        act = torch.as_tensor(data.action, device=device)
        act = act[None].expand(e, *act.shape)
        phi = self.design(obs, act)  # (E, T, S, R)
        delta = torch.as_tensor(data.next_obs - data.obs, device=device)
        y = self.features.delta_norm(delta)  # (T, S)
        starts, lengths = data.episode_bounds()
        k = len(starts)
        traj = torch.as_tensor(np.repeat(np.arange(k), lengths), device=device)
        r = self.cfg.rank
        gram = torch.einsum("etsr,etsq->etrq", phi, phi)  # (E, T, R, R)
        rhs = torch.einsum("etsr,ts->etr", phi, y)  # (E, T, R)
        a = torch.zeros(e, k, r, r, device=device).index_add_(1, traj, gram)
        b = torch.zeros(e, k, r, device=device).index_add_(1, traj, rhs)
        # equations per trajectory
        n = torch.as_tensor(lengths * data.obs_dim, dtype=torch.float32, device=device)
        a = a + self.cfg.fold_in_ridge * n[None, :, None, None] * torch.eye(r, device=device)
        u: torch.Tensor = torch.linalg.solve(a, b)
        return u


def build_persim(data: Transitions, action_dim: int, cfg: PerSimConfig, seed: int) -> PerSim:
    """A fresh :class:`PerSim` for ``cfg.agents`` agents, initialized from ``seed``,
    normalizers fitted on ``data``."""
    with seeded(seed):
        model = PerSim(data.obs_dim, action_dim, data.discrete, cfg)
    model.features.fit(data)
    return model


@dataclass
class PerSimPersonalized(EnsemblePersonalized):
    """PerSim with the test trajectories' factors: member m = (trajectory m div E, simulator
    m mod E), u (M, R)."""

    model: PerSim
    u: torch.Tensor
    initial_states: torch.Tensor

    @property
    def num_members(self) -> int:
        return int(self.u.shape[0])

    def _predict(self, obs: torch.Tensor, action: torch.Tensor, sample: bool) -> torch.Tensor:
        lead, m = obs.shape[:-2], obs.shape[-2]
        e = self.model.cfg.simulators
        u = self.u.expand(*lead, m, self.u.shape[-1])
        discrete = self.model.features.discrete
        delta = self.model.predict(
            to_networks(u, e), to_networks(obs, e), to_networks(action, e, discrete)
        )
        delta = members_from_network(delta, lead, m)
        return obs + self.model.features.delta_norm.inverse(delta)


@torch.no_grad()
def adapt_persim(model: PerSim, test_data: Transitions) -> PerSimPersonalized:
    """Each test trajectory folded in as an agent of one trajectory (module docstring)."""
    model.eval()
    u = model.fold_in(test_data)  # (E, K, R)
    e, k, r = u.shape
    starts, _ = test_data.episode_bounds()
    first = torch.as_tensor(test_data.obs[starts], device=u.device)
    return PerSimPersonalized(model, u.permute(1, 0, 2).reshape(k * e, r), first)


def persim_batches(
    data: Transitions, agent: np.ndarray, cfg: PerSimConfig, batch_size: int, device: str = "cpu"
) -> Callable[[np.random.Generator], PerSimBatch]:
    """The training sampler ``sample(rng) -> PerSimBatch``; ``agent`` (T,) is each row's id."""
    if agent.shape != (len(data),) or agent.min() < 0 or agent.max() >= cfg.agents:
        raise ValueError(f"agent ids must be (T,) integers in [0, {cfg.agents}), one per row")
    cols = {
        k: torch.as_tensor(getattr(data, k), device=device) for k in ("obs", "action", "next_obs")
    }
    agent_t = torch.as_tensor(agent, dtype=torch.int64, device=device)
    simulators = cfg.simulators

    def sample(rng: np.random.Generator) -> PerSimBatch:
        drawn = rng.integers(0, len(data), size=(simulators, batch_size))
        rows = torch.as_tensor(drawn, device=device)
        return PerSimBatch(
            agent_t[rows], cols["obs"][rows], cols["action"][rows], cols["next_obs"][rows]
        )

    return sample


@dataclass(frozen=True)
class PerSimMethod:
    """PerSim or PerSim-M as a :class:`~pldmm_offline.methods.protocol.TaskInference` method:
    it needs each row's agent id (the task index), trains the tensor model, and folds each test
    trajectory in as a new agent.

    ``own_data``: None trains on the pipeline's training split (PerSim-M); ``OwnData(n, m)``
    has the pipeline collect n tasks evenly spaced over the training range with m
    trajectories each (PerSim's regime, §5.2: 100 tasks, 1 trajectory).
    """

    code: str
    title: str
    preset: PerSimConfig
    own_data: OwnData | None = None
    needs: TaskInfo = "task_index"
    reads_context: bool = False  # a test task is folded in as a new agent, offline

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> PerSimConfig:
        if setting.varies != "transition":
            raise ValueError(f"{self.title} models transitions; this family varies the reward")
        return replace(self.preset, agents=setting.num_train_tasks)

    def build(
        self, data: Transitions, action_dim: int, cfg: PerSimConfig, seed: int, labels: TaskLabels
    ) -> PerSim:
        if labels is None or labels.index is None:
            raise ValueError(f"{self.title} needs each row's agent id (the task index)")
        return build_persim(data, action_dim, cfg, seed)

    def restore(
        self, obs_dim: int, action_dim: int, discrete: bool, config: dict[str, Any]
    ) -> PerSim:
        return PerSim(obs_dim, action_dim, discrete, config_from_dict(PerSimConfig, config))

    def batches(
        self,
        model: PerSim,
        data: Transitions,
        labels: TaskLabels | None,
        cfg: TrainConfig,
        device: str,
    ) -> Callable[[np.random.Generator], PerSimBatch]:
        if labels is None or labels.index is None:
            raise ValueError(f"{self.title} needs each row's agent id (the task index)")
        return persim_batches(data, labels.index, model.cfg, cfg.batch_size, device)

    def steps(self, cfg: TrainConfig) -> int:
        return cfg.steps

    def step_macs(self, model: PerSim, cfg: TrainConfig) -> float:
        """Each simulator's action and state factors on every sample (the agent factor is
        looked up, and Φ u is elementwise: neither is a matmul)."""
        factors = weight_macs(model.action_factor) + weight_macs(model.state_factor)
        return float(cfg.batch_size * factors)

    def loss(self, model: PerSim, batch: PerSimBatch, step: int, cfg: TrainConfig) -> PerSimLosses:
        return model.loss(batch)

    def adapt(
        self,
        model: PerSim,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        pm = adapt_persim(model, test_data)
        return {"u": pm.u, "initial_states": pm.initial_states}

    def personalize(self, model: PerSim, adapted: dict[str, torch.Tensor]) -> PerSimPersonalized:
        return PerSimPersonalized(model, adapted["u"], adapted["initial_states"])


# PerSim collects its own training data (§5.2: 100 tasks over the training range, one
# trajectory each); PerSim-M trains on the pipeline's split
PERSIM = PerSimMethod(
    "persim", "PerSim", PerSimConfig(**baseline_model("persim")), own_data=OwnData(100, 1)
)
PERSIM_M = PerSimMethod("persim_m", "PerSim-M", PerSimConfig(**baseline_model("persim_m")))
