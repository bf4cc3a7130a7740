"""Evaluation protocols of the paper: prediction error (§5.3) and MPC return (§5.4).

Both run many real episodes at once: the real envs are stepped one by one (gymnasium envs are
Python objects), while every model call is one batched tensor program over all episodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Annotated, Any, Literal, NamedTuple, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import torch

from .adaptation import Personalized
from .families import Params, TaskFamily
from .planning import CEMConfig, EpisodeModels
from .ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig


@dataclass(frozen=True)
class EvaluateConfig(RangedConfig):
    """Budgets of the two protocols; defaults are the paper's (§5.3, §5.4).

    The planner settings default to 0, "the planner's own default" (PerSim's settings, see
    :class:`~pldmm_offline.planning.RandomShootingConfig` and
    :class:`~pldmm_offline.planning.CEMConfig`): 1000 candidates × horizon 50 for random
    shooting, 200 × 30 with 50 elites and 5 iterations for CEM.
    """

    prediction_repeats: Annotated[int, COUNT] = 200  # §5.3: episodes per test task
    behavior_errors: bool = False  # also §5.3 with the behavior policy's actions (not random)
    # §5.4: episodes per repeat; 0: prediction error only
    mpc_episodes: Annotated[int, NONNEGATIVE] = 20
    mpc_repeats: Annotated[int, COUNT] = 5  # §5.4
    # MPC candidates C (§4.3); 0: the planner's default (1000 RS, 200 CEM)
    candidates: Annotated[int, NONNEGATIVE] = 0
    # MPC horizon h; 0: the planner's default (50 RS, 30 CEM)
    horizon: Annotated[int, NONNEGATIVE] = 0
    # CEM only (continuous actions); PerSim's, as the rest
    elites: Annotated[int, COUNT] = CEMConfig.elites
    iterations: Annotated[int, COUNT] = CEMConfig.iterations  # CEM only
    # CEM only: σ₀ in units of the box's half-width
    init_std: Annotated[float, POSITIVE] = CEMConfig.init_std
    # CEM only: 0 refits to the elites outright
    smoothing: Annotated[float, FRACTION] = CEMConfig.smoothing
    warm_start: bool = True  # the previous plan, shifted, seeds the next (PerSim; both planners)
    ceiling: bool = False  # also plan with the family's true dynamics (``ceiling_return``)
    planning_precision: Literal["fp32", "bf16"] = "fp32"  # the planner's decoder copy
    # 0: the family's horizon; quick pipelines may shorten it
    max_episode_steps: Annotated[int, NONNEGATIVE] = 0
    seed: Annotated[int, NONNEGATIVE] = 0
    # §5.4 (task, repeat) units planned in one batch, committed when the batch ends; 0: all the
    # missing ones at once. An execution setting (what a kill loses, how wide the matmuls are),
    # not part of any key: each unit's episodes are drawn from its own seeds either way
    batch_units: Annotated[int, NONNEGATIVE] = 5

    def to_dict(self) -> dict[str, Any]:
        """The fields that decide the results (what keys hash): all but ``batch_units``."""
        d = asdict(self)
        del d["batch_units"]
        return d


@dataclass(frozen=True)
class Summary:
    """Mean and std over the finite values, and how many were not finite.

    An open-loop model rollout can diverge to inf/NaN in a few of the §5.3 episodes; one such
    episode would make the mean NaN and hide the other 199, so it is counted instead
    (``nonfinite``), and reported beside the statistics of the rest. All values non-finite
    gives a NaN mean.
    """

    mean: float
    std: float
    nonfinite: int = 0

    @staticmethod
    def of(values: np.ndarray) -> Summary:
        v = np.asarray(values, dtype=np.float64)
        ok = np.isfinite(v)
        if not ok.any():
            return Summary(math.nan, math.nan, int(v.size))
        return Summary(float(v[ok].mean()), float(v[ok].std()), int((~ok).sum()))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PredictionError:
    """Per-episode errors of the §5.3 protocol (one entry per repeat).

    ``accumulated``: sum over the episode of the per-step MSE (what §5.3 describes);
    ``per_step``: the same divided by the episode length. ``squared`` keeps every episode's
    per-step squared error per state dimension in raw units, (repeats, longest episode, S),
    zero past an episode's length: the other readings of §5.3 (:mod:`.metrics`) derive from it.
    """

    accumulated: np.ndarray  # (repeats,)
    per_step: np.ndarray  # (repeats,)
    lengths: np.ndarray  # (repeats,)
    squared: np.ndarray  # (repeats, T, S) float32


Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""A batched policy for :func:`episode_returns`: ``act(obs (E, S), episodes (E,)) -> actions``.

``obs`` holds the still-running episodes, ``episodes`` their indices in the batch, so a policy
with memory per episode (the MPC planners' previous plans) finds each episode's own row."""


