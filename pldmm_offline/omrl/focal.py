r"""FOCAL (Li et al., 2020, "FOCAL: Efficient Fully-Offline Meta-Reinforcement Learning via
Distance Metric Learning and Behavior Regularization"), a baseline of the PLDMM paper's §5.2.

Two parts, trained separately (FOCAL §4: the encoder's gradient never reaches the critics):

1. **Context encoder** :math:`q_\phi`: a deterministic MLP of one transition
   :math:`c = (s, a, r, s')`, squashed by ``tanh`` (the bounded embedding space); a context
   of many transitions is embedded as the mean of theirs. It is trained with the distance
   metric loss on pairs of transitions :math:`(c_i, c_j)` with task labels :math:`y_i, y_j`:

   .. math::

      \mathcal{L}_{dml} = \mathbb{1}\{y_i = y_j\}\,\lVert q_i - q_j \rVert_2^2
        + \mathbb{1}\{y_i \neq y_j\}\,\frac{\beta}{\lVert q_i - q_j \rVert_2^{n} + \epsilon}

   (squared distance within a task, the negative-power distance across tasks).
   Here the pairs are contexts (``context_size`` transitions each, embedded as the mean),
   so a task need not be identifiable from a single transition.
2. **Offline actor-critic** conditioned on the inferred task vector :math:`z` (detached):
   behaviour-regularized (BRAC, Wu et al., 2019, policy-regularization form): twin critics
   with target networks and the Bellman target
   :math:`r + \gamma (1 - d) \min_k Q'_k(s', a', z)`, :math:`a' \sim \pi(\cdot|s', z)`, and
   the actor

   .. math::

      \mathcal{L}_\pi = \mathbb{E}_{s, a' \sim \pi}\big[-\min_k Q_k(s, a', z)
        + \alpha\,(\log \pi(a'|s, z) - \log \hat\pi_b(a'|s, z))\big]

   with :math:`\hat\pi_b` a behaviour policy fitted by maximum likelihood on the data (the
   sample estimate of :math:`KL(\pi \| \hat\pi_b)`, BRAC's KL option).

At test time the encoder embeds the test task's trajectories (the paper's five, §5.4) into
:math:`z` and the policy acts with it; the zero-shot return is the return of that policy,
since FOCAL takes no gradient step on the test task.

Choices made here, not fixed by the FOCAL paper's text: the power :math:`n = 1`, the weight
:math:`\beta = 1` and :math:`\epsilon = 0.1` (configurable); the KL estimate against a learned
Gaussian behaviour policy (BRAC offers also MMD and a dual-form KL); a fixed regularization
weight :math:`\alpha` (no dual gradient descent on it); 3-layer networks. From FOCAL's default
experiment config: a 20-dimensional latent and 256 units per layer (presets:
``BASELINE_PRESETS["focal"]``); per setting, the pipeline files set FOCAL's point-robot and
ant-dir budgets and discounts where its configs give them.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import torch
import torch.nn.functional as F
from torch import nn

from ..device import generator_on, seeded
from ..model import mlp
from ..numerics import check_losses
from ..offpolicy import Batch
from ..ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig
from .protocol import Resumable


@dataclass(frozen=True)
class FOCALConfig(RangedConfig):
    """FOCAL's knobs (module docstring: the two losses; choices marked there)."""

    latent_dim: Annotated[int, COUNT] = 20  # FOCAL's default config: latent_size 20
    encoder_steps: Annotated[int, COUNT] = 2000
    encoder_lr: Annotated[float, POSITIVE] = 3e-4
    dml_beta: Annotated[float, NONNEGATIVE] = 1.0  # weight of the negative-power term
    dml_power: Annotated[float, POSITIVE] = 1.0  # n
    dml_eps: Annotated[float, POSITIVE] = 0.1
    contexts: Annotated[int, COUNT] = 8  # contexts per task in an encoder step
    context_size: Annotated[int, COUNT] = 32  # transitions per context
    steps: Annotated[int, COUNT] = 10_000  # actor-critic gradient steps
    batch_size: Annotated[int, COUNT] = 256  # transitions per task and step
    hidden: Annotated[int, COUNT] = 256
    layers: Annotated[int, COUNT] = 3
    actor_lr: Annotated[float, POSITIVE] = 3e-4
    critic_lr: Annotated[float, POSITIVE] = 3e-4
    gamma: Annotated[float, FRACTION] = 0.99
    tau: Annotated[float, FRACTION] = 0.005
    alpha: Annotated[float, NONNEGATIVE] = 1.0  # behaviour-regularization weight
    # gradient steps between learning-curve points (true test envs)
    eval_every: Annotated[int, COUNT] = 5000
    eval_episodes: Annotated[int, COUNT] = 5  # per point and test task
    seed: Annotated[int, NONNEGATIVE] = 0


