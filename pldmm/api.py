"""The Python API for notebooks and scripts (``docs/api.md``), re-exported as :mod:`pldmm`.

It lives in ``pldmm`` because it reaches the lake and the stages: the method package
``pldmm_offline`` must never import either (the layer rule of ``docs/architecture.md``, tested
by ``tests/test_layers.py``), and the CLI is a thin shell over the same functions. Everything
here uses the stage cache exactly as ``pldmm run`` does: the same pipeline file in the same
lake gives the same keys and reuses the same artifacts.

* :func:`open_lake`, :func:`artifacts` (a DataFrame), :func:`load` (an artifact's content);
* :func:`run` (a pipeline, or one stage) and :func:`results` (the evaluation as a DataFrame);
* :func:`personalize` (a model + your trajectories), :func:`personalized_env` (a test task's
  personalized model, or a personalized artifact, as a gymnasium env; also
  ``gymnasium.make("pldmm/Personalized-v0", lake=..., artifact=..., task=...)``) and
  :func:`mpc_policy`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd

from pldmm import GYM_ID  # registered with gymnasium by `import pldmm`
from pldmm.engine.cache import plan
from pldmm.engine.context import model_from_artifact
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import RunResult, run_pipeline
from pldmm.engine.spec import PipelineSpec, load_spec, section_config
from pldmm.lake.errors import LakeError
from pldmm.lake.remote import open_lake as _open_lake
from pldmm.lake.store import Artifact, Lake
from pldmm.lake.tensors import load_pt
from pldmm.lake.transitions import read_task
from pldmm.stages import StageOutcome, make_context, run_stage
from pldmm.stages import personalize as _personal
from pldmm_offline.adaptation import Personalized, PersonalizedEnv
from pldmm_offline.data import Transitions
from pldmm_offline.evaluation import EvaluateConfig
from pldmm_offline.families import TaskFamily, get_family

LakeLike = Lake | str | os.PathLike


def open_lake(root: str | os.PathLike = "lake-data", create: bool = True) -> Lake:
    """The lake at ``root``: a folder (created when missing) or an object-store URI."""
    return _open_lake(root, create=create)


def _lake(lake: LakeLike) -> Lake:
    return lake if isinstance(lake, Lake) else open_lake(lake)


def _spec(pipeline: str | os.PathLike | PipelineSpec, overrides: Sequence[str]) -> PipelineSpec:
    return pipeline if isinstance(pipeline, PipelineSpec) else load_spec(pipeline, overrides)


def artifacts(lake: LakeLike, kind: str | None = None) -> pd.DataFrame:
    """One row per committed artifact: kind, key, stage, family, created, bytes."""
    rows = []
    for a in _lake(lake).list(kind):
        inputs = a.manifest.get("inputs", {})
        family = inputs.get("family")
        rows.append(
            {
                "kind": a.kind,
                "key": a.key,
                "stage": inputs.get("stage"),
                "family": family.get("name") if isinstance(family, dict) else family,
                "created": a.manifest.get("created"),
                "bytes": sum(f["bytes"] for f in a.manifest.get("files", {}).values()),
            }
        )
    columns = ["kind", "key", "stage", "family", "created", "bytes"]
    return pd.DataFrame(rows, columns=columns)


def load(lake: LakeLike, key: str) -> Any:
    """An artifact's content, by key (a unique prefix is enough):

    * a dataset: ``{task_id: Transitions}``;
    * a trained model: the ``torch.nn.Module`` (eval mode);
    * a pipeline's adapt artifact: ``{task_id: personalized model}``; a ``pldmm personalize``
      artifact: its personalized model;
    * an evaluation: its result rows as a DataFrame (:func:`results`);
    * anything else: the :class:`pldmm.lake.store.Artifact` (folder and manifest).
    """
    store = _lake(lake)
    art = store.find(key)
    if art.kind == "datasets":
        tasks = json.loads(art.file("tasks.json").read_text())["tasks"]
        return {t["task_id"]: Transitions(**read_task(art.path, t["task_id"])[0]) for t in tasks}
    if art.kind == "models":
        return model_from_artifact(art, _personal.method_of(art))
    if art.kind == "adapted":
        if art.file("personalized.json").is_file():
            return _personal.load_personalized_artifact(store, art.key).model
        return _adapted(store, art)[1]
    if art.kind == "evals":
        return _frame(json.loads(art.file("results.json").read_text()))
    return art


def _adapted(store: Lake, art: Artifact) -> tuple[TaskFamily, dict[str, Personalized], list]:
    """A pipeline's adapt artifact -> (family, personalized model per test task, task entries)."""
    upstream = art.manifest.get("inputs", {}).get("upstream", {})
    # the model stage it adapts: train, oracle, or a [baselines] method's train:CODE
    models = [(k, v) for k, v in upstream.items() if k.split(":")[0] in ("train", "oracle")]
    if len(models) != 1 or "collect" not in upstream:
        raise PipelineError(f"adapted/{art.key} names no model and dataset it came from")
    stage, model_key = models[0]
    model_art = store.get("models", model_key)
    code = stage.split(":", 1)[1] if ":" in stage else "oracle" if stage == "oracle" else None
    method = _personal.method_of(model_art, code)
    model = model_from_artifact(model_art, method)
    doc = json.loads(store.get("datasets", upstream["collect"]).file("tasks.json").read_text())
    family = get_family(doc["provenance"]["family"])
    adapted = load_pt(art.file("latents.pt"))
    personalized = {tid: method.personalize(model, v) for tid, v in adapted.items()}
    return family, personalized, [t for t in doc["tasks"] if t["split"] == "test"]


