"""`pldmm bench …`: benchmarks of the hot loops (numbers for notes and docs, never tests)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import torch
import typer

from pldmm.bench.lake import storage_benchmark
from pldmm.bench.method import box_shapes, evaluate_benchmark, mpc_benchmark, train_benchmark
from pldmm.bench.policies import behavior_benchmark, collection_benchmark
from pldmm.engine.errors import PipelineError
from pldmm.lake.remote import open_lake
from pldmm_offline.device import DeviceError, runtime_device
from pldmm_offline.families import get_family
from pldmm_offline.model import MetaModelConfig
from pldmm_offline.planning import CEMConfig
from pldmm_offline.presets import setting_preset

from .common import DEFAULT_LAKE, LakeOpt, bench_app, guarded, print_json, print_metrics


def continuous_shapes(setting: str, what: str) -> tuple[int, int]:
    """(obs_dim, action_dim) of a setting with a box action space; bad input otherwise."""
    try:
        obs_dim, space = box_shapes(get_family(setting), what)
    except ValueError as e:
        raise PipelineError(str(e)) from None
    return obs_dim, int(space.shape[0])


def paper_model(setting: str) -> MetaModelConfig:
    """The meta-model of SETTING's paper preset (Table 7 or 8); bad input for other families."""
    get_family(setting)  # an unknown family is reported as such
    try:
        return MetaModelConfig(**setting_preset(setting).values["model"])
    except KeyError as e:
        raise PipelineError(str(e.args[0])) from None


