"""`pldmm personalize`, `pldmm plan` and `pldmm ppo KEY`: a trained model personalized from a
user's own trajectories, and policies on it, with no environment (pldmm/stages/personalize.py)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from pldmm.engine.spec import section_config
from pldmm.lake.remote import open_lake
from pldmm.stages.personalize import (
    load_personalized_artifact,
    load_reward,
    online_source,
    personalize,
    plan,
    ppo_on,
)
from pldmm_offline.families.tasks import TaskSetError, check_task

from .common import DEFAULT_LAKE, LakeOpt, PipelineError, SetOpt, app, guarded, print_json

MinariRootOpt = Annotated[
    Path | None,
    typer.Option(
        "--minari-root",
        help="Minari root for a dataset id (default $MINARI_DATASETS_PATH or ~/.minari/datasets).",
    ),
]
RewardOpt = Annotated[
    str | None,
    typer.Option("--reward", help="module:function, a batched reward(obs, action, next_obs)."),
]


def _minari_root(root: Path | None) -> Path:
    if root is not None:
        return root
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


@app.command("personalize")
@guarded
def personalize_cmd(
    model: Annotated[str, typer.Argument(help="A train artifact key, or a pipeline file.")],
    data: Annotated[
        str,
        typer.Argument(help="Trajectories: a .parquet file or folder, a .npz, or a Minari id."),
    ],
    lake: LakeOpt = DEFAULT_LAKE,
    minari_root: MinariRootOpt = None,
    seed: Annotated[int, typer.Option("--seed", help="Draws the context positions.")] = 0,
    set_: SetOpt = None,
) -> None:
    """Personalize a trained meta-model from K trajectories of a new system (Algorithm 2)."""
    store = open_lake(lake)
    key, cached = personalize(
        store, model, data, minari_root=_minari_root(minari_root), seed=seed, overrides=set_ or []
    )
    art = store.get("adapted", key)
    print_json({"key": key, "cached": cached, "path": str(art.path), "metrics": art.metrics})


def _task(family, text: str | None) -> dict | None:
    if text is None:
        return None
    try:
        raw = dict(kv.split("=", 1) for kv in text.split(","))
        return check_task(family, {k.strip(): float(v) for k, v in raw.items()})
    except (ValueError, TaskSetError) as e:
        raise PipelineError(f"bad --task {text!r}: {e}") from None


@app.command("plan")
@guarded
def plan_cmd(
    key: Annotated[str, typer.Argument(help="A personalized model's key (pldmm personalize).")],
    lake: LakeOpt = DEFAULT_LAKE,
    reward: RewardOpt = None,
    task: Annotated[
        str | None,
        typer.Option("--task", help="Also run the MPC in this task's simulator, e.g. force=16."),
    ] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    set_: SetOpt = None,
    online: Annotated[
        bool,
        typer.Option(
            "--online",
            help="In the --task simulator, re-infer the latents from the episodes' own recent "
            "transitions (online task inference).",
        ),
    ] = False,
    window: Annotated[
        int, typer.Option("--window", help="Online: transitions kept (default: the encoder's L).")
    ] = 0,
    every: Annotated[int, typer.Option("--every", help="Online: re-infer every n steps.")] = 1,
    prior: Annotated[
        float, typer.Option("--prior", help="Online: weight of the fixed latents, 0..1.")
    ] = 0.0,
) -> None:
    """MPC (random shooting or CEM, §4.3) inside a personalized model; --set evaluate.k=v."""
    p = load_personalized_artifact(open_lake(lake), key)
    cfg = section_config("evaluate", set_ or [], seed)
    if online and task is None:
        raise PipelineError(
            "--online needs --task: the latents follow a real episode's transitions"
        )
    source = (
        online_source(p, {"window": window, "every": every, "prior": prior}) if online else None
    )
    fn = load_reward(reward) if reward else None
    print_json(plan(p, cfg, fn, _task(p.family, task), seed, source))


def ppo_personalized(key: str, lake: str, reward: str | None, overrides: list[str]) -> None:
    """`pldmm ppo KEY`: PPO inside a personalized model (called by the ppo command)."""
    store = open_lake(lake)
    p = load_personalized_artifact(store, key)
    cfg = section_config("ppo", overrides)
    fn = load_reward(reward) if reward else None
    policy_key, metrics = ppo_on(store, p, cfg, fn, reward or "")
    art = store.get("policies", policy_key)
    print_json({"key": policy_key, "path": str(art.path), "metrics": metrics})