def stateless(fn: Callable[[torch.Tensor], torch.Tensor]) -> Policy:
    """A :data:`Policy` from a memoryless ``obs -> actions`` function."""
    return lambda obs, episodes: fn(obs)


def zero_action(low: np.ndarray, high: np.ndarray) -> Policy:
    """The policy that does nothing: every action 0, clipped into the box ``[low, high]``. Its
    return is the floor that a learned policy must beat to count (the gate of C6,
    docs/claims-protocol.md: no method at the budgets measured so far did)."""

    def act(obs: torch.Tensor, episodes: torch.Tensor) -> torch.Tensor:
        lo = torch.as_tensor(low, dtype=torch.float32, device=obs.device)
        hi = torch.as_tensor(high, dtype=torch.float32, device=obs.device)
        zeros = torch.zeros(obs.shape[0], lo.shape[0], dtype=torch.float32, device=obs.device)
        return zeros.clamp(lo, hi)

    return act


@runtime_checkable
class OnlineAdaptive(Protocol):
    """A personalized model that keeps adapting during the real episodes it plans in (CaDM's
    context from each episode's own recent transitions, :mod:`pldmm_offline.methods.cadm`):
    :func:`episode_returns` tells it when its ``episodes`` start, every real transition of the
    episodes at ``index`` (the positions among all ``episodes``) and when they are over."""

    def begin(self, episodes: int) -> None: ...

    def observe(
        self,
        index: np.ndarray,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        done: np.ndarray,
    ) -> None: ...

    def end(self) -> None: ...


def _reset_all(envs: list[gym.Env[Any, Any]], seeds: np.ndarray) -> np.ndarray:
    return np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]).astype(np.float32)


