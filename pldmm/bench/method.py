"""Benchmarks of the meta-model's hot loops: training steps, MPC planning and evaluate (the
policy side is in :mod:`pldmm.bench.policies`).

Numbers from here go into notes and docs, never into timed unit tests. Each benchmark measures
its reference in the same process, so a reported ratio is side by side on one machine. The
train, mpc, evaluate and combo benchmarks run on a ``device`` (``cpu`` or ``cuda[:N]``, checked
by the caller with :func:`~pldmm_offline.device.runtime_device`); their timers wait for the
device's queued work (:func:`~pldmm_offline.device.synchronize`), and the matmul peak they
report against is measured on the same device.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.data import EpisodeBuilder, Transitions
from pldmm_offline.device import describe, generator_on, synchronize
from pldmm_offline.methods.registry import PLDMM
from pldmm_offline.model import MetaModel, MetaModelConfig
from pldmm_offline.planning import CEMConfig, CEMPlanner
from pldmm_offline.training import TrainConfig, Trainer, build_model


def synthetic_transitions(
    obs_dim: int, action_dim: int, episodes: int, length: int, seed: int = 0
) -> Transitions:
    """Chained random-walk episodes of the given shapes (continuous actions)."""
    rng = np.random.default_rng(seed)
    b = EpisodeBuilder()
    obs = rng.normal(size=(episodes, obs_dim)).astype(np.float32)
    for t in range(length):
        act = rng.uniform(-1, 1, size=(episodes, action_dim)).astype(np.float32)
        nxt = (0.95 * obs + 0.1 * act.sum(1, keepdims=True)).astype(np.float32)
        nxt += 0.01 * rng.normal(size=nxt.shape).astype(np.float32)
        b.add(
            np.arange(episodes),
            np.full(episodes, t),
            obs,
            act,
            nxt,
            np.zeros(episodes),
            np.zeros(episodes, bool),
            np.full(episodes, t == length - 1),
        )
        obs = nxt
    return b.build(discrete=False)


def time_calls(
    fn: Callable[[], object], warmup: int, repeats: int, device: torch.device | str = "cpu"
) -> float:
    """Seconds per call of ``fn`` after ``warmup`` untimed calls (its work on ``device`` done)."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    synchronize(device)
    return (time.perf_counter() - t0) / repeats


