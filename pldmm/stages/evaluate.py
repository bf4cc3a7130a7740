"""The ``evaluate`` stage: §5.3's prediction error and §5.4's MPC return of every method on
every test task, on the same episodes, as units of work that a killed run resumes and a later
run with more methods or repeats reuses (:func:`method_units`)."""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
import torch

from pldmm.engine import stopping
from pldmm.engine.context import (
    StageContext,
    dataset_tasks,
    load_personalized,
    load_split,
    seed_for,
    shelf,
)
from pldmm.lake.store import ArtifactWriter
from pldmm.stages.adapt import adapt_tasks
from pldmm.stages.common import WorkUnits, planner_for
from pldmm.stages.data import load_behavior
from pldmm_offline.adaptation import Personalized
from pldmm_offline.behavior import BehaviorPolicy
from pldmm_offline.evaluation import (
    OnlineAdaptive,
    Summary,
    episode_returns,
    episode_seeds,
    prediction_errors,
)
from pldmm_offline.families.base import RewardFn
from pldmm_offline.planning import (
    Dynamics,
    EpisodeModels,
    KnownDynamics,
)


# ----- evaluate ---------------------------------------------------------------------------
def _errors_unit(pe, stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {
        "squared": pe.squared,  # (episodes, T, S) raw units, 0 past each episode's length
        "lengths": pe.lengths,
        "accumulated": pe.accumulated,  # what the row reports, summed while the episode ran
        "per_step": pe.per_step,
        **stats,  # obs_mean, obs_std of the training data: normalized = squared / obs_std²
    }


def _plan_fields(prefix: str, units: list[dict]) -> dict:
    per_repeat = np.array([u["returns"] for u in units])
    return {
        f"{prefix}_return": Summary.of(per_repeat.mean(axis=1)).to_dict(),
        f"{prefix}_returns": per_repeat.tolist(),
        f"{prefix}_nonfinite_candidates": sum(u["nonfinite_candidates"] for u in units),
    }


def _speed(units: list[dict]) -> dict:
    """Planning speed (for cost estimates; kept out of results.json, which is deterministic)."""
    seconds, actions = sum(u["seconds"] for u in units), sum(u["actions"] for u in units)
    return {"actions": actions, "seconds": seconds, "actions_per_s": actions / seconds}


class TestTask(NamedTuple):
    """A test task as evaluate walks them: its position (which seeds it gets), id, parameters."""

    position: int
    task_id: str
    params: dict


def plan_episodes(
    ctx: StageContext,
    units: WorkUnits,
    label: str,
    tasks: Sequence[TestTask],
    models: Sequence[Dynamics],
    rewards: Sequence[RewardFn | None],
    online: bool = False,
) -> list[list[dict]]:
    """§5.4's ``mpc_repeats`` × ``mpc_episodes`` real episodes of every test task in
    ``tasks``, one unit of work per task and repeat (``{task_id}/{label}-mpc-r{r}``); task j is
    planned with ``models[j]`` and scored with ``rewards[j]`` (None: the model's own reward).

    Seeds depend on the task and repeat only: every model planned in a task (PLDMM, the
    oracle, the ceiling) meets the same episodes. The (task, repeat) units not yet in the
    lake run in batches (issue 17): one planner call per time step for all their running
    episodes, each episode with its own task's members (:class:`EpisodeModels`) and true env,
    each (task, repeat) drawing with its own generator (``group_size`` episodes per group, see
    :class:`~pldmm_offline.planning.CEMPlanner`), so each repeat's returns are the ones it
    would give alone. The missing units run in batches of ``[evaluate] batch_units``, each
    committed when it ends, so a kill loses at most one batch. ``units`` is the method's own
    shelf (:func:`method_units`), so the units of another run of the same model and planner
    are used as they are. ``online``:
    the models adapt to the real transitions as the episodes go (CaDM); their units run one at
    a time, as the adaptation state is per batch. Returns the units per task."""
    cfg, fam = ctx.spec.evaluate, ctx.family
    n = cfg.mpc_episodes
    names = [[f"{t.task_id}/{label}-mpc-r{r}" for r in range(cfg.mpc_repeats)] for t in tasks]
    missing = [  # repeat-major: a batch holds one repeat of every task before the next
        (j, r)
        for r in range(cfg.mpc_repeats)
        for j in range(len(tasks))
        if not units.has(names[j][r])
    ]
    size = 1 if online else cfg.batch_units or len(missing)
    batches = [missing[i : i + size] for i in range(0, len(missing), size)]
    for b, batch in enumerate(batches):
        stopping.check(f"evaluate: {label}: MPC batch {b + 1}/{len(batches)}")  # a stop point
        owner = np.repeat([j for j, _ in batch], n)
        per_episode = EpisodeModels(models, torch.as_tensor(owner, device="cpu"), rewards)
        seeds = [seed_for(cfg.seed, tasks[j].position, 1, r) for j, r in batch]
        planner = planner_for(cfg, fam, per_episode, None, seeds, n, ctx.device)
        env_seeds = np.concatenate(
            [episode_seeds(seed_for(cfg.seed, tasks[j].position, 2, r), n) for j, r in batch]
        )
        t0 = time.perf_counter()
        returns = episode_returns(
            fam,
            [tasks[j].params for j in owner],
            planner.act,
            n * len(batch),
            env_seeds,
            cfg.max_episode_steps or None,
            cast(OnlineAdaptive, models[batch[0][0]]) if online else None,
            ctx.device,
        )
        seconds = time.perf_counter() - t0
        for g, (j, r) in enumerate(batch):  # the batch's time shared evenly among its units
            unit = {
                "returns": returns[g * n : (g + 1) * n].tolist(),
                "seconds": seconds / len(batch),
                "batched_repeats": len(batch),
                **planner.counters(g),
            }
            units.put(names[j][r], unit)
        ctx.reporter.log(
            f"evaluate: {label}: MPC batch {b + 1}/{len(batches)} ({len(batch)} units of "
            f"{len(batch) * n} episodes) committed in {seconds:.0f}s"
        )
    return [[units.json(unit, dict) for unit in task_names] for task_names in names]


def prediction_units(
    ctx: StageContext,
    units: Callable[[str], contextlib.AbstractContextManager[WorkUnits]],
    label: str,
    tasks: Sequence[TestTask],
    models: Sequence[Personalized],
    stats: dict[str, np.ndarray],
    behavior: BehaviorPolicy | None,
) -> list[tuple[dict, dict[str, Path]]]:
    """§5.3 of every test task in ``tasks`` with ``models[j]`` (random actions, and the
    behavior policy's where ``behavior``): one unit per task and action source
    (``{task_id}/{label}-errors-{source}``, on the shelf ``units(source)`` holds); the missing
    ones run as one batch (:func:`~pldmm_offline.evaluation.prediction_errors`), each task
    with the seeds it has alone. Returns per task its row fields and its stored error files
    (name in the artifact -> unit file)."""
    cfg, fam = ctx.spec.evaluate, ctx.family
    sources: dict[str, tuple[BehaviorPolicy | None, int]] = {"random": (None, 0)}
    if behavior is not None:
        sources["behavior"] = (behavior, 3)
    out: list[tuple[dict, dict[str, Path]]] = [({}, {}) for _ in tasks]
    for actions, (policy, salt) in sources.items():
        names = [f"{t.task_id}/{label}-errors-{actions}" for t in tasks]
        with units(actions) as shelved:
            missing = [j for j, name in enumerate(names) if not shelved.has(name, ".npz")]
            if missing:
                stopping.check(f"evaluate: {label}: prediction errors ({actions} actions)")
                errors = prediction_errors(
                    fam,
                    [tasks[j].params for j in missing],
                    [models[j] for j in missing],
                    cfg.prediction_repeats,
                    [seed_for(cfg.seed, tasks[j].position, salt) for j in missing],
                    cfg.max_episode_steps or None,
                    policy,
                )
                for j, pe in zip(missing, errors):
                    shelved.put_arrays(names[j], _errors_unit(pe, stats))
            paths = [shelved.arrays(name, dict) for name in names]  # sealed above or before
        suffix = "" if actions == "random" else "_behavior"
        for j, (t, path) in enumerate(zip(tasks, paths)):
            row, files = out[j]
            files[f"errors/{t.task_id}-{label}-{actions}.npz"] = path
            with np.load(path) as z:
                row[f"prediction_error{suffix}"] = Summary.of(z["accumulated"]).to_dict()
                row[f"prediction_error_per_step{suffix}"] = Summary.of(z["per_step"]).to_dict()
    return out


def evaluate_models(
    ctx: StageContext,
    method: EvaluatedMethod,
    tasks: Sequence[TestTask],
    stats: dict[str, np.ndarray],
    behavior: BehaviorPolicy | None,
) -> tuple[list[dict], dict[str, Path], dict[str, dict]]:
    """§5.3 prediction error and §5.4 MPC return of one method's personalized model in every
    test task (``models[j]`` in ``tasks[j]``): per task its row fields, the stored per-step
    errors (file name in the artifact -> unit file) and the planning speed.

    The seeds depend on the task only, so two models evaluated on one task see the same
    episodes and the same random actions (a paired comparison); all tasks run as one batch."""
    cfg, fam = ctx.spec.evaluate, ctx.family
    label, made_of, extra = method.label, method.made_of, method.settings
    models = [method.models[t.task_id] for t in tasks]

    def error_units(source: str) -> contextlib.AbstractContextManager[WorkUnits]:
        return method_units(
            ctx, "errors", (*made_of, *(["behavior"] * (source == "behavior"))), extra
        )

    done = prediction_units(ctx, error_units, label, tasks, models, stats, behavior)
    rows = [row for row, _ in done]
    files = {name: path for _, f in done for name, path in f.items()}
    speed: dict[str, dict] = {}
    if method.mpc:
        planned = [pm.for_planning(cfg.planning_precision) for pm in models]
        rewards = [  # None: the model's own reward
            None if pm.learns_reward else fam.reward_fn_for(t.params)
            for pm, t in zip(models, tasks)
        ]
        online = isinstance(planned[0], OnlineAdaptive)
        with method_units(ctx, "mpc", made_of, extra) as shelved:
            plans = plan_episodes(ctx, shelved, label, tasks, planned, rewards, online)
        for t, row, task_units in zip(tasks, rows, plans):
            row |= _plan_fields("mpc", task_units)
            speed[f"{t.task_id}-{label}"] = _speed(task_units)
    return rows, files, speed


class EvaluatedMethod(NamedTuple):
    """A method that evaluate runs: its row label, personalized model per test task id, whether
    it plans, the stages its models are made from and its own settings (what its units'
    identity holds besides [evaluate]'s, :func:`method_units`)."""

    label: str
    models: dict[str, Personalized]
    mpc: bool
    made_of: tuple[str, ...]
    settings: dict[str, Any]


# The settings in evaluate's key that decide no single unit: how many repeats there are, which
# methods run beside one, whether the ceiling runs, whether the behavior policy's errors are
# wanted (that source's units name the behavior policy themselves), the batch size.
_BESIDE_THE_UNITS = frozenset(
    {"mpc_repeats", "ceiling", "compare_unrefined", "oracle", "baselines", "behavior_errors"}
)
_OTHER_PART = {  # what one part's units never read
    "errors": frozenset(
        {
            "mpc_episodes",
            "candidates",
            "horizon",
            "elites",
            "iterations",
            "init_std",
            "smoothing",
            "warm_start",
            "planning_precision",
        }
    ),
    "mpc": frozenset({"prediction_repeats"}),
}


@contextlib.contextmanager
def method_units(
    ctx: StageContext, part: str, made_of: Sequence[str], settings: dict[str, Any]
) -> Iterator[WorkUnits]:
    """The shelf of one method's ``part`` units ("errors": §5.3, "mpc": §5.4) in the lake
    (:meth:`pldmm.lake.store.Lake.units`), held under its lease while the caller fills it.

    Its identity is what decides the numbers: evaluate's stage version, libraries and family;
    [evaluate]'s settings but those of :data:`_BESIDE_THE_UNITS` and of the other part; the
    method's ``settings``; and the manifest digests of the artifacts its models are made from
    (``made_of``: a rebuilt model is another identity, even under its old key). So a run that
    adds a method, grows ``mpc_repeats`` or changes only the planner (for the errors) reuses
    every unit it shares with an earlier run; ``--force`` redoes them."""
    config = ctx.keys["evaluate"].inputs["config"]
    drop = _BESIDE_THE_UNITS | _OTHER_PART[part]
    what = {
        "part": part,
        "config": {n: v for n, v in config.items() if n not in drop},
        "settings": settings,
    }
    with shelf(ctx, "evaluate", what, made_of) as area:
        yield WorkUnits(area)


def training_statistics(ctx: StageContext) -> dict[str, np.ndarray]:
    """Per-dimension mean and std of the training data's observations (the normalization of
    §5.3's normalized readings)."""
    obs = np.concatenate([d.obs for _, d in load_split(ctx, "train")]).astype(np.float64)
    return {"obs_mean": obs.mean(0), "obs_std": np.maximum(obs.std(0), 1e-6)}


def stage_evaluate(ctx: StageContext, w: ArtifactWriter) -> None:
    """§5.3 and §5.4 of every method on every test task; every task's errors and every
    repeat's episodes are a unit of work in the lake, so a long run resumes where it was killed
    (issue 11 item 8), and each method's units are shelved by what decides them
    (:func:`method_units`), so a later run that adds a method or repeats redoes none of them.
    Each method's missing units of all test tasks run as one batch (issue 17: one model call
    per step for all its episodes). The steps: the test tasks, the methods to evaluate
    (:func:`evaluated_methods`), each method's fields and files, the ceiling
    (:func:`ceiling_fields`), the result rows (:func:`result_rows`)."""
    cfg = ctx.spec.evaluate
    planning = cfg.mpc_episodes > 0  # 0: prediction error only
    tasks = test_tasks(ctx)
    stats = training_statistics(ctx)
    behavior = load_behavior(ctx)[0] if cfg.behavior_errors else None
    methods = evaluated_methods(ctx, planning)
    fields: dict[str, list[dict]] = {}
    files: dict[str, Path] = {}
    speed: dict[str, Any] = {}
    steps = len(methods) + (planning and cfg.ceiling)
    with ctx.reporter.bar(f"evaluate: {len(tasks)} test tasks x {steps} models", steps) as bar:
        for method in methods:
            fields[method.label], more, more_speed = evaluate_models(
                ctx, method, tasks, stats, behavior
            )
            files |= more
            speed |= more_speed
            bar.advance()
        if planning and cfg.ceiling:  # the same planner on the true dynamics
            fields["ceiling"], more_speed = ceiling_fields(ctx, tasks)
            speed |= more_speed
            bar.advance()
    results = result_rows(ctx, tasks, fields)
    for name, path in files.items():
        shutil.copyfile(path, w.file(name))
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": results, "planning_speed": speed}


def test_tasks(ctx: StageContext) -> list[TestTask]:
    """The test tasks in collect's order (their position decides their seeds)."""
    return [
        TestTask(i, t["task_id"], t["params"]) for i, t in enumerate(dataset_tasks(ctx, "test"))
    ]


def evaluated_methods(ctx: StageContext, planning: bool) -> list[EvaluatedMethod]:
    """PLDMM, then what the pipeline adds beside it on the same episodes: the unrefined
    latents (``[adapt] compare_unrefined``), the oracle (``[oracle]``), each ``[baselines]``
    method."""
    models = load_personalized(ctx)
    methods = [EvaluatedMethod("pldmm", models, planning, ("adapt",), {})]
    if ctx.spec.adapt.compare_unrefined:  # the same model and tasks, told apart by the label
        unrefined = load_personalized(ctx, refined=False)
        methods.append(EvaluatedMethod("unrefined", unrefined, planning, ("adapt",), {}))
    oracle = ctx.spec.oracle
    if oracle is not None:  # the oracle's "adaptation": z from the task's true parameters
        oracles = adapt_tasks(ctx, "oracle")[1]  # from the test tasks (collect) and adapt's seed
        own = {"oracle": oracle.to_dict(), "adapt_seed": ctx.spec.adapt.seed}
        made_of = ("oracle", "collect")
        methods.append(EvaluatedMethod("oracle", oracles, planning and oracle.mpc, made_of, own))
    baselines = ctx.spec.baselines
    if baselines is not None:  # the same seeds: the same episodes, actions, planner
        own = {k: v for k, v in baselines.to_dict().items() if k != "methods"}
        for c in ctx.spec.baseline_codes():
            pms = load_personalized(ctx, f"adapt:{c}")
            methods.append(
                EvaluatedMethod(c, pms, planning and baselines.mpc, (f"adapt:{c}",), own)
            )
    return methods


def ceiling_fields(ctx: StageContext, tasks: list[TestTask]) -> tuple[list[dict], dict]:
    """The same planner on the family's true dynamics: each task's ``ceiling_*`` fields, and
    the planning speed."""
    fam = ctx.family
    with method_units(ctx, "mpc", ("collect",), {}) as shelved:  # collect: the tasks
        done = plan_episodes(
            ctx,
            shelved,
            "ceiling",
            tasks,
            [KnownDynamics.of(fam, t.params) for t in tasks],
            [fam.reward_fn_for(t.params) for t in tasks],
        )
    speed = {f"{t.task_id}-ceiling": _speed(d) for t, d in zip(tasks, done)}
    return [_plan_fields("ceiling", d) for d in done], speed


def result_rows(
    ctx: StageContext, tasks: list[TestTask], fields: dict[str, list[dict]]
) -> list[dict[str, Any]]:
    """One row per test task: its parameters and PLDMM's fields, with each other method's
    under its own entry (``unrefined``, ``oracle``, ``baselines``) and the ceiling's beside."""
    entries = {t["task_id"]: t for t in dataset_tasks(ctx, "test")}
    results: list[dict[str, Any]] = []
    for j, t in enumerate(tasks):
        row = {
            "task_id": t.task_id,
            "params": t.params,
            "param": float(t.params[ctx.family.params[0]]),
            "in_range": entries[t.task_id]["in_range"],  # judged by collect against its training
            **fields["pldmm"][j],
        }
        if "unrefined" in fields:  # the encoder's latents, on the same episodes
            row["unrefined"] = fields["unrefined"][j]
        if "ceiling" in fields:
            row |= fields["ceiling"][j]
        if "oracle" in fields:
            row["oracle"] = fields["oracle"][j]
        if ctx.spec.baselines is not None:
            row["baselines"] = {c: fields[c][j] for c in ctx.spec.baseline_codes()}
        results.append(row)
    return results
