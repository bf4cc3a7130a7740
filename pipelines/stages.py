"""The stages of a PLDMM pipeline: each reads its upstream artifacts and commits one artifact.

behavior -> collect -> train -> adapt -> evaluate  (DESIGN.md's data flow; paper §4, §5.3-5.4)

Each stage is a function ``(ctx, writer) -> None`` that writes files and metrics into the
artifact being committed; :func:`run_stage` wraps it with the cache (a hit does no work) and the
atomic commit of :class:`lake.store.Lake`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import version

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from lake.errors import LakeError, MissingArtifactError
from lake.store import SCHEMA_VERSION, ArtifactWriter, Lake
from lake.transitions import read_task, write_any
from pldmm_offline.adaptation import PersonalizedModel, adapt
from pldmm_offline.behavior import BehaviorPolicy, train_behavior
from pldmm_offline.collection import collect_replay, collect_task, epsilon_of
from pldmm_offline.combo import COMBO, train_combo
from pldmm_offline.combo import Batch as ComboBatch
from pldmm_offline.data import DataError, Transitions
from pldmm_offline.evaluation import Summary, episode_returns, mpc_return, prediction_error
from pldmm_offline.families import TaskFamily, get_family, task_label
from pldmm_offline.model import MetaModel, MetaModelConfig
from pldmm_offline.planning import CEMConfig, CEMPlanner, RandomShootingConfig, RandomShootingMPC
from pldmm_offline.ppo import policy_act, train_ppo_in_model
from pldmm_offline.training import Trainer, build_model

from .cache import STAGES, StageKey, plan
from .errors import PipelineError
from .progress import Reporter
from .spec import PipelineSpec


@dataclass
class StageContext:
    lake: Lake
    spec: PipelineSpec
    keys: dict[str, StageKey]
    reporter: Reporter

    @property
    def family(self) -> TaskFamily:
        return get_family(self.spec.family)

    def upstream(self, stage: str):
        """The committed artifact of ``stage``; a clear error if it has not been run."""
        k = self.keys[stage]
        try:
            art = self.lake.get(k.kind, k.key)
        except MissingArtifactError:
            if k.inputs.get("stage") == "import":
                hint = "bring it in with `pldmm lake import`"
            else:
                hint = f"run `pldmm {stage}` or `pldmm run` first"
            raise MissingArtifactError(
                f"missing upstream artifact: stage {stage!r} ({k.kind}/{k.key}) is not in the "
                f"lake; {hint}"
            ) from None
        problems = self.lake.verify_local([art])  # the copy the stage is about to read
        if problems:
            raise LakeError(
                f"upstream artifact {k.kind}/{k.key} is damaged ({problems[0]}); "
                "`pldmm lake verify` lists every problem"
            )
        return art


@dataclass(frozen=True)
class StageOutcome:
    stage: str
    key: str
    cached: bool
    seconds: float


def task_ids(family: TaskFamily) -> list[tuple[str, str, dict]]:
    """``(task_id, split, params)`` of every train and test task, in order."""
    out = [(f"train-{i:02d}", "train", dict(t)) for i, t in enumerate(family.train_tasks)]
    out += [(f"test-{i:02d}", "test", dict(t)) for i, t in enumerate(family.test_tasks)]
    return out


def _seed(base: int, *salt: int) -> int:
    return int(np.random.SeedSequence([base, *salt]).generate_state(1)[0])


# ----- behavior ---------------------------------------------------------------------------
class _BarCallback(BaseCallback):
    def __init__(self, bar) -> None:
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps)
        return True


def _act_numpy(policy: Callable[[np.ndarray], np.ndarray]):
    return lambda obs: torch.as_tensor(np.asarray(policy(obs.numpy())))


def stage_behavior(ctx: StageContext, w: ArtifactWriter) -> None:
    cfg, fam = ctx.spec.behavior, ctx.family
    env = fam.env(fam.nominal)
    with ctx.reporter.bar(
        f"behavior: {cfg.algo} on {task_label(fam, fam.nominal)}", cfg.timesteps
    ) as bar:
        policy = train_behavior(env, cfg, callback=_BarCallback(bar))
    policy.save(w.file("policy.pt"))
    returns = episode_returns(
        fam, fam.nominal, _act_numpy(policy), cfg.eval_episodes, _seed(cfg.seed, 1)
    )
    w.metrics = {"return_mean": float(returns.mean()), "return_std": float(returns.std())}


def load_behavior(ctx: StageContext) -> tuple[BehaviorPolicy, dict]:
    art = ctx.upstream("behavior")
    fam = ctx.family
    policy = BehaviorPolicy.load(art.file("policy.pt"), fam.env(fam.nominal), ctx.spec.behavior)
    return policy, art.metrics


# ----- collect ----------------------------------------------------------------------------
def stage_collect(ctx: StageContext, w: ArtifactWriter) -> None:
    cfg, fam = ctx.spec.collect, ctx.family
    replay = cfg.mode == "replay"
    if replay:
        policy, behavior_metrics = None, {}
        behavior_info = {"mode": "replay", **ctx.spec.behavior.to_dict()}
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
    all_tasks = task_ids(fam)
    units = ctx.lake.work_dir(ctx.keys["collect"].kind, ctx.keys["collect"].key)
    with ctx.reporter.bar(
        f"collect: {'replay' if replay else cfg.quality} in {len(all_tasks)} tasks", len(all_tasks)
    ) as bar:
        for i, (task_id, split, params) in enumerate(all_tasks):
            n = cfg.train_trajectories if split == "train" else cfg.test_trajectories
            # each task is a unit of work, kept until the commit: a killed job resumes at the
            # first missing task
            unit = units / task_id
            if unit.is_dir():
                data = Transitions(**read_task(unit, task_id)[0])
            else:
                seed = _seed(cfg.seed, i)
                if replay:
                    data = collect_replay(fam, params, ctx.spec.behavior, n, seed, next_episode)
                else:
                    data = collect_task(fam, params, policy, n, eps, seed, next_episode)
                meta = {**provenance, "task_id": task_id, "split": split, "params": params}
                tmp = units / f".tmp-{task_id}"
                shutil.rmtree(tmp, ignore_errors=True)
                write_any(tmp, task_id, vars(data), meta, cfg.format)
                os.rename(tmp, unit)
            next_episode += n
            shutil.copytree(unit / "transitions", w.path / "transitions", dirs_exist_ok=True)
            returns = np.bincount(np.unique(data.episode, return_inverse=True)[1], data.reward)
            tasks.append(
                {
                    "task_id": task_id,
                    "split": split,
                    "params": params,
                    "in_range": fam.in_range(params),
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


def dataset_tasks(ctx: StageContext, split: str) -> list[dict]:
    """The task entries (task_id, split, params, ...) of ``split`` in the dataset's tasks.json."""
    art = ctx.upstream("collect")
    tasks = json.loads(art.file("tasks.json").read_text())["tasks"]
    return [t for t in tasks if t["split"] == split]


