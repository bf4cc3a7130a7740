"""The task-family seam: a hidden-parameter MDP (HiP-MDP) the rest of the framework runs on.

A *family* is a set of MDPs that share state and action spaces and differ in a few hidden
parameters (paper §3, "HiP-MDP"). The framework needs five things from one, and nothing else:

* its named parameters and the training and test tasks (paper Table 5),
* a gymnasium env for given parameter values,
* batched torch reward and termination functions, used when rolling out a learned model
  (the paper assumes both are known, §5.1 and Appendix B.1),
* the episode horizon, and
* whether the parameters move the transition or the reward.

Families are values, not subclasses: :class:`TaskFamily` is a frozen dataclass whose callables
are supplied by the module that defines the family. A user adds a family by building one and
calling :func:`register_family`; nothing in this package needs to change.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import sys
import types
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch

Params = Mapping[str, float]
RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``reward_fn(obs (B, S), action (B, A) or (B,), next_obs (B, S)) -> reward (B,)``."""
TerminationFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``termination_fn(obs (B, S), action, next_obs (B, S)) -> terminated (B,) bool``."""
StepFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``step(obs (B, S), action (B, A) or (B,)) -> next_obs (B, S)``: a batched transition."""
TrueStepFn = Callable[[Mapping[str, float], torch.Tensor, torch.Tensor], torch.Tensor]
"""``true_step(params, obs (B, S), action (B, A) or (B,)) -> next_obs (B, S)``."""
PlanningBonusFn = Callable[[torch.Tensor], torch.Tensor]
"""``planning_bonus(states (B, h + 1, S)) -> (B,)``: a planner's search aid, never a reward."""


class FamilyError(ValueError):
    """A family whose definition is inconsistent (raised when the family is built)."""


class PluginError(Exception):
    """A ``pldmm.families`` plug-in that defines a bad family (one line naming the plug-in)."""


def definition_problems(f: TaskFamily) -> list[str]:
    """What is wrong with a family's definition (empty when nothing is): task keys equal to
    the parameters, a complete ``train_range`` and ``nominal``, callables where callables
    belong, a positive horizon. The reward: ``reward_fn`` must be callable unless the reward
    is what varies, in which case ``task_reward_fn`` must be (§5.1.2)."""
    out: list[str] = []
    params = tuple(f.params) if isinstance(f.params, tuple | list) else ()
    if not params or not all(isinstance(p, str) and p for p in params):
        out.append(f"params must be a non-empty tuple of names, got {f.params!r}")
    elif len(set(params)) != len(params):
        out.append(f"params repeat a name: {params}")
    want = set(params)
    for split in ("train_tasks", "test_tasks"):
        tasks = getattr(f, split)
        if not tasks:
            out.append(f"{split} is empty")
        for i, task in enumerate(tasks or ()):
            if not isinstance(task, Mapping) or set(task) != want:
                keys = sorted(task) if isinstance(task, Mapping) else task
                out.append(f"{split}[{i}] has keys {keys}, expected {sorted(want)}")
                break
    if not isinstance(f.nominal, Mapping) or set(f.nominal) != want:
        out.append(f"nominal must give every parameter {sorted(want)}, got {f.nominal!r}")
    rng = f.train_range if isinstance(f.train_range, Mapping) else {}
    if set(rng) != want:
        out.append(f"train_range must give every parameter {sorted(want)}, got {sorted(rng)}")
    out += _bounds_problems("train_range", rng)
    for name in ("make_env", "termination_fn"):
        if not callable(getattr(f, name)):
            out.append(f"{name} must be callable")
    if f.varies == "reward":
        if not callable(f.task_reward_fn):
            out.append('varies = "reward" needs a callable task_reward_fn (the reward of a task)')
    elif f.varies == "transition":
        if not callable(f.reward_fn):
            out.append(
                "reward_fn must be callable: the planners use the known reward when the "
                'parameters move the transition (set varies = "reward" if the reward varies)'
            )
    else:
        out.append(f'varies must be "transition" or "reward", got {f.varies!r}')
    if f.domain is not None:
        if not isinstance(f.domain, Mapping) or not set(f.domain) <= want:
            out.append(f"domain must map parameters {sorted(want)} to (low, high)")
        else:
            out += _bounds_problems("domain", f.domain)
    if isinstance(f.max_episode_steps, bool) or not isinstance(f.max_episode_steps, int):
        out.append(f"max_episode_steps must be an integer, got {f.max_episode_steps!r}")
    elif f.max_episode_steps < 1:
        out.append(f"max_episode_steps must be >= 1, got {f.max_episode_steps}")
    return out