SettingOpt = Annotated[str, typer.Option("--setting", help="A family name, e.g. halfcheetah_mass.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="Where to run: cpu, cuda, cuda:1, ...")]


def bench_device(name: str) -> torch.device:
    """``--device`` checked against this machine (one line of bad input, before any work)."""
    try:
        return runtime_device(name)
    except DeviceError as e:
        raise PipelineError(f"--device {e}") from None


@bench_app.command("train")
@guarded
def bench_train(
    setting: SettingOpt = "halfcheetah_mass",
    steps: Annotated[int, typer.Option(help="Timed steps of the fast path.")] = 100,
    device: DeviceOpt = "cpu",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Meta-model training steps/s at the paper's configuration for SETTING (Table 7/8), and
    the naive reference (contexts encoded per target transition) in the same run."""
    where = bench_device(device)
    obs_dim, action_dim = continuous_shapes(setting, "bench train")
    result = {
        "setting": setting,
        **train_benchmark(obs_dim, action_dim, paper_model(setting), steps=steps, device=where),
    }
    print_json(result) if as_json else print_metrics(f"bench {result['setting']}", result)


@bench_app.command("mpc")
@guarded
def bench_mpc(
    setting: SettingOpt = "halfcheetah_mass",
    episodes: Annotated[int, typer.Option(help="Parallel episodes planned at once.")] = 1,
    precision: Annotated[str, typer.Option(help="The planner's decoder: fp32 | bf16.")] = "fp32",
    device: DeviceOpt = "cpu",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """CEM planning cost per action at CaDM/PerSim settings (h 30, 200 candidates, 50 elites,
    5 iterations) over K = 5 members, against this machine's fp32 matmul rate."""
    where = bench_device(device)
    obs_dim, action_dim = continuous_shapes(setting, "bench mpc (CEM)")
    if precision not in ("fp32", "bf16"):
        raise PipelineError(f"--precision {precision!r}: use fp32 or bf16")
    result = {
        "setting": setting,
        **mpc_benchmark(
            obs_dim,
            action_dim,
            paper_model(setting),
            CEMConfig(),
            episodes=episodes,
            precision=precision,
            device=where,
        ),
    }
    print_json(result) if as_json else print_metrics(f"bench {result['setting']}", result)


@bench_app.command("evaluate")
@guarded
def bench_evaluate(
    setting: SettingOpt = "halfcheetah_mass",
    episodes: Annotated[
        list[int] | None,
        typer.Option(help="Episodes in flight under one planner; repeat for several variants."),
    ] = None,
    precision: Annotated[
        list[str] | None, typer.Option(help="The planner's decoder: fp32 | bf16; repeatable.")
    ] = None,
    steps: Annotated[int, typer.Option(help="Real steps per episode.")] = 3,
    rounds: Annotated[int, typer.Option(help="Interleaved rounds; the best is reported.")] = 2,
    device: DeviceOpt = "cpu",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """§5.4's MPC episodes as evaluate plans them (CEM at PerSim's settings, K = 5 members per
    test task, the setting's paper model, its real envs; the episodes spread over the test
    tasks in one planner call per step): actions/s over all episodes in flight and the
    fraction of this machine's matmul peak, every episodes × precision variant interleaved in
    one run (default: 1 and 100 episodes, fp32), with the load average before and after."""
    where = bench_device(device)
    if steps < 1 or rounds < 1:
        raise PipelineError("--steps and --rounds must be at least 1")
    counts, precisions = episodes or [1, 100], precision or ["fp32"]
    if any(n < 1 for n in counts):
        raise PipelineError("--episodes must be at least 1")
    for p in precisions:
        if p not in ("fp32", "bf16"):
            raise PipelineError(f"--precision {p!r}: use fp32 or bf16")
    continuous_shapes(setting, "bench evaluate (CEM)")
    variants = [(n, p) for n in counts for p in precisions]
    load_start = os.getloadavg()[0]
    rows = evaluate_benchmark(
        get_family(setting),
        paper_model(setting),
        CEMConfig(),
        variants,
        steps,
        rounds,
        device=where,
    )
    first = rows[0]["actions_per_s"]
    first_cpu = rows[0]["actions_per_cpu_s"]
    for row in rows:
        row["speedup_over_first"] = row["actions_per_s"] / first
        row["cpu_speedup_over_first"] = row["actions_per_cpu_s"] / first_cpu
    result = {
        "setting": setting,
        "load_1min_start": load_start,
        "load_1min": os.getloadavg()[0],
        "variants": rows,
    }
    if as_json:
        print_json(result)
        return
    for row in rows:
        print_metrics(f"bench evaluate {setting} {row['episodes']} x {row['precision']}", row)


@bench_app.command("collect")
@guarded
def bench_collect(
    setting: SettingOpt = "halfcheetah_mass",
    trajectories: Annotated[int, typer.Option(help="Parallel episodes collected.")] = 16,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """ε-mixed collection throughput (behavior policy included) next to random-action stepping
    of the family's env and of the plain gymnasium env it derives from, in the same run."""
    result = {"setting": setting, **collection_benchmark(get_family(setting), trajectories)}
    print_json(result) if as_json else print_metrics(f"bench {result['setting']}", result)


@bench_app.command("behavior")
@guarded
def bench_behavior(
    setting: SettingOpt = "halfcheetah_mass",
    algo: Annotated[str, typer.Option(help="dqn | ppo | sac")] = "sac",
    timesteps: Annotated[int, typer.Option(help="Training budget in env steps.")] = 20_000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Wall time and return reached by one behavior-policy budget on the nominal task."""
    result = {"setting": setting, **behavior_benchmark(get_family(setting), algo, timesteps)}
    print_json(result) if as_json else print_metrics(f"bench {result['setting']}", result)


@bench_app.command("lake")
@guarded
def bench_lake(
    transitions: Annotated[
        int, typer.Option(help="Rows of the HalfCheetah-shaped dataset.")
    ] = 500_000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Parquet against HDF5: write/read throughput and size on disk against raw arrays."""
    result = {"setting": "halfcheetah-shaped", **storage_benchmark(transitions)}
    if as_json:
        print_json(result)
        return
    for fmt in ("parquet", "hdf5"):
        print_metrics(f"bench lake: {fmt}", result[fmt])


@bench_app.command("plan")
@guarded
def bench_plan(
    setting: SettingOpt = "cartpole_force",
    episodes: Annotated[int, typer.Option(help="Parallel episodes planned at once.")] = 4,
    calls: Annotated[int, typer.Option(help="Timed planner calls.")] = 2,
    ceiling_episodes: Annotated[
        int, typer.Option(help="Real episodes per test task planned with the true dynamics.")
    ] = 0,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override evaluate.k=v (with --pipeline: any k=v; repeatable)."),
    ] = None,
    pipeline: Annotated[
        Path | None,
        typer.Option(
            "--pipeline",
            help="Plan with this pipeline's trained model (its first test task's, from --lake) "
            "instead of an untrained one; its family replaces --setting.",
        ),
    ] = None,
    lake: LakeOpt = DEFAULT_LAKE,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """The cost of one planned action under SETTING's paper planner (PerSim's, from its preset),
    in CPU seconds (one thread's work, so a loaded machine does not inflate it): on the paper's
    model (untrained, K members; or a pipeline's trained one) with and without the rollouts'
    compaction (finished candidates dropped; ``compaction_speedup``, measured side by side)
    and, where the family has them, on the true dynamics (the ceiling); with
    --ceiling-episodes, the ceiling's returns on every test task."""
    import time

    import torch

    from pldmm.engine.context import dataset_tasks, load_personalized
    from pldmm.engine.progress import Reporter
    from pldmm.engine.spec import load_spec, spec_from_dict
    from pldmm.stages import make_context
    from pldmm.stages.common import planner_for
    from pldmm_offline.adaptation import PersonalizedModel
    from pldmm_offline.evaluation import episode_returns
    from pldmm_offline.model import MetaModel
    from pldmm_offline.planning import KnownDynamics

    if pipeline is not None:
        spec = load_spec(pipeline, set_ or [])
        setting = spec.family
    else:
        spec = spec_from_dict({"pipeline": {"family": setting, "preset": setting}}, set_ or [])
    fam, cfg = get_family(setting), spec.evaluate
    env = fam.env(fam.nominal)
    space: Any = env.action_space  # Discrete or Box, told apart without importing gymnasium
    obs = env.reset(seed=0)[0]
    env.close()
    discrete = hasattr(space, "n")  # a Discrete space
    adim = int(space.n) if discrete else int(space.shape[0])
    k = spec.collect.test_trajectories
    task = fam.nominal
    pm: Any
    if pipeline is not None:  # the trained model of the first test task, in its own task
        ctx = make_context(open_lake(lake, create=False), spec, Reporter(enabled=False))
        first = dataset_tasks(ctx, "test")[0]
        pm, task = load_personalized(ctx)[first["task_id"]], first["params"]
    else:
        model = MetaModel(len(obs), adim, discrete, spec.model).eval()
        pm = PersonalizedModel(
            model, torch.randn(k, spec.model.latent_dim), torch.zeros(k, len(obs))
        )
    batch = torch.as_tensor(obs).expand(episodes, -1).clone()
    result: dict = {"setting": setting, "episodes": episodes, "members": pm.num_members}
    result |= {f: getattr(cfg, f) for f in ("candidates", "horizon", "elites", "iterations")}
    learned = None if fam.varies == "reward" else fam.reward_fn_for(task)  # None: the model's
    planned = pm.for_planning(cfg.planning_precision)
    dynamics: dict[str, tuple[Any, Any, bool]] = {
        "model": (planned, learned, True),
        "model_uncompacted": (planned, learned, False),
    }
    if fam.true_step is not None:
        dynamics["ceiling"] = (KnownDynamics.of(fam, task), fam.reward_fn_for(task), True)
    for name, (dyn, reward, compact) in dynamics.items():
        planner = planner_for(cfg, fam, dyn, reward, 0)
        planner.compact = compact
        planner.act(batch)  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            planner.act(batch, torch.arange(episodes))
        cpu = (time.process_time() - c0) / (calls * episodes)
        result[f"{name}_cpu_s_per_action"] = cpu
        result[f"{name}_wall_s_per_action"] = (time.perf_counter() - t0) / (calls * episodes)
    result["compaction_speedup"] = (
        result["model_uncompacted_cpu_s_per_action"] / result["model_cpu_s_per_action"]
    )
    for i, task in enumerate(fam.test_tasks if ceiling_episodes and fam.true_step else ()):
        truth = KnownDynamics.of(fam, task)
        planner = planner_for(cfg, fam, truth, fam.reward_fn_for(task), i)
        returns = episode_returns(fam, task, planner.act, ceiling_episodes, seed=i)
        result[f"ceiling_return_test-{i:02d}"] = [float(r) for r in returns]
    print_json(result) if as_json else print_metrics(f"bench plan {setting}", result)


def _sizes(text: str, what: str) -> list[int]:
    try:
        sizes = [int(float(x)) for x in text.split(",") if x.strip()]
    except ValueError:
        raise PipelineError(f"--{what}: expected comma-separated counts, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise PipelineError(f"--{what}: expected counts >= 1, got {text!r}")
    return sizes


@bench_app.command("scale")
@guarded
def bench_scale(
    artifacts: Annotated[
        str, typer.Option(help="Lake sizes (artifacts), comma-separated; empty: skip.")
    ] = "1000,10000",
    transitions: Annotated[
        str, typer.Option(help="Training set sizes (transitions), comma-separated; empty: skip.")
    ] = "100000,1000000,10000000",
    cells: Annotated[
        str, typer.Option(help="Sweep sizes (cells), comma-separated; empty: skip.")
    ] = "1000,10000",
    steps: Annotated[int, typer.Option(help="Timed training steps per size.")] = 30,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """How ls/verify/gc/a cached run, training and sweep planning grow with the work: each
    figure beside its ratio to the smallest size (pldmm/bench/scale.py)."""
    from pldmm.bench.scale import lake_scale, sweep_scale, train_scale

    result: dict[str, Any] = {}
    if artifacts:
        result["lake"] = lake_scale(_sizes(artifacts, "artifacts"))
    if transitions:
        result["train"] = train_scale(_sizes(transitions, "transitions"), steps)
    if cells:
        result["sweep"] = sweep_scale(_sizes(cells, "cells"))
    if as_json:
        print_json(result)
        return
    for part, rows in result.items():
        for r in rows:
            print_metrics(f"bench scale: {part}", r)