def load_split(ctx: StageContext, split: str) -> list[tuple[dict, Transitions]]:
    """``(task entry, validated Transitions)`` of every task of ``split`` in the dataset."""
    path = ctx.upstream("collect").path
    out = []
    for t in dataset_tasks(ctx, split):
        cols, _ = read_task(path, t["task_id"])
        try:
            out.append((t, Transitions(**cols).validate()))
        except DataError as e:
            raise DataError(f"task {t['task_id']!r}: {e}") from None
    if not out:
        raise DataError(f"the dataset has no {split} tasks")
    return out


def task_vector(family: TaskFamily, params: dict) -> np.ndarray:
    """A task's parameters as a float32 vector in the family's parameter order."""
    return np.array([float(params[p]) for p in family.params], np.float32)


def action_dim(space: gym.Space) -> int:
    return int(space.n) if isinstance(space, gym.spaces.Discrete) else int(np.prod(space.shape))


# ----- train ------------------------------------------------------------------------------
def stage_train(ctx: StageContext, w: ArtifactWriter) -> None:
    fam, spec = ctx.family, ctx.spec
    parts = load_split(ctx, "train")
    data = Transitions.concat([d for _, d in parts])
    # per-row true task parameters, for the oracle only (PLDMM never sees them)
    params = np.concatenate([np.tile(task_vector(fam, t["params"]), (len(d), 1)) for t, d in parts])
    task_params = params if spec.model.encoder == "oracle" else None
    # per-row training-task index, for the onehot and supervised baselines only
    index = np.concatenate([np.full(len(d), i) for i, (_, d) in enumerate(parts)])
    task_index = index if spec.model.encoder in ("onehot", "supervised") else None
    space = fam.env(fam.nominal).action_space
    model = build_model(
        data,
        action_dim(space),
        spec.model,
        seed=spec.train.seed,
        task_params=task_params,
        task_index=task_index,
    )
    trainer = Trainer(
        model, data, spec.train, spec.device, task_params=task_params, task_index=task_index
    )
    ckpt = ctx.lake.work_dir(ctx.keys["train"].kind, ctx.keys["train"].key) / "checkpoint.pt"
    if ckpt.is_file():
        trainer.load_state_dict(torch.load(ckpt, weights_only=True, map_location=spec.device))
        ctx.reporter.log(f"train: resuming from checkpoint at step {trainer.step}")

    def save_checkpoint(t: Trainer) -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save(t.state_dict(), tmp)
        os.replace(tmp, ckpt)  # a kill mid-save leaves the previous checkpoint intact

    start, t0 = trainer.step, time.perf_counter()
    with ctx.reporter.bar("train: meta-model", spec.train.steps) as bar:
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
                "config": spec.model.to_dict(),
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