def _bounds_problems(name: str, bounds_of: Mapping[str, object]) -> list[str]:
    """What is wrong with a mapping of parameter -> ``(low, high)`` called ``name``."""
    out = []
    for p, bounds in bounds_of.items():
        try:
            lo, hi = (float(b) for b in bounds)  # type: ignore[attr-defined]
        except (TypeError, ValueError):
            out.append(f"{name}[{p!r}] must be (low, high), got {bounds!r}")
            continue
        if not lo <= hi:
            out.append(f"{name}[{p!r}] has low {lo} above high {hi}")
    return out


class UnknownFamilyError(KeyError):
    """Raised for a family name that is not registered."""

    def __str__(self) -> str:  # KeyError quotes its argument; we want a readable line
        return str(self.args[0])


@dataclass(frozen=True)
class TaskFamily:
    """One HiP-MDP family with its train/test split.

    Attributes:
        name: registry name, the paper's setting code where there is one (``cartpole_force``).
        params: names of the hidden parameters, e.g. ``("force",)``.
        train_tasks: parameter values of the training tasks (paper Table 5).
        test_tasks: parameter values of the unseen test tasks (paper Table 5).
        train_range: inclusive ``(low, high)`` per parameter; a test task is "in range" when
            every parameter lies inside it.
        make_env: builds a gymnasium env (with its time limit) for given parameter values.
        reward_fn: batched reward of a transition, agreeing with the env.
        termination_fn: batched termination of a transition, agreeing with the env.
        max_episode_steps: the episode horizon used for collection and evaluation.
        nominal: parameter values of the unmodified task that the behavior policy is trained on.
        varies: ``"transition"`` or ``"reward"``: what the parameters change.
        gym_id: the id under which :func:`register_family` registers ``make_env`` with gymnasium.
        counterpart: the unmodified gymnasium env the family derives from, if any
            (``"HalfCheetah-v5"``): the raw-speed baseline of ``pldmm bench collect``.
        description: one line for ``pldmm families``.
        task_reward_fn: for reward-varying families, builds the batched reward of one task
            (``reward_fn`` is then the reward shared by all tasks, if any, used for checks).
        sample_task: draws one task from the family's task distribution (given a numpy
            generator); ``[tasks] ... = {sample = n}`` uses it (uniform over ``train_range``
            when it is None, see :mod:`pldmm_offline.families.tasks`).
        extra: free-form facts about the family (e.g. which MuJoCo fields it scales).
        version: a version the family declares for its code. When set it stands in for the
            source of its functions in :func:`family_fingerprint` (bump it on every change that
            moves a result); when ``None`` that source is hashed.
        true_step: optional, the family's known transition as a batched torch function of the
            task's parameters, agreeing with the env; ``evaluate``'s ceiling row plans with it.
        planning_bonus: optional, a score that MPC adds to each candidate's predicted return
            to guide its search (MountainCar: the highest position reached, PerSim's shaping);
            *planning only*, never part of a reported return.
        domain: optional, inclusive ``(low, high)`` per parameter: the values the family's env
            accepts. Every task that enters from outside (a ``[tasks]`` table, an imported
            dataset, ``--task``) is checked against it; where it is None (or leaves a
            parameter out) the rule of :func:`pldmm_offline.families.tasks.param_domain`
            applies.
    """

    name: str
    params: tuple[str, ...]
    train_tasks: tuple[Params, ...]
    test_tasks: tuple[Params, ...]
    train_range: Mapping[str, tuple[float, float]]
    make_env: Callable[..., gym.Env]
    reward_fn: RewardFn | None  # None only where the reward varies (task_reward_fn)
    termination_fn: TerminationFn
    max_episode_steps: int
    nominal: Params
    varies: Literal["transition", "reward"] = "transition"
    gym_id: str | None = None
    counterpart: str | None = None
    description: str = ""
    task_reward_fn: Callable[[Params], RewardFn] | None = None
    sample_task: Callable[[np.random.Generator], Params] | None = None
    extra: Mapping[str, object] = field(default_factory=dict)
    version: str | None = None
    true_step: TrueStepFn | None = None
    planning_bonus: PlanningBonusFn | None = None
    domain: Mapping[str, tuple[float, float]] | None = None

    def __post_init__(self) -> None:
        """Check the definition at once, so a bad family fails where it is written, with one
        line naming it (and not later, inside a stage)."""
        problems = definition_problems(self)
        if problems:
            raise FamilyError(f"family {self.name!r} is badly defined: {'; '.join(problems)}")

    def reward_fn_for(self, task: Params) -> RewardFn:
        """The true reward of ``task``: ``task_reward_fn(task)`` for families whose parameters
        move the reward (``varies == "reward"``), else the shared ``reward_fn``."""
        if self.task_reward_fn is not None:
            return self.task_reward_fn(task)
        if self.reward_fn is None:  # TaskFamily's own checks make this unreachable
            raise ValueError(f"family {self.name!r} has neither a task reward nor a reward_fn")
        return self.reward_fn

    def in_range(self, task: Params) -> bool:
        """True when every parameter of ``task`` lies in the training range."""
        return all(lo <= float(task[p]) <= hi for p, (lo, hi) in self.train_range.items())

    def env(self, task: Params, max_episode_steps: int | None = None) -> gym.Env:
        """A gymnasium env for ``task`` (a mapping of every parameter to its value).

        ``max_episode_steps`` shortens the family's horizon (quick budgets); it cannot extend it.
        """
        missing = [p for p in self.params if p not in task]
        if missing:
            raise ValueError(f"family {self.name!r}: task {dict(task)} lacks parameters {missing}")
        env = self.make_env(**{p: float(task[p]) for p in self.params})
        if max_episode_steps and max_episode_steps < self.max_episode_steps:
            env = gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)
        return env


