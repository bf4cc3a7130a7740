r"""MACAW (Mitchell et al., 2021, "Offline Meta-Reinforcement Learning with Advantage Weighting"),
a baseline of the PLDMM paper's §5.2: advantage-weighted regression inside MAML.

A value function :math:`V_\phi(s)` and a policy :math:`\pi_\theta(a|s)` with an advantage
head :math:`\hat A_\theta(s, a)` (on the policy trunk's features and the action) are
meta-trained so that a few gradient steps on one task's data adapt them to it. For a task
with support data :math:`D^{tr}` and query data :math:`D^{val}` (two disjoint halves of a
sample of its transitions), with the value target
:math:`y = r + \gamma (1 - d)\,V_\phi(s')` (held fixed) and advantages
:math:`A = y - V_\phi(s)`:

.. math::

   \mathcal{L}_V(\phi, D) = \mathbb{E}_D[(V_\phi(s) - y)^2], \qquad
   \mathcal{L}_{AWR}(\theta, \phi, D) = -\mathbb{E}_D\big[\log \pi_\theta(a|s)\,
       \exp(A / T)\big],

   \mathcal{L}_\pi^{in}(\theta) = \mathcal{L}_{AWR}(\theta) + \lambda\,
       \mathbb{E}_D[(\hat A_\theta(s, a) - A)^2],

inner steps :math:`\phi' = \phi - \eta \nabla_\phi \mathcal{L}_V(\phi, D^{tr})` and
:math:`\theta' = \theta - \eta \nabla_\theta \mathcal{L}_\pi^{in}(\theta, \phi', D^{tr})`
(the inner policy update is MACAW's richer one, with the advantage-regression head), and
outer losses :math:`\mathcal{L}_V(\phi', D^{val})` and
:math:`\mathcal{L}_{AWR}(\theta', \phi', D^{val})` differentiated through the inner steps
(second order, ``torch.func.functional_call`` and ``torch.autograd.grad``). At test time the
same inner steps on the test task's trajectories (the paper's five, §5.4) adapt the meta-
parameters; the unadapted meta-policy's return is the zero-shot return.

Choices made here: one-step bootstrapped value targets (MACAW regresses on Monte-Carlo
returns of whole trajectories; transitions here need not come in whole trajectories); fixed
inner learning rates (MACAW learns them per parameter); the weights :math:`\exp(A/T)` clipped
at ``max_weight`` as in AWR; networks 3x256 by default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import torch
from torch import nn
from torch.func import functional_call

from ..device import generator_on, seeded
from ..model import mlp
from ..numerics import check_losses
from ..offpolicy import Batch
from ..ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig
from .protocol import Resumable

Params = dict[str, torch.Tensor]


@dataclass(frozen=True)
class MACAWConfig(RangedConfig):
    """MACAW's knobs (module docstring: the losses; choices marked there)."""

    steps: Annotated[int, COUNT] = 10_000  # outer (meta) gradient steps
    # transitions per task, split into support and query halves
    batch_size: Annotated[int, COUNT] = 256
    hidden: Annotated[int, COUNT] = 256
    layers: Annotated[int, COUNT] = 3
    inner_steps: Annotated[int, COUNT] = 1
    inner_lr: Annotated[float, POSITIVE] = 1e-3
    outer_lr: Annotated[float, POSITIVE] = 1e-3
    gamma: Annotated[float, FRACTION] = 0.99
    temperature: Annotated[float, POSITIVE] = 1.0  # T
    max_weight: Annotated[float, POSITIVE] = 20.0
    advantage_weight: Annotated[float, NONNEGATIVE] = 0.01  # lambda
    eval_every: Annotated[int, COUNT] = 5000
    eval_episodes: Annotated[int, COUNT] = 5
    seed: Annotated[int, NONNEGATIVE] = 0


