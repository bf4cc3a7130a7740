"""Dynamics that change while the system runs, and task inference that follows them.

Beyond the paper: §4.2 infers each test task's latents once, from five fixed trajectories. A
robot whose payload changes or whose motor wears needs the latent re-inferred from the
episode's own recent transitions. PLDMM's encoder reads a set of L transitions with no labels,
so it can do that at no training cost; CaDM's baselines already do it (their context is the
episode's last H transitions, :mod:`pldmm_offline.methods.cadm`).

* :class:`DriftSchedule` changes the true task during an episode: a switch to ``to`` at step
  ``at``, or a linear ramp there over ``ramp`` steps. :class:`DriftingEnv` applies it to a
  running env through the family's *drifter* (:func:`drifter_for`): how to change a live env's
  parameters. The built-in families that can drift are registered here (CartPole force and
  length, MountainCar gravity, HalfCheetah and SlimHumanoid mass and damping), not in the
  families' own modules (so their fingerprints, hence every stage key, stay as they were); a
  user's family registers its own with :func:`register_drifter`. Walker/Hopper-Param scale
  their fields by 1.3^μ per entry and have none.
* :class:`TrackedModel` is a personalized model that keeps its latents per episode while real
  episodes run (the :class:`~pldmm_offline.evaluation.OnlineAdaptive` protocol) and records the
  one-step error of the latents it planned with on every real transition. Where its latents
  come from is a :class:`LatentSource`: :class:`FixedLatents` (the paper's: never updated),
  :class:`WindowLatents` (online: every ``every`` steps, K contexts of L transitions from the
  last ``window`` real transitions, optionally blended with the fixed latents as a prior) or
  :class:`ScheduleLatents` (the oracle told the true parameter at every step: the ceiling of
  what task inference can give). :class:`Recorder` records the same errors for a model that
  adapts by itself (CaDM).
* :func:`drift_metrics` turns an episode's recorded errors into the one-step error before and
  after the change and the steps the latents take to recover.

Choices the issue leaves open, made here: the K online members read K contexts of L
consecutive transitions spread evenly over the window, the newest ending at the latest
transition (``window = L``: all K read the same context); a member's latent is
``prior · z_fixed + (1 − prior) · z_online``; before the window holds L transitions the fixed
latents are used. *Recovered* means: the mean one-step error over ``RECOVERY_SPAN``
consecutive transitions falls to within ``RECOVERY_FACTOR`` × the episode's own mean error
before the change (its error when its latents matched the task); the recovery steps are the
transitions from the end of the change (the switch, or the ramp's last step) to the first such
span's start (0: recovered at once; fewer than ``RECOVERY_SPAN`` transitions after the change
are judged as one span).

One concept, one module: dynamics that drift and the inference that follows them. The schedule
and drifting env make the episodes; the tracked model, its latent sources and the recorder
follow them; the metrics and the controller read what those record. Each part is small and used
only with the others.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from .adaptation import PersonalizedModel
from .families import TaskFamily
from .families.base import Params
from .ranges import COUNT, FRACTION, NONNEGATIVE, RangedConfig

RECOVERY_SPAN = 5  # transitions averaged when deciding that the error has recovered
RECOVERY_FACTOR = 2.0  # within this multiple of the pre-change error


class DriftError(ValueError):
    """A drift that cannot run: a family without a drifter, a bad schedule."""


# ----- schedules ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriftSchedule:
    """The true task of an episode as a function of its step ``t`` (the transition from the
    t-th observation): the episode's own task before ``at``; from ``at`` on, ``to`` (a switch),
    or, with ``ramp`` > 0, a linear move from the task's values to ``to`` over steps
    ``at .. at + ramp`` (reaching ``to`` at ``at + ramp``)."""

    to: Mapping[str, float]
    at: int
    ramp: int = 0

    def __post_init__(self) -> None:
        if self.at < 1:
            raise DriftError(f"drift: the change must come after the first step (at >= 1), "
                             f"got at = {self.at}")  # fmt: skip
        if self.ramp < 0:
            raise DriftError(f"drift: ramp must be >= 0, got {self.ramp}")
        bad = {k: v for k, v in self.to.items() if not math.isfinite(float(v))}
        if bad:
            raise DriftError(f"drift: the parameters after the change must be finite: {bad}")

    @property
    def settled(self) -> int:
        """The first step whose parameters are ``to`` (the end of the change)."""
        return self.at + self.ramp

    def params_at(self, start: Params, t: int) -> dict[str, float]:
        base = {k: float(v) for k, v in start.items()}
        if t < self.at:
            return base
        w = 1.0 if self.ramp == 0 else min(1.0, (t - self.at) / self.ramp)
        return {k: base[k] + w * (float(self.to.get(k, base[k])) - base[k]) for k in base}

    def to_dict(self) -> dict[str, Any]:
        return {"to": {k: float(v) for k, v in self.to.items()}, "at": self.at, "ramp": self.ramp}


@dataclass(frozen=True)
class DriftConfig(RangedConfig):
    """``[drift]``: MPC episodes whose true task changes mid-episode (module doc), planned with
    PLDMM's fixed latents, with online task inference, with the oracle told the true parameter
    (where ``[oracle]`` is trained) and with every ``[baselines]`` method that adapts online
    (CaDM), all on the same episodes; the planner is ``[evaluate]``'s."""

    to: dict[str, float] = field(default_factory=dict)  # the parameters after the change
    at: Annotated[int, COUNT] = 100  # the step of the change
    # 0: a switch; else the steps of a linear ramp from the task's values
    ramp: Annotated[int, NONNEGATIVE] = 0
    tasks: list[str] = field(default_factory=list)  # test task ids to start from; []: all
    episodes: Annotated[int, COUNT] = 4  # per task and method
    # online: transitions kept per episode; 0: the encoder's context length L
    window: Annotated[int, NONNEGATIVE] = 0
    every: Annotated[int, COUNT] = 1  # online: re-infer every this many steps
    # online: weight of the fixed latents in each member's latent
    prior: Annotated[float, FRACTION] = 0.0
    seed: Annotated[int, NONNEGATIVE] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.to:
            raise ValueError("to must name the parameters after the change, e.g. {force = 3.0}")
        for k, v in self.to.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"to.{k} must be a finite number, got {v!r}")
        if not all(isinstance(t, str) for t in self.tasks):
            raise ValueError(f"tasks must be test task ids (strings), got {self.tasks}")

    @property
    def schedule(self) -> DriftSchedule:
        return DriftSchedule(dict(self.to), self.at, self.ramp)

    def source(self, context_length: int) -> WindowLatents:
        return WindowLatents(self.window or context_length, self.every, self.prior)