# ----- fingerprint ------------------------------------------------------------------------
_FINGERPRINTS: dict[int, tuple[TaskFamily, str]] = {}  # id -> (family kept alive, digest)


def family_fingerprint(family: TaskFamily) -> str:
    """A sha256 of everything in ``family`` that can change a result (hex digits).

    It covers the parameters, the train and test tasks, the training range, the nominal task,
    the horizon, what varies, ``extra``, the observation and action spaces of the nominal env,
    and either the declared :attr:`TaskFamily.version` or the source of the family's code: the
    modules that define ``make_env``, ``reward_fn``, ``termination_fn``, ``task_reward_fn``,
    ``true_step`` and ``planning_bonus``
    and the modules they use from the same package or from the built-in families (this seam's
    own module is the framework's, covered by the stage versions). Stage keys hash it, so an
    edited reward, test task or range misses the cache. Computed once per family object.
    """
    cached = _FINGERPRINTS.get(id(family))
    if cached is not None and cached[0] is family:
        return cached[1]
    env = family.env(family.nominal)
    try:
        spaces = [_space_summary(env.observation_space), _space_summary(env.action_space)]
    finally:
        env.close()
    doc = {
        "params": list(family.params),
        "train_tasks": [_task(family, t) for t in family.train_tasks],
        "test_tasks": [_task(family, t) for t in family.test_tasks],
        "train_range": {p: [float(lo), float(hi)] for p, (lo, hi) in family.train_range.items()},
        "nominal": _task(family, family.nominal),
        "max_episode_steps": int(family.max_episode_steps),
        "varies": family.varies,
        "extra": family.extra,
        "spaces": spaces,
        "code": family.version if family.version is not None else _source_digest(family),
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=repr)
    digest = hashlib.sha256(text.encode()).hexdigest()
    _FINGERPRINTS[id(family)] = (family, digest)
    return digest


