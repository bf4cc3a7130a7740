"""The stages of a PLDMM pipeline: each reads its upstream artifacts and commits one artifact.

behavior -> collect -> train [+ oracle] -> adapt -> evaluate [-> ppo, combo]
(DESIGN.md's data flow; paper §4, §5.3-5.4; the policy stages are in :mod:`.policy_stages`)

Each stage is a function ``(ctx, writer) -> None`` that writes files and metrics into the
artifact being committed; :func:`run_stage` wraps it with the cache (a hit does no work) and the
atomic commit of :class:`pldmm.lake.store.Lake`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import resource
import shutil
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from pldmm.engine.cache import OMRL_CODES, STAGES, plan
from pldmm.engine.context import (
    StageContext,
    StageOutcome,
    action_dim,
    dataset_tasks,
    load_model,
    load_personalized,
    load_split,
    seed_for,
    shelf,
    task_ids,
    task_vector,
)
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.provenance import provenance
from pldmm.engine.spec import OPTIONAL_SECTIONS, PipelineSpec
from pldmm.lake.publish import is_published
from pldmm.lake.store import SCHEMA_VERSION, ArtifactWriter, Lake
from pldmm.lake.tensors import load_pt
from pldmm.lake.transitions import read_task, write_any
from pldmm.lake.work import WorkArea
from pldmm.stages.drift import stage_drift
from pldmm.stages.policies import stage_combo, stage_omrl, stage_ppo
from pldmm_offline.adaptation import AdaptConfig, Personalized
from pldmm_offline.behavior import BehaviorPolicy, train_behavior
from pldmm_offline.collection import collect_replay, collect_task, epsilon_of
from pldmm_offline.data import Transitions
from pldmm_offline.device import DeviceError, generator_on, runtime_device, to_cpu
from pldmm_offline.evaluation import (
    EvaluateConfig,
    OnlineAdaptive,
    Summary,
    episode_returns,
    episode_seeds,
    prediction_errors,
)
from pldmm_offline.families import TaskFamily, task_label
from pldmm_offline.families.base import RewardFn
from pldmm_offline.methods.protocol import TaskLabels
from pldmm_offline.model import MetaModel
from pldmm_offline.planning import (
    CEMConfig,
    CEMPlanner,
    Dynamics,
    EpisodeModels,
    KnownDynamics,
    RandomShootingConfig,
    RandomShootingMPC,
)
from pldmm_offline.refine import TaskTrajectories, diagnose, fit_probe, refine_adapted
from pldmm_offline.training import Trainer

__all__ = [  # the loaders that callers of the stages use too
    "load_model",
    "load_personalized",
    "load_split",
    "make_context",
    "run_stage",
]


# ----- behavior ---------------------------------------------------------------------------
class _BarCallback(BaseCallback):
    def __init__(self, bar) -> None:
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps)
        return True


def _act_numpy(policy: Callable[[np.ndarray], np.ndarray]):
    return lambda obs, _episodes: torch.as_tensor(
        np.asarray(policy(obs.cpu().numpy())), device=obs.device
    )


def stage_behavior(ctx: StageContext, w: ArtifactWriter) -> None:
    cfg, fam = ctx.spec.behavior, ctx.family
    env = fam.env(fam.nominal)
    with ctx.reporter.bar(
        f"behavior: {cfg.algo} on {task_label(fam, fam.nominal)}", cfg.timesteps
    ) as bar:
        policy, target = train_behavior(
            env, cfg, callback=_BarCallback(bar), eval_env=fam.env(fam.nominal)
        )
    policy.save(w.file("policy.pt"))
    returns = episode_returns(
        fam, fam.nominal, _act_numpy(policy), cfg.eval_episodes, seed_for(cfg.seed, 1)
    )
    w.metrics = {"return_mean": float(returns.mean()), "return_std": float(returns.std())}
    if target:  # [behavior] target_return: where training stopped and what the checks saw
        w.metrics["target"] = target


def load_behavior(ctx: StageContext) -> tuple[BehaviorPolicy, dict]:
    art = ctx.upstream("behavior")
    fam = ctx.family
    state = load_pt(art.file("policy.pt"))
    policy = BehaviorPolicy.from_state_dict(state, fam.env(fam.nominal), ctx.spec.behavior)
    return policy, art.metrics


# ----- collect ----------------------------------------------------------------------------
def stage_collect(ctx: StageContext, w: ArtifactWriter) -> None:
    collect_data(ctx, w, "collect")


def collect_data(ctx: StageContext, w: ArtifactWriter, stage: str) -> None:
    """The collect stage ``stage``: the pipeline's, or a [baselines] method's own training
    tasks (``collect:CODE``), with the same data quality and behavior policy."""
    cfg, fam = ctx.spec.collect_config(stage), ctx.family
    replay = cfg.mode == "replay"
    behavior_metrics: dict[str, object]
    if replay:
        policy, behavior_metrics = None, {}
        behavior_info = {"mode": "replay", **ctx.spec.behavior.to_dict()}
    elif "behavior" not in ctx.keys:  # random data: every action is uniform
        policy, behavior_info = None, {"mode": "uniform random"}
    else:
        policy, behavior_metrics = load_behavior(ctx)
        behavior_info = {
            "key": ctx.keys["behavior"].key,
            "algo": ctx.spec.behavior.algo,
            "return_mean": behavior_metrics.get("return_mean"),
        }
    eps = epsilon_of(cfg.quality)
    provenance = {
        "family": fam.name,
        "quality": "replay" if replay else cfg.quality,
        "epsilon": None if replay else eps,
        "format": cfg.format,
        "seed": cfg.seed,
        "behavior": behavior_info,
        "schema_version": SCHEMA_VERSION,
        "versions": {lib: version(lib) for lib in ("pldmm-offline", "gymnasium", "torch")},
    }
    tasks, next_episode = [], 0
    task_set = ctx.spec.task_set(stage)
    all_tasks = task_ids(task_set)
    work = ctx.lake.work(ctx.keys[stage].kind, ctx.keys[stage].key)
    with ctx.reporter.bar(
        f"{stage}: {'replay' if replay else cfg.quality} in {len(all_tasks)} tasks", len(all_tasks)
    ) as bar:
        for i, (task_id, split, params) in enumerate(all_tasks):
            n = cfg.train_trajectories if split == "train" else cfg.test_trajectories
            # each task is a unit of work (pldmm.lake.work), kept until the commit: a killed job
            # resumes at the first missing task
            unit = work.unit(task_id)
            if unit is not None:
                data = Transitions(**read_task(unit, task_id)[0])
            else:
                seed = seed_for(cfg.seed, i)
                if replay:
                    data = collect_replay(fam, params, ctx.spec.behavior, n, seed, next_episode)
                else:
                    data = collect_task(fam, params, policy, n, eps, seed, next_episode)
                meta = {**provenance, "task_id": task_id, "split": split, "params": params}
                with work.write_unit(task_id) as tmp:
                    write_any(tmp, task_id, vars(data), meta, cfg.format)
                unit = work.unit(task_id)
                if unit is None:
                    raise PipelineError(f"{stage}: the unit of {task_id} vanished after its commit")
            next_episode += n
            shutil.copytree(unit / "transitions", w.path / "transitions", dirs_exist_ok=True)
            returns = np.bincount(np.unique(data.episode, return_inverse=True)[1], data.reward)
            tasks.append(
                {
                    "task_id": task_id,
                    "split": split,
                    "params": params,
                    "in_range": task_set.in_range(params),
                    "episodes": n,
                    "transitions": len(data),
                    "return_mean": float(returns.mean()),
                }
            )
            w.row_counts[task_id] = len(data)
            bar.advance()
    w.file("tasks.json").write_text(
        json.dumps({"provenance": provenance, "tasks": tasks}, indent=2)
    )
    w.metrics = {
        t["task_id"]: {"return_mean": t["return_mean"], "transitions": t["transitions"]}
        for t in tasks
    }


# ----- train and oracle -----------------------------------------------------------------
def fit_model(ctx: StageContext, w: ArtifactWriter, stage: str) -> None:
    """Train the model of ``stage``'s task-inference method on the training split (Algorithm
    1 for PLDMM) and write it into ``w``; resumes from the last checkpoint of an interrupted
    run of the same key."""
    fam, spec = ctx.family, ctx.spec
    run = spec.model_stage(stage)
    parts = load_split(ctx, "train", spec.collect_of(stage))
    data = Transitions.concat([d for _, d in parts])
    # per-row task labels, handed over only where the method needs them (PLDMM sees none)
    params = np.concatenate([np.tile(task_vector(fam, t["params"]), (len(d), 1)) for t, d in parts])
    index = np.concatenate([np.full(len(d), i) for i, (_, d) in enumerate(parts)])
    labels = TaskLabels.keep(run.method.needs, index, params)
    space = fam.env(fam.nominal).action_space
    model = run.method.build(data, action_dim(space), run.model, run.train.seed, labels)
    train_cfg = run.train
    trainer = Trainer(run.method, model, data, train_cfg, spec.device, labels)
    work = ctx.lake.work(ctx.keys[stage].kind, ctx.keys[stage].key)
    state = work.load_checkpoint("checkpoint", map_location=spec.device)
    if state is not None:
        trainer.load_state_dict(state)
        ctx.reporter.log(f"{stage}: resuming from checkpoint at step {trainer.step}")

    def save_checkpoint(t: Trainer) -> None:
        work.save_checkpoint("checkpoint", t.state_dict())  # a kill leaves the previous one

    start, t0 = trainer.step, time.perf_counter()
    with ctx.reporter.bar(f"{stage}: {run.method.title}", trainer.total_steps) as bar:
        bar.update(trainer.step)
        history = trainer.run(on_checkpoint=save_checkpoint, on_progress=lambda s, _: bar.update(s))
    elapsed = time.perf_counter() - t0
    torch.save(model.to("cpu").state_dict(), w.file("model.pt"))
    w.file("model.json").write_text(
        json.dumps(
            {
                "obs_dim": data.obs_dim,
                "action_dim": action_dim(space),
                "discrete": data.discrete,
                "config": run.model.to_dict(),
            },
            indent=2,
        )
    )
    w.file("history.json").write_text(json.dumps(history))
    w.row_counts["train_transitions"] = len(data)
    w.metrics = {
        "final": history[-1] if history else {},
        "steps_per_s": (trainer.step - start) / elapsed if elapsed > 0 else None,
    }


def stage_train(ctx: StageContext, w: ArtifactWriter) -> None:
    fit_model(ctx, w, "train")


def stage_oracle(ctx: StageContext, w: ArtifactWriter) -> None:
    """The oracle baseline: the same decoder trained with the true parameters as z."""
    fit_model(ctx, w, "oracle")


# ----- adapt ------------------------------------------------------------------------------
def adapt_tasks(
    ctx: StageContext, stage: str, refine: AdaptConfig | None = None
) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Personalized]]:
    """What the method of model stage ``stage`` fixes for every test task from the task's test
    trajectories (Algorithm 2 for PLDMM), and the personalized models that makes. With
    ``refine``, the latents are then refined on all K trajectories (``z``), the encoder's kept
    beside them (``z_encoder``; :mod:`~pldmm_offline.refine`)."""
    method, model = load_model(ctx, stage)
    adapted, personalized = {}, {}
    for i, (task, data) in enumerate(load_split(ctx, "test")):
        rng = np.random.default_rng(seed_for(ctx.spec.adapt.seed, i))
        tid, params = task["task_id"], task_vector(ctx.family, task["params"])
        adapted[tid] = method.adapt(model, data, rng, params)
        if refine is not None:
            adapted[tid] = refine_adapted(model, adapted[tid], data, refine)
        personalized[tid] = method.personalize(model, adapted[tid])
    return adapted, personalized


def adapt_model(ctx: StageContext, w: ArtifactWriter, stage: str) -> None:
    """The adapt stage ``stage`` (``adapt``, or a baseline's ``adapt:CODE``). The pipeline's own
    method (``adapt``) gets the optional refinement of its latents (``[adapt] refine_steps``) and
    the task-inference diagnostic in its metrics; a baseline keeps its own adaptation."""
    own = stage == "adapt"
    model_stage = ctx.spec.adapted_from(stage)
    adapted, personalized = adapt_tasks(ctx, model_stage, refine=ctx.spec.adapt if own else None)
    torch.save(to_cpu(adapted), w.file("latents.pt"))  # the lake's tensors are the CPU's
    w.metrics = {tid: {"members": pm.num_members} for tid, pm in personalized.items()}
    if own:
        w.metrics["task_inference"] = task_inference(ctx, model_stage)


def task_inference(ctx: StageContext, stage: str) -> dict:
    """:func:`~pldmm_offline.refine.diagnose` for the model of ``stage`` on the test tasks,
    with the linear probe fitted on the training trajectories (single-parameter families)."""
    cfg, fam = ctx.spec.adapt, ctx.family
    method, model = load_model(ctx, stage)

    def infer(data: Transitions, seed: int, params: np.ndarray) -> torch.Tensor:
        return method.adapt(model, data, np.random.default_rng(seed), params)["z"]

    tasks = [  # the diagnostic's contexts are drawn apart from the stored latents'
        TaskTrajectories(
            t["task_id"], d, t["in_range"], task_vector(fam, t["params"]), seed_for(cfg.seed, i, 1)
        )
        for i, (t, d) in enumerate(load_split(ctx, "test"))
    ]
    probe = None
    if len(fam.params) == 1:  # the probe reads a single parameter
        train = [(task_vector(fam, t["params"]), d) for t, d in load_split(ctx, "train")]
        probe = fit_probe(infer, train, contexts=4, seed=seed_for(cfg.seed, 2))
    return diagnose(cast(MetaModel, model), infer, tasks, cfg, probe)


def stage_adapt(ctx: StageContext, w: ArtifactWriter) -> None:
    adapt_model(ctx, w, "adapt")


# ----- evaluate ---------------------------------------------------------------------------
def planner_for(
    cfg: EvaluateConfig,
    fam: TaskFamily,
    model: Dynamics | EpisodeModels,
    reward_fn: RewardFn | None,
    seed: int | Sequence[int],
    group_size: int = 0,
    device: torch.device | str = "cpu",
) -> RandomShootingMPC | CEMPlanner:
    """PerSim's planners (§4.3, §5.4) under ``[evaluate]`` ``cfg``: random shooting for
    discrete action spaces, CEM for boxes; zero ``candidates``/``horizon`` leave the planner's
    own default. ``reward_fn=None`` plans with the model's own reward (a reward-varying model;
    an :class:`EpisodeModels` brings each episode's reward and ignores ``reward_fn``);
    ``model`` is planned as given (a caller wanting ``planning_precision`` passes
    ``pm.for_planning(...)``). A list of seeds plans that many groups of ``group_size``
    episodes at once, each group drawing as a planner of its seed alone would. The planner
    draws and plans on ``device``, where ``model`` must be."""
    space = fam.env(fam.nominal).action_space
    generator: torch.Generator | list[torch.Generator]
    if isinstance(seed, int):
        generator = generator_on(device, seed)
    else:
        generator = [generator_on(device, int(s)) for s in seed]
    sizes: dict[str, Any] = {
        k: v for k, v in (("candidates", cfg.candidates), ("horizon", cfg.horizon)) if v
    }
    bonus = fam.planning_bonus
    if isinstance(space, gym.spaces.Discrete):
        rs = dataclasses.replace(RandomShootingConfig(warm_start=cfg.warm_start), **sizes)
        return RandomShootingMPC(
            model, reward_fn, fam.termination_fn, int(space.n), rs, generator, bonus, group_size
        )
    cem = CEMConfig(
        elites=cfg.elites,
        iterations=cfg.iterations,
        init_std=cfg.init_std,
        smoothing=cfg.smoothing,
        warm_start=cfg.warm_start,
    )
    cem = dataclasses.replace(cem, **sizes)
    assert isinstance(space, gym.spaces.Box)
    low, high = (torch.as_tensor(b, device=device) for b in (space.low, space.high))
    return CEMPlanner(
        model, reward_fn, fam.termination_fn, low, high, cem, generator, bonus, group_size
    )


class WorkUnits:
    """Finished pieces of a stage's work, kept in the lake's scratch space until the commit.

    Each unit is one sealed file (:meth:`pldmm.lake.work.WorkArea.file_unit`: written whole under a
    unique name, hashed, renamed), so a killed run resumes at the first missing unit:
    evaluate's units are one test task's prediction errors and one repeat of its MPC episodes.
    The value is computed only when the unit is missing.
    """

    def __init__(self, work: WorkArea) -> None:
        self.work = work

    def has(self, name: str, suffix: str = ".json") -> bool:
        """Whether the unit ``name`` (a JSON unit, or ``suffix`` ``.npz``) is finished and
        matches its seal."""
        return self.work.ready_file_unit(f"{name}{suffix}") is not None

    def put(self, name: str, value: dict) -> None:
        """Write the JSON unit ``name`` whole."""
        self.work.put_file_unit(f"{name}.json", lambda p: p.write_text(json.dumps(value)))

    def put_arrays(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Write the ``.npz`` unit ``name`` whole."""
        self.work.put_file_unit(f"{name}.npz", lambda p: write_npz(p, arrays))

    def json(self, name: str, compute: Callable[[], dict]) -> dict:
        path = self.work.file_unit(f"{name}.json", lambda p: p.write_text(json.dumps(compute())))
        return json.loads(path.read_text())

    def arrays(self, name: str, compute: Callable[[], dict[str, np.ndarray]]) -> Path:
        return self.work.file_unit(f"{name}.npz", lambda p: write_npz(p, compute()))


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A compressed ``.npz`` that ``np.load`` reads, with fixed entry dates, so the same arrays
    give the same bytes (``np.savez_compressed`` stamps each entry with the current time)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w") as f:
                np.lib.format.write_array(f, np.asarray(value), allow_pickle=False)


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
    per step for all its episodes)."""
    fam, cfg = ctx.family, ctx.spec.evaluate
    models = load_personalized(ctx)
    # the encoder's latents on the same episodes: the refinement's gain as a paired measurement
    unrefined = load_personalized(ctx, refined=False) if ctx.spec.adapt.compare_unrefined else {}
    oracle = ctx.spec.oracle
    planning = cfg.mpc_episodes > 0  # 0: prediction error only
    stats = training_statistics(ctx)
    behavior = load_behavior(ctx)[0] if cfg.behavior_errors else None
    baselines = ctx.spec.baselines
    tasks = [
        TestTask(i, t["task_id"], t["params"]) for i, t in enumerate(dataset_tasks(ctx, "test"))
    ]
    entries = {t["task_id"]: t for t in dataset_tasks(ctx, "test")}
    methods = [EvaluatedMethod("pldmm", models, planning, ("adapt",), {})]
    if unrefined:  # the same model and tasks: its units are told apart by their label
        methods.append(EvaluatedMethod("unrefined", unrefined, planning, ("adapt",), {}))
    if oracle is not None:  # the oracle's "adaptation": z from the task's true parameters
        oracles = adapt_tasks(ctx, "oracle")[1]  # from the test tasks (collect) and adapt's seed
        own = {"oracle": oracle.to_dict(), "adapt_seed": ctx.spec.adapt.seed}
        made_of = ("oracle", "collect")
        methods.append(EvaluatedMethod("oracle", oracles, planning and oracle.mpc, made_of, own))
    if baselines is not None:  # the same seeds: the same episodes, actions, planner
        own = {k: v for k, v in baselines.to_dict().items() if k != "methods"}
        for c in ctx.spec.baseline_codes():
            pms = load_personalized(ctx, f"adapt:{c}")
            methods.append(
                EvaluatedMethod(c, pms, planning and baselines.mpc, (f"adapt:{c}",), own)
            )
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
            with method_units(ctx, "mpc", ("collect",), {}) as shelved:  # collect: the tasks
                done = plan_episodes(
                    ctx,
                    shelved,
                    "ceiling",
                    tasks,
                    [KnownDynamics.of(fam, t.params) for t in tasks],
                    [fam.reward_fn_for(t.params) for t in tasks],
                )
            fields["ceiling"] = [_plan_fields("ceiling", d) for d in done]
            speed |= {f"{t.task_id}-ceiling": _speed(d) for t, d in zip(tasks, done)}
            bar.advance()
    results: list[dict[str, Any]] = []
    for j, t in enumerate(tasks):
        row = {
            "task_id": t.task_id,
            "params": t.params,
            "param": float(t.params[fam.params[0]]),
            "in_range": entries[t.task_id]["in_range"],  # judged by collect against its training
            **fields["pldmm"][j],
        }
        if "unrefined" in fields:  # the encoder's latents, on the same episodes
            row["unrefined"] = fields["unrefined"][j]
        if "ceiling" in fields:
            row |= fields["ceiling"][j]
        if "oracle" in fields:
            row["oracle"] = fields["oracle"][j]
        if baselines is not None:
            row["baselines"] = {c: fields[c][j] for c in ctx.spec.baseline_codes()}
        results.append(row)
    for name, path in files.items():
        shutil.copyfile(path, w.file(name))
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": results, "planning_speed": speed}


STAGE_FUNCTIONS: dict[str, Callable[[StageContext, ArtifactWriter], None]] = {
    "behavior": stage_behavior,
    "collect": stage_collect,
    "train": stage_train,
    "oracle": stage_oracle,
    "adapt": stage_adapt,
    "evaluate": stage_evaluate,
    "ppo": stage_ppo,
    "combo": stage_combo,
    "drift": stage_drift,
    **{code: functools.partial(stage_omrl, code) for code in OMRL_CODES},
}
assert tuple(STAGE_FUNCTIONS) == STAGES
# the stages that run once per [baselines] method, named STAGE:CODE (e.g. train:mlp)
METHOD_STAGES: dict[str, Callable[[StageContext, ArtifactWriter, str], None]] = {
    "collect": collect_data,  # for a method that needs its own training data (PerSim)
    "train": fit_model,
    "adapt": adapt_model,
}


def check_stage(name: str) -> str:
    base, sep, code = name.partition(":")
    if (base not in METHOD_STAGES or not code) if sep else name not in STAGE_FUNCTIONS:
        stages = [*STAGES, *(f"{s}:CODE" for s in METHOD_STAGES)]
        raise PipelineError(f"unknown stage {name!r} (stages: {', '.join(stages)})")
    return name


def stage_function(name: str) -> Callable[[StageContext, ArtifactWriter], None]:
    base, sep, _ = check_stage(name).partition(":")
    if not sep:
        return STAGE_FUNCTIONS[name]
    return lambda ctx, w: METHOD_STAGES[base](ctx, w, name)


def run_stage(ctx: StageContext, stage: str, force: bool = False) -> StageOutcome:
    """Run ``stage`` unless its artifact is cached (or ``force``); commit it atomically."""
    check_stage(stage)
    if stage not in ctx.keys:
        why = (
            f"add {stage.partition(':')[2]!r} to [baselines] methods"
            if ":" in stage
            else f"add a [{stage}] table to the pipeline file"
            if stage in OPTIONAL_SECTIONS
            else f"it trains on the imported dataset {ctx.spec.dataset}"
            if ctx.spec.dataset is not None
            else "random data needs no behavior policy"
        )
        raise PipelineError(f"stage {stage!r} does not run in this pipeline: {why}")
    k = ctx.keys[stage]
    if k.inputs.get("stage") == "import":
        ctx.upstream(stage)  # an imported dataset is never rebuilt: it must be in the lake
        return StageOutcome(stage, k.key, True, 0.0)
    if ctx.lake.exists(k.kind, k.key) and not force:
        return StageOutcome(stage, k.key, True, 0.0)
    upstream = ctx.upstream_digests(stage)  # fail early and clearly, before any work
    t0, cpu0, started = time.perf_counter(), time.process_time(), time.time()
    # one writer per key (pldmm.lake.lease): a second run of this key waits, then finds it cached
    with ctx.lake.lease(k.kind, k.key, on_wait=ctx.reporter.log):
        if ctx.lake.exists(k.kind, k.key) and not force:
            return StageOutcome(stage, k.key, True, time.perf_counter() - t0)
        # scratch state of a killed run (a checkpoint, finished units): this run does less
        resumed = ctx.lake.has_work(k.kind, k.key)
        with ctx.lake.commit(k.kind, k.key, k.inputs, replace=force, upstream=upstream) as w:
            if force:  # a stage that reuses shelved units redoes them (context.shelf)
                ctx.forced.add(stage)
            ctx.reused = False
            try:
                stage_function(stage)(ctx, w)
            finally:
                ctx.forced.discard(stage)
            w.timing = {  # what `pldmm sweep plan` learns its cost estimates from
                "seconds": round(time.perf_counter() - t0, 3),
                "cpu_seconds": round(time.process_time() - cpu0, 3),
                # part of the work was done before (resumed, or units from a shelf): the time
                # is not the whole stage's, so the estimator does not learn a rate from it
                "partial": resumed or ctx.reused,
                "threads": torch.get_num_threads(),
                # peak resident memory of this process up to the stage's end (getrusage: KiB
                # on Linux); the stage's own peak when it ran alone in its process (a sweep
                # worker), else an upper bound. Kept with the timings: it varies run to run.
                "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            }
            w.provenance = provenance(ctx.device, started, ctx.spec.name)
    ctx.read.pop(f"{k.kind}/{k.key}", None)  # a forced redo replaced what was read before
    return StageOutcome(stage, k.key, False, time.perf_counter() - t0)


def make_context(lake: Lake, spec: PipelineSpec, reporter: Reporter) -> StageContext:
    """The context every stage runs in (the CLI's stage commands, ``pldmm run``, the API and
    sweep workers all build it here). ``[pipeline] device`` is checked here, once for every
    stage and before any of them runs: a device this machine lacks is one line of bad input."""
    if is_published(lake):
        raise PipelineError(
            f"{lake.root} is a published lake (its large payloads are left out): run stages in "
            "a working lake, after `pldmm lake restore --from ... --lake LAKE` if you want its "
            "artifacts there"
        )
    try:
        runtime_device(spec.device)
    except DeviceError as e:
        raise PipelineError(f"[pipeline].device {e}") from None
    return StageContext(lake, spec, plan(spec), reporter)