@torch.no_grad()
def prediction_error(
    family: TaskFamily,
    task: Params,
    personalized: Personalized,
    repeats: int,
    seed: int,
    max_episode_steps: int | None = None,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> PredictionError:
    """§5.3: the personalized model and the real env rolled out side by side.

    Both start from the env's reset state and receive the same actions: uniformly random ones
    (§5.3), or ``policy``'s actions on the real states (the behavior policy's, a check of the
    model where its data lie). The model is rolled out open-loop on its own predictions (member
    mean, see :class:`~pldmm_offline.adaptation.PersonalizedModel`). The per-step MSE over
    state dimensions between predicted and true next state is accumulated until the real
    episode terminates or is truncated. (One task of :func:`prediction_errors`.)
    """
    return prediction_errors(
        family, [task], [personalized], repeats, [seed], max_episode_steps, policy
    )[0]


@torch.no_grad()
def prediction_errors(
    family: TaskFamily,
    tasks: Sequence[Params],
    models: Sequence[Personalized],
    repeats: int,
    seeds: Sequence[int],
    max_episode_steps: int | None = None,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> list[PredictionError]:
    """:func:`prediction_error` of several test tasks as one batch (issue 17): task j's
    ``repeats`` episodes run with ``models[j]`` under ``seeds[j]``, all tasks' episodes in one
    model call per step (:class:`~pldmm_offline.planning.EpisodeModels`), each episode with
    the env seed, random actions and model it has alone; one :class:`PredictionError` per task.
    """
    if not len(tasks) == len(models) == len(seeds):
        raise ValueError("one model and one seed per task")
    owner = np.repeat(np.arange(len(tasks)), repeats)
    per_episode = EpisodeModels(models, torch.as_tensor(owner, device="cpu"))
    envs = [family.env(tasks[int(j)], max_episode_steps) for j in owner]
    env_seeds = np.concatenate([np.random.SeedSequence(s).generate_state(repeats) for s in seeds])
    for env, env_seed in zip(envs, env_seeds):
        env.action_space.seed(int(env_seed))
    true = _reset_all(envs, env_seeds)
    device = models[0].initial_states.device  # the models': their rollout stays there
    pred = torch.as_tensor(true, device=device)
    n = len(envs)
    active = np.ones(n, bool)
    acc = np.zeros(n)
    lengths = np.zeros(n, np.int64)
    steps: list[np.ndarray] = []  # per step: (episodes, S) squared errors, 0 where finished
    discrete = hasattr(envs[0].action_space, "n")
    while active.any():
        idx = np.flatnonzero(active)
        if policy is None:
            actions = np.stack([envs[i].action_space.sample() for i in idx])
        else:
            actions = np.asarray(policy(true[idx]))
        a = torch.as_tensor(
            actions, dtype=torch.int64 if discrete else torch.float32, device=device
        )
        model, _ = per_episode.select(torch.as_tensor(idx, device="cpu"))
        pred_next = model.step(pred[idx], a)
        predicted = pred_next.cpu().numpy()  # once per step, for the real envs' side
        sq = np.zeros((n, true.shape[1]), np.float32)
        for j, i in enumerate(idx):
            obs, _, terminated, truncated, _ = envs[i].step(actions[j])
            err = (predicted[j] - obs) ** 2
            sq[i] = err
            acc[i] += float(err.mean())
            lengths[i] += 1
            true[i] = obs
            if terminated or truncated:
                active[i] = False
        steps.append(sq)
        pred[idx] = pred_next
    for env in envs:
        env.close()
    squared = np.stack(steps, axis=1)
    out = []
    for j in range(len(tasks)):
        part = slice(j * repeats, (j + 1) * repeats)
        longest = int(lengths[part].max())  # as the task alone: its own longest episode
        acc_j, len_j = acc[part], lengths[part]
        out.append(
            PredictionError(acc_j, acc_j / np.maximum(len_j, 1), len_j, squared[part, :longest])
        )
    return out


def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """The reset seeds of ``episodes`` episodes run under ``seed`` (one per episode)."""
    return np.random.SeedSequence(seed).generate_state(episodes)


def episode_returns(
    family: TaskFamily,
    task: Params | Sequence[Params],
    act: Policy,
    episodes: int,
    seed: int | np.ndarray,
    max_episode_steps: int | None = None,
    online: OnlineAdaptive | None = None,
    device: torch.device | str = "cpu",
    make_env: Callable[[Params], gym.Env[Any, Any]] | None = None,
) -> np.ndarray:
    """Returns of ``episodes`` real episodes run in parallel under the batched policy ``act``.

    ``act`` maps observations (E, S) of the still-running episodes and their indices (E,) to
    actions (E[, A]) (:data:`Policy`); ``online``, a model that adapts as the episodes go, is
    told every real transition. ``seed``: an int (the episodes' reset seeds drawn from it,
    :func:`episode_seeds`) or the (episodes,) reset seeds themselves, so the episodes of several
    seeds (§5.4's repeats) run as one batch, each as it would alone. ``task``: one task for
    every episode, or one per episode (a vector of true envs, so several test tasks' episodes
    run as one batch too). ``act`` gets the observations on ``device`` (the policy's), its
    actions go back to the CPU for the real envs: the one crossing per step. ``make_env``
    builds each task's env instead of the family (episodes whose task drifts,
    :func:`pldmm_offline.drift.drifting_envs`).
    """
    tasks = [task] * episodes if isinstance(task, Mapping) else list(task)
    if len(tasks) != episodes:
        raise ValueError(f"{episodes} episodes need {episodes} tasks, got {len(tasks)}")
    envs = [
        make_env(t) if make_env is not None else family.env(t, max_episode_steps) for t in tasks
    ]
    if isinstance(seed, (int, np.integer)):
        seeds = episode_seeds(int(seed), episodes)
    else:
        seeds = np.asarray(seed)
        if seeds.shape != (episodes,):
            raise ValueError(f"{episodes} episodes need {episodes} seeds, got {seeds.shape}")
    obs = _reset_all(envs, seeds)
    active = np.ones(episodes, bool)
    returns = np.zeros(episodes)
    if online is not None:
        online.begin(episodes)
    while active.any():
        idx = np.flatnonzero(active)
        before = obs[idx].copy()
        rows = torch.as_tensor(idx, device="cpu")  # bookkeeping: the policy's memory rows
        actions = act(torch.as_tensor(obs[idx], device=device), rows).cpu().numpy()
        for j, i in enumerate(idx):
            o, r, terminated, truncated, _ = envs[i].step(actions[j])
            obs[i] = o
            returns[i] += r
            if terminated or truncated:
                active[i] = False
        if online is not None:
            online.observe(idx, before, actions, obs[idx], ~active[idx])
    if online is not None:
        online.end()
    for env in envs:
        env.close()
    return returns


def mpc_return(
    family: TaskFamily,
    task: Params,
    act: Policy,
    episodes: int,
    repeats: int,
    seed: int,
    max_episode_steps: int | None = None,
    online: OnlineAdaptive | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Summary, np.ndarray]:
    """§5.4: the average return over ``episodes`` episodes, repeated ``repeats`` times.

    All ``episodes × repeats`` episodes run in parallel (``act`` on ``device``, as in
    :func:`episode_returns`). Returns the mean and std over repeats of the per-repeat average,
    and the raw returns (repeats, episodes).
    """
    returns = episode_returns(
        family, task, act, episodes * repeats, seed, max_episode_steps, online, device
    )
    per_repeat = returns.reshape(repeats, episodes)
    return Summary.of(per_repeat.mean(axis=1)), per_repeat


class Run(NamedTuple):
    """The evaluation episodes of one policy: its task, how many episodes, and the seed their
    reset seeds are drawn from (:func:`episode_seeds`)."""

    task: Params
    episodes: int
    seed: int


def runs_returns(
    family: TaskFamily,
    runs: Sequence[Run],
    act_of: Callable[[np.ndarray], Policy],
    max_episode_steps: int | None = None,
    device: torch.device | str = "cpu",
) -> list[np.ndarray]:
    """The episodes of every run stepped as one batch (one vector of true envs, one batched
    policy call per time step): ``act_of(owner)`` is the policy for the whole batch, where
    ``owner[e]`` is the run of episode ``e``. Each run's episodes keep the reset seeds they
    have alone, so their returns are those of the run evaluated by itself (to the policy's
    float rounding in a larger batch); the policy gets its observations on ``device``
    (:func:`episode_returns`). Returns each run's (episodes,) returns."""
    counts = [run.episodes for run in runs]
    returns = episode_returns(
        family,
        [run.task for run in runs for _ in range(run.episodes)],
        act_of(np.repeat(np.arange(len(runs)), counts)),
        sum(counts),
        np.concatenate([episode_seeds(run.seed, run.episodes) for run in runs]),
        max_episode_steps,
        device=device,
    )
    return np.split(returns, np.cumsum(counts)[:-1])