def _task(family: TaskFamily, task: Params) -> dict[str, float]:
    return {p: float(v) for p, v in task.items()}


def _space_summary(space: gym.Space[Any]) -> dict[str, Any]:
    """Type, shape, dtype and (for boxes) a digest of the bounds of ``space``."""
    out: dict[str, Any] = {"type": type(space).__name__, "shape": list(space.shape or ())}
    out["dtype"] = str(space.dtype) if space.dtype is not None else None
    if isinstance(space, gym.spaces.Box):
        bounds = np.concatenate([np.asarray(space.low).ravel(), np.asarray(space.high).ravel()])
        out["bounds"] = hashlib.sha256(bounds.astype(np.float64).tobytes()).hexdigest()
    elif isinstance(space, gym.spaces.Discrete):
        out |= {"n": int(space.n), "start": int(space.start)}
    else:
        out["repr"] = repr(space)
    return out


_BUILTIN = __name__.rsplit(".", 1)[0]  # pldmm_offline.families


def _source_digest(family: TaskFamily) -> str:
    """sha256 over the source of the modules that define the family's functions, and of the
    modules those use from their own top-level package or from the built-in families."""
    fns = [
        family.make_env,
        family.reward_fn,
        family.termination_fn,
        family.task_reward_fn,
        family.true_step,
        family.planning_bonus,
    ]
    starts = [m for m in (_module_of(fn) for fn in fns if fn is not None) if m is not None]
    roots = {_BUILTIN} | {m.__name__.split(".")[0] for m in starts if not _within(m, _BUILTIN)}
    seen: dict[str, types.ModuleType] = {}
    todo = list(starts)
    while todo:
        module = todo.pop()
        if module.__name__ in seen or module.__name__ == __name__:
            continue
        seen[module.__name__] = module
        for value in vars(module).values():
            used = value if isinstance(value, types.ModuleType) else _module_of(value)
            if used is not None and any(_within(used, r) for r in roots):
                todo.append(used)
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode() + b"\0" + _module_source(seen[name]).encode() + b"\0")
    for fn in fns:  # functions whose module has no source file (built in a REPL, exec'd)
        fn_module = None if fn is None else _module_of(fn)
        if fn is not None and (fn_module is None or not _has_source(fn_module)):
            h.update(_code_digest(_unwrap(fn)).encode())
    return h.hexdigest()


def _unwrap(obj):
    while isinstance(obj, functools.partial):
        obj = obj.func
    return obj


def _module_of(obj) -> types.ModuleType | None:
    """The module that defines ``obj`` (a function, class, partial or callable instance)."""
    obj = _unwrap(obj)
    if not (inspect.isfunction(obj) or inspect.isclass(obj) or inspect.ismethod(obj)):
        if not callable(obj) or isinstance(obj, types.BuiltinFunctionType):
            return None
        obj = type(obj)
    return sys.modules.get(getattr(obj, "__module__", None) or "")


def _within(module: types.ModuleType, root: str) -> bool:
    return module.__name__ == root or module.__name__.startswith(root + ".")


def _has_source(module: types.ModuleType) -> bool:
    return _module_source(module) != ""


def _module_source(module: types.ModuleType) -> str:
    """The module's source as it is on disk now ("" when it has none: its functions' code
    objects are hashed instead). Read afresh, not through ``linecache``."""
    file = getattr(module, "__file__", None)
    if file and file.endswith(".py"):
        try:
            with open(file, encoding="utf-8") as f:
                return f.read()
        except OSError:
            pass
    loader = getattr(module, "__loader__", None)
    try:
        return loader.get_source(module.__name__) or ""  # type: ignore[union-attr]
    except Exception:  # no loader, or one without sources
        return ""


