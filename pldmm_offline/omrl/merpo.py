r"""MerPO (Lin, Wan, Xu, Liang and Zhang, ICLR 2022, "Model-Based Offline Meta-Reinforcement
Learning with Regularization"), a baseline of the PLDMM paper's §5.2: a meta-model for
task-structure inference and a meta-policy learned with regularized policy optimization.

No official code is known to us, and what we could read of the paper is its abstract and
introduction: the parts below follow that description, and every place where we had to choose
is marked **choice**.

1. **Meta-model** (task-structure inference), trained on the training tasks' offline data
   before any policy: a context encoder :math:`e_\psi` embeds each transition
   :math:`(s, a, r, s')` and averages the embeddings of a task's context into its task
   representation :math:`z` (**choice**: deterministic mean pooling); an ensemble of
   ``members`` Gaussian MLPs :math:`\hat T_k(\Delta s, r \mid s, a, z)` (inputs and targets
   normalized with the training data's statistics) and a termination classifier
   :math:`\hat d(s')` are trained with the encoder, end to end, by

   .. math::

      \mathcal{L}_{model} = \sum_{n, k} \mathbb{E}_{c \sim D_n,\,(s,a,r,s') \sim D_n}
        \big[-\log \hat T_k(s' - s, r \mid s, a, e_\psi(c))\big]
        + \mathrm{BCE}(\hat d(s'), d)

   (each member on its own minibatch; the context :math:`c` and the targets are drawn
   independently from the same task, so :math:`z` must carry what the task changes: the
   reward in Point-Robot, the dynamics in Walker-Param). A test task is adapted from its
   offline data (the PLDMM paper's five trajectories, §5.4): :math:`z_0 = e_\psi(c_{test})`,
   then ``latent_steps`` gradient steps on :math:`z` alone minimizing the model's NLL of those
   transitions (**choice**: the gradient-based adaptation of the PLDMM paper's description of
   MerPO, applied to the task representation, not to the model's weights). **Choice**: the
   termination is learned (a task-shared function of :math:`s'`), so MerPO needs nothing but
   the data; model rollouts use the predicted reward in every setting.
   This meta-model is MerPO's own: it shares no class with PLDMM's encoder/decoder
   (:mod:`pldmm_offline.model`); the ensemble is the batched
   :class:`~pldmm_offline.ensemble.EnsembleMLP` of the other baselines.

2. **RAC** (meta-Regularized model-based Actor-Critic), the within-task policy optimization,
   for every task :math:`n` at once (policies and critics batched over tasks,
   :class:`~pldmm_offline.combo.Actor` / :class:`~pldmm_offline.combo.TwinQ` with ``members``):

   * *Conservative policy evaluation*, as COMBO (Yu et al., 2021; our
     :mod:`pldmm_offline.combo`): branched rollouts of ``rollout_length`` steps from the task's
     real states through the meta-model with the task's :math:`z` (one random member per row
     and step), a batch that is ``real_ratio`` real and the rest model data, twin critics with
     targets :math:`r + \gamma (1 - d) \min_j \bar Q_j(s', a')`,
     :math:`a' \sim \pi_n(\cdot|s')`, and the penalty
     :math:`\beta\,(\mathbb{E}_{s \sim \text{model}}[\log \sum_a e^{Q(s,a)}] -
     \mathbb{E}_{(s,a) \sim D_n}[Q(s,a)])` (:func:`~pldmm_offline.combo.conservative_lse`).
   * *Regularized policy improvement* toward both the behaviour policy and the meta-policy,
     interpolated by :math:`\omega`:

     .. math::

        \max_{\pi_n} \mathbb{E}_{s,\,a \sim \pi_n}\big[\min_j Q_j(s, a)\big]
          - \lambda \big[\omega\, D(\pi_n, \hat\pi_{\beta,n})
          + (1 - \omega)\, D(\pi_n, \pi_c)\big]

     **Choices**: :math:`D` is :math:`KL(\pi_n \| \cdot)`, estimated with a reparameterized
     sample :math:`a \sim \pi_n` (the gradient flows through :math:`a` into the frozen
     :math:`\log \hat\pi_\beta(a|s)` and :math:`\log \pi_c(a|s)`); the KL terms hold
     :math:`\pi_n`'s entropy, so there is no separate SAC temperature and no entropy term in
     the critics' target; :math:`\hat\pi_{\beta,n}` is a tanh-Gaussian fitted to the task's
     data by behaviour cloning (maximum likelihood, ``bc_steps``); :math:`\omega = 0.5`,
     :math:`\lambda = 1` by default (both configurable).

3. **Meta-policy** :math:`\pi_c(a|s)` (task-agnostic), updated from the task policies every
   ``inner_steps`` RAC steps (the inner loop) by one gradient step (the outer loop) on

   .. math::

      \min_{\pi_c} \sum_n \mathbb{E}_{s \sim D_n,\,a \sim \pi_n}[-\log \pi_c(a|s)]
        = \sum_n KL(\pi_n \| \pi_c) + \text{const}.

   **Choice**: this is the block-coordinate step on the sum of the tasks' RAC objectives
   (the meta-policy appears there only in the :math:`(1 - \omega)` regularizers), in place of
   the paper's bi-level meta-gradient through the task policies. The task policies start as
   copies of the meta-policy and are warm-started across outer steps (**choice**: not reset).

At test time, ``adapt`` runs RAC on the test task alone for ``adapt_steps`` steps: the task
representation from its trajectories (1.), a behaviour policy cloned from them, the policy
started from the meta-policy and regularized toward both, the critics started from those of the
training task whose representation is nearest (**choice**: a warm start of the evaluation, so
that a short run suffices), the trajectories as the real data. The zero-shot return is the
meta-policy's (before any update on the test task). One ``train_step`` is one RAC gradient
step on every training task (the learning curves' x-axis counts them); ``pretrain`` trains the
meta-model and the training tasks' behaviour policies. Sizes: 3x256 networks as COMBO's, a
5-member ensemble of 3x200 (**choice**: the PLDMM paper's model size); the stage's budgets per
setting are in the pipeline files (``pldmm_offline/presets.py``: ``BASELINE_PRESETS["merpo"]``).

One concept, one module: MerPO is one method whose parts (the task-structure meta-model, RAC's
regularized critics and actors, meta-training and adaptation) are defined by each other and
used nowhere else; the networks it shares with COMBO are in :mod:`pldmm_offline.offpolicy`.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated, Any

import torch
import torch.nn.functional as F
from torch import nn

from ..device import generator_on, seeded
from ..ensemble import EnsembleMLP
from ..model import mlp
from ..numerics import check_losses
from ..offpolicy import Actor, Batch, TwinQ, conservative_lse
from ..ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, Range, RangedConfig
from .protocol import Resumable


@dataclass(frozen=True)
class MerPOConfig(RangedConfig):
    """MerPO's knobs (module docstring: the losses; choices marked there)."""

    # 1. the meta-model
    latent_dim: Annotated[int, COUNT] = 8  # z
    members: Annotated[int, COUNT] = 5  # ensemble size
    model_hidden: Annotated[int, COUNT] = 200
    model_layers: Annotated[int, COUNT] = 3
    model_steps: Annotated[int, COUNT] = 2000
    model_lr: Annotated[float, POSITIVE] = 1e-3
    model_batch: Annotated[int, COUNT] = 256  # target transitions per task, member and model step
    # transitions averaged into one task representation in training
    context_size: Annotated[int, COUNT] = 64
    latent_steps: Annotated[int, NONNEGATIVE] = 20  # gradient steps on a test task's z
    latent_lr: Annotated[float, POSITIVE] = 0.05
    # 2. RAC
    # meta-training gradient steps (one RAC step on every training task)
    steps: Annotated[int, COUNT] = 10_000
    inner_steps: Annotated[int, COUNT] = 10  # RAC steps between meta-policy updates
    adapt_steps: Annotated[int, COUNT] = 2000  # RAC steps on a test task
    bc_steps: Annotated[int, COUNT] = 1000  # behaviour cloning steps (every task at once)
    # weight of the behaviour regularizer; 1 - omega: the meta-policy's
    omega: Annotated[float, FRACTION] = 0.5
    reg_weight: Annotated[float, NONNEGATIVE] = 1.0  # lambda
    batch_size: Annotated[int, COUNT] = 256  # transitions per task and RAC step
    hidden: Annotated[int, COUNT] = 256
    layers: Annotated[int, COUNT] = 3
    actor_lr: Annotated[float, POSITIVE] = 1e-4  # COMBO's
    critic_lr: Annotated[float, POSITIVE] = 3e-4  # COMBO's
    meta_lr: Annotated[float, POSITIVE] = 3e-4
    bc_lr: Annotated[float, POSITIVE] = 1e-3
    gamma: Annotated[float, FRACTION] = 0.99
    tau: Annotated[float, FRACTION] = 0.005
    beta: Annotated[float, NONNEGATIVE] = 0.5  # conservative weight (COMBO's)
    num_action_samples: Annotated[int, COUNT] = 10
    real_ratio: Annotated[float, Range(0.0, 1.0, low_open=True)] = 0.5  # f (COMBO's)
    rollout_length: Annotated[int, COUNT] = 5  # h (COMBO's)
    rollout_batch: Annotated[int, COUNT] = 5000  # start states per task and rollout round
    rollout_every: Annotated[int, COUNT] = 250  # RAC steps between rollout rounds
    model_buffer: Annotated[int, COUNT] = 50_000  # model transitions kept per task (FIFO)
    eval_every: Annotated[int, COUNT] = 5000
    eval_episodes: Annotated[int, COUNT] = 5
    seed: Annotated[int, NONNEGATIVE] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rollout_batch > self.model_buffer:
            raise ValueError(
                f"rollout_batch {self.rollout_batch} exceeds model_buffer {self.model_buffer}"
            )


