"""The stages of a PLDMM pipeline: each reads its upstream artifacts and commits one artifact.

behavior -> collect -> train [+ oracle] -> adapt -> evaluate [-> ppo, combo, focal, macaw,
merpo, drift] (DESIGN.md's data flow; paper §4, §5.3-5.4). One module per stage:
:mod:`.data` (behavior, collect), :mod:`.train` (train, oracle), :mod:`.adapt`,
:mod:`.evaluate`, :mod:`.policies` (ppo, combo, the offline meta-RL baselines), :mod:`.drift`;
:mod:`.common` holds what several of them share. This module is the registry.

Each stage is a function ``(ctx, writer) -> None`` that writes files and metrics into the
artifact being committed; :func:`run_stage` wraps it with the cache (a hit does no work) and the
atomic commit of :class:`pldmm.lake.store.Lake`.
"""

from __future__ import annotations

import functools
import resource
import time
from collections.abc import Callable

import torch

from pldmm.engine.cache import OMRL_CODES, STAGES, plan
from pldmm.engine.context import (
    StageContext,
    StageOutcome,
    load_model,
    load_personalized,
    load_split,
)
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.provenance import provenance, speed_probe
from pldmm.engine.spec import OPTIONAL_SECTIONS, PipelineSpec
from pldmm.lake.publish import is_published
from pldmm.lake.store import ArtifactWriter, Lake
from pldmm.stages.adapt import adapt_model, stage_adapt
from pldmm.stages.data import collect_data, stage_behavior, stage_collect
from pldmm.stages.drift import stage_drift
from pldmm.stages.evaluate import stage_evaluate
from pldmm.stages.policies import stage_combo, stage_omrl, stage_ppo
from pldmm.stages.train import fit_model, stage_oracle, stage_train
from pldmm_offline.device import DeviceError, runtime_device

__all__ = [  # the loaders that callers of the stages use too
    "StageOutcome",
    "check_stage",
    "load_model",
    "load_personalized",
    "load_split",
    "make_context",
    "run_stage",
]

# a stage that took at least this many CPU seconds records the machine's speed_probe() beside
# its timing (a shorter one barely moves a forecast, and the suite's thousands of tiny stages
# would pay its few hundredths of a second each)
PROBE_MIN_CPU_S = 5.0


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
            if w.timing["cpu_seconds"] >= PROBE_MIN_CPU_S:  # how fast this machine ran then
                w.timing["probe_cpu_s"] = speed_probe()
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
