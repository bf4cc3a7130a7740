"""The data stages: ``behavior`` (an SB3 policy trained on the nominal task, B.1.5) and
``collect`` (ε-mixed or replay trajectories of every task, one partition per task; §5.1, B.2)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from importlib.metadata import version

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from pldmm.engine.context import (
    StageContext,
    seed_for,
    task_ids,
)
from pldmm.engine.errors import PipelineError
from pldmm.lake.store import SCHEMA_VERSION, ArtifactWriter
from pldmm.lake.tensors import load_pt
from pldmm.lake.transitions import read_task, write_any
from pldmm_offline.behavior import BehaviorPolicy, train_behavior
from pldmm_offline.collection import collect_replay, collect_task, epsilon_of
from pldmm_offline.data import Transitions
from pldmm_offline.evaluation import (
    episode_returns,
)
from pldmm_offline.families import task_label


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
