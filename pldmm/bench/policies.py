"""Benchmarks of the policy side: the behavior policy and data collection, COMBO's updates, PPO
inside the model, the offline meta-RL baselines' meta-training and the policy stages' true-env
evaluation (one batch against one policy at a time). Numbers for notes, never for tests; each
ratio is measured side by side in one run, as in :mod:`pldmm.bench.method`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from pldmm.bench.method import (
    box_shapes,
    counted_flops,
    cpu_and_wall,
    matmul_flops_per_second,
)
from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.device import describe, synchronize
from pldmm_offline.model import MetaModel, MetaModelConfig


def collection_benchmark(family, trajectories: int = 16, algo: str | None = None) -> dict[str, Any]:
    """ε-mixed collection (behavior policy included) against raw stepping with random actions.

    The behavior policy is an untrained SB3 agent of the default algorithm: the same network
    and inference cost as a trained one. Both sides make the same number of env steps.
    """
    from pldmm_offline.behavior import (
        BehaviorConfig,
        BehaviorPolicy,
        _make_agent,
        default_algo,
        default_hyperparams,
    )
    from pldmm_offline.collection import collect_task

    env = family.env(family.nominal)
    discrete = hasattr(env.action_space, "n")
    algo = algo or default_algo(discrete)
    cfg = BehaviorConfig(algo=algo, hyperparams=default_hyperparams(algo, family.name))
    policy = BehaviorPolicy(_make_agent(env, cfg))
    t0 = time.perf_counter()
    data = collect_task(family, family.nominal, policy, trajectories, 0.2, seed=0)
    collect_s = time.perf_counter() - t0
    steps = len(data)
    raw_s = _random_stepping_seconds(env, steps)
    out = {
        "env_steps": steps,
        "collect_steps_per_s": steps / collect_s,
        "raw_random_steps_per_s": steps / raw_s,  # the family's own env
        "fraction_of_raw": raw_s / collect_s,
        "algo": algo,
    }
    if family.counterpart is not None:  # the plain gymnasium env the family modifies
        plain = gym.make(family.counterpart)
        plain_s = _random_stepping_seconds(plain, steps)
        plain.close()
        out |= {
            "counterpart": family.counterpart,
            "counterpart_random_steps_per_s": steps / plain_s,
            "fraction_of_counterpart": plain_s / collect_s,
        }
    return out


def _random_stepping_seconds(env, steps: int) -> float:
    """Seconds for ``steps`` env steps with random actions (resets included)."""
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - t0


def behavior_benchmark(
    family, algo: str, timesteps: int, eval_episodes: int = 5, seed: int = 0
) -> dict[str, Any]:
    """Wall time and reached return of one behavior-policy budget on the nominal task."""
    from pldmm_offline.behavior import BehaviorConfig, default_hyperparams, train_behavior
    from pldmm_offline.evaluation import episode_returns

    cfg = BehaviorConfig(
        algo=algo,
        timesteps=timesteps,
        seed=seed,
        hyperparams=default_hyperparams(algo, family.name),
    )
    t0 = time.perf_counter()
    policy, _ = train_behavior(family.env(family.nominal), cfg)
    seconds = time.perf_counter() - t0
    returns = episode_returns(
        family,
        family.nominal,
        lambda o, _episodes: torch.as_tensor(np.asarray(policy(o.numpy()))),
        eval_episodes,
        seed + 1,
    )
    return {
        "algo": algo,
        "timesteps": timesteps,
        "train_seconds": seconds,
        "steps_per_s": timesteps / seconds,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
    }


def _untrained_combo(
    obs_dim: int,
    action_dim: int,
    model_cfg: MetaModelConfig,
    cfg,
    rows: int,
    box: gym.spaces.Box | None = None,
    device: torch.device | str = "cpu",
):
    """A COMBO over an untrained personalized model (K = 5 members) of the given shapes on
    ``device``, with ``rows`` random real transitions (drawn on the CPU from the seed, then
    moved), a zero reward and no termination, acting in ``box`` (default [-1, 1]^A)."""
    from pldmm_offline.combo import COMBO
    from pldmm_offline.offpolicy import Batch

    g = torch.Generator().manual_seed(cfg.seed)
    model = MetaModel(obs_dim, action_dim, False, model_cfg).eval().to(device)
    z = torch.randn(5, model_cfg.latent_dim, generator=g).to(device)
    pm = PersonalizedModel(model, z, torch.zeros(5, obs_dim, device=device))
    obs = torch.randn(rows, obs_dim, generator=g)
    real = Batch(
        *(
            t.to(device)
            for t in (
                obs,
                torch.rand(rows, action_dim, generator=g) * 2 - 1,
                torch.randn(rows, generator=g),
                obs + 0.01 * torch.randn(rows, obs_dim, generator=g),
                torch.zeros(rows),
            )
        )
    )

    def zero(o, a, nx):
        return torch.zeros(nx.shape[0], device=nx.device)

    def never(o, a, nx):
        return torch.zeros(nx.shape[0], dtype=torch.bool, device=nx.device)

    low, high = (-np.ones(action_dim), np.ones(action_dim)) if box is None else (box.low, box.high)
    return COMBO(pm, real, zero, never, low, high, cfg)


def combo_benchmark(
    obs_dim: int,
    action_dim: int,
    model_cfg: MetaModelConfig,
    updates: int = 200,
    seed: int = 0,
    rollout_batch: int = 50_000,
    device: torch.device | str = "cpu",
    cfg: Any = None,
) -> dict[str, Any]:
    """COMBO gradient updates per second at ``cfg`` (a :class:`COMBOConfig`; default: its
    defaults, batch 256, 3x256 critics and actor) over an untrained personalized model of the
    given shapes (K = 5 members), on ``device``, where the time goes, and how far from this
    machine's floor that is.

    FLOPs are counted by torch's ``FlopCounterMode`` (matmuls only, forward and backward):
    one gradient update (critics with the conservative term's importance-sampled actions,
    actor, temperature) and one round of model rollouts (``rollout_batch`` start states ×
    ``rollout_length`` steps through the actor and the K members), which COMBO runs every
    ``rollout_every`` updates and which counts towards an update's cost by that share (the
    round is timed under the counter, whose overhead per op is small next to its matmuls).
    ``peak_fraction`` is the updates' FLOP rate over the fp32 matmul rate measured in the same
    run on the same device at the critics' width with the conservative term's row count (its
    share of the update's FLOPs is the largest); ``rollout_peak_fraction`` the same for a
    rollout round at the decoder's width and the rollout batch times K rows.
    """
    from torch.profiler import ProfilerActivity, profile

    from pldmm_offline.combo import COMBOConfig

    # time the gradient updates alone; the rollout round once, by itself
    default = COMBOConfig() if cfg is None else cfg
    cfg = dataclasses.replace(default, seed=seed, rollout_every=10**9, rollout_batch=rollout_batch)
    combo = _untrained_combo(obs_dim, action_dim, model_cfg, cfg, 5000, device=device)
    synchronize(device)

    def rollout() -> None:
        combo.rollout()
        synchronize(device)

    rollout_flops, rollout_s = counted_flops(rollout)  # fills the model buffer once
    for _ in range(10):
        combo.update()
    update_flops = counted_flops(combo.update)[0]
    synchronize(device)

    def timed() -> None:
        for _ in range(updates):
            combo.update()
        synchronize(device)

    cpu, wall = cpu_and_wall(timed)
    rate = updates / wall
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(20):
            combo.update()
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in ops) or 1.0
    top = {e.key: round(e.self_cpu_time_total / total, 3) for e in ops[:6]}
    lse_rows = (cfg.batch_size - int(cfg.batch_size * cfg.real_ratio)) * 3 * cfg.num_action_samples
    peak = matmul_flops_per_second(lse_rows, cfg.hidden, device=device)
    rollout_peak = matmul_flops_per_second(
        cfg.rollout_batch * 5, model_cfg.decoder_width, 10, device=device
    )
    per_update_s = (
        1 / rate + rollout_s * default.rollout_batch / rollout_batch / default.rollout_every
    )
    return {
        **describe(device),
        "updates_per_s": rate,
        "updates_per_cpu_s": updates / cpu,
        "batch_size": cfg.batch_size,
        "hidden": cfg.hidden,
        "layers": cfg.layers,
        "gflop_per_update": update_flops / 1e9,
        "gflops": rate * update_flops / 1e9,
        "peak_fraction": rate * update_flops / peak,
        "matmul_gflops": peak / 1e9,
        "rollout_s": rollout_s,
        "rollout_gflop": rollout_flops / 1e9,
        "rollout_peak_fraction": rollout_flops / rollout_s / rollout_peak,
        "rollout_matmul_gflops": rollout_peak / 1e9,
        "rollout_batch": rollout_batch,
        # at the config's rollout_batch and rollout_every (the round scaled linearly)
        "seconds_per_update_with_rollouts": per_update_s,
        "self_time_share_of_top_ops": top,
    }


def policy_eval_benchmark(
    family,
    tasks: int = 5,
    runs: int = 5,
    episodes: int = 20,
    curve_episodes: int = 5,
    steps: int = 50,
    rounds: int = 2,
    seed: int = 0,
) -> dict[str, Any]:
    """The policy stages' true-env evaluations, one run at a time (the old path: one batch per
    policy) against all runs as one batch (:func:`~pldmm_offline.evaluation.runs_returns`,
    stacked policies), side by side in this process, interleaved ``rounds`` times (each side's
    best round is kept).

    ``ppo``: ``tasks × runs`` untrained SB3 PPO agents (SB3's default MlpPolicy; training does
    not change the evaluation's cost), ``episodes`` episodes each (§5.4's protocol: 5 runs ×
    20 episodes per test task). ``combo``: one COMBO actor per test task (3×256, COMBO's
    defaults), ``curve_episodes`` episodes each (one point of the learning curve). Episodes run
    at most ``steps`` steps. ``max_return_difference`` compares the two paths' per-episode
    returns (the same seeds; the stacked policies round differently in the last bit).
    """
    from stable_baselines3 import PPO

    from pldmm_offline.combo import COMBOConfig, actors_act
    from pldmm_offline.evaluation import Run, episode_returns, runs_returns, stateless
    from pldmm_offline.ppo import policies_act, policy_act

    test = [family.test_tasks[i % len(family.test_tasks)] for i in range(tasks)]
    env = family.env(family.nominal)
    agents = [PPO("MlpPolicy", env, seed=seed + j, device="cpu") for j in range(tasks * runs)]
    ppo_runs = [Run(test[j // runs], episodes, seed + j) for j in range(tasks * runs)]
    sides: dict[str, tuple[Callable[[], list[np.ndarray]], Callable[[], list[np.ndarray]]]] = {
        "ppo": (
            lambda: [
                episode_returns(family, r.task, stateless(policy_act(a)), r.episodes, r.seed, steps)
                for a, r in zip(agents, ppo_runs, strict=True)
            ],
            lambda: runs_returns(family, ppo_runs, lambda o: policies_act(agents, o), steps),
        )
    }
    space = env.action_space
    if isinstance(space, gym.spaces.Box):
        obs_dim, action_dim = int(np.prod(env.observation_space.shape or ())), space.shape[0]
        combos = [
            _untrained_combo(
                obs_dim,
                action_dim,
                MetaModelConfig(),
                COMBOConfig(seed=seed + j, model_buffer=8),
                8,
                space,
            )
            for j in range(tasks)
        ]
        combo_runs = [Run(t, curve_episodes, seed + j) for j, t in enumerate(test)]
        sides["combo"] = (
            lambda: [
                episode_returns(family, r.task, stateless(c.act), r.episodes, r.seed, steps)
                for c, r in zip(combos, combo_runs, strict=True)
            ],
            lambda: runs_returns(family, combo_runs, lambda o: actors_act(combos, o), steps),
        )
    env.close()
    out: dict[str, Any] = {"tasks": tasks, "runs": runs, "steps": steps}
    for name, (alone, together) in sides.items():
        best = {"alone": math.inf, "together": math.inf}
        returns: dict[str, list[np.ndarray]] = {}
        for _ in range(rounds):
            for side, fn in (("alone", alone), ("together", together)):
                t0 = time.perf_counter()
                returns[side] = fn()
                best[side] = min(best[side], time.perf_counter() - t0)
        a, b = np.concatenate(returns["alone"]), np.concatenate(returns["together"])
        out[name] = {
            "policies": len(returns["alone"]),
            "episodes": int(a.size),
            "alone_s": best["alone"],
            "together_s": best["together"],
            "speedup": best["alone"] / best["together"],
            "max_return_difference": float(np.abs(a - b).max()),
        }
    return out


def ppo_benchmark(family, model_cfg: MetaModelConfig, timesteps: int, members: int = 5):
    """PPO inside an untrained personalized model of the family's shapes and the paper's
    model (the ``ppo`` stage's inner loop: :func:`~pldmm_offline.ppo.train_ppo_in_model` at
    its defaults, 16 model rollouts per step), ``timesteps`` model steps, in model steps per
    CPU second and per wall second."""
    from pldmm_offline.ppo import PPOConfig, train_ppo_in_model

    obs_dim, space = box_shapes(family, "bench ppo")
    action_dim = int(space.shape[0])
    g = torch.Generator().manual_seed(0)
    model = MetaModel(obs_dim, action_dim, False, model_cfg).eval()
    env = family.env(family.nominal)
    starts = torch.as_tensor(np.stack([env.reset(seed=k)[0] for k in range(members)]))
    env.close()
    pm = PersonalizedModel(model, torch.randn(members, model_cfg.latent_dim, generator=g), starts)
    cfg = PPOConfig(timesteps=timesteps)
    done: list[int] = []
    cpu, wall = cpu_and_wall(
        lambda: done.append(train_ppo_in_model(pm, family, family.nominal, cfg)[0].num_timesteps)
    )
    steps = done[0]  # SB3 finishes its rollout: a multiple of num_envs x n_steps
    return {
        "timesteps": steps,
        "num_envs": cfg.num_envs,
        "steps_per_cpu_s": steps / cpu,
        "steps_per_s": steps / wall,
    }


def omrl_benchmark(family, code: str, cfg: Any, steps: int, rows: int = 2000) -> dict[str, Any]:
    """An offline meta-RL baseline (``code``: FOCAL, MACAW, MerPO) at ``cfg`` (its config
    dataclass: the defaults, or a pipeline's table) on random data of the family's shapes, one
    batch of ``rows`` per training task, in CPU seconds of each part of its run:

    * ``pretrain_cpu_s``: what it trains before meta-training (FOCAL's encoder, MerPO's model,
      its training tasks' latents and behaviour cloning), each step count cut to ``steps``;
    * ``first_step_cpu_s``: the first meta-training step alone, which holds MerPO's first round
      of model rollouts (RAC runs one every ``rollout_every`` steps);
    * ``steps_per_cpu_s`` (and per wall second): the ``steps`` steps after it;
    * ``cpu_s_per_step_with_rollouts`` (a config with ``rollout_every``): a step's cost with its
      share of a rollout round (the first step's excess over a later one), what a long run pays;
    * ``adapt_cpu_s``: the test-time adaptation of one task from ``rows // 10`` transitions
      (FOCAL's encoding, MACAW's inner steps; MerPO's behaviour cloning and RAC, each cut to
      ``steps`` steps, with RAC's first rollout round).

    A short run's steps per CPU second would otherwise include MerPO's rollout round: with 5
    steps, most of their time (session 12: 5.3 CPU-s a step at the defaults, where a later step
    takes a fifth of it)."""
    from pldmm_offline.offpolicy import Batch
    from pldmm_offline.omrl.registry import methods

    obs_dim, space = box_shapes(family, f"bench omrl {code}")
    action_dim = int(space.shape[0])
    ctor = methods()[code][1]
    cut = ("encoder_steps", "model_steps", "bc_steps", "adapt_steps")
    known = {f.name for f in dataclasses.fields(cfg)}
    cfg = dataclasses.replace(cfg, steps=steps + 1, **{k: steps for k in cut if k in known})
    g = torch.Generator().manual_seed(0)

    def task(n: int) -> Batch:
        obs = torch.randn(n, obs_dim, generator=g)
        action = torch.rand(n, action_dim, generator=g) * 2 - 1
        nxt = obs + 0.01 * torch.randn(n, obs_dim, generator=g)
        return Batch(obs, action, torch.randn(n, generator=g), nxt, torch.zeros(n))

    train = [task(rows) for _ in family.train_tasks]
    method = ctor(train, cfg)
    pre_cpu = cpu_and_wall(method.pretrain)[0]
    first = cpu_and_wall(method.train_step)[0]

    def meta_train() -> None:
        while method.step < steps + 1:
            method.train_step()

    cpu, wall = cpu_and_wall(meta_train)
    context = task(max(rows // 10, 1))
    adapt = cpu_and_wall(lambda: method.adapt(context))[0]
    out: dict[str, Any] = {"method": code, "train_tasks": len(train), "steps": steps}
    out |= {"hidden": cfg.hidden, "layers": cfg.layers, "batch_size": cfg.batch_size}
    out |= {"steps_per_cpu_s": steps / cpu, "steps_per_s": steps / wall}
    out |= {"first_step_cpu_s": first}
    if "rollout_every" in known:
        per_step = cpu / steps
        out["cpu_s_per_step_with_rollouts"] = (
            per_step + max(first - per_step, 0.0) / cfg.rollout_every
        )
    if known & {"encoder_steps", "model_steps", "bc_steps"}:
        out["pretrain_cpu_s"] = pre_cpu
    out["adapt_cpu_s"] = adapt
    return out
