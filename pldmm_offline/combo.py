"""COMBO (Yu et al., 2021) with the personalized model in place of a single-task learned model
(paper §4.3: "we replace the prediction model T̂θ(s'|s,a) ... with the PLDMM").

Written by hand: no maintained library implements COMBO on top of a user-supplied model. The
update reads in the paper's order:

1. **Model rollouts.** Every ``rollout_every`` steps, ``rollout_batch`` states are drawn from
   the real data and rolled ``rollout_length`` steps with the current policy through the K
   personalized models (one random member per row and step), with the task's known reward and
   termination. As in COMBO, a rollout runs its full length: the only rows dropped are those
   with a non-finite prediction, so NaN never reaches the critics. ``truncate = true`` is the
   named MOPO-style option (not COMBO's): a rollout also stops, and its last step is dropped,
   where the K members disagree by more than ``max_disagreement`` (max over state dimensions of
   their std, in units of the data's per-dimension std) or a state leaves the data's range
   widened by ``support_margin`` of its spread. With a single member (the oracle, the one-hot
   baseline) there is no disagreement to measure, and only the support check applies.
2. **Critics** (twin, with targets): the Bellman error on a batch that is ``real_ratio`` real and
   the rest model data, plus the conservative penalty
   ``beta · (E_{s~model}[log Σ_a exp Q(s, a)] − E_{(s,a)~real}[Q(s, a)])``, the log-sum-exp
   estimated by importance sampling with uniform actions and policy actions at s and s'
   (CQL(H)), as in COMBO's reference implementation.
3. **Actor** (tanh-Gaussian SAC) and the **entropy temperature** (automatic tuning to
   ``-dim(A)``).

Defaults follow COMBO's paper (Yu et al., 2021, App. C: beta = 0.5 for medium data, rollout
length h = 5, real/model ratio f = 0.5, critic lr 3e-4, actor lr 1e-4, 3×256 networks, no
rollout truncation) and the MOPO code base it builds on (rollout batch 50,000 start states
every 1,000 steps). Some of COMBO's released D4RL configs use f = 0.05; we keep the paper's
0.5. Every knob is configurable.

What COMBO sees for a test task: the PLDMM paper's protocol (§5.4 "Offline meta-RL": five
trajectories from the replay buffer of each test task are selected for transfer) makes the K
test trajectories the only real data of that task, and they are COMBO's real dataset D; with
``use_train_data`` the training tasks' transitions, relabelled with the test task's known
reward, join them (not the paper's protocol; an option): they cover far more of the state
space, and the personalized model, not those transitions, decides the dynamics of the model
rollouts.

The learning curve's first row (gradient step 0) is the zero-shot return: the untrained actor
in the true test env, before any update on the test task (Figs. 3–4 start there).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .adaptation import Personalized
from .device import generator_on, seeded
from .ensemble import member_rows, stack_mlps
from .evaluation import Policy
from .families.base import RewardFn, TerminationFn
from .numerics import check_losses, check_parameters
from .offpolicy import Actor, Batch, Buffer, TwinQ, conservative_lse
from .ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig


@dataclass(frozen=True)
class COMBOConfig(RangedConfig):
    """COMBO's knobs; defaults from Yu et al. (2021), HalfCheetah."""

    steps: Annotated[int, COUNT] = 100_000  # gradient steps
    batch_size: Annotated[int, COUNT] = 256
    hidden: Annotated[int, COUNT] = 256  # width of the 3-layer actor and critics
    layers: Annotated[int, COUNT] = 3
    actor_lr: Annotated[float, POSITIVE] = 1e-4
    critic_lr: Annotated[float, POSITIVE] = 3e-4
    alpha_lr: Annotated[float, POSITIVE] = 1e-4
    gamma: Annotated[float, FRACTION] = 0.99
    tau: Annotated[float, FRACTION] = 0.005  # target critic smoothing
    beta: Annotated[float, NONNEGATIVE] = 0.5  # conservative weight
    # per kind (uniform, policy at s, policy at s') in the LSE
    num_action_samples: Annotated[int, COUNT] = 10
    real_ratio: Annotated[float, FRACTION] = 0.5  # f
    rollout_length: Annotated[int, COUNT] = 5  # h
    rollout_batch: Annotated[int, COUNT] = 50_000  # start states per rollout round (COMBO's code)
    rollout_every: Annotated[int, COUNT] = 1000  # gradient steps between rollout rounds
    model_buffer: Annotated[int, COUNT] = 500_000  # model transitions kept (FIFO)
    truncate: bool = False  # MOPO-style stop on disagreement / leaving the support (not COMBO)
    # with truncate: member std / data std that stops a rollout
    max_disagreement: Annotated[float, POSITIVE] = 2.0
    # with truncate: excursion beyond the data's range, in its spread
    support_margin: Annotated[float, NONNEGATIVE] = 0.5
    use_train_data: bool = False
    checkpoint_every: Annotated[int, COUNT] = 5000
    eval_every: Annotated[int, COUNT] = 5000  # gradient steps between evaluations in the true env
    eval_episodes: Annotated[int, COUNT] = 5  # per evaluation point of the learning curve
    seed: Annotated[int, NONNEGATIVE] = 0