def load_model(ctx: StageContext) -> MetaModel:
    art = ctx.upstream("train")
    info = json.loads(art.file("model.json").read_text())
    model = MetaModel(
        info["obs_dim"], info["action_dim"], info["discrete"], MetaModelConfig(**info["config"])
    )
    model.load_state_dict(torch.load(art.file("model.pt"), weights_only=True, map_location="cpu"))
    return model.eval()


# ----- adapt ------------------------------------------------------------------------------
def stage_adapt(ctx: StageContext, w: ArtifactWriter) -> None:
    model = load_model(ctx)
    latents = {}
    for i, (task, data) in enumerate(load_split(ctx, "test")):
        rng = np.random.default_rng(_seed(ctx.spec.adapt.seed, i))
        pm = adapt(model, data, rng, task_vector(ctx.family, task["params"]))
        latents[task["task_id"]] = {"z": pm.z, "initial_states": pm.initial_states}
    torch.save(latents, w.file("latents.pt"))
    w.metrics = {tid: {"members": int(v["z"].shape[0])} for tid, v in latents.items()}


def load_personalized(ctx: StageContext) -> dict[str, PersonalizedModel]:
    model = load_model(ctx)
    latents = torch.load(ctx.upstream("adapt").file("latents.pt"), weights_only=True)
    return {
        tid: PersonalizedModel(model, v["z"], v["initial_states"]) for tid, v in latents.items()
    }


# ----- evaluate ---------------------------------------------------------------------------
def make_planner(ctx: StageContext, pm: PersonalizedModel, params: dict, seed: int):
    """Random shooting for discrete action spaces, CEM for boxes (§4.3)."""
    cfg, fam = ctx.spec.evaluate, ctx.family
    space = fam.env(fam.nominal).action_space
    pm = pm.for_planning(cfg.planning_precision)
    generator = torch.Generator().manual_seed(seed)
    reward_fn = None if pm.learns_reward else fam.reward_fn_for(params)  # None: the model's
    if isinstance(space, gym.spaces.Discrete):
        rs = RandomShootingConfig(cfg.candidates, cfg.horizon)
        return RandomShootingMPC(pm, reward_fn, fam.termination_fn, int(space.n), rs, generator)
    cem = CEMConfig(cfg.candidates, cfg.horizon, cfg.elites, cfg.iterations, cfg.smoothing)
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    return CEMPlanner(pm, reward_fn, fam.termination_fn, low, high, cem, generator)


