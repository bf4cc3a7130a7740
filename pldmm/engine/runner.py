"""Run a whole pipeline: every stage in order, reusing cached artifacts."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from pldmm.engine import stopping
from pldmm.engine.cache import OMRL_CODES, StageKey
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import PipelineSpec
from pldmm.engine.sweep import NOT_NEEDED, Unit, unit_status
from pldmm.lake.store import Lake
from pldmm.stages import StageOutcome, check_stage, make_context, run_stage


@dataclass(frozen=True)
class RunResult:
    stages: dict[str, StageOutcome]
    results: list[dict]  # one row per test task (from the evaluate artifact)

    def to_json(self) -> dict:
        """The ``pldmm run --json`` document."""
        return {
            "stages": {
                s.stage: {
                    "key": s.key,
                    "cached": s.cached,
                    "seconds": round(s.seconds, 3),
                    **({} if s.needed else {"not_needed": True}),
                }
                for s in self.stages.values()
            },
            "results": [
                {
                    "param": r["param"],
                    "params": r["params"],
                    "in_range": r["in_range"],
                    "prediction_error": r["prediction_error"],
                    "prediction_error_per_step": r["prediction_error_per_step"],
                    **{
                        f: r[f]
                        for f in (
                            "mpc_return",
                            "ceiling_return",
                            "unrefined",
                            "oracle",
                            "baselines",
                            "ppo_return",
                            "combo_return",
                            "combo_curve",
                            "combo_zero_action_return",
                            "drift",
                        )
                        if f in r
                    },
                }
                for r in self.results
            ],
        }


def needed_stages(lake: Lake, keys: dict[str, StageKey], forced: set[str]) -> set[str]:
    """The stages of ``keys`` (upstream first) that run: all but those missing from ``lake``
    whose every reader is cached or itself not needed (:func:`pldmm.engine.sweep.unit_status`,
    the rule ``sweep run`` follows). So a lake restored from a lean published one, which
    holds a pipeline's evaluate but not the model it read (its weights were left out), runs
    no training to remake it. A ``forced`` stage runs, and with it what it reads."""
    units = {
        k.key: Unit(stage, k.key, k.kind, 0, tuple(k.inputs["upstream"].values()))
        for stage, k in keys.items()
    }
    redo = {keys[s].key for s in forced if s in keys}
    cached = {k.key for k in keys.values() if k.key not in redo and lake.exists(k.kind, k.key)}
    status = unit_status(units, cached, wanted=redo)
    return {stage for stage, k in keys.items() if status[k.key] != NOT_NEEDED}


def upstream_closure(keys: dict[str, StageKey], stage: str) -> list[str]:
    """``stage`` and every stage it reads, transitively, in ``keys``' (upstream-first) order."""
    need, todo = {stage}, [stage]
    while todo:
        for up in keys[todo.pop()].inputs["upstream"]:
            if up not in need:
                need.add(up)
                todo.append(up)
    return [s for s in keys if s in need]


def run_pipeline(
    spec: PipelineSpec,
    lake: Lake,
    force: Iterable[str] = (),
    reporter: Reporter | None = None,
    until: str | None = None,
) -> RunResult:
    """Run every stage of ``spec`` in order, but those not needed (:func:`needed_stages`:
    missing, and every stage that reads them is cached); stages named in ``force`` are
    redone, with what they read made first if it is missing. With
    ``until``, only that stage and what it reads run (``pldmm run --until evaluate`` leaves
    the policy stages out of a long batch job). A stop request (:mod:`pldmm.engine.stopping`)
    raises :class:`~pldmm.engine.stopping.Stopped` at the next stop point, or before the next
    stage starts."""
    forced = {check_stage(s) for s in force}
    if spec.tensorboard is not None:  # before any stage runs, not after hours of work
        from pldmm.report.tensorboard import check_writer

        check_writer()
    ctx = make_context(lake, spec, reporter or Reporter())
    if until is not None:
        if check_stage(until) not in ctx.keys:
            raise PipelineError(
                f"--until {until}: this pipeline has no such stage "
                f"(its stages: {', '.join(ctx.keys)})"
            )
    stages = list(ctx.keys) if until is None else upstream_closure(ctx.keys, until)
    needed = needed_stages(lake, {s: ctx.keys[s] for s in stages}, forced)
    outcomes = {}
    for stage in stages:  # upstream first
        key = ctx.keys[stage].key
        if stage not in needed:
            outcomes[stage] = StageOutcome(stage, key, False, 0.0, needed=False)
            ctx.reporter.log(f"[{stage}] not needed: every stage that reads it is cached ({key})")
            continue
        if stage in forced or not lake.exists(ctx.keys[stage].kind, key):
            stopping.check(f"[{stage}]")  # a stop request: no stage starts after it
        outcomes[stage] = o = run_stage(ctx, stage, force=stage in forced)
        ctx.reporter.log(
            f"[{stage}] {'cached' if o.cached else f'done in {o.seconds:.1f}s'} ({o.key})"
        )
    ran = {s: ctx.keys[s] for s in stages}
    if spec.tensorboard is not None:  # the curves, from the committed artifacts
        from pldmm.report.tensorboard import write_curves

        folders = write_curves(lake, ran, spec.tensorboard, spec.name)
        ctx.reporter.log(f"tensorboard: {len(folders)} event folders in {spec.tensorboard}")
    return RunResult(outcomes, collect_results(lake, ran))


def collect_results(lake: Lake, keys: dict[str, StageKey]) -> list[dict]:
    """One row per test task from a pipeline's committed evaluate artifact, with each policy
    stage's return in the true env (``ppo_return``, ``combo_return``) where it ran; none
    when ``keys`` stop before ``evaluate``."""
    if "evaluate" not in keys:
        return []
    k = keys["evaluate"]
    results = [dict(r) for r in lake.get(k.kind, k.key).metrics["results"]]
    for stage in ("ppo", "combo"):
        if stage in keys:
            k = keys[stage]
            field = f"{stage}_return"
            rows = {r["task_id"]: r for r in lake.get(k.kind, k.key).metrics["results"]}
            for r in results:
                got = rows[r["task_id"]]
                r[field] = got[field]
                if f"{stage}_curve" in got:
                    r[f"{stage}_curve"] = got[f"{stage}_curve"]
                if "zero_action_return" in got:  # the floor on the same episodes (C6's gate)
                    r[f"{stage}_zero_action_return"] = got["zero_action_return"]
    if "drift" in keys:  # the episodes that drift, for the tasks they start from
        k = keys["drift"]
        rows = {r["task_id"]: r for r in lake.get(k.kind, k.key).metrics["results"]}
        for r in results:
            if r["task_id"] in rows:
                r["drift"] = rows[r["task_id"]]["drift"]
    for code in OMRL_CODES:  # offline meta-RL baselines: rows' "baselines" by code
        if code in keys:
            k = keys[code]
            rows = {r["task_id"]: r for r in lake.get(k.kind, k.key).metrics["results"]}
            for r in results:
                got = rows[r["task_id"]]
                fields = ("policy_return", "zero_shot_return", "zero_action_return", "curve")
                r.setdefault("baselines", {})[code] = {f: got[f] for f in fields if f in got}
    return results
