"""Model predictive control over the K personalized models (paper §4.3), as PerSim's MPC does it.

A planner scores C candidate action sequences of length h by their return averaged over the K
members,  r^(i) = 1/K Σ_k Σ_t f(ŝ_t^(k,i), a_t^(i)),  and executes the first action of the
chosen plan: random shooting for discrete actions, the cross-entropy method (CEM) for
continuous ones. The paper plans "with the MPC of PerSim" (§5.4); the variants implemented here
follow PerSim's released planner (``mpc/mpc.py`` of AbdullahO/PerSim), read for its behaviour:

* **random shooting** keeps the best sequence of the previous step and, shifted by one step
  (its last action drawn afresh), makes it one of the C candidates, so a good plan found once is
  never lost to sampling noise;
* **CEM** warm-starts its first iteration's mean from the previous step's solution shifted by
  one step (the new last step at the box centre, PerSim's 0), restarts the standard deviation at
  σ₀ every step, refits mean and std to the elites and executes the first action of the final
  elite mean.

Each scoring is one batched tensor program over episodes × candidates × members, stepped in
blocks of about :data:`ROWS_PER_BLOCK` rows (a block's activations stay in cache); the other
Python loops run over the h steps of the horizon and CEM's iterations. The episodes of one
batch may each have their own model (:class:`EpisodeModels`: every test task's episodes in one
planner call, each with its own personalized members and reward). A planner keeps one
memory row per episode of the batch it plans for (the ``episodes`` index of :meth:`act`), so a
planner object serves one batch of episodes; build a new one for the next batch.

Several independent batches (§5.4's repeats, each with its own seed) can share one planner:
give it one generator per *group* of ``group_size`` consecutive episodes. Every random draw is
then made group by group with the group's own generator and the group's own shape, exactly the
draws a planner of that group alone would make, while the scoring of all groups is one tensor
program (issue 17: the protocol as one batch, per-episode results paired with the one-group
path).

A planner runs on the device of its generators (:func:`~pldmm_offline.device.generator_on`):
its draws, plans and memory live there, and the model it scores and the observations it is
given must live there too; only the episode rows it keeps for its bookkeeping stay on the CPU.

Returns stop accumulating after a member's predicted trajectory terminates (the family's known
termination function; the terminating step's reward still counts, as in the env). A candidate
whose return is not finite (a diverged model rollout) scores −inf, so it is never chosen while a
finite one exists, and the planner counts such candidates (:attr:`nonfinite_candidates`;
issue 10 item 8: NaN ranks highest in ``argmax``/``topk``).

A family may supply a *planning bonus* (``TaskFamily.planning_bonus``): a score added to every
candidate's return to guide the search, never part of the reported return (MountainCar's bonus
on the highest position reached, from PerSim).

One concept, one module: the paper's planners. Random shooting and CEM share the one batched
rollout over episodes × candidates × members, its termination and non-finite handling, warm
starts and the per-episode model gathering (:class:`EpisodeModels`); splitting them would split
that engine.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch

from .families.base import Params, RewardFn, StepFn, TaskFamily, TerminationFn
from .families.base import PlanningBonusFn as PlanningBonus


class Dynamics(Protocol):
    """What a planner needs from a model: K members stepped at once.

    Every :class:`~pldmm_offline.adaptation.Personalized` model (PLDMM's, a baseline's) is one;
    :class:`KnownDynamics` (the family's true transition, the ceiling) is another.
    """

    @property
    def num_members(self) -> int: ...

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """obs (..., K, S), action (..., K[, A]) -> next obs (..., K, S)."""
        ...

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """obs (..., K, S), action (..., K[, A]) -> predicted rewards (..., K)."""
        ...


@dataclass(frozen=True)
class KnownDynamics:
    """A family's true batched transition as a one-member model: the planner's ceiling.

    Planning with it under the same planner, budget and episodes as the learned model separates
    "the planner is weak" from "the model is wrong" (issue 11, the ceiling row).
    """

    step_fn: StepFn
    num_members: int = 1

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        flat = self.step_fn(obs.flatten(0, -2), action.flatten(0, obs.dim() - 2))
        return flat.reshape(obs.shape)

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        raise TypeError("known dynamics carry no reward model; plan with the family's reward_fn")

    @staticmethod
    def of(family: TaskFamily, task: Params) -> KnownDynamics:
        step = family.true_step
        if step is None:
            raise ValueError(f"family {family.name!r} exposes no batched true dynamics")
        return KnownDynamics(lambda obs, action: step(task, obs, action))


ROWS_PER_BLOCK = 2048
"""Model rows (episodes × candidates × members) a rollout steps at once: a block of 2048 rows
keeps the decoder's activations (2048 × 200 floats at Table 7's width) in a core's L2 cache.
Stepping 100 episodes' 10⁵ rows at once is slower per row than one episode on this CPU
(63k against 104k rows/s at fp32, measured in issue 17): every elementwise pass over the
activations then streams from memory. Blocks are independent rows, so the scores do not
depend on the block size beyond float rounding."""


def _blocks(e: int, c: int, k: int, rows: int) -> list[tuple[slice, slice]]:
    """(episodes, candidates) slices covering an (E, C) grid in blocks of about ``rows`` model
    rows (E'·C'·K), whole episodes per block where one episode's C·K rows fit."""
    if c * k >= rows:
        step = max(1, rows // k)
        return [(slice(i, i + 1), slice(j, j + step)) for i in range(e) for j in range(0, c, step)]
    step = max(1, rows // (c * k))
    return [(slice(i, i + step), slice(None)) for i in range(0, e, step)]


def _splittable(model: object) -> bool:
    """Whether ``model``'s rows may be stepped apart: no state or random draws across rows
    (CaDM online holds one context per episode and draws particles: it is stepped whole)."""
    return bool(getattr(model, "splittable", True))


@torch.no_grad()
def rollout_returns(
    model: Dynamics | EpisodeModels,
    reward_fn: RewardFn | None,
    termination_fn: TerminationFn,
    obs: torch.Tensor,
    actions: torch.Tensor,
    bonus: PlanningBonus | None = None,
    episodes: torch.Tensor | None = None,
    rows_per_block: int = ROWS_PER_BLOCK,
    compact: bool = True,
) -> torch.Tensor:
    """Member-averaged scores of candidate sequences; non-finite scores become −inf.

    obs (E, S); actions (E, C, h) int64 or (E, C, h, A) float -> scores (E, C): the predicted
    return plus ``bonus`` of each member's predicted states, averaged over members.
    ``reward_fn=None`` scores with each member's predicted reward (a reward-varying model).
    ``model`` may give each episode its own members (:class:`EpisodeModels`, then its rewards
    replace ``reward_fn``; ``episodes`` (E,) are the rows of ``obs``'s episodes in it, default
    0..E-1). The (E, C) grid is rolled out in blocks of about
    ``rows_per_block`` model rows (:data:`ROWS_PER_BLOCK`) on the CPU, unless the model must be
    stepped whole (:func:`_splittable`); on another device the grid is one block. ``compact``:
    single-episode blocks drop the candidates whose members have all terminated
    (:func:`_block_returns`; never for a model that must be stepped whole).
    """
    e, c = actions.shape[:2]
    rows = (
        torch.arange(e, device="cpu")
        if episodes is None
        else torch.as_tensor(episodes, dtype=torch.int64, device="cpu")
    )
    whole = model.select(rows) if isinstance(model, EpisodeModels) else (model, reward_fn)
    grid = [(slice(None), slice(None))]
    if _splittable(model) and obs.device.type == "cpu":  # a GPU wants the whole grid at once
        grid = _blocks(e, c, whole[0].num_members, rows_per_block)
    score = torch.empty(e, c, device=obs.device)
    for eps, cands in grid:
        dyn, reward = whole
        if isinstance(model, EpisodeModels) and len(grid) > 1:
            dyn, reward = model.select(rows[eps])
        score[eps, cands] = _block_returns(
            dyn,
            reward,
            termination_fn,
            obs[eps],
            actions[eps, cands],
            bonus,
            compact and _splittable(model),
        )
    return torch.where(torch.isfinite(score), score, -torch.inf)


def _block_returns(
    model: Dynamics,
    reward_fn: RewardFn | None,
    termination_fn: TerminationFn,
    obs: torch.Tensor,
    actions: torch.Tensor,
    bonus: PlanningBonus | None,
    compact: bool = True,
) -> torch.Tensor:
    """:func:`rollout_returns` of one block: states (E, C, K, S), so a per-episode model
    (:meth:`EpisodeModels.select`) finds each episode on the leading axis; scores (E, C).

    A member's rollout adds nothing once it has terminated, whatever the model predicts after
    (a diverged state past the end is not the candidate's fault). With ``compact``, a block of
    one episode steps only the candidates that still have a live member: once all K members
    of a candidate have terminated it is dropped from the batch, as its score can no longer
    change (CartPole's random candidates: about 43 % of the candidate-steps of a 50-step
    horizon are alive under the true dynamics). Not with a ``bonus``, which reads every
    predicted state to the horizon, nor for several episodes in a block, whose candidates
    must stay a rectangle for the per-episode models. The scores are the uncompacted ones up
    to the float rounding of a smaller batch."""
    e, c, h = actions.shape[:3]
    k = model.num_members
    extra = actions.shape[3:]
    state = obs[:, None, None, :].expand(e, c, k, obs.shape[-1]).contiguous()
    alive = torch.ones(e, c, k, dtype=torch.bool, device=obs.device)
    total = torch.zeros(e, c, k, device=obs.device)
    states = [state] if bonus is not None else None
    compact = compact and e == 1 and bonus is None
    live: Any = slice(None)  # the candidates stepped: all, or (compact) an index tensor
    for t in range(h):
        a = actions[:, live, t, None].expand(*state.shape[:3], *extra)  # (E, C', K[, A])
        nxt = model.members_step(state, a)  # (E, C', K, S)
        flat = (state.flatten(0, 2), a.flatten(0, 2), nxt.flatten(0, 2))
        if reward_fn is None:  # the model's own reward, member by member (§5.1.2)
            r = model.members_reward(state, a)
        else:
            r = reward_fn(*flat).reshape(state.shape[:3])
        now = alive[:, live]
        total[:, live] += torch.where(now, r, 0.0)
        alive[:, live] = now & ~termination_fn(*flat).reshape(state.shape[:3])
        state = nxt
        if states is not None:
            states.append(state)
        elif compact and t + 1 < h:
            keep = alive[0, live].any(dim=-1)  # (C',): a member still running
            if not bool(keep.all()):
                index = torch.arange(c, device=obs.device) if isinstance(live, slice) else live
                live, state = index[keep], state[:, keep]
                if live.numel() == 0:
                    break
    if states is not None and bonus is not None:
        traj = torch.stack(states, dim=3)  # (E, C, K, h + 1, S)
        total += bonus(traj.flatten(0, 2)).reshape(e, c, k)
    return total.mean(dim=2)


class Stackable(Protocol):
    """A model that can fuse several of its kind into one program over episodes (the fast path
    of :class:`EpisodeModels`): ``stack(models)`` gives a function of the (E,) part index of
    each episode that returns one :data:`Dynamics` whose tensors have the episodes on their
    leading axis, or None when these models cannot be fused (PLDMM's fuse when they share one
    meta-model: then only the latents differ)."""

    def stack(self, models: Sequence[Any]) -> Callable[[torch.Tensor], Any] | None: ...


class EpisodeModels:
    """Each episode of a batch with its own model (issue 17: every test task's episodes in one
    planner call): episode ``e`` of the batch is planned and stepped with ``models[owner[e]]``
    and scored with ``rewards[owner[e]]``.

    :meth:`select` gives, for some episode rows, one dynamics whose tensors carry those
    episodes on their leading axis: one fused program where the models can be stacked
    (:class:`Stackable`, PLDMM's personalized models of one meta-model: the latents are
    gathered per episode), else the rows split into runs of one part, each stepped by its own
    model (any :data:`Dynamics`; same results, one call per run). Episodes are meant to be
    ordered by part (contiguous runs), as evaluate orders them.
    """

    def __init__(
        self,
        models: Sequence[Any],
        owner: torch.Tensor | Sequence[int],
        rewards: Sequence[RewardFn | None] | None = None,
    ) -> None:
        if not models:
            raise ValueError("EpisodeModels needs at least one model")
        members = {m.num_members for m in models}
        if len(members) != 1:
            raise ValueError(f"the episodes' models differ in member count: {sorted(members)}")
        self.models, self.owner = (
            list(models),
            torch.as_tensor(owner, dtype=torch.int64, device="cpu"),
        )
        if len(self.owner) and not 0 <= int(self.owner.min()) <= int(self.owner.max()) < len(
            models
        ):
            raise ValueError("an episode's owner indexes no model")
        rewards = list(rewards) if rewards is not None else [None] * len(models)
        if len(rewards) != len(models):
            raise ValueError("one reward per model")
        self.rewards = rewards
        stack = getattr(models[0], "stack", None)
        self.fused = stack(self.models) if stack is not None else None

    @property
    def splittable(self) -> bool:
        """Read at each rollout: a model may become unsplittable (CaDM once online)."""
        return all(_splittable(m) for m in self.models)

    @property
    def num_members(self) -> int:
        return int(self.models[0].num_members)

    def _runs(self, owner: torch.Tensor) -> list[tuple[int, slice]]:
        parts, counts = torch.unique_consecutive(owner, return_counts=True)
        out, start = [], 0
        for p, n in zip(parts.tolist(), counts.tolist()):
            out.append((p, slice(start, start + n)))
            start += n
        return out

    def select(self, rows: torch.Tensor) -> tuple[Any, RewardFn | None]:
        """(dynamics, reward) of episode ``rows``: the dynamics' inputs carry those episodes
        on their leading axis (members_step's obs (E, ..., K, S), step's obs (E, S)); the
        reward takes flat rows in episode-major order (E · rows per episode)."""
        owner = self.owner[torch.as_tensor(rows, dtype=torch.int64, device="cpu")]
        runs = self._runs(owner)
        dyn = self.fused(owner) if self.fused is not None else _Split(self.models, runs)
        return dyn, _split_reward(self.rewards, runs, len(owner))


def _split_reward(
    rewards: Sequence[RewardFn | None], runs: list[tuple[int, slice]], episodes: int
) -> RewardFn | None:
    """One reward over flat episode-major rows from the parts' rewards: the shared one where
    all parts share it (a transition-varying family), else each run's own."""
    used = [rewards[p] for p, _ in runs]
    if all(r is used[0] for r in used):
        return used[0]
    if any(r is None for r in used):
        raise ValueError("either every episode's model predicts its reward or none does")

    def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        per = obs.shape[0] // episodes
        return torch.cat(
            [
                rewards[p](*(x[s.start * per : s.stop * per] for x in (obs, action, next_obs)))  # type: ignore[misc]
                for p, s in runs
            ]
        )

    return reward


@dataclass(frozen=True)
class _Split:
    """Runs of episodes each stepped by its own model (the general path of EpisodeModels)."""

    models: Sequence[Any]
    runs: list[tuple[int, slice]]

    @property
    def num_members(self) -> int:  # of the first run's model (CaDM online: its particles)
        return int(self.models[self.runs[0][0]].num_members)

    def _each(self, method: str, *xs: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [getattr(self.models[p], method)(*(x[s] for x in xs)) for p, s in self.runs]
        )

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._each("members_step", obs, action)

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._each("members_reward", obs, action)

    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._each("step", obs, action)


class _Planner:
    """Shared plumbing: the model, the objective, the per-episode plan memory, the counters."""

    def __init__(
        self,
        model: Dynamics | EpisodeModels,
        reward_fn: RewardFn | None,
        termination_fn: TerminationFn,
        generator: torch.Generator | Sequence[torch.Generator],
        bonus: PlanningBonus | None,
        group_size: int = 0,
    ) -> None:
        self.model, self.reward_fn, self.termination_fn = model, reward_fn, termination_fn
        self.bonus = bonus
        self.compact = True  # drop finished candidates from the rollouts (_block_returns)
        gens = [generator] if isinstance(generator, torch.Generator) else list(generator)
        if not gens or (len(gens) > 1 and group_size < 1):
            raise ValueError("several generators need a positive group_size")
        self.generators, self.group_size = gens, group_size
        self.device = gens[0].device  # where the draws are made, hence where it plans
        if any(g.device != self.device for g in gens):
            raise ValueError("a planner's generators must share one device")
        self.memory: torch.Tensor | None = None  # (episodes, h[, A]): each episode's last plan
        self.known: torch.Tensor | None = None  # (episodes,) bool: the row holds a plan
        groups = len(gens)
        # per group: candidate sequences scored −inf for a non-finite return, all scored, and
        # actions planned (one per episode per step)
        self.group_nonfinite = [0] * groups
        self.group_scored = [0] * groups
        self.group_actions = [0] * groups

    @property
    def generator(self) -> torch.Generator:
        return self.generators[0]

    def _groups(self, rows: torch.Tensor) -> list[tuple[int, slice]]:
        """(group, slice of ``rows``) for each group present; ``rows`` ascending."""
        if len(self.generators) == 1:
            return [(0, slice(0, len(rows)))]
        if len(rows) > 1 and bool((rows[1:] < rows[:-1]).any()):
            raise ValueError("a grouped planner needs its episode rows in ascending order")
        g = (rows // self.group_size).tolist()
        out, start = [], 0
        for j in range(1, len(g) + 1):
            if j == len(g) or g[j] != g[start]:
                if g[start] >= len(self.generators):
                    raise ValueError(f"episode row {int(rows[start])} has no group generator")
                out.append((g[start], slice(start, j)))
                start = j
        return out

    def _draw(
        self, rows: torch.Tensor, draw: Callable[[torch.Generator, slice], torch.Tensor]
    ) -> torch.Tensor:
        """``draw(generator, part)`` for each group's part of ``rows``, concatenated."""
        parts = [draw(self.generators[k], part) for k, part in self._groups(rows)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _score(self, obs: torch.Tensor, actions: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        returns = rollout_returns(
            self.model,
            self.reward_fn,
            self.termination_fn,
            obs,
            actions,
            self.bonus,
            rows,
            compact=self.compact,
        )
        bad = torch.isneginf(returns)
        for k, part in self._groups(rows):
            self.group_nonfinite[k] += int(bad[part].sum())
            self.group_scored[k] += bad[part].numel()
        return returns

    @staticmethod
    def _rows(obs: torch.Tensor, episodes: torch.Tensor | None) -> torch.Tensor:
        if episodes is None:  # bookkeeping rows stay on the CPU (their groups are read there)
            return torch.arange(obs.shape[0], device="cpu")
        return torch.as_tensor(episodes, dtype=torch.int64, device="cpu")

    def _remember(self, rows: torch.Tensor, plans: torch.Tensor) -> None:
        size = int(rows.max()) + 1
        memory, known = self.memory, self.known
        if memory is None or known is None or memory.shape[0] < size:
            grown = torch.zeros(size, *plans.shape[1:], dtype=plans.dtype, device=plans.device)
            grown_known = torch.zeros(size, dtype=torch.bool, device=plans.device)
            if memory is not None and known is not None:
                grown[: memory.shape[0]], grown_known[: memory.shape[0]] = memory, known
            memory, known = self.memory, self.known = grown, grown_known
        at = rows.to(plans.device)
        memory[at], known[at] = plans, True
        for k, part in self._groups(rows):
            self.group_actions[k] += part.stop - part.start

    def previous(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(plans, known)`` remembered for episode ``rows``; None before any plan."""
        if self.memory is None or self.known is None or int(rows.max()) >= self.memory.shape[0]:
            return None
        at = rows.to(self.memory.device)
        return self.memory[at], self.known[at]

    @property
    def nonfinite_candidates(self) -> int:
        return sum(self.group_nonfinite)

    @property
    def scored_candidates(self) -> int:
        return sum(self.group_scored)

    @property
    def actions(self) -> int:
        return sum(self.group_actions)

    def counters(self, group: int | None = None) -> dict[str, Any]:
        """Planning counters of one group, or of all (``group=None``)."""
        pick = sum if group is None else (lambda v: v[group])
        return {
            "nonfinite_candidates": pick(self.group_nonfinite),
            "scored_candidates": pick(self.group_scored),
            "actions": pick(self.group_actions),
        }


@dataclass(frozen=True)
class RandomShootingConfig:
    """Random shooting for discrete actions (§4.3); defaults are PerSim's for MountainCar and
    CartPole: 1000 candidates, horizon 50, the previous best plan carried over."""

    candidates: int = 1000  # C
    horizon: int = 50  # h
    warm_start: bool = True  # the previous best plan, shifted by one step, is a candidate

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class RandomShootingMPC(_Planner):
    """PerSim's discrete MPC: uniform random sequences plus the carried-over best plan.

    Candidate 0 of each episode is the plan chosen at the previous step, shifted by one step
    with a fresh random last action (``warm_start``); the other C − 1 are uniform. The chosen
    plan is the highest-scoring candidate; its first action is executed.
    """

    def __init__(
        self,
        model: Dynamics | EpisodeModels,
        reward_fn: RewardFn | None,
        termination_fn: TerminationFn,
        num_actions: int,
        cfg: RandomShootingConfig,
        generator: torch.Generator | Sequence[torch.Generator],
        bonus: PlanningBonus | None = None,
        group_size: int = 0,
    ) -> None:
        super().__init__(model, reward_fn, termination_fn, generator, bonus, group_size)
        self.num_actions, self.cfg = num_actions, cfg

    @torch.no_grad()
    def plan(self, obs: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """obs (E, S) of episodes ``episodes`` (default 0..E-1) -> chosen plans (E, h)."""
        e, rows = obs.shape[0], self._rows(obs, episodes)
        shape = (self.cfg.candidates, self.cfg.horizon)
        actions = self._draw(
            rows,
            lambda gen, part: torch.randint(
                self.num_actions, (part.stop - part.start, *shape), generator=gen, device=gen.device
            ),
        )
        prev = self.previous(rows) if self.cfg.warm_start else None
        if prev is not None:
            plans, known = prev
            carried = actions[:, 0].clone()
            carried[:, :-1] = plans[:, 1:]
            actions[:, 0] = torch.where(known[:, None], carried, actions[:, 0])
        returns = self._score(obs, actions, rows)
        best = actions[torch.arange(e, device=self.device), returns.argmax(dim=1)]
        self._remember(rows, best)
        return best

    def act(self, obs: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """obs (E, S) -> first actions (E,) of the chosen plans."""
        return self.plan(obs, episodes)[:, 0]


@dataclass(frozen=True)
class CEMConfig:
    """Cross-entropy method for continuous actions; defaults are PerSim's for HalfCheetah
    (200 candidates, horizon 30, 50 elites, 5 iterations, σ₀ 0.5, warm start)."""

    candidates: int = 200  # C, sequences sampled per iteration
    horizon: int = 30  # h
    elites: int = 50  # sequences refitted per iteration
    iterations: int = 5
    init_std: float = 0.5  # σ₀ in units of the box's half-width (PerSim: 0.5 on [-1, 1])
    smoothing: float = 0.0  # mean <- s·mean + (1 - s)·elite mean (same for std); PerSim: 0
    warm_start: bool = True  # first mean = the previous solution shifted by one step

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class CEMPlanner(_Planner):
    """PerSim's CEM over action sequences in the box [low, high]^A, batched over episodes.

    Each step starts from :meth:`initial_mean` (the previous step's final mean shifted by one
    step, or the box centre before the first plan or without ``warm_start``) with the standard
    deviation σ₀ · half-width. Samples are drawn from the diagonal Gaussian truncated to the box
    (out-of-box entries are redrawn a few times, then clipped, as PerSim redraws them); the mean
    and std are refitted to the ``elites`` best; the final mean is the plan, and its first
    action is executed.
    """

    REDRAWS = 8  # rounds of redrawing out-of-box entries before clipping

    def __init__(
        self,
        model: Dynamics | EpisodeModels,
        reward_fn: RewardFn | None,
        termination_fn: TerminationFn,
        low: torch.Tensor,
        high: torch.Tensor,
        cfg: CEMConfig,
        generator: torch.Generator | Sequence[torch.Generator],
        bonus: PlanningBonus | None = None,
        group_size: int = 0,
    ) -> None:
        if not 0 < cfg.elites <= cfg.candidates:
            raise ValueError("CEM needs 0 < elites <= candidates")
        super().__init__(model, reward_fn, termination_fn, generator, bonus, group_size)
        self.cfg = cfg
        self.low = torch.as_tensor(low, dtype=torch.float32, device=self.device)
        self.high = torch.as_tensor(high, dtype=torch.float32, device=self.device)

    def initial_mean(self, rows: torch.Tensor) -> torch.Tensor:
        """The first iteration's mean (E, h, A) for episode ``rows``."""
        cfg = self.cfg
        centre = ((self.low + self.high) / 2).expand(len(rows), cfg.horizon, -1).clone()
        prev = self.previous(rows) if cfg.warm_start else None
        if prev is None:
            return centre
        plans, known = prev
        shifted = centre.clone()
        shifted[:, :-1] = plans[:, 1:]
        return torch.where(known[:, None, None], shifted, centre)

    def _sample(
        self,
        mean: torch.Tensor,
        std: torch.Tensor,
        generator: torch.Generator,
        part: slice = slice(None),  # noqa: B008 (an immutable default)
    ) -> torch.Tensor:
        """Candidates (E', C, h, A) for the episodes ``part`` of ``mean``/``std``."""
        mean, std = mean[part], std[part]
        shape = (mean.shape[0], self.cfg.candidates, *mean.shape[1:])
        noise = torch.randn(shape, generator=generator, device=self.device)
        samples = mean[:, None] + noise * std[:, None]
        for _ in range(self.REDRAWS):
            out = (samples < self.low) | (samples > self.high)
            if not out.any():
                break
            noise = torch.randn(shape, generator=generator, device=self.device)
            samples = torch.where(out, mean[:, None] + noise * std[:, None], samples)
        return torch.maximum(torch.minimum(samples, self.high), self.low)

    @torch.no_grad()
    def plan(self, obs: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """obs (E, S) of episodes ``episodes`` -> the final elite mean sequence (E, h, A)."""
        cfg, e, rows = self.cfg, obs.shape[0], self._rows(obs, episodes)
        mean = self.initial_mean(rows)
        half = (self.high - self.low) / 2
        std = (cfg.init_std * half).expand_as(mean).clone()
        for _ in range(cfg.iterations):
            samples = self._draw(rows, functools.partial(self._sample, mean, std))
            returns = self._score(obs, samples, rows)
            top = returns.topk(cfg.elites, dim=1).indices  # (E, elites)
            elites = samples[torch.arange(e, device=self.device)[:, None], top]  # (E, elites, h, A)
            s = cfg.smoothing
            mean = s * mean + (1 - s) * elites.mean(dim=1)
            std = s * std + (1 - s) * elites.std(dim=1, unbiased=False)
        self._remember(rows, mean)
        return mean

    def act(self, obs: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """obs (E, S) -> first actions (E, A) of the final elite means."""
        return self.plan(obs, episodes)[:, 0]