# ----- drifters: changing a running env ------------------------------------------------------
Drifter = Callable[[gym.Env, Params], None]
_DRIFTERS: dict[str, Drifter] = {}


def register_drifter(family: str, fn: Drifter, *, replace: bool = False) -> None:
    """Say how ``family``'s running env takes new parameters (``fn(env, params)``, effective
    from the env's next step), so that its episodes can drift."""
    if family in _DRIFTERS and not replace:
        raise DriftError(f"family {family!r} already has a drifter (replace=True to change it)")
    _DRIFTERS[family] = fn


def drifter_for(family: TaskFamily) -> Drifter:
    """The drifter of ``family``; one line of :class:`DriftError` if it has none."""
    try:
        return _DRIFTERS[family.name]
    except KeyError:
        can = ", ".join(sorted(_DRIFTERS))
        raise DriftError(
            f"family {family.name!r} cannot drift: nothing says how its running env takes new "
            f"parameters (families that can: {can}; register_drifter adds one)"
        ) from None


def _cartpole(env: gym.Env, params: Params) -> None:
    inner: Any = env.unwrapped
    if "force" in params:
        inner.force_mag = float(params["force"])
    if "length" in params:
        inner.length = float(params["length"])
        inner.polemass_length = inner.masspole * inner.length


def _mountaincar(env: gym.Env, params: Params) -> None:
    env.unwrapped.gravity = float(params["gravity"])  # type: ignore[attr-defined]