class COMBO:
    """COMBO over a :class:`PersonalizedModel` for a box action space [low, high]^A.

    ``real`` holds the real transitions (actions in env units); rewards of model rollouts come
    from ``reward_fn``, terminations from ``termination_fn`` (both in env units). COMBO runs
    on the device of ``real`` (the personalized model's): buffers, networks and the generator
    live there; the networks are initialized on the CPU from the seed and moved, so their
    initial weights do not depend on the device.
    """

    def __init__(
        self,
        personalized: Personalized,
        real: Batch,
        reward_fn: RewardFn,
        termination_fn: TerminationFn,
        low: np.ndarray,
        high: np.ndarray,
        cfg: COMBOConfig,
    ) -> None:
        self.pm, self.cfg = personalized, cfg
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        device = self.device = real.obs.device
        self.low = torch.as_tensor(low, dtype=torch.float32, device=device)
        self.high = torch.as_tensor(high, dtype=torch.float32, device=device)
        s, a = real.obs.shape[1], real.action.shape[1]
        self.action_dim = a
        # all randomness from one generator (in the checkpoint); networks initialized from the
        # seed without touching the global RNG
        self.generator = generator_on(device, cfg.seed)
        self.real = Buffer(real.obs.shape[0], s, a, device)
        self.real.add(real._replace(action=self.to_unit(real.action)))
        self.model_data = Buffer(cfg.model_buffer, s, a, device)
        states = torch.cat([real.obs, real.next_obs])
        self.obs_low, self.obs_high = states.min(0).values, states.max(0).values
        self.obs_std = states.std(0).clamp_min(1e-6)
        with seeded(cfg.seed):
            self.actor = Actor(s, a, cfg.hidden, cfg.layers)
            self.critic = TwinQ(s, a, cfg.hidden, cfg.layers)
            self.target = TwinQ(s, a, cfg.hidden, cfg.layers)
        for net in (self.actor, self.critic, self.target):
            net.to(device)
        self.target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.zeros(1, device=device, requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.step = 0
        self.dropped = 0  # model transitions rejected (non-finite; with truncate, off support)
        self.curve: list[dict[str, Any]] = []  # the learning curve so far (train_combos)

    # ----- action scaling ------------------------------------------------------------------
    def to_unit(self, action: torch.Tensor) -> torch.Tensor:
        return (2 * (action - self.low) / (self.high - self.low) - 1).clamp(-1, 1)

    def to_env(self, unit: torch.Tensor) -> torch.Tensor:
        return self.low + (unit + 1) * (self.high - self.low) / 2

    # ----- 1. model rollouts ---------------------------------------------------------------
    @torch.no_grad()
    def rollout(self) -> int:
        """One round of branched rollouts; returns the number of transitions added."""
        cfg, k = self.cfg, self.pm.num_members
        obs = self.real.sample(cfg.rollout_batch, self.generator).obs
        added = 0
        span = self.obs_high - self.obs_low
        lo, hi = self.obs_low - cfg.support_margin * span, self.obs_high + cfg.support_margin * span
        for _ in range(cfg.rollout_length):
            unit, _ = self.actor(obs, generator=self.generator)
            act = self.to_env(unit)
            members = self.pm.members_step(
                obs[:, None].expand(-1, k, -1), act[:, None].expand(-1, k, -1)
            )  # (B, K, S)
            pick = torch.randint(k, (obs.shape[0],), generator=self.generator, device=self.device)
            nxt = members[torch.arange(obs.shape[0], device=self.device), pick]
            # one member (oracle, onehot): no disagreement to measure, the support checks remain
            spread = members.std(dim=1) if k > 1 else torch.zeros_like(nxt)
            ok = torch.isfinite(members).all(dim=(1, 2))
            if cfg.truncate:
                disagreement = (spread / self.obs_std).amax(dim=-1)
                ok &= disagreement <= cfg.max_disagreement
                ok &= ((nxt >= lo) & (nxt <= hi)).all(dim=-1)
            self.dropped += int((~ok).sum())
            obs, act, nxt, unit = obs[ok], act[ok], nxt[ok], unit[ok]
            if obs.shape[0] == 0:
                break
            reward = self.reward_fn(obs, act, nxt)
            done = self.termination_fn(obs, act, nxt)
            self.model_data.add(Batch(obs, unit, reward, nxt, done.float()))
            added += obs.shape[0]
            obs = nxt[~done]
            if obs.shape[0] == 0:
                break
        return added

    # ----- 2 + 3. one gradient step --------------------------------------------------------
    def _q_lse(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Importance-sampled log Σ_a exp Q(s, a) per critic: (2, B)."""
        n = self.cfg.num_action_samples
        return conservative_lse(self.critic, self.actor, obs, next_obs, n, self.generator)

    def update(self) -> dict[str, Any]:
        cfg = self.cfg
        if self.step % cfg.rollout_every == 0:
            self.rollout()
        n_real = int(cfg.batch_size * cfg.real_ratio) if self.model_data.size else cfg.batch_size
        real = self.real.sample(n_real, self.generator)
        parts = [real]
        if self.model_data.size and n_real < cfg.batch_size:
            model = self.model_data.sample(cfg.batch_size - n_real, self.generator)
            parts.append(model)
        batch = Batch(*(torch.cat([getattr(p, f) for p in parts]) for f in Batch._fields))
        alpha = self.log_alpha.exp().detach()
        # critics: Bellman error on the mixed batch + the conservative penalty
        with torch.no_grad():
            next_a, next_logp = self.actor(batch.next_obs, generator=self.generator)
            t1, t2 = self.target(batch.next_obs, next_a)
            target = batch.reward + cfg.gamma * (1 - batch.done) * (
                torch.min(t1, t2) - alpha * next_logp
            )
        q1, q2 = self.critic(batch.obs, batch.action)
        bellman = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        penalty_states = parts[-1] if len(parts) > 1 else real  # d_model (COMBO's rho)
        lse = self._q_lse(penalty_states.obs, penalty_states.next_obs).mean(dim=1)  # (2,)
        rq1, rq2 = self.critic(real.obs, real.action)
        data_q = torch.stack([rq1.mean(), rq2.mean()])
        penalty = (lse - data_q).sum()
        critic_loss = bellman + cfg.beta * penalty
        step = self.step + 1
        check_losses("COMBO", step, {"critic": bellman, "penalty": penalty})
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()  # type: ignore[no-untyped-call]
        self.critic_opt.step()
        # actor and temperature (SAC)
        a, logp = self.actor(batch.obs, generator=self.generator)
        qa1, qa2 = self.critic(batch.obs, a)
        actor_loss = (alpha * logp - torch.min(qa1, qa2)).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() - self.action_dim)).mean()
        check_losses("COMBO", step, {"actor": actor_loss, "alpha": alpha_loss})
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target.parameters(), strict=True):
                tp.mul_(1 - cfg.tau).add_(cfg.tau * p)
        check_parameters("COMBO", step, [self.actor, self.critic, self.log_alpha])
        self.step += 1
        return {
            "critic": float(bellman.detach()),
            "penalty": float(penalty.detach()),
            "actor": float(actor_loss.detach()),
            "alpha": float(alpha),
        }

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic actions in env units for evaluation: obs (E, S) -> (E, A)."""
        with torch.no_grad():
            return self.to_env(self.actor(obs, deterministic=True)[0])

    # ----- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "step": self.step,
            "generator": self.generator.get_state(),
            "model_data": self.model_data.state_dict(),
            "meta": json.dumps({"dropped": self.dropped, "curve": self.curve}),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint: weights, optimizers, step, the generator and the model-rollout
        buffer, so the resumed run continues exactly as the uninterrupted one."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.step = int(state["step"])
        self.generator.set_state(state["generator"])
        self.model_data.load_state_dict(state["model_data"])
        meta = json.loads(state["meta"])
        self.dropped = meta["dropped"]
        self.curve = meta.get("curve", [])  # checkpoints of stage version <= 6 kept none


def actors_act(combos: Sequence[COMBO], owner: np.ndarray) -> Policy:
    """The deterministic actions of several COMBO actors as one batched :data:`Policy`:
    episode ``e`` of the batch is run by ``combos[owner[e]]``, and each time step is one
    stacked forward pass over all running episodes; per row it is :meth:`COMBO.act` (tanh of
    the Gaussian's mean, scaled to that COMBO's action box). A snapshot of the actors' weights
    at the call."""
    nets = [c.actor.net for c in combos]
    assert all(isinstance(n, nn.Sequential) for n in nets), "COMBO's actors are single MLPs"
    net = stack_mlps([n for n in nets if isinstance(n, nn.Sequential)])
    device = net.device
    low = torch.stack([c.low for c in combos]).to(device)  # (G, A)
    high = torch.stack([c.high for c in combos]).to(device)
    owners = torch.as_tensor(np.asarray(owner), dtype=torch.int64, device=device)

    def act(obs: torch.Tensor, episodes: torch.Tensor) -> torch.Tensor:
        g = owners[episodes.to(device)]
        mean, _ = member_rows(net, obs, g).chunk(2, dim=-1)
        unit = torch.tanh(mean)
        return (low[g] + (unit + 1) * (high[g] - low[g]) / 2).cpu()

    return act


def train_combos(
    combos: Sequence[COMBO],
    evaluate: Callable[[list[int]], Sequence[float | np.ndarray]] | None = None,
    on_checkpoint: Callable[[int, COMBO], None] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> list[list[dict[str, Any]]]:
    """Run every COMBO of ``combos`` to its ``cfg.steps`` in lockstep, one gradient update of
    each in turn, and return their learning curves; ``stop``, asked after every round, ends
    the run early once it says True, every unfinished COMBO checkpointed first (a batch job's
    graceful stop: a COMBO below its ``cfg.steps`` tells the caller).

    A curve row holds the return in the true env at gradient step 0 (the zero-shot return, on
    a fresh run) and every ``eval_every`` gradient steps. ``evaluate(indices)`` gives the
    returns of the COMBOs at ``indices`` that are at such a point together (one return or the
    episodes' returns each; then the row holds their mean and ``return_std``), so one batch of
    true-env episodes serves all test tasks at once. Each COMBO draws from its own generator,
    so the lockstep gives every run the updates it would get alone;
    ``on_checkpoint(index, combo)`` and ``on_progress(index, step)`` are per COMBO. The curves
    grow on the COMBOs (:attr:`COMBO.curve`, part of their checkpoints, each saved after the
    step's curve point), so a run resumed from a checkpoint returns its whole curve.
    """

    def points(due: list[int], losses: dict[int, dict[str, Any]]) -> None:
        if evaluate is None or not due:
            return
        for j, returns in zip(due, evaluate(due), strict=True):
            r = np.asarray(returns, dtype=float)
            row = {"gradient_steps": combos[j].step, "return": float(r.mean())}
            combos[j].curve.append({**row, "return_std": float(r.std()), **losses.get(j, {})})

    points([j for j, c in enumerate(combos) if c.step == 0 and not c.curve], {})
    while True:
        running = [j for j, c in enumerate(combos) if c.step < c.cfg.steps]
        if not running:
            return [c.curve for c in combos]
        due, saving, losses = [], [], {}
        for j in running:
            combo, cfg = combos[j], combos[j].cfg
            losses[j] = combo.update()
            if on_progress is not None:
                on_progress(j, combo.step)
            if combo.step % cfg.eval_every == 0 or combo.step == cfg.steps:
                due.append(j)
            if combo.step % cfg.checkpoint_every == 0 or combo.step == cfg.steps:
                saving.append(j)
        points(due, losses)
        unfinished = any(combos[j].step < combos[j].cfg.steps for j in running)
        halt = unfinished and stop is not None and stop()
        for j in running if halt else saving:  # after the curve's point: a checkpoint holds
            if on_checkpoint is not None:  # the curve up to it
                on_checkpoint(j, combos[j])
        if halt:
            return [c.curve for c in combos]


def train_combo(
    combo: COMBO,
    evaluate: Callable[[COMBO], float | np.ndarray] | None = None,
    on_checkpoint: Callable[[COMBO], None] | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """:func:`train_combos` for one COMBO: ``evaluate(combo)`` gives its return or its
    episodes' returns at each point of the learning curve."""
    return train_combos(
        [combo],
        None if evaluate is None else lambda due: [evaluate(combo) for _ in due],
        None if on_checkpoint is None else lambda _, c: on_checkpoint(c),
        None if on_progress is None else lambda _, step: on_progress(step),
    )[0]
