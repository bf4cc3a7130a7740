"""`pldmm bench combo|policy-eval|ppo|omrl`: the policy stages' benchmarks (COMBO's updates,
the policies' true-env evaluation, PPO inside the model, the offline meta-RL baselines), as
:mod:`pldmm.bench.policies` holds them; each at its defaults or a pipeline's table."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from pldmm.bench.policies import (
    combo_benchmark,
    omrl_benchmark,
    policy_eval_benchmark,
    ppo_benchmark,
)
from pldmm.engine.errors import PipelineError
from pldmm_offline.families import get_family

from .bench_cmds import DeviceOpt, SettingOpt, bench_device, continuous_shapes, paper_model
from .common import SetOpt, bench_app, guarded, print_json, print_metrics

# the pipeline file whose table a policy benchmark runs at (its defaults without one)
TablePipelineOpt = Annotated[
    Path | None,
    typer.Option(
        "--pipeline",
        help="Benchmark at this pipeline file's table (and model); its family replaces --setting.",
    ),
]


def _table_spec(setting: str, pipeline: Path | None, sets: list[str] | None, table: str):
    """The spec a policy benchmark reads its ``[table]`` from, and its family: the pipeline file
    with ``--set`` applied, else SETTING's paper preset with that table at its defaults."""
    from pldmm.engine.spec import load_spec, spec_from_dict

    if pipeline is not None:
        spec = load_spec(pipeline, sets or [])
    else:
        doc = {"pipeline": {"family": setting, "preset": setting}, table: {}}
        spec = spec_from_dict(doc, sets or [])
    if getattr(spec, table) is None:
        raise PipelineError(f"{pipeline} has no [{table}] table")
    return spec, spec.family


@bench_app.command("combo")
@guarded
def bench_combo(
    setting: SettingOpt = "halfcheetah_mass",
    updates: Annotated[int, typer.Option(help="Timed gradient updates.")] = 200,
    rollout_batch: Annotated[
        int, typer.Option(help="Start states of the timed rollout round (COMBO's: 50000).")
    ] = 50_000,
    set_: SetOpt = None,
    pipeline: TablePipelineOpt = None,
    device: DeviceOpt = "cpu",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """COMBO gradient updates per second at its defaults (or a pipeline's [combo]), their
    GFLOP/s and fraction of this machine's fp32 matmul rate (measured in the same run), one
    round of model rollouts timed and counted the same way, and the top ops of a profile."""
    where = bench_device(device)
    if updates < 1 or rollout_batch < 1:
        raise PipelineError("--updates and --rollout-batch must be at least 1")
    spec, setting = _table_spec(setting, pipeline, set_, "combo")
    obs_dim, action_dim = continuous_shapes(setting, "bench combo")
    result = {
        "setting": setting,
        "load_1min": os.getloadavg()[0],
        **combo_benchmark(
            obs_dim,
            action_dim,
            spec.model,
            updates,
            rollout_batch=rollout_batch,
            device=where,
            cfg=spec.combo,
        ),
    }
    if as_json:
        print_json(result)
    else:
        top = result.pop("self_time_share_of_top_ops")
        print_metrics(f"bench combo {setting}", {**result, **top})


@bench_app.command("policy-eval")
@guarded
def bench_policy_eval(
    setting: SettingOpt = "halfcheetah_mass",
    tasks: Annotated[int, typer.Option(help="Test tasks (cycling the family's).")] = 5,
    runs: Annotated[int, typer.Option(help="PPO runs per test task (§5.4: 5).")] = 5,
    episodes: Annotated[int, typer.Option(help="Episodes per PPO run (§5.4: 20).")] = 20,
    curve_episodes: Annotated[
        int, typer.Option(help="Episodes per COMBO curve point ([combo] eval_episodes).")
    ] = 5,
    steps: Annotated[int, typer.Option(help="Real steps per episode at most.")] = 50,
    rounds: Annotated[int, typer.Option(help="Interleaved rounds; the best is reported.")] = 2,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """The ppo and combo stages' true-env evaluations one policy at a time (the old path)
    against all policies' episodes as one batch (a vector of true envs, one stacked policy
    call per step), side by side in one run, with the load average and the largest
    difference between the two paths' per-episode returns."""
    for name, n in (("tasks", tasks), ("runs", runs), ("episodes", episodes)):
        if n < 1:
            raise PipelineError(f"--{name} must be at least 1")
    if min(curve_episodes, steps, rounds) < 1:
        raise PipelineError("--curve-episodes, --steps and --rounds must be at least 1")
    result = {
        "setting": setting,
        "load_1min": os.getloadavg()[0],
        **policy_eval_benchmark(
            get_family(setting), tasks, runs, episodes, curve_episodes, steps, rounds
        ),
    }
    if as_json:
        print_json(result)
        return
    for name in ("ppo", "combo"):
        if name in result:
            print_metrics(f"bench policy-eval {setting} {name}", result.pop(name))
    print_metrics(f"bench policy-eval {setting}", result)


@bench_app.command("ppo")
@guarded
def bench_ppo(
    setting: SettingOpt = "halfcheetah_mass",
    timesteps: Annotated[int, typer.Option(help="PPO timesteps inside the model.")] = 4096,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """PPO inside an untrained personalized model of SETTING's paper model (the ppo stage's
    inner loop at its defaults), in model steps per CPU second and per wall second."""
    if timesteps < 1:
        raise PipelineError("--timesteps must be at least 1")
    continuous_shapes(setting, "bench ppo")
    fam = get_family(setting)
    result = {
        "setting": setting,
        "load_1min": os.getloadavg()[0],
        **ppo_benchmark(fam, paper_model(setting), timesteps),
    }
    print_json(result) if as_json else print_metrics(f"bench ppo {setting}", result)


@bench_app.command("omrl")
@guarded
def bench_omrl(
    setting: SettingOpt = "cheetah_vel",
    method: Annotated[
        str, typer.Option(help="An offline meta-RL baseline: focal | macaw | merpo.")
    ] = "focal",
    steps: Annotated[int, typer.Option(help="Timed meta-training steps.")] = 50,
    set_: SetOpt = None,
    pipeline: TablePipelineOpt = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """An offline meta-RL baseline's meta-training steps per CPU second and per wall second, the
    CPU seconds of its pretraining and of one test task's adaptation, and a step's share of the
    rollout rounds (MerPO), at its defaults or a pipeline's table, on random data of SETTING's
    shapes (one batch per training task)."""
    from pldmm_offline.omrl.registry import methods

    if method not in methods():
        raise PipelineError(f"--method {method!r}: use one of {', '.join(methods())}")
    if steps < 1:
        raise PipelineError("--steps must be at least 1")
    spec, setting = _table_spec(setting, pipeline, set_, method)
    cfg = getattr(spec, method)
    continuous_shapes(setting, f"bench omrl {method}")
    result = {
        "setting": setting,
        "load_1min": os.getloadavg()[0],
        **omrl_benchmark(get_family(setting), method, cfg, steps),
    }
    print_json(result) if as_json else print_metrics(f"bench omrl {setting}", result)
