"""The ``drift`` stage: MPC episodes whose true task changes while they run (``[drift]``).

For every chosen test task, the same episodes (reset seeds and planner draws depend on the task
only) are planned by every method: PLDMM with its fixed latents (``fixed``), PLDMM with online
task inference (``online``: :class:`~pldmm_offline.drift.WindowLatents`), the oracle told the
true parameter at every step (``oracle``, where ``[oracle]`` is trained) and every
``[baselines]`` method that adapts online by itself (CaDM's codes). Each method's episodes of
one task are a unit of work (sealed in the lake's scratch space), so a killed run resumes.

A row per task: its id and parameters, the schedule, and per method the return (mean and std
over the episodes, and each episode's), the mean one-step error before the change and after it
settled, and the recovery steps (:func:`~pldmm_offline.drift.drift_metrics`; ``recovered``
counts the episodes whose error did recover). ``online_updates`` counts re-inferences and
``seconds`` the method's wall time, for the cost of online inference beside the planner's
(in the artifact's metrics, not in results.json, which is deterministic).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from pldmm.engine.context import StageContext, dataset_tasks, load_personalized, seed_for
from pldmm.engine.errors import PipelineError
from pldmm.lake.store import ArtifactWriter
from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.drift import (
    FixedLatents,
    Recorder,
    ScheduleLatents,
    TrackedModel,
    drift_metrics,
    drifting_envs,
)
from pldmm_offline.evaluation import OnlineAdaptive, Summary, episode_returns, episode_seeds


def _summary(values: list[float | None]) -> dict[str, Any]:
    got = [v for v in values if v is not None and np.isfinite(v)]
    s = Summary.of(np.asarray(got, dtype=np.float64)).to_dict() if got else None
    return {"summary": s, "values": values}


def _episodes(ctx: StageContext, make, params: dict, position: int, make_env) -> dict:
    """One method's episodes of one task: returns, per-episode drift metrics, cost."""
    from pldmm.stages.common import planner_for

    cfg, ev, fam = ctx.spec.drift, ctx.spec.evaluate, ctx.family
    assert cfg is not None
    model = make()
    planner = planner_for(
        ev, fam, model, fam.reward_fn_for(params), seed_for(cfg.seed, position, 1), 0, ctx.device
    )
    t0 = time.perf_counter()
    returns = episode_returns(
        fam,
        params,
        planner.act,
        cfg.episodes,
        episode_seeds(seed_for(cfg.seed, position, 2), cfg.episodes),
        ev.max_episode_steps or None,
        cast(OnlineAdaptive, model),
        ctx.device,
        make_env,
    )
    per = [drift_metrics(e, cfg.schedule) for e in model.errors.per_episode]
    return {
        "returns": returns.tolist(),
        "episodes": per,
        "online_updates": int(getattr(model, "updates", 0)),
        "seconds": time.perf_counter() - t0,
        "actions": int(sum(p["steps"] for p in per)),
    }


def stage_drift(ctx: StageContext, w: ArtifactWriter) -> None:
    """The ``drift`` stage (module doc)."""
    from pldmm.stages.adapt import adapt_tasks
    from pldmm.stages.common import WorkUnits

    cfg, ev, fam = ctx.spec.drift, ctx.spec.evaluate, ctx.family
    assert cfg is not None
    schedule = cfg.schedule
    entries = dataset_tasks(ctx, "test")
    chosen = [t for t in entries if not cfg.tasks or t["task_id"] in cfg.tasks]
    missing = sorted(set(cfg.tasks) - {t["task_id"] for t in entries})
    if missing:
        ids = ", ".join(t["task_id"] for t in entries)
        raise PipelineError(f"[drift].tasks names {missing[0]!r}, not a test task ({ids})")
    fixed = load_personalized(ctx)
    oracles = adapt_tasks(ctx, "oracle")[1] if ctx.spec.oracle is not None else {}
    baselines = {c: load_personalized(ctx, f"adapt:{c}") for c in ctx.spec.baseline_codes()}
    online_codes = [
        c for c, pms in baselines.items() if isinstance(next(iter(pms.values())), OnlineAdaptive)
    ]
    units = WorkUnits(ctx.lake.work(ctx.keys["drift"].kind, ctx.keys["drift"].key))
    limit = ev.max_episode_steps or None
    make_env = drifting_envs(fam, schedule, limit)
    results, speed = [], {}
    labels = ["fixed", "online", *(["oracle"] if oracles else []), *online_codes]
    with ctx.reporter.bar(f"drift: {len(chosen)} tasks x {len(labels)} methods",
                          len(chosen) * len(labels)) as bar:  # fmt: skip
        for t in chosen:
            position = next(i for i, e in enumerate(entries) if e["task_id"] == t["task_id"])
            base = cast(PersonalizedModel, fixed[t["task_id"]])
            context_length = base.model.cfg.context_length
            factories: dict[str, Callable[[], Any]] = {
                "fixed": functools.partial(TrackedModel, base, FixedLatents()),
                "online": functools.partial(TrackedModel, base, cfg.source(context_length)),
            }
            if oracles:
                pm = cast(PersonalizedModel, oracles[t["task_id"]])
                source = ScheduleLatents(fam, t["params"], schedule)
                factories["oracle"] = functools.partial(TrackedModel, pm, source)
            for c in online_codes:
                factories[c] = functools.partial(Recorder, baselines[c][t["task_id"]])
            row: dict[str, Any] = {}
            for label, make in factories.items():
                run = functools.partial(_episodes, ctx, make, t["params"], position, make_env)
                unit = units.json(f"{t['task_id']}/{label}", run)
                per = unit["episodes"]
                row[label] = {
                    "return": Summary.of(np.asarray(unit["returns"])).to_dict(),
                    "returns": unit["returns"],
                    "error_before": _summary([p["error_before"] for p in per]),
                    "error_after": _summary([p["error_after"] for p in per]),
                    "recovery_steps": _summary([p["recovery_steps"] for p in per]),
                    "recovered": sum(p["recovery_steps"] is not None for p in per),
                }
                speed[f"{t['task_id']}-{label}"] = {
                    k: unit[k] for k in ("seconds", "actions", "online_updates")
                }
                bar.advance()
            results.append({
                "task_id": t["task_id"], "params": t["params"], "in_range": t["in_range"],
                "drift": {**schedule.to_dict(), "episodes": cfg.episodes, "methods": row},
            })  # fmt: skip
    w.file("results.json").write_text(json.dumps(results, indent=2))
    w.metrics = {"results": results, "speed": speed}