def _mujoco_scales(env: gym.Env, params: Params, fields: Mapping[str, Sequence[str]]) -> None:
    """Scale the MuJoCo fields that each parameter multiplies (the families' ``scaled_fields``)
    through the env's own wrapper, which keeps the nominal values."""
    probe: Any = env
    while not hasattr(probe, "set_model_scales"):
        if not hasattr(probe, "env"):
            raise DriftError("this env has no scalable MuJoCo model")
        probe = probe.env
    probe.set_model_scales({f: float(params[p]) for p, fs in fields.items() for f in fs})


register_drifter("cartpole_force", _cartpole)
register_drifter("cartpole_length", _cartpole)
register_drifter("mountaincar_gravity", _mountaincar)


def _scaler(param: str, field_name: str) -> Drifter:
    """The drifter of a MuJoCo family whose ``param`` multiplies ``field_name``."""

    def drift(env: gym.Env, params: Params) -> None:
        _mujoco_scales(env, params, {param: (field_name,)})

    return drift


for _name, _field in (("mass", "body_mass"), ("damping", "dof_damping")):
    for _body in ("halfcheetah", "slimhumanoid"):
        register_drifter(f"{_body}_{_name}", _scaler(_name, _field))


class DriftingEnv(gym.Wrapper):
    """``env`` of ``task`` whose parameters follow ``schedule`` as its episode goes: before the
    t-th step the drifter sets ``schedule.params_at(task, t)``. ``params`` is the current
    parameters (what the step just taken ran under, after it)."""

    def __init__(self, env: gym.Env, family: TaskFamily, task: Params, schedule: DriftSchedule):
        super().__init__(env)
        self.drift, self.task, self.schedule = drifter_for(family), dict(task), schedule
        unknown = sorted(set(schedule.to) - set(family.params))
        if unknown:
            raise DriftError(
                f"drift: {family.name!r} has no parameter {unknown[0]!r} "
                f"(its parameters: {', '.join(family.params)})"
            )
        self.t = 0
        self.params = dict(self.task)

    def reset(self, **kwargs: Any) -> Any:
        self.t = 0
        self.params = dict(self.task)
        self.drift(self.env, self.params)
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        now = self.schedule.params_at(self.task, self.t)
        if now != self.params:
            self.drift(self.env, now)
            self.params = now
        self.t += 1
        return self.env.step(action)


def drifting_envs(
    family: TaskFamily, schedule: DriftSchedule, max_episode_steps: int | None = None
) -> Callable[[Params], gym.Env]:
    """An env factory for :func:`~pldmm_offline.evaluation.episode_returns`: each task's env
    wrapped in :class:`DriftingEnv`."""
    drifter_for(family)  # refuse a family that cannot drift before any env is made

    def make(task: Params) -> gym.Env:
        return DriftingEnv(family.env(task, max_episode_steps), family, task, schedule)

    return make


# ----- latents per episode --------------------------------------------------------------------
class LatentSource(Protocol):
    """Where a :class:`TrackedModel`'s per-episode latents come from."""

    def begin(self, fixed: torch.Tensor, episodes: int) -> torch.Tensor:
        """(E, K, Z) latents at the episodes' start, from the fixed (K, Z) ones."""
        ...

    def update(self, model: TrackedModel, index: torch.Tensor) -> torch.Tensor | None:
        """New (n, K, Z) latents of episodes ``index`` after their latest transition, or None
        to keep theirs."""
        ...


class FixedLatents:
    """The paper's latents, never updated (the reference beside the online ones)."""

    def begin(self, fixed: torch.Tensor, episodes: int) -> torch.Tensor:
        return fixed[None].expand(episodes, *fixed.shape).clone()

    def update(self, model: TrackedModel, index: torch.Tensor) -> torch.Tensor | None:
        return None