def stage_evaluate(ctx: StageContext, w: ArtifactWriter) -> None:
    cfg, fam = ctx.spec.evaluate, ctx.family
    models = load_personalized(ctx)
    tasks = {t["task_id"]: t["params"] for t in dataset_tasks(ctx, "test")}
    results = []
    with ctx.reporter.bar(f"evaluate: {len(tasks)} test tasks", len(tasks)) as bar:
        for i, (tid, params) in enumerate(tasks.items()):
            pm = models[tid]
            steps = cfg.max_episode_steps or None
            pe = prediction_error(
                fam, params, pm, cfg.prediction_repeats, _seed(cfg.seed, i, 0), steps
            )
            planner = make_planner(ctx, pm, params, _seed(cfg.seed, i, 1))
            ret, per_repeat = mpc_return(
                fam,
                params,
                planner.act,
                cfg.mpc_episodes,
                cfg.mpc_repeats,
                _seed(cfg.seed, i, 2),
                steps,
            )
            results.append(
                {
                    "task_id": tid,
                    "params": params,
                    "param": float(params[fam.params[0]]),
                    "in_range": fam.in_range(params),
                    "prediction_error": Summary.of(pe.accumulated).to_dict(),
                    "prediction_error_per_step": Summary.of(pe.per_step).to_dict(),
                    "mpc_return": ret.to_dict(),
                    "mpc_returns": per_repeat.tolist(),
                }
            )
            bar.advance()
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": results}


# ----- ppo --------------------------------------------------------------------------------
def stage_ppo(ctx: StageContext, w: ArtifactWriter) -> None:
    """PPO inside each test task's personalized model, evaluated in the true test env (§5.4)."""
    cfg, fam = ctx.spec.ppo, ctx.family
    models = load_personalized(ctx)
    tasks = dataset_tasks(ctx, "test")
    results = []
    for i, t in enumerate(tasks):
        tid, params = t["task_id"], t["params"]
        run_cfg = dataclasses.replace(cfg, seed=_seed(cfg.seed, i))
        with ctx.reporter.bar(f"ppo: {tid} in the model", cfg.timesteps) as bar:
            agent, curve = train_ppo_in_model(models[tid], fam, params, run_cfg, bar.update)
        torch.save(agent.policy.state_dict(), w.file(f"ppo-{tid}.pt"))
        ret, per_repeat = mpc_return(
            fam,
            params,
            policy_act(agent),
            cfg.eval_episodes,
            cfg.eval_repeats,
            _seed(cfg.seed, i, 2),
            ctx.spec.evaluate.max_episode_steps or None,
        )
        results.append(
            {
                "task_id": tid,
                "params": params,
                "ppo_return": ret.to_dict(),
                "ppo_returns": per_repeat.tolist(),
                "learning_curve": curve,
            }
        )
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": [{k: r[k] for k in ("task_id", "ppo_return")} for r in results]}


# ----- combo ------------------------------------------------------------------------------
def task_reward(fam: TaskFamily, pm: PersonalizedModel, params: dict):
    """The reward a policy optimizes for a test task: the model's inferred reward when the
    reward is what varies (§5.1.2), else the task's known reward (the paper's setting, §5.1)."""
    return pm.reward_fn() if pm.learns_reward else fam.reward_fn_for(params)


def _real_batch(fam: TaskFamily, reward_fn, data: Transitions, relabel: bool) -> ComboBatch:
    obs, act, nxt = (torch.as_tensor(getattr(data, k)) for k in ("obs", "action", "next_obs"))
    if relabel:  # another task's transitions: the test task's reward and termination
        reward = reward_fn(obs, act, nxt)
        done = fam.termination_fn(obs, act, nxt).float()
    else:
        reward = torch.as_tensor(data.reward)
        done = torch.as_tensor(data.terminated).float()
    return ComboBatch(obs, act, reward, nxt, done)