# ----- data ---------------------------------------------------------------------------------
class TaskBuffer:
    """Transitions of T tasks in (T, capacity, ·) columns: per-task FIFO writes of any number
    of rows and per-task uniform sampling, both one vectorized program over the tasks."""

    def __init__(
        self, tasks: int, capacity: int, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.capacity = capacity
        self.size = torch.zeros(tasks, dtype=torch.long, device=device)
        self.pos = torch.zeros(tasks, dtype=torch.long, device=device)
        shapes = {"obs": (obs_dim,), "action": (action_dim,), "reward": (), "next_obs": (obs_dim,)}
        shapes["done"] = ()
        self.columns = {
            k: torch.zeros(tasks, capacity, *s, device=device) for k, s in shapes.items()
        }

    @classmethod
    def of(cls, batches: Sequence[Batch], device: torch.device) -> TaskBuffer:
        """One task per batch (their sizes may differ)."""
        s, a = batches[0].obs.shape[1], batches[0].action.shape[1]
        buf = cls(len(batches), max(b.obs.shape[0] for b in batches), s, a, device)
        for t, b in enumerate(batches):
            n = b.obs.shape[0]
            for k in Batch._fields:
                buf.columns[k][t, :n] = getattr(b, k).to(device)
            buf.size[t] = n
        return buf

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The rows and the write positions (a resumed run's buffer: :class:`Resumable`)."""
        return {"size": self.size, "pos": self.pos, **self.columns}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.size.copy_(state["size"])
        self.pos.copy_(state["pos"])
        for k, column in self.columns.items():
            column.copy_(state[k])

    def add(self, b: Batch, keep: torch.Tensor) -> None:
        """Rows of ``b`` (fields (T, R, ·), R <= capacity) where ``keep`` (T, R) holds."""
        rank = keep.long().cumsum(1) - 1
        slot = (self.pos[:, None] + rank) % self.capacity
        task = torch.arange(keep.shape[0], device=keep.device)[:, None].expand_as(keep)
        for k in Batch._fields:
            self.columns[k][task[keep], slot[keep]] = getattr(b, k)[keep]
        count = keep.long().sum(1)
        self.pos = (self.pos + count) % self.capacity
        self.size = (self.size + count).clamp(max=self.capacity)

    def sample(self, n: int, generator: torch.Generator) -> Batch:
        """``n`` rows per task, fields (T, n, ·); every task must hold a row."""
        t = self.size.shape[0]
        u = torch.rand(t, n, generator=generator, device=self.size.device)
        idx = (u * self.size[:, None]).long().clamp(max=self.capacity - 1)
        task = torch.arange(t, device=idx.device)[:, None]
        return Batch(*(self.columns[k][task, idx] for k in Batch._fields))

    def first(self, task: int) -> Batch:
        """Task ``task``'s rows (for contexts)."""
        n = int(self.size[task])
        return Batch(*(self.columns[k][task, :n] for k in Batch._fields))


def _transition(b: Batch) -> torch.Tensor:
    return torch.cat([b.obs, b.action, b.reward[..., None], b.next_obs], dim=-1)


def _stats(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return x.mean(0), x.std(0).clamp_min(1e-6)


# ----- 1. the meta-model ----------------------------------------------------------------------
BETA_NLL = 0.5  # choice: Seitzer et al.'s recommended beta


class TaskDynamics(nn.Module):
    """Context encoder, Gaussian ensemble on (s, a, z) -> (s' - s, r) and termination of s'."""

    obs_mean: torch.Tensor  # normalization buffers (the training data's statistics)
    obs_std: torch.Tensor
    target_mean: torch.Tensor
    target_std: torch.Tensor
    transition_mean: torch.Tensor
    transition_std: torch.Tensor

    def __init__(self, data: Batch, cfg: MerPOConfig) -> None:
        super().__init__()
        s, a = data.obs.shape[-1], data.action.shape[-1]
        self.obs_dim, self.members = s, cfg.members
        self.encoder = mlp(2 * s + a + 1, cfg.model_hidden, 2, cfg.latent_dim)
        hidden = [cfg.model_hidden] * cfg.model_layers
        self.ensemble = EnsembleMLP(cfg.members, s + a + cfg.latent_dim, hidden, 2 * (s + 1))
        self.max_log_std = nn.Parameter(torch.full((cfg.members, 1, s + 1), 0.5))
        self.min_log_std = nn.Parameter(torch.full((cfg.members, 1, s + 1), -10.0))
        self.termination = mlp(s, cfg.model_hidden, 2, 1)
        # normalization of inputs and targets (the training data's statistics, in the state dict)
        target = torch.cat([data.next_obs - data.obs, data.reward[:, None]], dim=-1)
        for name, x in (("obs", data.obs), ("target", target), ("transition", _transition(data))):
            mean, std = _stats(x)
            self.register_buffer(f"{name}_mean", mean)
            self.register_buffer(f"{name}_std", std)

    def embed(self, b: Batch) -> torch.Tensor:
        """Per-transition embeddings (…, Z); a context's z is their mean."""
        out: torch.Tensor = self.encoder(
            (_transition(b) - self.transition_mean) / self.transition_std
        )
        return out

    def distribution(
        self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized (s' - s, r) means and log stds (M, B, S + 1) for inputs (M, B, ·)."""
        x = torch.cat([(obs - self.obs_mean) / self.obs_std, action, z], dim=-1)
        mean, log_std = self.ensemble(x).chunk(2, dim=-1)
        log_std = self.max_log_std - F.softplus(self.max_log_std - log_std)
        log_std = self.min_log_std + F.softplus(log_std - self.min_log_std)
        return mean, log_std

    def nll(self, b: Batch, z: torch.Tensor) -> torch.Tensor:
        """The ensemble's Gaussian NLL of transitions (M, B, ·) under task vectors (M, B, Z)."""
        target = torch.cat([b.next_obs - b.obs, b.reward[..., None]], dim=-1)
        mean, log_std = self.distribution(b.obs, b.action, z)
        target = (target - self.target_mean) / self.target_std
        per_dim = 0.5 * ((target - mean) / log_std.exp()) ** 2
        # beta-NLL (Seitzer et al., 2022): each dimension's NLL weighted by its detached
        # variance^beta, so a deterministic dimension (Point-Robot's s' - s, whose std falls to
        # the floor) does not starve the others (the reward, which z must explain) of gradient
        weight = (2 * BETA_NLL * log_std.detach()).exp()
        return ((per_dim + log_std) * weight).mean()

    @torch.no_grad()
    def predict(
        self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The members' mean next state (B, S) and reward (B,) for obs (B, S), action (B, A)
        in the task with representation z (Z,)."""
        m, b = self.members, obs.shape[0]
        mean, _ = self.distribution(
            obs.expand(m, -1, -1), action.expand(m, -1, -1), z.expand(m, b, -1)
        )
        out = mean.mean(0) * self.target_std + self.target_mean
        return obs + out[:, :-1], out[:, -1]

    def step(
        self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One sampled step of one random member per row: obs (R, S), action (R, A), z (R, Z)
        -> next obs (R, S), reward (R,), done (R,) float."""
        m, r = self.members, obs.shape[0]
        mean, log_std = self.distribution(*(x.expand(m, -1, -1) for x in (obs, action, z)))
        pick = torch.randint(m, (r,), generator=generator, device=obs.device)
        rows = torch.arange(r, device=obs.device)
        mean, log_std = mean[pick, rows], log_std[pick, rows]
        noise = torch.randn(mean.shape, generator=generator, device=obs.device)
        out = (mean + noise * log_std.exp()) * self.target_std + self.target_mean
        nxt = obs + out[:, :-1]
        done = (self.done_logit(nxt) > 0).float()  # P(done) > 0.5
        return nxt, out[:, -1], done

    def done_logit(self, next_obs: torch.Tensor) -> torch.Tensor:
        """The termination classifier's logit (…,) of next states (…, S)."""
        out: torch.Tensor = self.termination((next_obs - self.obs_mean) / self.obs_std)
        return out[..., 0]


def fit_meta_model(
    model: TaskDynamics, tasks: TaskBuffer, cfg: MerPOConfig, generator: torch.Generator
) -> list[float]:
    """Train the encoder, the ensemble and the termination classifier together on every
    training task (module docstring, 1.); returns the losses."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.model_lr)
    t, m, n = tasks.size.shape[0], cfg.members, cfg.model_batch
    losses = []
    for step in range(cfg.model_steps):
        z = model.embed(tasks.sample(cfg.context_size, generator)).mean(1)  # (T, Z)
        b = tasks.sample(m * n, generator)  # (T, M * n, ·): each member its own targets
        per_member = Batch(
            *(x.reshape(t, m, n, *x.shape[2:]).transpose(0, 1).flatten(1, 2) for x in b)
        )
        z_rows = z[None, :, None].expand(m, t, n, -1).flatten(1, 2)
        nll = model.nll(per_member, z_rows)
        bound = 0.01 * (model.max_log_std.sum() - model.min_log_std.sum())
        done = F.binary_cross_entropy_with_logits(model.done_logit(b.next_obs), b.done)
        loss = nll + bound + done
        check_losses("MerPO meta-model", step + 1, {"nll": nll, "done": done})
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def infer_latent(model: TaskDynamics, context: Batch, cfg: MerPOConfig) -> torch.Tensor:
    """A task's representation (Z,) from its transitions: the encoder's mean embedding, then
    ``latent_steps`` Adam steps on z alone minimizing the model's NLL of the transitions."""
    with torch.no_grad():
        z0 = model.embed(context).mean(0)
    z = z0.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=cfg.latent_lr)
    rows = Batch(*(x.expand(cfg.members, *x.shape) for x in context))
    with frozen(model):
        for _ in range(cfg.latent_steps):
            loss = model.nll(rows, z.expand(cfg.members, context.obs.shape[0], -1))
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
    return z.detach()


@contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """No gradient into ``modules``' parameters (gradients still flow through their inputs)."""
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(params, flags, strict=True):
            p.requires_grad_(f)


# ----- 2. RAC --------------------------------------------------------------------------------
def log_prob_any(policy: Actor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log pi(a|s) (T, B) of a one-member policy at states (T, B, S) of any number of tasks."""
    t, b, s = obs.shape
    return policy.log_prob(obs.reshape(1, t * b, s), action.reshape(1, t * b, -1)).reshape(t, b)


def fit_behaviour(data: TaskBuffer, cfg: MerPOConfig, generator: torch.Generator) -> Actor:
    """Each task's behaviour policy, a tanh-Gaussian by maximum likelihood (cloning), frozen."""
    t = data.size.shape[0]
    s, a = data.columns["obs"].shape[-1], data.columns["action"].shape[-1]
    with seeded(cfg.seed):
        policy = Actor(s, a, cfg.hidden, cfg.layers, members=t)
    policy.to(data.size.device)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.bc_lr)
    for step in range(cfg.bc_steps):
        b = data.sample(cfg.batch_size, generator)
        loss = -policy.log_prob(b.obs, b.action).mean(1).sum()
        check_losses("MerPO behaviour cloning", step + 1, {"bc": loss})
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    return policy.requires_grad_(False)


class RAC:
    """RAC on T tasks at once (module docstring, 2.): per-task policies started from the
    meta-policy, per-task critics, the meta-model's rollouts with each task's z."""

    def __init__(
        self,
        model: TaskDynamics,
        z: torch.Tensor,  # (T, Z)
        real: TaskBuffer,
        behaviour: Actor,
        meta: Actor,
        cfg: MerPOConfig,
        generator: torch.Generator,
        critic: dict[str, torch.Tensor] | None = None,  # a one-task critic to start from
    ) -> None:
        self.model, self.z, self.real, self.behaviour, self.meta = model, z, real, behaviour, meta
        self.cfg, self.generator = cfg, generator
        t = z.shape[0]
        s, a = real.columns["obs"].shape[-1], real.columns["action"].shape[-1]
        device = z.device
        with seeded(cfg.seed + 1):
            self.actor = Actor(s, a, cfg.hidden, cfg.layers, members=t)
            self.critic = TwinQ(s, a, cfg.hidden, cfg.layers, members=t)
        if critic is not None:
            self.critic.load_state_dict({k: v.expand(t, *v.shape[1:]) for k, v in critic.items()})
        self.actor.load_state_dict(
            {k: v.expand(t, *v.shape[1:]) for k, v in meta.state_dict().items()}
        )
        self.actor.to(device)
        self.critic.to(device)
        self.target = copy.deepcopy(self.critic)
        self.model_data = TaskBuffer(t, cfg.model_buffer, s, a, device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.step = 0

    @torch.no_grad()
    def rollout(self) -> None:
        """One round of branched rollouts through the meta-model, every task at once."""
        cfg = self.cfg
        obs = self.real.sample(cfg.rollout_batch, self.generator).obs  # (T, R, S)
        t, r, s = obs.shape
        z = self.z[:, None].expand(t, r, -1).reshape(t * r, -1)
        alive = torch.ones(t, r, dtype=torch.bool, device=obs.device)
        for _ in range(cfg.rollout_length):
            action, _ = self.actor(obs, generator=self.generator)
            nxt, reward, done = self.model.step(
                obs.reshape(t * r, s), action.reshape(t * r, -1), z, self.generator
            )
            nxt, reward, done = nxt.reshape(t, r, s), reward.reshape(t, r), done.reshape(t, r)
            alive &= torch.isfinite(nxt).all(-1) & torch.isfinite(reward)
            self.model_data.add(Batch(obs, action, reward, nxt, done), alive)
            alive &= done == 0
            obs = torch.where(alive[..., None], nxt, obs)  # finished rows stay, unstored

    def _batch(self) -> tuple[Batch, Batch, Batch | None]:
        cfg = self.cfg
        use_model = bool((self.model_data.size > 0).all())
        n_real = int(cfg.batch_size * cfg.real_ratio) if use_model else cfg.batch_size
        real = self.real.sample(n_real, self.generator)
        if not use_model or n_real == cfg.batch_size:
            return real, real, None
        model = self.model_data.sample(cfg.batch_size - n_real, self.generator)
        both = Batch(*(torch.cat([x, y], dim=1) for x, y in zip(real, model, strict=True)))
        return both, real, model

    def update(self) -> dict[str, float]:
        """One RAC gradient step of every task: critics, then the regularized policies."""
        cfg = self.cfg
        if self.step % cfg.rollout_every == 0:
            self.rollout()
        batch, real, model = self._batch()
        # conservative policy evaluation (COMBO): Bellman error + penalty on model states
        with torch.no_grad():
            next_a, _ = self.actor(batch.next_obs, generator=self.generator)
            t1, t2 = self.target(batch.next_obs, next_a)
            target = batch.reward + cfg.gamma * (1 - batch.done) * torch.min(t1, t2)
        q1, q2 = self.critic(batch.obs, batch.action)
        bellman = ((q1 - target).pow(2) + (q2 - target).pow(2)).mean(1).sum()
        states = model if model is not None else real
        lse = conservative_lse(
            self.critic,
            self.actor,
            states.obs,
            states.next_obs,
            cfg.num_action_samples,
            self.generator,
        ).mean(-1)  # (2, T)
        rq1, rq2 = self.critic(real.obs, real.action)
        penalty = (lse - torch.stack([rq1.mean(-1), rq2.mean(-1)])).sum()
        critic_loss = bellman + cfg.beta * penalty
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        # regularized policy improvement: toward the behaviour policy and the meta-policy
        a, logp = self.actor(batch.obs, generator=self.generator)
        with frozen(self.critic, self.meta):
            qa1, qa2 = self.critic(batch.obs, a)
            log_b = self.behaviour.log_prob(batch.obs, a)
            log_c = log_prob_any(self.meta, batch.obs, a)
        kl_b, kl_c = logp - log_b, logp - log_c
        reg = cfg.omega * kl_b + (1 - cfg.omega) * kl_c
        actor_loss = (-torch.min(qa1, qa2) + cfg.reg_weight * reg).mean(1).sum()
        check_losses(
            "MerPO RAC", self.step + 1, {"critic": bellman, "penalty": penalty, "actor": actor_loss}
        )
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target.parameters(), strict=True):
                tp.mul_(1 - cfg.tau).add_(cfg.tau * p)
        self.step += 1
        return {
            "critic": float(bellman.detach()),
            "penalty": float(penalty.detach()),
            "actor": float(actor_loss.detach()),
            "kl_behaviour": float(kl_b.mean().detach()),
            "kl_meta": float(kl_c.mean().detach()),
        }


# ----- MerPO ---------------------------------------------------------------------------------
class MerPO(Resumable):
    """MerPO on the training tasks' transitions (one :class:`Batch` each; actions in [-1, 1]),
    an :class:`~pldmm_offline.omrl.protocol.OfflineMetaPolicy`. Everything lives on ``device``
    (default: the device of the tasks' tensors)."""

    RESUMABLE = (
        *("model", "meta", "meta_opt", "generator", "step"),
        *("rac.actor", "rac.critic", "rac.target", "rac.actor_opt", "rac.critic_opt"),
        *("rac.model_data", "rac.step"),
    )

    def __init__(
        self, tasks: Sequence[Batch], cfg: MerPOConfig, device: torch.device | str | None = None
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device) if device is not None else tasks[0].obs.device
        self.tasks = TaskBuffer.of(tasks, self.device)
        self.generator = generator_on(self.device, cfg.seed)
        s, a = tasks[0].obs.shape[1], tasks[0].action.shape[1]
        pooled = Batch(*(torch.cat([getattr(b, f) for b in tasks]) for f in Batch._fields))
        with seeded(cfg.seed):
            self.model = TaskDynamics(pooled, cfg)
            self.meta = Actor(s, a, cfg.hidden, cfg.layers, members=1)
        self.model.to(self.device)
        self.meta.to(self.device)
        self.meta_opt = torch.optim.Adam(self.meta.parameters(), lr=cfg.meta_lr)
        self.rac: RAC | None = None
        self.step = 0
        self.pretrain_losses: list[float] = []

    # ----- OfflineMetaPolicy ---------------------------------------------------------------
    def pretrain(self) -> list[float]:
        """The meta-model, then the training tasks' representations and behaviour policies."""
        losses = fit_meta_model(self.model, self.tasks, self.cfg, self.generator)
        self.model.requires_grad_(False)
        n = self.tasks.size.shape[0]
        z = torch.stack([infer_latent(self.model, self.tasks.first(i), self.cfg) for i in range(n)])
        behaviour = fit_behaviour(self.tasks, self.cfg, self.generator)
        self.rac = RAC(self.model, z, self.tasks, behaviour, self.meta, self.cfg, self.generator)
        self.pretrain_losses = losses
        return losses

    # ----- Resumable: a resumed run skips the meta-model's training --------------------------
    def pretraining_state(self) -> dict[str, Any] | None:
        """The training tasks' representations and behaviour policies (the meta-model itself
        is in ``RESUMABLE``), and the meta-model's losses."""
        if self.rac is None:
            return None
        behaviour = self.rac.behaviour.state_dict()
        return {"losses": self.pretrain_losses, "z": self.rac.z, "behaviour": behaviour}

    def restore_pretraining(self, state: dict[str, Any]) -> list[float]:
        """RAC as :meth:`pretrain` builds it, from the saved representations and behaviour
        policies; the meta-model's weights follow with the training state."""
        self.model.requires_grad_(False)
        t, s = self.tasks.size.shape[0], self.tasks.columns["obs"].shape[-1]
        a = self.tasks.columns["action"].shape[-1]
        with seeded(self.cfg.seed):  # as fit_behaviour builds it: no global RNG is drawn
            behaviour = Actor(s, a, self.cfg.hidden, self.cfg.layers, members=t)
        behaviour.to(self.device).load_state_dict(state["behaviour"])
        z = state["z"].to(self.device)
        behaviour.requires_grad_(False)
        self.rac = RAC(self.model, z, self.tasks, behaviour, self.meta, self.cfg, self.generator)
        self.pretrain_losses = [float(x) for x in state["losses"]]
        return self.pretrain_losses

    def train_step(self) -> dict[str, float]:
        """One RAC step on every training task; every ``inner_steps`` of them, one meta-policy
        step toward the task policies (module docstring, 3.)."""
        if self.rac is None:
            raise RuntimeError("pretrain first: MerPO's RAC needs the meta-model")
        out = self.rac.update()
        self.step += 1
        if self.step % self.cfg.inner_steps == 0:
            b = self.tasks.sample(self.cfg.batch_size, self.generator)
            with torch.no_grad():
                a, _ = self.rac.actor(b.obs, generator=self.generator)
            meta = -log_prob_any(self.meta, b.obs, a).mean()
            check_losses("MerPO meta-policy", self.step, {"meta": meta})
            self.meta_opt.zero_grad(set_to_none=True)
            meta.backward()  # type: ignore[no-untyped-call]
            self.meta_opt.step()
            out["meta"] = float(meta.detach())
        return out

    def infer(self, context: Batch) -> torch.Tensor:
        """A test task's representation (Z,) from its transitions (module docstring, 1.)."""
        return infer_latent(self.model, context, self.cfg)

    def adapt(self, context: Batch) -> Actor:
        """RAC on the test task alone (``adapt_steps``), from the meta-policy: its policy."""
        cfg = self.cfg
        generator = generator_on(self.device, cfg.seed + 1)  # the same context: the same policy
        real = TaskBuffer.of([Batch(*(x.to(self.device) for x in context))], self.device)
        z = self.infer(real.first(0))[None]
        behaviour = fit_behaviour(real, cfg, generator)
        assert self.rac is not None, "pretrain first"
        nearest = int((self.rac.z - z).norm(dim=-1).argmin())
        critic = {k: v[nearest : nearest + 1] for k, v in self.rac.critic.state_dict().items()}
        rac = RAC(self.model, z, real, behaviour, self.meta, cfg, generator, critic)
        for _ in range(cfg.adapt_steps):
            rac.update()
        return rac.actor

    def unadapted(self, context: Batch) -> None:
        """:class:`~.protocol.OfflineMetaPolicy`: the meta-policy itself (``act(obs, None)``)."""
        return None

    def act(self, obs: torch.Tensor, adapted: Actor | None = None) -> torch.Tensor:
        """Deterministic actions (E, A) in [-1, 1]; ``adapted=None``: the meta-policy."""
        policy = self.meta if adapted is None else adapted
        with torch.no_grad():
            action: torch.Tensor = policy(obs.to(self.device)[None], deterministic=True)[0]
        return action[0]

    def state_dict(self) -> dict[str, Any]:
        """The meta-model, the meta-policy and the training tasks' policies (the artifact)."""
        out = {"model": self.model.state_dict(), "meta_policy": self.meta.state_dict()}
        if self.rac is not None:
            out["task_policies"] = self.rac.actor.state_dict()
        return out