@dataclass(frozen=True)
class WindowLatents:
    """Online task inference (module doc): every ``every`` steps, each member's latent from a
    context of L transitions in the episode's last ``window``, blended with the fixed latent
    by ``prior``."""

    window: int
    every: int = 1
    prior: float = 0.0

    def __post_init__(self) -> None:
        if self.window < 1 or self.every < 1:
            raise DriftError(f"online: window and every must be >= 1, got {self.window}, "
                             f"{self.every}")  # fmt: skip
        if not 0.0 <= self.prior <= 1.0:
            raise DriftError(f"online: prior must lie in [0, 1], got {self.prior}")

    def begin(self, fixed: torch.Tensor, episodes: int) -> torch.Tensor:
        return fixed[None].expand(episodes, *fixed.shape).clone()

    def update(self, model: TrackedModel, index: torch.Tensor) -> torch.Tensor | None:
        meta, length = model.base.model, model.base.model.cfg.context_length
        if self.window < length:
            raise DriftError(f"online: window {self.window} is shorter than the encoder's "
                             f"context L = {length}")  # fmt: skip
        seen = model.seen[index]
        due = (seen >= length) & (seen % self.every == 0)
        if not bool(due.any()):
            return None
        k = model.base.num_members
        offsets = torch.linspace(0, self.window - length, k, device=seen.device)
        ends = seen[:, None] - offsets.round().long()[None]  # (n, K): each context's end
        ends = torch.maximum(torch.minimum(ends, seen[:, None]), torch.full_like(ends, length))
        rows = ends[..., None] - length + torch.arange(length, device=seen.device)  # (n, K, L)
        ring = rows % model.capacity
        ep = index[:, None, None].expand_as(ring)
        ctx = {name: buf[ep, ring] for name, buf in model.buffers.items()}
        with torch.no_grad():
            z = meta.encode(ctx["obs"], ctx["action"], ctx["next_obs"], ctx.get("reward"))
        z = self.prior * model.base.z[None] + (1 - self.prior) * z  # (n, K, Z)
        return torch.where(due[:, None, None], z, model.latents[index])


@dataclass(frozen=True)
class ScheduleLatents:
    """The oracle's latent (the true parameters, normalized) following the schedule: what
    knowing the change at once would give."""

    family: TaskFamily
    task: Params
    schedule: DriftSchedule

    def _z(self, model: TrackedModel, t: int) -> torch.Tensor:
        params = self.schedule.params_at(self.task, t)
        p = torch.tensor([[params[n] for n in self.family.params]], dtype=torch.float32,
                         device=model.base.z.device)  # fmt: skip
        return model.base.model.oracle_latent(p)  # (1, P)

    def begin(self, fixed: torch.Tensor, episodes: int) -> torch.Tensor:
        return fixed[None].expand(episodes, *fixed.shape).clone()

    def update(self, model: TrackedModel, index: torch.Tensor) -> torch.Tensor | None:
        out = model.latents[index].clone()
        for j, t in enumerate(model.seen[index].tolist()):
            out[j] = self._z(model, int(t))  # the parameters of the next step
        return out


