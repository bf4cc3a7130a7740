"""The ``adapt`` stage (Algorithm 2): each test task's K trajectories give what the method
fixes for it (PLDMM: K latents, optionally refined), with the task-inference diagnostic."""

from __future__ import annotations

from typing import cast

import numpy as np
import torch

from pldmm.engine.context import (
    StageContext,
    load_model,
    load_split,
    seed_for,
    task_vector,
)
from pldmm.lake.store import ArtifactWriter
from pldmm_offline.adaptation import AdaptConfig, Personalized
from pldmm_offline.data import Transitions
from pldmm_offline.device import to_cpu
from pldmm_offline.model import MetaModel
from pldmm_offline.refine import TaskTrajectories, diagnose, fit_probe, refine_adapted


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