def _code_digest(fn) -> str:
    """A digest of a function's bytecode, names and constants (recursively), for functions
    whose source is not available."""
    if not inspect.isfunction(fn) and callable(fn):
        fn = type(fn).__call__  # a callable instance: its class's method
    code = getattr(fn, "__code__", None)
    if code is None:
        return repr(fn)

    def walk(c: types.CodeType) -> list[Any]:
        consts = [walk(k) if isinstance(k, types.CodeType) else repr(k) for k in c.co_consts]
        return [c.co_code.hex(), list(c.co_names), list(c.co_varnames), consts]

    return hashlib.sha256(json.dumps(walk(code)).encode()).hexdigest()


_REGISTRY: dict[str, TaskFamily] = {}


def register_family(family: TaskFamily, *, replace: bool = False) -> TaskFamily:
    """Add ``family`` to the registry (and, if it has a ``gym_id``, to gymnasium's)."""
    if family.name in _REGISTRY and not replace:
        raise ValueError(f"a family named {family.name!r} is already registered")
    _REGISTRY[family.name] = family
    if family.gym_id is not None and (replace or family.gym_id not in gym.registry):
        gym.register(id=family.gym_id, entry_point=entry_point(family.make_env))
    return family


def entry_point(fn: Callable[..., gym.Env]) -> str | Callable[..., gym.Env]:
    """``"module:function"`` for a module-level function, else ``fn`` itself.

    A string entry point makes the env spec serializable, so a Minari dataset's
    ``recover_environment()`` can rebuild the parameterized env in a fresh process.
    """
    qualname = getattr(fn, "__qualname__", "")
    if "<" in qualname or not getattr(fn, "__module__", None):
        return fn
    return f"{fn.__module__}:{qualname}"


def family_of_gym_id(gym_id: str) -> TaskFamily:
    """The registered family whose env is registered as ``gym_id``."""
    for family in _REGISTRY.values():
        if family.gym_id == gym_id:
            return family
    raise UnknownFamilyError(f"no registered family has the gymnasium id {gym_id!r}")


def get_family(name: str) -> TaskFamily:
    """The registered family called ``name``; :class:`UnknownFamilyError` names the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise UnknownFamilyError(f"unknown family {name!r} (known: {known})") from None


def list_families() -> Sequence[TaskFamily]:
    """All registered families, sorted by name."""
    return [_REGISTRY[k] for k in sorted(_REGISTRY)]


def task_label(family: TaskFamily, task: Params) -> str:
    """A short human-readable label such as ``force=7.5``."""
    return ",".join(f"{p}={float(task[p]):g}" for p in family.params)


PLUGIN_GROUP = "pldmm.families"


def load_plugin_families(on_skip: Callable[[str], None] | None = None) -> list[str]:
    """Import every module in the ``pldmm.families`` entry-point group (which registers its
    families); return the names of the entry points loaded. Safe to call more than once.

    A plug-in that defines a bad family raises :class:`PluginError` naming it. A plug-in that
    fails to import for any other reason is skipped: ``on_skip`` gets one line saying so
    (default: a warning), and the built-in families stay usable."""
    import warnings
    from importlib.metadata import entry_points

    loaded = []
    for ep in entry_points(group=PLUGIN_GROUP):
        try:
            ep.load()
        except FamilyError as e:
            raise PluginError(f"plug-in {ep.name!r} ({ep.value}): {e}") from None
        except Exception as e:  # a broken plug-in must not break pldmm
            line = " ".join(f"{type(e).__name__}: {e}".split())
            message = f"plug-in {ep.name!r} ({ep.value}) failed to import and is skipped: {line}"
            if on_skip is None:
                warnings.warn(message, stacklevel=2)
            else:
                on_skip(message)
            continue
        loaded.append(ep.name)
    return loaded