# ----- the tracked model ----------------------------------------------------------------------
def _one_step_errors(
    model: Any, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> np.ndarray:
    """Squared error of ``model``'s member-mean prediction on each real transition (n,),
    averaged over the state."""
    k = model.num_members
    pred = model.members_step(
        obs[:, None].expand(-1, k, -1), action[:, None].expand(-1, k, *action.shape[1:])
    ).mean(dim=1)
    out: np.ndarray = ((pred - next_obs) ** 2).mean(dim=-1).cpu().numpy().astype(np.float64)
    return out


@dataclass
class _Errors:
    """Per-episode lists of (step, one-step error) recorded while the episodes run."""

    per_episode: list[list[float]] = field(default_factory=list)

    def begin(self, episodes: int) -> None:
        self.per_episode = [[] for _ in range(episodes)]

    def add(self, index: np.ndarray, errors: np.ndarray) -> None:
        for i, e in zip(index.tolist(), errors.tolist()):
            self.per_episode[i].append(float(e))


class TrackedModel:
    """A PLDMM personalized model (``base``) whose latents are kept per episode while real
    episodes run and come from ``source`` (module doc). Between :meth:`begin` and :meth:`end`
    its members read the running episodes' latents (the planners' rows are the running
    episodes in order, as for CaDM online); outside, ``base``'s fixed latents. Every observed
    transition's one-step error (member mean, squared, averaged over the state) is recorded in
    :attr:`errors` before the latents move."""

    stack = None  # never fused with other tasks' models: its latents are per episode

    def __init__(self, base: PersonalizedModel, source: LatentSource, capacity: int = 64):
        self.base, self.source = base, source
        self.capacity = max(capacity, int(getattr(source, "window", 0)))
        self.initial_states = base.initial_states
        self.errors = _Errors()
        self.latents = base.z[None]
        self.seen = torch.zeros(0, dtype=torch.int64)
        self.active = np.zeros(0, bool)
        self.buffers: dict[str, torch.Tensor] = {}
        self.running = False
        self.updates = 0  # re-inferences done (cost accounting)

    # -- Personalized --------------------------------------------------------------------------
    @property
    def num_members(self) -> int:
        return self.base.num_members

    @property
    def learns_reward(self) -> bool:
        return self.base.learns_reward

    @property
    def splittable(self) -> bool:
        return not self.running

    def for_planning(self, precision: str) -> TrackedModel:
        if precision != "fp32":
            raise DriftError("online task inference plans in fp32 only")
        return self

    def _view(self) -> PersonalizedModel:
        if not self.running:
            return self.base
        running = torch.as_tensor(np.flatnonzero(self.active), device=self.latents.device)
        return PersonalizedModel(self.base.model, self.latents[running], self.initial_states)

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._view().members_step(obs, action)

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._view().members_reward(obs, action)

    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._view().step(obs, action)

    def reward_fn(self) -> Any:
        return self.base.reward_fn()

    # -- OnlineAdaptive ------------------------------------------------------------------------
    def begin(self, episodes: int) -> None:
        device = self.base.z.device
        self.latents = self.source.begin(self.base.z, episodes).to(device)
        self.seen = torch.zeros(episodes, dtype=torch.int64, device=device)
        self.active = np.ones(episodes, bool)
        self.buffers = {}
        self.errors.begin(episodes)
        self.running = True
        self.updates = 0

    @torch.no_grad()
    def observe(self, index: Any, obs: Any, action: Any, next_obs: Any, done: Any) -> None:
        device = self.base.z.device
        idx = torch.as_tensor(np.asarray(index), dtype=torch.int64, device=device)
        o = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=device)
        a = torch.as_tensor(np.asarray(action), device=device)
        n = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32, device=device)
        # the error of the latents the step was planned with (rows: the running episodes)
        view = PersonalizedModel(self.base.model, self.latents[idx], self.initial_states)
        self.errors.add(np.asarray(index), _one_step_errors(view, o, a, n))
        if not self.buffers:
            e = len(self.active)
            self.buffers = {
                "obs": torch.zeros(e, self.capacity, o.shape[-1], device=device),
                "action": torch.zeros(e, self.capacity, *a.shape[1:], dtype=a.dtype,
                                      device=device),
                "next_obs": torch.zeros(e, self.capacity, n.shape[-1], device=device),
            }  # fmt: skip
        slot = self.seen[idx] % self.capacity
        for name, x in (("obs", o), ("action", a), ("next_obs", n)):
            self.buffers[name][idx, slot] = x.to(self.buffers[name].dtype)
        self.seen[idx] += 1
        new = self.source.update(self, idx)
        if new is not None:
            self.latents[idx] = new
            self.updates += 1
        self.active[np.asarray(index)[np.asarray(done, bool)]] = False

    def end(self) -> None:
        self.running = False