class Policy(nn.Module):
    """A tanh-squashed Gaussian on [-1, 1]^A with an advantage head on (trunk(s), a)."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: MACAWConfig) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, cfg.hidden, cfg.layers - 1, cfg.hidden)
        self.head = nn.Linear(cfg.hidden, 2 * action_dim)
        self.advantage = mlp(cfg.hidden + action_dim, cfg.hidden, 1, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """log pi(a|s) (B,), the advantage head (B,), the mode (B, A)."""
        h = torch.relu(self.trunk(obs))
        mean, log_std = self.head(h).chunk(2, dim=-1)
        log_std = log_std.clamp(-5.0, 2.0)
        a = action.clamp(-0.999, 0.999)
        u = torch.atanh(a)
        logp = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        logp = (logp - torch.log(1 - a.pow(2) + 1e-6)).sum(-1)
        adv = self.advantage(torch.cat([h, action], dim=-1))[..., 0]
        return logp, adv, torch.tanh(mean)


class MACAW(Resumable):
    """MACAW on the training tasks' transitions (one :class:`Batch` each; actions in [-1, 1])."""

    RESUMABLE = ("value", "policy", "opt", "generator", "step")

    def __init__(self, tasks: Sequence[Batch], cfg: MACAWConfig) -> None:
        """On the device of ``tasks`` (networks initialized on the CPU from the seed, moved)."""
        self.tasks, self.cfg = list(tasks), cfg
        s, a = tasks[0].obs.shape[1], tasks[0].action.shape[1]
        self.device = tasks[0].obs.device
        self.generator = generator_on(self.device, cfg.seed)
        with seeded(cfg.seed):
            self.value = mlp(s, cfg.hidden, cfg.layers, 1)
            self.policy = Policy(s, a, cfg)
        self.value.to(self.device)
        self.policy.to(self.device)
        params = [*self.value.parameters(), *self.policy.parameters()]
        self.opt = torch.optim.Adam(params, lr=cfg.outer_lr)
        self.step = 0

    # ----- the losses, on explicit parameters (torch.func) ---------------------------------
    def _v(self, phi: Params, obs: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = functional_call(self.value, phi, (obs,))
        return out[..., 0]

    def _advantages(self, phi: Params, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The value loss and the (detached) advantages under value parameters ``phi``."""
        v = self._v(phi, b.obs)
        with torch.no_grad():
            y = b.reward + self.cfg.gamma * (1 - b.done) * self._v(phi, b.next_obs)
        return (v - y).pow(2).mean(), (y - v).detach()

    def _policy_loss(self, theta: Params, phi: Params, b: Batch, inner: bool) -> torch.Tensor:
        cfg = self.cfg
        _, adv = self._advantages(phi, b)
        out: tuple[torch.Tensor, ...] = functional_call(self.policy, theta, (b.obs, b.action))
        logp, adv_hat, _ = out
        weight = (adv / cfg.temperature).exp().clamp(max=cfg.max_weight)
        loss = -(logp * weight).mean()
        if inner:
            loss = loss + cfg.advantage_weight * (adv_hat - adv).pow(2).mean()
        return loss

    def _inner(
        self, phi: Params, theta: Params, b: Batch, create_graph: bool
    ) -> tuple[Params, Params]:
        cfg = self.cfg
        for _ in range(cfg.inner_steps):
            v_loss, _ = self._advantages(phi, b)
            grads = torch.autograd.grad(v_loss, list(phi.values()), create_graph=create_graph)
            phi = {k: p - cfg.inner_lr * g for (k, p), g in zip(phi.items(), grads, strict=True)}
            pi_loss = self._policy_loss(theta, phi, b, inner=True)
            grads = torch.autograd.grad(pi_loss, list(theta.values()), create_graph=create_graph)
            theta = {
                k: p - cfg.inner_lr * g for (k, p), g in zip(theta.items(), grads, strict=True)
            }
        return phi, theta

    def _meta(self) -> tuple[Params, Params]:
        return dict(self.value.named_parameters()), dict(self.policy.named_parameters())

    def _sample(self, b: Batch, n: int) -> Batch:
        idx = torch.randint(b.obs.shape[0], (n,), generator=self.generator, device=self.device)
        return Batch(*(t[idx] for t in b))

    # ----- OfflineMetaPolicy ---------------------------------------------------------------
    def pretrain(self) -> list[float]:
        """Nothing precedes MACAW's meta-training."""
        return []

    def train_step(self) -> dict[str, float]:
        """One outer step over every training task (support and query halves of a batch)."""
        half = max(1, self.cfg.batch_size // 2)
        outer_v = outer_pi = torch.zeros((), device=self.device)
        for t in self.tasks:
            b = self._sample(t, 2 * half)
            support = Batch(*(x[:half] for x in b))
            query = Batch(*(x[half:] for x in b))
            phi, theta = self._inner(*self._meta(), support, create_graph=True)
            outer_v = outer_v + self._advantages(phi, query)[0]
            outer_pi = outer_pi + self._policy_loss(theta, phi, query, inner=False)
        loss = (outer_v + outer_pi) / len(self.tasks)
        check_losses("MACAW", self.step + 1, {"value": outer_v, "policy": outer_pi})
        self.opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        self.opt.step()
        self.step += 1
        return {"value": float(outer_v.detach()), "policy": float(outer_pi.detach())}

    def adapt(self, context: Batch) -> dict[str, Params]:
        """The inner steps on a test task's transitions: adapted copies of the parameters."""
        phi, theta = self._meta()
        phi, theta = self._inner(phi, theta, context, create_graph=False)
        return {
            "value": {k: v.detach() for k, v in phi.items()},
            "policy": {k: v.detach() for k, v in theta.items()},
        }

    def unadapted(self, context: Batch) -> None:
        """:class:`~.protocol.OfflineMetaPolicy`: the meta-policy itself (``act(obs, None)``)."""
        return None

    def act(self, obs: torch.Tensor, adapted: dict[str, Params] | None = None) -> torch.Tensor:
        """Deterministic actions (E, A) in [-1, 1]; ``adapted=None``: the meta-policy."""
        theta = self._meta()[1] if adapted is None else adapted["policy"]
        with torch.no_grad():
            dummy = torch.zeros(obs.shape[0], self.policy.head.out_features // 2, device=obs.device)
            out: tuple[torch.Tensor, ...] = functional_call(self.policy, theta, (obs, dummy))
        return out[2]

    def state_dict(self) -> dict[str, Any]:
        """The meta-trained networks (the stage's artifact)."""
        return {"value": self.value.state_dict(), "policy": self.policy.state_dict()}