def run(
    pipeline: str | os.PathLike | PipelineSpec,
    lake: LakeLike = "lake-data",
    *,
    stage: str | None = None,
    overrides: Sequence[str] = (),
    force: Sequence[str] = (),
    progress: bool = False,
) -> RunResult | StageOutcome:
    """Run a pipeline file (every stage, cached as by ``pldmm run``), or only ``stage`` of it
    (as ``pldmm STAGE``). ``overrides`` are ``--set`` strings (``"train.steps=500"``)."""
    spec, store = _spec(pipeline, overrides), _lake(lake)
    if stage is not None:
        return run_stage(make_context(store, spec, Reporter(progress)), stage, stage in force)
    return run_pipeline(spec, store, force, Reporter(progress))


def _frame(rows: list[dict]) -> pd.DataFrame:
    """Result rows -> one row per test task: each parameter its own column, each summary as
    ``<field>`` (mean), ``<field>_std`` and ``<field>_nonfinite``."""
    flat = []
    for r in rows:
        row: dict[str, Any] = {"task_id": r.get("task_id")}
        row |= {p: v for p, v in r["params"].items()}
        row["in_range"] = r.get("in_range")
        for field, value in r.items():
            if isinstance(value, Mapping) and "mean" in value:
                row[field] = value["mean"]
                row[f"{field}_std"] = value.get("std")
                row[f"{field}_nonfinite"] = value.get("nonfinite", 0)
            elif field == "oracle" and isinstance(value, Mapping):
                for sub, s in value.items():
                    if isinstance(s, Mapping) and "mean" in s:
                        row[f"oracle_{sub}"] = s["mean"]
        flat.append(row)
    return pd.DataFrame(flat)


def results(
    source: RunResult | str | os.PathLike | PipelineSpec, lake: LakeLike = "lake-data"
) -> pd.DataFrame:
    """The evaluation as a DataFrame (one row per test task), from a :class:`RunResult` or a
    pipeline already run into ``lake``."""
    if isinstance(source, RunResult):
        return _frame(source.results)
    k = plan(_spec(source, ()))["evaluate"]
    return _frame(_lake(lake).get(k.kind, k.key).metrics["results"])


def personalize(
    lake: LakeLike,
    model: str | os.PathLike,
    trajectories: str | os.PathLike,
    *,
    minari_root: str | os.PathLike | None = None,
    seed: int = 0,
) -> str:
    """``pldmm personalize``: a trained model (key or pipeline file) + your trajectories
    (Parquet, ``.npz`` or a Minari id) -> the personalized model's key."""
    root = Path(minari_root) if minari_root is not None else None
    key, _ = _personal.personalize(
        _lake(lake), str(model), str(trajectories), minari_root=root, seed=seed
    )
    return key