def train_steps_per_second(
    data: Transitions,
    model_cfg: MetaModelConfig,
    train_cfg: TrainConfig,
    steps: int,
    warmup: int = 5,
    device: torch.device | str = "cpu",
) -> tuple[float, list[float]]:
    """Training steps per second and the per-step losses of ``steps`` steps on ``device``."""
    model = build_model(data, data.action.shape[1], model_cfg, seed=train_cfg.seed)
    trainer = Trainer(PLDMM, model, data, train_cfg, str(device))
    losses: list[float] = []
    for _ in range(warmup):
        trainer.train_step()
    synchronize(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        losses.append(trainer.train_step()["total"])
    synchronize(device)
    return steps / (time.perf_counter() - t0), losses


def matmul_flops_per_second(
    rows: int,
    width: int,
    repeats: int = 50,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> float:
    """This machine's rate on a (rows, width) @ (width, width) matmul on ``device``, in FLOP/s."""
    a = torch.randn(rows, width, dtype=dtype, device=device)
    b = torch.randn(width, width, dtype=dtype, device=device)
    out = torch.empty(rows, width, dtype=dtype, device=device)
    seconds = time_calls(lambda: torch.matmul(a, b, out=out), 5, repeats, device)
    return 2.0 * rows * width * width / seconds


def decoder_flops_per_row(model: MetaModel) -> float:
    """Multiply-add FLOPs of one decoder evaluation (all Linear layers)."""
    return float(
        sum(
            2 * m.in_features * m.out_features
            for m in model.decoder.modules()
            if isinstance(m, torch.nn.Linear)
        )
    )


def mpc_benchmark(
    obs_dim: int,
    action_dim: int,
    model_cfg: MetaModelConfig,
    cem: CEMConfig,
    members: int = 5,
    episodes: int = 1,
    repeats: int = 3,
    precision: str = "fp32",
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """CEM planning time per action on an untrained model of the given shapes, on ``device``.

    ``peak_fraction`` is the planner's decoder FLOP rate over this machine's matmul rate in the
    same precision, measured on the decoder's hidden-layer shape in the same run.
    """
    model = MetaModel(obs_dim, action_dim, False, model_cfg).eval().to(device)
    z = torch.randn(members, model_cfg.latent_dim, device=device)
    pm = PersonalizedModel(model, z, torch.zeros(members, obs_dim, device=device))
    pm = pm.for_planning(precision)

    def zero_reward(o, a, n):
        return n[:, 0]

    def never(o, a, n):
        return torch.zeros(n.shape[0], dtype=torch.bool, device=n.device)

    planner = CEMPlanner(
        pm,
        zero_reward,
        never,
        -torch.ones(action_dim, device=device),
        torch.ones(action_dim, device=device),
        cem,
        generator_on(device, 0),
    )
    obs = torch.zeros(episodes, obs_dim, device=device)
    seconds = time_calls(lambda: planner.act(obs), 1, repeats, device)
    rows = episodes * cem.candidates * members * cem.horizon * cem.iterations
    rows_per_s = rows / seconds
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    peak = matmul_flops_per_second(
        episodes * cem.candidates * members, model_cfg.decoder_width, dtype=dtype, device=device
    )
    return {
        **describe(device),
        "precision": precision,
        "ms_per_action": 1000.0 * seconds / episodes,
        "model_rows_per_s": rows_per_s,
        "peak_fraction": rows_per_s * decoder_flops_per_row(model) / peak,
        "matmul_gflops": peak / 1e9,
    }


def counted_flops(fn: Callable[[], object]) -> tuple[float, float]:
    """Matmul FLOPs (torch's ``FlopCounterMode``: matmuls and convolutions, forward and
    backward; elementwise work is not counted) and wall seconds of one call of ``fn``; the
    counter's per-op overhead is small next to large matmuls, not next to tiny ones."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    t0 = time.perf_counter()
    with counter:
        fn()
    return float(counter.get_total_flops()), time.perf_counter() - t0


def train_step_flops(
    data: Transitions,
    model_cfg: MetaModelConfig,
    train_cfg: TrainConfig,
    device: torch.device | str = "cpu",
) -> float:
    """FLOPs of one training step (forward, backward, optimizer), counted by torch's
    ``FlopCounterMode`` (matmuls and convolutions; elementwise work is not counted)."""
    model = build_model(data, data.action.shape[1], model_cfg, seed=train_cfg.seed)
    trainer = Trainer(PLDMM, model, data, train_cfg, str(device))
    trainer.train_step()  # the first step builds the optimizer's state
    return counted_flops(trainer.train_step)[0]


def train_benchmark(
    obs_dim: int,
    action_dim: int,
    model_cfg: MetaModelConfig,
    steps: int = 50,
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """Fast path (trajectory-major batches) against the naive reference (one trajectory per
    target transition, so contexts are encoded per transition), same model and loss; the fast
    path's achieved GFLOP/s (torch's FLOP counter on one step) and its fraction of this
    machine's fp32 matmul rate, measured in the same run at the decoder's width with one row per
    target transition of a batch."""
    data = synthetic_transitions(obs_dim, action_dim, episodes=200, length=200, seed=seed)
    fast_cfg = TrainConfig(seed=seed)
    ref_cfg = replace(fast_cfg, transitions_per_trajectory=1)
    ref_steps = max(5, steps // 5)
    ref, ref_losses = train_steps_per_second(data, model_cfg, ref_cfg, ref_steps, 2, device)
    fast, fast_losses = train_steps_per_second(data, model_cfg, fast_cfg, steps, device=device)
    flops = train_step_flops(data, model_cfg, fast_cfg, device)
    peak = matmul_flops_per_second(fast_cfg.batch_size, model_cfg.decoder_width, device=device)
    return {
        **describe(device),
        "steps_per_s": fast,
        "gflop_per_step": flops / 1e9,
        "gflops": fast * flops / 1e9,
        "peak_fraction": fast * flops / peak,
        "matmul_gflops": peak / 1e9,
        "reference_steps_per_s": ref,
        "ratio": fast / ref,
        "fast_first_last_loss": [fast_losses[0], fast_losses[-1]],
        "reference_first_last_loss": [ref_losses[0], ref_losses[-1]],
    }


def cpu_and_wall(fn: Callable[[], object]) -> tuple[float, float]:
    """CPU seconds (this process, all threads) and wall seconds of one call of ``fn``."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - t0


def box_shapes(family, what: str) -> tuple[int, gym.spaces.Box]:
    """(obs_dim, action box) of a family with continuous actions; ValueError otherwise."""
    env = family.env(family.nominal)
    obs_dim = int(np.prod(env.observation_space.shape or ()))
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"{what} needs continuous actions; {family.name} has {space}")
    return obs_dim, space


def evaluate_benchmark(
    family,
    model_cfg: MetaModelConfig,
    cem: CEMConfig,
    variants: list[tuple[int, str]],
    steps: int = 3,
    rounds: int = 2,
    members: int = 5,
    device: torch.device | str = "cpu",
) -> list[dict[str, Any]]:
    """§5.4's MPC protocol as evaluate runs it (issue 17): ``episodes`` real episodes in flight
    under one CEM planner, one planner call per time step for all of them, spread evenly over
    the family's test tasks (as many as divide ``episodes``, up to all of them), each task with
    its own personalized members (random latents on one untrained model of the paper's shapes,
    ``members`` per task: :class:`~pldmm_offline.planning.EpisodeModels`), its own generator
    and its own true envs, ``steps`` steps each. ``variants`` are (episodes, precision) pairs,
    run interleaved ``rounds`` times in this process so their rates are side by side under the
    same load; each reports its best round's actions/s (actions planned and executed in the
    real envs over all episodes in flight; also per CPU second of this process, which a shared
    machine's load moves less: a one-episode round lasts seconds and can catch a quiet moment,
    a 100-episode round lasts minutes and cannot) and the decoder's FLOP rate over this machine's
    matmul rate in the same precision, measured in the same run on the decoder's hidden-layer
    shape at the rows the rollout multiplies at once (on the CPU its blocks,
    :data:`~pldmm_offline.planning.ROWS_PER_BLOCK`). The model and the planner run on
    ``device`` (the real envs on the CPU, as in evaluate).
    """
    from pldmm_offline.evaluation import episode_returns, episode_seeds
    from pldmm_offline.planning import ROWS_PER_BLOCK, EpisodeModels

    obs_dim, space = box_shapes(family, "bench evaluate (CEM)")
    action_dim = int(space.shape[0])
    model = MetaModel(obs_dim, action_dim, False, model_cfg).eval().to(device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    bases = [
        PersonalizedModel(
            model,
            torch.randn(members, model_cfg.latent_dim, generator=gen, device="cpu").to(device),
            torch.zeros(members, obs_dim, device=device),
        )
        for _ in family.test_tasks
    ]
    low, high = (torch.as_tensor(b, device=device) for b in (space.low, space.high))
    best: dict[tuple[int, str], float] = {}
    best_cpu: dict[tuple[int, str], float] = {}  # per CPU second of this process
    split: dict[int, int] = {}
    for r in range(rounds):
        for episodes, precision in variants:
            tasks = max(t for t in range(1, len(bases) + 1) if episodes % t == 0)
            per = split[episodes] = episodes // tasks
            owner = np.repeat(np.arange(tasks), per)
            rewards = [family.reward_fn_for(family.test_tasks[j]) for j in range(tasks)]
            models = [bases[j].for_planning(precision) for j in range(tasks)]
            planner = CEMPlanner(
                EpisodeModels(models, torch.as_tensor(owner, device="cpu"), rewards),
                None,
                family.termination_fn,
                low,
                high,
                cem,
                [generator_on(device, 100 * r + j) for j in range(tasks)],
                group_size=per,
            )
            seeds = np.concatenate([episode_seeds(100 * r + j, per) for j in range(tasks)])
            envs_tasks = [family.test_tasks[j] for j in owner]
            t0, c0 = time.perf_counter(), time.process_time()
            episode_returns(family, envs_tasks, planner.act, episodes, seeds, steps, device=device)
            rate = planner.actions / (time.perf_counter() - t0)  # synchronized: actions ran
            cpu_rate = planner.actions / (time.process_time() - c0)
            best[episodes, precision] = max(rate, best.get((episodes, precision), 0.0))
            best_cpu[episodes, precision] = max(cpu_rate, best_cpu.get((episodes, precision), 0))
    flops = decoder_flops_per_row(model) * members * cem.candidates * cem.horizon * cem.iterations
    out = []
    for episodes, precision in variants:
        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        rows = episodes * cem.candidates * members
        if torch.device(device).type == "cpu":  # the rollout's blocks (planning._blocks)
            per_episode = cem.candidates * members
            block = per_episode * max(1, ROWS_PER_BLOCK // per_episode)
            rows = min(rows, block if per_episode < ROWS_PER_BLOCK else ROWS_PER_BLOCK)
        peak = matmul_flops_per_second(rows, model_cfg.decoder_width, 20, dtype, device)
        rate = best[episodes, precision]
        out.append(
            {
                **describe(device),
                "episodes": episodes,
                "tasks": episodes // split[episodes],
                "precision": precision,
                "steps": steps,
                "actions_per_s": rate,
                "actions_per_cpu_s": best_cpu[episodes, precision],
                "ms_per_action": 1000.0 / rate,
                "decoder_gflops": rate * flops / 1e9,
                "peak_fraction": rate * flops / peak,
                "matmul_gflops": peak / 1e9,
                "matmul_rows": rows,
            }
        )
    return out


def methods_benchmark(ctx: Any, stages: list[str], steps: int, warmup: int = 3) -> list[dict]:
    """CPU and wall seconds per training step of each model stage (``train``, ``train:CODE``)
    of ``ctx``'s pipeline at its own settings, on its own training data (the pipeline's
    collect stage, cached in ``ctx.lake``), one stage after another in this run; each beside
    its ratio to the first's CPU seconds. A step is the trainer's (``Trainer.train_step``)
    from the start of the run, so the supervised encoder's are its Eq. 3 pretraining steps."""
    from pldmm.stages.train import model_trainer

    rows: list[dict] = []
    for stage in stages:
        trainer, data, _ = model_trainer(ctx, stage)
        for _ in range(warmup):
            trainer.train_step()
        synchronize(ctx.device)
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        synchronize(ctx.device)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        run = ctx.spec.model_stage(stage)
        rows.append(
            {
                "stage": stage,
                "method": run.method.code,
                "batch_size": run.train.batch_size,
                "train_transitions": len(data),
                "steps": steps,
                "cpu_s_per_step": cpu / steps,
                "wall_s_per_step": wall / steps,
            }
        )
    first = rows[0]["cpu_s_per_step"] if rows else 0.0
    for row in rows:
        row["ratio_to_first"] = row["cpu_s_per_step"] / first if first > 0 else None
    return rows
