"""The ``train`` stage (Algorithm 1, Eq. 2: any registered task-inference method, resumable
from its checkpoint) and the ``oracle`` stage (the same trainer, z the true parameters)."""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from pldmm.engine import stopping
from pldmm.engine.context import (
    StageContext,
    action_dim,
    load_split,
    task_vector,
)
from pldmm.lake.store import ArtifactWriter
from pldmm_offline.data import Transitions
from pldmm_offline.methods.protocol import TaskLabels
from pldmm_offline.training import Trainer

# ----- train and oracle -----------------------------------------------------------------
# seconds of training between checkpoints where [train] checkpoint_every has none (it is part
# of the key, so a slow method cannot be given a shorter one without new keys): a checkpoint
# restores the run draw for draw (Trainer.run), so its timing changes no result
TRAIN_CHECKPOINT_S = 600.0


def model_trainer(ctx: StageContext, stage: str) -> tuple[Trainer, Transitions, int]:
    """The untrained model of ``stage``'s task-inference method on its training data, in its
    trainer (the ``train`` stages, and ``pldmm bench methods``): (trainer, data, action dim)."""
    fam, spec = ctx.family, ctx.spec
    run = spec.model_stage(stage)
    parts = load_split(ctx, "train", spec.collect_of(stage))
    data = Transitions.concat([d for _, d in parts])
    # per-row task labels, handed over only where the method needs them (PLDMM sees none)
    params = np.concatenate([np.tile(task_vector(fam, t["params"]), (len(d), 1)) for t, d in parts])
    index = np.concatenate([np.full(len(d), i) for i, (_, d) in enumerate(parts)])
    labels = TaskLabels.keep(run.method.needs, index, params)
    actions = action_dim(fam.env(fam.nominal).action_space)
    model = run.method.build(data, actions, run.model, run.train.seed, labels)
    return Trainer(run.method, model, data, run.train, spec.device, labels), data, actions


def fit_model(ctx: StageContext, w: ArtifactWriter, stage: str) -> None:
    """Train the model of ``stage``'s task-inference method on the training split (Algorithm
    1 for PLDMM) and write it into ``w``; resumes from the last checkpoint of an interrupted
    run of the same key."""
    run = ctx.spec.model_stage(stage)
    trainer, data, actions = model_trainer(ctx, stage)
    model = trainer.model
    work = ctx.lake.work(ctx.keys[stage].kind, ctx.keys[stage].key)
    state = work.load_checkpoint("checkpoint", map_location=ctx.spec.device)
    if state is not None:
        trainer.load_state_dict(state)
        ctx.reporter.log(f"{stage}: resuming from checkpoint at step {trainer.step}")

    def save_checkpoint(t: Trainer) -> None:
        work.save_checkpoint("checkpoint", t.state_dict())  # a kill leaves the previous one

    start, t0 = trainer.step, time.perf_counter()
    with ctx.reporter.bar(f"{stage}: {run.method.title}", trainer.total_steps) as bar:
        bar.update(trainer.step)
        history = trainer.run(
            on_checkpoint=save_checkpoint,
            on_progress=lambda s, _: bar.update(s),
            checkpoint_s=TRAIN_CHECKPOINT_S,
            stop=stopping.stop_now,
        )
    if trainer.step < trainer.total_steps:  # a stop request, its checkpoint saved
        raise stopping.Stopped(
            f"{stage}: stopped at step {trainer.step} of {trainer.total_steps} "
            f"({stopping.requested()}); its checkpoint resumes it"
        )
    elapsed = time.perf_counter() - t0
    torch.save(model.to("cpu").state_dict(), w.file("model.pt"))
    w.file("model.json").write_text(
        json.dumps(
            {
                "obs_dim": data.obs_dim,
                "action_dim": actions,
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