def _test_task(family: TaskFamily, tasks: list[dict], task) -> dict:
    """The test task entry named by ``task``: its id (``"test-02"``), its index, or its
    parameters (``{"force": 13.0}``)."""
    if isinstance(task, int) and not isinstance(task, bool) and 0 <= task < len(tasks):
        return tasks[task]
    for t in tasks:
        if task == t["task_id"] or (
            isinstance(task, Mapping)
            and set(task) <= set(t["params"])
            and all(np.isclose(float(task[p]), float(t["params"][p])) for p in task)
        ):
            return t
    known = ", ".join(f"{t['task_id']} ({t['params']})" for t in tasks)
    raise PipelineError(f"no test task {task!r} (test tasks: {known})")


def personalized_env(
    lake: LakeLike,
    artifact: str | os.PathLike,
    task: str | int | Mapping[str, float] | None = None,
    *,
    reward_fn=None,
    max_episode_steps: int | None = None,
) -> gym.Env:
    """A personalized model as a gymnasium env (§4.3): SB3 algorithms train on it directly.

    ``artifact`` is a ``pldmm personalize`` key (``task`` not needed), a pipeline's adapt key,
    or a pipeline file (its adapt artifact); ``task`` then picks the test task by id, index or
    parameters. The reward is the task's known one (or the model's learned reward for a
    reward-varying family) unless ``reward_fn`` is given."""
    store = _lake(lake)
    if str(artifact).endswith(".toml") or Path(artifact).is_file():
        k = plan(load_spec(artifact))["adapt"]
        art = store.get(k.kind, k.key)
    else:
        art = store.find(str(artifact))
    if art.kind != "adapted":
        raise PipelineError(f"{art.kind}/{art.key} is not a personalized model (an adapt key)")
    if art.file("personalized.json").is_file():
        return _personal.load_personalized_artifact(store, art.key).env(
            reward_fn, max_episode_steps
        )
    if task is None:
        raise PipelineError("name the test task: task='test-00', an index, or its parameters")
    family, models, tasks = _adapted(store, art)
    entry = _test_task(family, tasks, task)
    pm = models[entry["task_id"]]
    if reward_fn is None:
        reward_fn = pm.reward_fn() if pm.learns_reward else family.reward_fn_for(entry["params"])
    real = family.env(entry["params"])
    spaces = real.observation_space, real.action_space
    real.close()
    return PersonalizedEnv(
        pm, family, *spaces, max_episode_steps=max_episode_steps, reward_fn=reward_fn
    )


def mpc_policy(
    lake: LakeLike,
    key: str,
    *,
    reward_fn=None,
    overrides: Sequence[str] = (),
    seed: int = 0,
    online: dict | None = None,
):
    """The MPC (random shooting or CEM, §4.3) on a ``pldmm personalize`` model: a batched
    ``act(obs (E, S) tensor) -> actions``; ``overrides`` set ``[evaluate]`` fields.

    ``online = {"window": W, "every": n, "prior": w}`` (each optional; the window defaults to
    the encoder's context length L) returns a controller that re-infers the latents from the
    transitions its consecutive calls reveal (:class:`pldmm_offline.drift.OnlineController`:
    call it with each new observation, ``reset()`` after an env reset)."""
    p = _personal.load_personalized_artifact(_lake(lake), key)
    cfg: EvaluateConfig = section_config("evaluate", overrides, seed)
    return _personal.mpc_policy(p, cfg, reward_fn, seed, _personal.online_source(p, online))


def _make_env(lake=None, artifact=None, task=None, **kwargs) -> gym.Env:
    """The entry point of ``gymnasium.make(GYM_ID, lake=..., artifact=..., task=...)``."""
    if lake is None or artifact is None:
        raise LakeError(f"{GYM_ID} needs lake=... and artifact=...")
    return personalized_env(lake, artifact, task, **kwargs)