def stage_combo(ctx: StageContext, w: ArtifactWriter) -> None:
    """COMBO per test task with the personalized model (§4.3), evaluated in the true env."""
    cfg, fam = ctx.spec.combo, ctx.family
    space = fam.env(fam.nominal).action_space
    if not isinstance(space, gym.spaces.Box):
        raise PipelineError(f"COMBO needs continuous actions; {fam.name} has {space}")
    models = load_personalized(ctx)
    train_parts = load_split(ctx, "train") if cfg.use_train_data else []
    work = ctx.lake.work_dir(ctx.keys["combo"].kind, ctx.keys["combo"].key)
    results = []
    for i, (task, data) in enumerate(load_split(ctx, "test")):
        tid, params = task["task_id"], task["params"]
        reward_fn = task_reward(fam, models[tid], params)
        parts = [_real_batch(fam, reward_fn, data, relabel=False)]
        parts += [_real_batch(fam, reward_fn, d, relabel=True) for _, d in train_parts]
        real = ComboBatch(*(torch.cat([getattr(p, f) for p in parts]) for f in ComboBatch._fields))
        run_cfg = dataclasses.replace(cfg, seed=_seed(cfg.seed, i))
        combo = COMBO(
            models[tid],
            real,
            reward_fn,
            fam.termination_fn,
            space.low,
            space.high,
            run_cfg,
        )
        ckpt = work / f"{tid}.pt"
        if ckpt.is_file():
            combo.load_state_dict(torch.load(ckpt, weights_only=True))
            ctx.reporter.log(f"combo: {tid} resuming at gradient step {combo.step}")

        def save(c: COMBO, ckpt=ckpt) -> None:
            tmp = ckpt.with_suffix(".tmp")
            torch.save(c.state_dict(), tmp)
            os.replace(tmp, ckpt)

        def evaluate(c: COMBO, params=params, i=i) -> float:
            returns = episode_returns(
                fam,
                params,
                c.act,
                cfg.eval_episodes,
                _seed(cfg.seed, i, 3),
                ctx.spec.evaluate.max_episode_steps or None,
            )
            return float(returns.mean())

        with ctx.reporter.bar(f"combo: {tid}", cfg.steps) as bar:
            bar.update(combo.step)
            curve = train_combo(combo, evaluate, save, bar.update)
        torch.save(combo.actor.state_dict(), w.file(f"combo-{tid}.pt"))
        ev = ctx.spec.evaluate
        ret, per_repeat = mpc_return(
            fam,
            params,
            combo.act,
            ev.mpc_episodes,
            ev.mpc_repeats,
            _seed(cfg.seed, i, 2),
            ev.max_episode_steps or None,
        )
        results.append(
            {
                "task_id": tid,
                "params": params,
                "combo_return": ret.to_dict(),
                "combo_returns": per_repeat.tolist(),
                "learning_curve": curve,
                "model_transitions_dropped": combo.dropped,
            }
        )
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": [{k: r[k] for k in ("task_id", "combo_return")} for r in results]}


STAGE_FUNCTIONS: dict[str, Callable[[StageContext, ArtifactWriter], None]] = {
    "behavior": stage_behavior,
    "collect": stage_collect,
    "train": stage_train,
    "adapt": stage_adapt,
    "evaluate": stage_evaluate,
    "ppo": stage_ppo,
    "combo": stage_combo,
}
assert tuple(STAGE_FUNCTIONS) == STAGES


def check_stage(name: str) -> str:
    if name not in STAGE_FUNCTIONS:
        raise PipelineError(f"unknown stage {name!r} (stages: {', '.join(STAGES)})")
    return name


def run_stage(ctx: StageContext, stage: str, force: bool = False) -> StageOutcome:
    """Run ``stage`` unless its artifact is cached (or ``force``); commit it atomically."""
    check_stage(stage)
    if stage not in ctx.keys:
        why = (
            f"add a [{stage}] table to the pipeline file"
            if stage in ("ppo", "combo")
            else f"it trains on the imported dataset {ctx.spec.dataset}"
        )
        raise PipelineError(f"stage {stage!r} does not run in this pipeline: {why}")
    k = ctx.keys[stage]
    if k.inputs.get("stage") == "import":
        ctx.upstream(stage)  # an imported dataset is never rebuilt: it must be in the lake
        return StageOutcome(stage, k.key, True, 0.0)
    if ctx.lake.exists(k.kind, k.key) and not force:
        return StageOutcome(stage, k.key, True, 0.0)
    for up in k.inputs["upstream"]:
        ctx.upstream(up)  # fail early and clearly, before any work
    t0 = time.perf_counter()
    with ctx.lake.commit(k.kind, k.key, k.inputs, replace=force) as writer:
        STAGE_FUNCTIONS[stage](ctx, writer)
    return StageOutcome(stage, k.key, False, time.perf_counter() - t0)


def make_context(lake: Lake, spec: PipelineSpec, reporter: Reporter) -> StageContext:
    return StageContext(lake, spec, plan(spec), reporter)