class Recorder:
    """A model that adapts by itself (CaDM online) with the one-step errors of what it planned
    with recorded as :class:`TrackedModel` records them; every call goes to ``inner``."""

    stack = None

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.errors = _Errors()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def for_planning(self, precision: str) -> Recorder:
        self.inner = self.inner.for_planning(precision)
        return self

    def members_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.inner.members_step(obs, action)
        return out

    def members_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.inner.members_reward(obs, action)
        return out

    def begin(self, episodes: int) -> None:
        self.errors.begin(episodes)
        if hasattr(self.inner, "begin"):
            self.inner.begin(episodes)

    @torch.no_grad()
    def observe(self, index: Any, obs: Any, action: Any, next_obs: Any, done: Any) -> None:
        o = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        a = torch.as_tensor(np.asarray(action))
        n = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32)
        self.errors.add(np.asarray(index), _one_step_errors(self.inner, o, a, n))
        if hasattr(self.inner, "observe"):
            self.inner.observe(index, obs, action, next_obs, done)

    def end(self) -> None:
        if hasattr(self.inner, "end"):
            self.inner.end()


# ----- what an episode says -------------------------------------------------------------------
def drift_metrics(errors: Sequence[float], schedule: DriftSchedule) -> dict[str, Any]:
    """One episode's one-step errors (one per transition) as: the mean before the change, the
    mean after it settled, and the transitions from the change's end until the error has
    recovered (module doc; None when it never did, or the episode ended first)."""
    e = np.asarray(errors, dtype=np.float64)
    before, after = e[: schedule.at], e[schedule.settled :]
    out: dict[str, Any] = {
        "error_before": float(before.mean()) if before.size else None,
        "error_after": float(after.mean()) if after.size else None,
        "recovery_steps": None,
        "steps": int(e.size),
    }
    if before.size and after.size:
        bar = RECOVERY_FACTOR * float(before.mean())
        span = min(RECOVERY_SPAN, after.size)
        for start in range(after.size - span + 1):  # the first span of ``span`` transitions
            if float(after[start : start + span].mean()) <= bar:  # whose mean is within bar
                out["recovery_steps"] = start
                break
    return out


# ----- for a loop outside the framework --------------------------------------------------------
class OnlineController:
    """MPC with online task inference for a controller running outside the framework: each
    call of :meth:`act` with the batch's new observations (E, S) first tells the model the
    transition that the previous call's actions caused, so the latents follow the system as it
    runs; :meth:`reset` starts new episodes (call it after an env reset). The batch is the first
    call's E episodes, in step (each call holds one observation of every one, in the same
    order; another size is refused: reset() first). ``planner_of(model)`` builds the planner (a
    fresh one per episode set)."""

    def __init__(self, model: TrackedModel, planner_of: Callable[[TrackedModel], Any]) -> None:
        self.model, self.planner_of = model, planner_of
        self.planner: Any = None
        self.last: tuple[torch.Tensor, torch.Tensor] | None = None

    def reset(self) -> None:
        self.planner, self.last = None, None
        self.model.end()

    @torch.no_grad()
    def act(self, obs: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        obs = torch.as_tensor(obs)
        if self.planner is None:
            self.model.begin(obs.shape[0])
            self.planner = self.planner_of(self.model)
        elif obs.shape[0] != len(self.model.active):
            raise DriftError(
                f"the controller runs {len(self.model.active)} episodes in step; got "
                f"{obs.shape[0]} observations (reset() to start a batch of another size)"
            )
        elif self.last is not None:
            before, taken = self.last
            index = np.arange(obs.shape[0])
            self.model.observe(index, before.cpu().numpy(), taken.cpu().numpy(),
                               obs.cpu().numpy(), np.zeros(len(index), bool))  # fmt: skip
        action: torch.Tensor = self.planner.act(obs, torch.arange(obs.shape[0]))
        self.last = (obs.clone(), action.clone())
        return action

    __call__ = act

    @property
    def latents(self) -> torch.Tensor:
        """The (E, K, Z) latents the next action is planned with."""
        return self.model.latents