def _transition(b: Batch) -> torch.Tensor:
    return torch.cat([b.obs, b.action, b.reward[:, None], b.next_obs], dim=-1)


def dml_loss(q: torch.Tensor, labels: torch.Tensor, cfg: FOCALConfig) -> torch.Tensor:
    """The distance metric loss over all pairs of embeddings ``q`` (N, D) with ``labels`` (N,)."""
    d2 = (q[:, None] - q[None]).pow(2).sum(-1)
    same = (labels[:, None] == labels[None]).float()
    off_diag = 1 - torch.eye(q.shape[0], device=q.device)
    dist = (d2 + 1e-12).sqrt()
    loss = same * d2 + (1 - same) * cfg.dml_beta / (dist.pow(cfg.dml_power) + cfg.dml_eps)
    return (loss * off_diag).sum() / off_diag.sum()


class Gaussian(nn.Module):
    """A tanh-Gaussian policy on [-1, 1]^A conditioned on (s, z)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: FOCALConfig) -> None:
        super().__init__()
        self.net = mlp(in_dim, cfg.hidden, cfg.layers, 2 * action_dim)

    def dist(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(x).chunk(2, dim=-1)
        return mean, log_std.clamp(-5.0, 2.0)

    def log_prob(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.dist(x)
        u = torch.atanh(a.clamp(-0.999, 0.999))
        logp = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return (logp - torch.log(1 - a.clamp(-0.999, 0.999).pow(2) + 1e-6)).sum(-1)

    def sample(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mean, log_std = self.dist(x)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        return torch.tanh(mean + noise * log_std.exp())

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dist(x)[0])


class FOCAL(Resumable):
    """FOCAL on the training tasks' transitions; actions in [-1, 1]^A (scale outside).

    ``tasks`` holds one :class:`Batch` per training task. ``fit_encoder`` then ``fit_policy``
    (or ``train_step`` in a loop, for learning curves); ``infer(context)`` gives a test task's
    vector, ``act(obs, z)`` the deterministic action. It runs on the device of ``tasks``
    (networks initialized on the CPU from the seed, then moved there).
    """

    RESUMABLE = (
        *("encoder", "actor", "behaviour", "critic", "target"),
        *("enc_opt", "actor_opt", "bc_opt", "critic_opt", "generator", "step", "_z"),
    )

    def __init__(self, tasks: Sequence[Batch], cfg: FOCALConfig) -> None:
        self.tasks, self.cfg = list(tasks), cfg
        s, a = tasks[0].obs.shape[1], tasks[0].action.shape[1]
        device = tasks[0].obs.device
        self.generator = generator_on(device, cfg.seed)
        with seeded(cfg.seed):
            self.encoder = mlp(2 * s + a + 1, cfg.hidden, cfg.layers, cfg.latent_dim)
            self.actor = Gaussian(s + cfg.latent_dim, a, cfg)
            self.behaviour = Gaussian(s + cfg.latent_dim, a, cfg)
            self.critic = nn.ModuleList(
                mlp(s + cfg.latent_dim + a, cfg.hidden, cfg.layers, 1) for _ in range(2)
            )
        for net in (self.encoder, self.actor, self.behaviour, self.critic):
            net.to(device)
        self.target = copy.deepcopy(self.critic)
        self.enc_opt = torch.optim.Adam(self.encoder.parameters(), lr=cfg.encoder_lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.bc_opt = torch.optim.Adam(self.behaviour.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.step = 0
        self._z: torch.Tensor | None = None  # the training tasks' vectors, once encoded

    def embed(self, b: Batch) -> torch.Tensor:
        """Per-transition embeddings (N, D) in the bounded space (-1, 1)^D."""
        return torch.tanh(self.encoder(_transition(b)))

    def infer(self, context: Batch) -> torch.Tensor:
        """A task's vector (D,) from its transitions: the mean of their embeddings."""
        with torch.no_grad():
            return self.embed(context).mean(0)

    def adapt(self, context: Batch) -> torch.Tensor:
        """FOCAL adapts by inference alone (no gradient step)."""
        return self.infer(context)

    def unadapted(self, context: Batch) -> torch.Tensor:
        """The same vector (FOCAL takes no test-task step)."""
        return self.infer(context)

    def pretrain(self) -> list[float]:
        """The encoder, trained before and apart from the policy."""
        return self.fit_encoder()

    def _sample(self, b: Batch, n: int) -> Batch:
        idx = torch.randint(b.obs.shape[0], (n,), generator=self.generator, device=b.obs.device)
        return Batch(*(t[idx] for t in b))

    def fit_encoder(self) -> list[float]:
        """Train the encoder alone with the distance metric loss on context embeddings
        (``contexts`` contexts of ``context_size`` transitions per task and step, each the mean
        of its transitions' embeddings); returns its losses."""
        cfg, losses = self.cfg, []
        n_tasks = len(self.tasks)
        labels = torch.arange(n_tasks, device=self.generator.device)
        labels = labels.repeat_interleave(cfg.contexts)
        for step in range(cfg.encoder_steps):
            q = torch.cat(
                [
                    self.embed(self._sample(t, cfg.contexts * cfg.context_size))
                    .reshape(cfg.contexts, cfg.context_size, -1)
                    .mean(1)
                    for t in self.tasks
                ]
            )
            loss = dml_loss(q, labels, cfg)
            check_losses("FOCAL encoder", step + 1, {"dml": loss})
            self.enc_opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            self.enc_opt.step()
            losses.append(float(loss.detach()))
        self._z = torch.stack([self.infer(t) for t in self.tasks])
        return losses

    def _q(self, net: nn.ModuleList, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        xa = torch.cat([x, a], dim=-1)
        return torch.stack([q(xa)[..., 0] for q in net])  # (2, B)

    def train_step(self) -> dict[str, float]:
        """One behaviour-regularized actor-critic step on every training task's batch."""
        if self._z is None:
            raise RuntimeError("fit_encoder first: FOCAL trains its encoder separately")
        cfg = self.cfg
        parts = [self._sample(t, cfg.batch_size) for t in self.tasks]
        b = Batch(*(torch.cat([getattr(p, f) for p in parts]) for f in Batch._fields))
        z = self._z.repeat_interleave(cfg.batch_size, 0)  # detached task vectors
        x, x_next = torch.cat([b.obs, z], -1), torch.cat([b.next_obs, z], -1)
        bc = -self.behaviour.log_prob(x, b.action).mean()
        with torch.no_grad():
            a_next = self.actor.sample(x_next, self.generator)
            target = (
                b.reward
                + cfg.gamma * (1 - b.done) * self._q(self.target, x_next, a_next).min(0).values
            )
        critic = F.mse_loss(self._q(self.critic, x, b.action), target.expand(2, -1))
        for opt, loss in ((self.bc_opt, bc), (self.critic_opt, critic)):
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
        a_pi = self.actor.sample(x, self.generator)
        # the KL's gradient flows through the reparameterized a_pi into log pi_b (what pulls the
        # actor toward the behaviour policy); the gradients it leaves on the behaviour policy's
        # and the critics' weights are cleared by their optimizers before their next step
        log_b = self.behaviour.log_prob(x, a_pi)
        kl = self.actor.log_prob(x, a_pi) - log_b
        actor = (-self._q(self.critic, x, a_pi).min(0).values + cfg.alpha * kl).mean()
        check_losses("FOCAL", self.step + 1, {"critic": critic, "actor": actor, "bc": bc})
        self.actor_opt.zero_grad(set_to_none=True)
        actor.backward()  # type: ignore[no-untyped-call]
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target.parameters(), strict=True):
                tp.mul_(1 - cfg.tau).add_(cfg.tau * p)
        self.step += 1
        return {k: float(v.detach()) for k, v in (("critic", critic), ("actor", actor), ("bc", bc))}

    def act(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Deterministic actions (E, A) in [-1, 1] for obs (E, S) in the task with vector z."""
        with torch.no_grad():
            return self.actor.mode(torch.cat([obs, z.expand(obs.shape[0], -1)], dim=-1))

    def state_dict(self) -> dict[str, Any]:
        """The trained networks (the stage's artifact)."""
        nets = {"encoder": self.encoder, "actor": self.actor, "critic": self.critic}
        return {k: n.state_dict() for k, n in nets.items()}
