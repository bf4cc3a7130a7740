"""Policy-generation stages on the personalized models (§4.3, §5.4): PPO inside the model
("OURS + PPO") and COMBO with conservative critics. Both evaluate in the true test env."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from pldmm.engine import stopping
from pldmm.engine.context import (
    StageContext,
    dataset_tasks,
    load_personalized,
    load_split,
    seed_for,
    shelf,
)
from pldmm.engine.errors import PipelineError
from pldmm.lake.store import ArtifactWriter
from pldmm.lake.tensors import load_pt
from pldmm.lake.work import WorkArea
from pldmm_offline.adaptation import Personalized
from pldmm_offline.combo import COMBO, actors_act, train_combos
from pldmm_offline.data import Transitions
from pldmm_offline.device import to_cpu
from pldmm_offline.evaluation import (
    Policy,
    Run,
    Summary,
    episode_returns,
    runs_returns,
    stateless,
    zero_action,
)
from pldmm_offline.families import TaskFamily
from pldmm_offline.offpolicy import Batch as ComboBatch
from pldmm_offline.omrl.protocol import Resumable
from pldmm_offline.omrl.registry import methods
from pldmm_offline.ppo import PPOConfig, policies_act, ppo_in_model, train_ppo_in_model


# ----- ppo --------------------------------------------------------------------------------
def returns_together(
    ctx: StageContext, runs: list[Run], act_of: Callable[[np.ndarray], Policy]
) -> list[np.ndarray]:
    """:func:`~pldmm_offline.evaluation.runs_returns` in the pipeline's true envs."""
    steps = ctx.spec.evaluate.max_episode_steps or None
    return runs_returns(ctx.family, runs, act_of, steps, device=ctx.device)


_NOT_TRAINED = frozenset({"repeats", "eval_episodes", "eval_repeats", "evaluate"})  # ppo's key


def _ppo_runs(
    ctx: StageContext,
    cfg: PPOConfig,
    models: dict[str, Personalized],
    tasks: list[dict],
    work: WorkArea,
    w: ArtifactWriter,
) -> list[tuple[int, int, Any, list]]:
    """Every (task, run) of the PPO stage, trained, or loaded from its unit on ``work`` (one
    sealed unit per run: its weights and learning curve), its weights copied into the
    artifact: (task index, run, agent, curve), task-major."""
    fam, out = ctx.family, []
    for i, t in enumerate(tasks):
        tid, params = t["task_id"], t["params"]
        for r in range(cfg.repeats):
            run_cfg = dataclasses.replace(cfg, seed=seed_for(cfg.seed, i, 1, r))
            suffix = "" if r == 0 else f"-run{r}"
            unit = f"{tid}{suffix}"  # one unit per trained run: a kill loses at most one run
            if (done := work.unit(unit)) is None:
                stopping.check(f"ppo: {unit}")  # the runs trained so far are sealed units
                name = tid if cfg.repeats == 1 else f"{tid} run {r + 1}/{cfg.repeats}"
                with ctx.reporter.bar(f"ppo: {name} in the model", cfg.timesteps) as bar:
                    agent, curve = train_ppo_in_model(models[tid], fam, params, run_cfg, bar.update)
                with work.write_unit(unit) as tmp:
                    torch.save(to_cpu(agent.policy.state_dict()), tmp / "policy.pt")
                    (tmp / "curve.json").write_text(json.dumps(curve))
                done = work.unit(unit)  # the weights as trained, sealed
                assert done is not None
            else:  # trained by an earlier run of the stage: its weights, in a fresh agent
                agent, _ = ppo_in_model(models[tid], fam, params, run_cfg)
                agent.policy.load_state_dict(load_pt(done / "policy.pt", map_location=ctx.device))
                curve = json.loads((done / "curve.json").read_text())
                ctx.reporter.log(f"ppo: {unit} trained by an earlier run, reused")
            shutil.copyfile(done / "policy.pt", w.file(f"ppo-{tid}{suffix}.pt"))  # byte for byte
            out.append((i, r, agent, curve))
    return out


def stage_ppo(ctx: StageContext, w: ArtifactWriter) -> None:
    """PPO inside each test task's personalized model, evaluated in the true test env (§5.4):
    ``repeats`` independent runs per task, each evaluated on its own episodes; the episodes of
    every run of every task are stepped as one batch once all runs are trained."""
    cfg = ctx.spec.ppo
    assert cfg is not None  # the stage runs only with a [ppo] table (plan)
    models = load_personalized(ctx)
    tasks = dataset_tasks(ctx, "test")
    agents, runs, curves = [], [], []  # per (task, repeat), task-major
    episodes = cfg.eval_episodes * cfg.eval_repeats
    # the trained runs are shelved by what decides them: not the number of runs, nor how they
    # are evaluated, so a stage that grows `repeats` or its evaluation trains only what is new
    config = ctx.keys["ppo"].inputs["config"]
    what = {"part": "runs", "config": {k: v for k, v in config.items() if k not in _NOT_TRAINED}}
    with shelf(ctx, "ppo", what, ["adapt"]) as work:
        trained = _ppo_runs(ctx, cfg, models, tasks, work, w)
    for i, r, agent, curve in trained:
        agents.append(agent)
        runs.append(Run(tasks[i]["params"], episodes, seed_for(cfg.seed, i, 2, r)))
        curves.append(curve)
    ctx.reporter.log(f"ppo: {len(runs) * episodes} evaluation episodes in the true envs")
    returns = returns_together(ctx, runs, lambda owner: policies_act(agents, owner))
    results = []
    for i, t in enumerate(tasks):
        mine = slice(i * cfg.repeats, (i + 1) * cfg.repeats)
        per_repeat = [r.reshape(cfg.eval_repeats, cfg.eval_episodes) for r in returns[mine]]
        task_returns = np.concatenate(per_repeat)  # (repeats * eval_repeats, eval_episodes)
        results.append(
            {
                "task_id": t["task_id"],
                "params": t["params"],
                "ppo_return": Summary.of(task_returns.mean(axis=1)).to_dict(),
                "ppo_returns": task_returns.tolist(),
                "learning_curve": curves[mine][0],
                "learning_curves": curves[mine],
                "model_divergence": divergence(curves[mine]),
            }
        )
    w.file("results.json").write_text(json.dumps(results, indent=2))
    keep = ("task_id", "ppo_return", "model_divergence")
    w.metrics = {"results": [{k: r[k] for k in keep} for r in results]}


def divergence(curves: list[list[dict]]) -> dict:
    """How often the personalized model diverged under PPO, over all runs of a task: model
    episodes ended, those cut short by divergence (truncated, see ``pldmm_offline/vec_env.py``)
    and their share."""
    last = [c[-1] for c in curves if c]  # each curve's counts are cumulative
    n, d = sum(int(r["episodes"]) for r in last), sum(int(r["diverged"]) for r in last)
    return {"episodes": n, "diverged": d, "rate": d / n if n else 0.0}


# ----- combo ------------------------------------------------------------------------------
def task_reward(fam: TaskFamily, pm: Personalized, params: dict):
    """The reward a policy optimizes for a test task: the model's inferred reward when the
    reward is what varies (§5.1.2), else the task's known reward (the paper's setting, §5.1)."""
    return pm.reward_fn() if pm.learns_reward else fam.reward_fn_for(params)


def _real_batch(
    fam: TaskFamily | None, reward_fn, data: Transitions, relabel: bool, device: torch.device
) -> ComboBatch:
    """A task's transitions as tensors on ``device`` (moved there once)."""
    obs, act, nxt = (
        torch.as_tensor(getattr(data, k), device=device) for k in ("obs", "action", "next_obs")
    )
    if relabel:  # another task's transitions: the test task's reward and termination
        assert fam is not None
        reward = reward_fn(obs, act, nxt)
        done = fam.termination_fn(obs, act, nxt).float()
    else:
        reward = torch.as_tensor(data.reward, device=device)
        done = torch.as_tensor(data.terminated, device=device).float()
    return ComboBatch(obs, act, reward, nxt, done)


def stage_combo(ctx: StageContext, w: ArtifactWriter) -> None:
    """COMBO per test task with the personalized model (§4.3), evaluated in the true env. The
    test tasks' runs advance in lockstep (:func:`~pldmm_offline.combo.train_combos`), so each
    point of the learning curves, and the final evaluation, is one batch of true-env episodes
    over every test task."""
    cfg, fam = ctx.spec.combo, ctx.family
    assert cfg is not None  # the stage runs only with a [combo] table (plan)
    space = fam.env(fam.nominal).action_space
    if not isinstance(space, gym.spaces.Box):
        raise PipelineError(f"COMBO needs continuous actions; {fam.name} has {space}")
    models = load_personalized(ctx)
    train_parts = load_split(ctx, "train") if cfg.use_train_data else []
    work = ctx.lake.work(ctx.keys["combo"].kind, ctx.keys["combo"].key)
    combos, tasks = [], []
    for i, (task, data) in enumerate(load_split(ctx, "test")):
        tid, params = task["task_id"], task["params"]
        reward_fn = task_reward(fam, models[tid], params)
        parts = [_real_batch(fam, reward_fn, data, False, ctx.device)]
        parts += [_real_batch(fam, reward_fn, d, True, ctx.device) for _, d in train_parts]
        real = ComboBatch(*(torch.cat([getattr(p, f) for p in parts]) for f in ComboBatch._fields))
        run_cfg = dataclasses.replace(cfg, seed=seed_for(cfg.seed, i))
        combo = COMBO(
            models[tid],
            real,
            reward_fn,
            fam.termination_fn,
            space.low,
            space.high,
            run_cfg,
        )
        state = work.load_checkpoint(tid)  # hashed, replaced atomically (pldmm.lake.work)
        if state is not None:
            combo.load_state_dict(state)
            ctx.reporter.log(f"combo: {tid} resuming at gradient step {combo.step}")
        combos.append(combo)
        tasks.append(task)

    def save(j: int, c: COMBO) -> None:
        work.save_checkpoint(tasks[j]["task_id"], c.state_dict())

    def evaluate(due: list[int]) -> list[np.ndarray]:  # the curve's episodes, fixed per task
        runs = [Run(tasks[j]["params"], cfg.eval_episodes, seed_for(cfg.seed, j, 3)) for j in due]
        return returns_together(
            ctx, runs, lambda owner: actors_act([combos[j] for j in due], owner)
        )

    done = [c.step for c in combos]
    label = f"combo: {len(combos)} test tasks"
    with ctx.reporter.bar(label, cfg.steps * len(combos)) as bar:
        bar.update(sum(done))

        def progress(j: int, step: int) -> None:
            done[j] = step
            bar.update(sum(done))

        curves = train_combos(combos, evaluate, save, progress, stop=stopping.stop_now)
    if any(c.step < c.cfg.steps for c in combos):  # a stop request, every COMBO saved
        raise stopping.Stopped(
            f"combo: stopped at gradient step {min(c.step for c in combos)} of {cfg.steps} "
            f"({stopping.requested()}); its checkpoints resume it"
        )
    for task, combo in zip(tasks, combos, strict=True):
        torch.save(to_cpu(combo.actor.state_dict()), w.file(f"combo-{task['task_id']}.pt"))
    ev = ctx.spec.evaluate
    episodes = ev.mpc_episodes or cfg.eval_episodes  # [evaluate] may plan no episodes
    runs = [
        Run(t["params"], episodes * ev.mpc_repeats, seed_for(cfg.seed, i, 2))
        for i, t in enumerate(tasks)
    ]
    final = returns_together(ctx, runs, lambda owner: actors_act(combos, owner))
    # the floor of C6's gate: doing nothing, on the same episodes
    floor = returns_together(ctx, runs, lambda owner: zero_action(space.low, space.high))
    results = []
    for task, combo, curve, returns, still in zip(tasks, combos, curves, final, floor, strict=True):
        per_repeat = returns.reshape(ev.mpc_repeats, episodes)
        results.append(
            {
                "task_id": task["task_id"],
                "params": task["params"],
                "combo_return": Summary.of(per_repeat.mean(axis=1)).to_dict(),
                "combo_returns": per_repeat.tolist(),
                "zero_action_return": Summary.of(still).to_dict(),  # over the same episodes
                "learning_curve": curve,
                "combo_curve": curve_points(curve),
                "model_transitions_dropped": combo.dropped,
            }
        )
    w.file("results.json").write_text(json.dumps(results, indent=2))
    keep = ("task_id", "combo_return", "combo_curve", "zero_action_return")
    w.metrics = {"results": [{k: r[k] for k in keep} for r in results]}


def curve_points(curve: list[dict]) -> list[list[float]]:
    """A learning curve as Figs. 3-4 plot it: ``[gradient step, mean, std]`` of the test
    return in the true env, the first point (step 0) the zero-shot return."""
    return [[c["gradient_steps"], c["return"], c.get("return_std", 0.0)] for c in curve]


# ----- focal ------------------------------------------------------------------------------
def _unit_batch(data: Transitions, low: torch.Tensor, high: torch.Tensor) -> ComboBatch:
    """A task's transitions with actions scaled to [-1, 1] (the actors' scale), on the device
    of ``low`` and ``high``."""
    b = _real_batch(None, None, data, False, low.device)  # type: ignore[arg-type]
    unit = (2 * (b.action - low) / (high - low) - 1).clamp(-1, 1)
    return b._replace(action=unit)


# seconds of meta-training between checkpoints where no curve point falls (MerPO's meta steps
# take seconds each: a run whose curve has two points would otherwise resume from step 0); a
# checkpoint restores the run draw for draw (omrl.protocol.Resumable), so its timing is no
# part of the key and changes no result
OMRL_CHECKPOINT_S = 600.0


def stage_omrl(code: str, ctx: StageContext, w: ArtifactWriter) -> None:
    """An offline meta-RL baseline ``code`` (``pldmm_offline.omrl.registry.methods()``: FOCAL,
    MACAW, MerPO; PLDMM paper §5.2) on the training tasks' data, then per test task adapted on
    its test trajectories (the paper's five, §5.4) and evaluated in the true test env. The curve
    is over meta-training gradient steps (Figs. 3-4), at step 0 and every ``eval_every`` steps,
    each point the adapted policy's return; ``zero_shot_return`` is the final policy before any
    update on the test task (for FOCAL, which takes none, its return)."""
    cfg, fam = getattr(ctx.spec, code), ctx.family
    assert cfg is not None  # the stage runs only with its table (plan)
    space = fam.env(fam.nominal).action_space
    if not isinstance(space, gym.spaces.Box):
        raise PipelineError(f"{code} needs continuous actions; {fam.name} has {space}")
    low = torch.as_tensor(space.low, dtype=torch.float32, device=ctx.device)
    high = torch.as_tensor(space.high, dtype=torch.float32, device=ctx.device)
    train = [_unit_batch(d, low, high) for _, d in load_split(ctx, "train")]
    test = [(t, _unit_batch(d, low, high)) for t, d in load_split(ctx, "test")]
    method = methods()[code][1](train, cfg)
    curves: dict[str, list[list[float]]] = {t["task_id"]: [] for t, _ in test}
    work = ctx.lake.work(ctx.keys[code].kind, ctx.keys[code].key)
    resumable = isinstance(method, Resumable) and bool(method.RESUMABLE)
    saved = work.load_checkpoint("meta-training", ctx.device) if resumable else None
    if saved is not None and saved.get("pretraining") is not None:
        pre_losses = cast(Resumable, method).restore_pretraining(saved["pretraining"])
        ctx.reporter.log(f"{code}: pretraining restored from the checkpoint")
    else:  # deterministic: a resumed run of a method without pretraining_state pretrains again
        pre_losses = method.pretrain()

    def returns_of(i: int, params: dict, adapted: Any) -> np.ndarray:
        def to_env(obs: torch.Tensor) -> torch.Tensor:
            return low + (method.act(obs, adapted) + 1) * (high - low) / 2

        return episode_returns(
            fam,
            params,
            stateless(to_env),
            cfg.eval_episodes,
            seed_for(cfg.seed, i, 3),
            ctx.spec.evaluate.max_episode_steps or None,
            device=ctx.device,
        )

    saved_at = time.monotonic()

    def checkpoint() -> None:
        """The state a killed run resumes from (resumable methods): the trainer's and the
        curve so far."""
        nonlocal saved_at
        if resumable:
            trainer = cast(Resumable, method)
            state = {"method": trainer.training_state(), "curves": curves}
            if (pretraining := trainer.pretraining_state()) is not None:
                state["pretraining"] = pretraining
            work.save_checkpoint("meta-training", to_cpu(state))
        saved_at = time.monotonic()

    def evaluate() -> None:
        """A curve point on every test task, then the checkpoint."""
        for i, (t, b) in enumerate(test):
            r = returns_of(i, t["params"], method.adapt(b))
            curves[t["task_id"]].append([method.step, float(np.mean(r)), float(np.std(r))])
        checkpoint()

    if saved is not None:
        cast(Resumable, method).restore_training_state(saved["method"])
        curves = saved["curves"]
        ctx.reporter.log(f"{code}: resuming meta-training at step {method.step}")
    else:  # pretrained: a kill in the first curve point (MerPO: ~800 CPU-s) keeps pretraining
        checkpoint()
    if not any(curves.values()):  # the curve's point at step 0
        evaluate()
    with ctx.reporter.bar(f"{code}: meta-training", cfg.steps) as bar:
        while method.step < cfg.steps:
            method.train_step()
            bar.update(method.step)
            if method.step % cfg.eval_every == 0 or method.step == cfg.steps:
                evaluate()
            elif resumable and time.monotonic() - saved_at >= OMRL_CHECKPOINT_S:
                checkpoint()  # between curve points too: a long meta-training loses little
            if method.step < cfg.steps and (why := stopping.requested()) is not None:
                if resumable:
                    checkpoint()
                kept = "its checkpoint resumes it" if resumable else "not resumable: it restarts"
                raise stopping.Stopped(
                    f"{code}: stopped at meta-training step {method.step} of {cfg.steps} "
                    f"({why}); {kept}"
                )
    torch.save(to_cpu(method.state_dict()), w.file(f"{code}.pt"))
    results = []
    for i, (t, b) in enumerate(test):
        c = curves[t["task_id"]]
        zero = returns_of(i, t["params"], method.unadapted(b))
        still = episode_returns(  # C6's floor: doing nothing, on the final point's episodes
            fam,
            t["params"],
            zero_action(space.low, space.high),
            cfg.eval_episodes,
            seed_for(cfg.seed, i, 3),
            ctx.spec.evaluate.max_episode_steps or None,
            device=ctx.device,
        )
        results.append(
            {
                "task_id": t["task_id"],
                "params": t["params"],
                "policy_return": {"mean": c[-1][1], "std": c[-1][2]},
                "zero_shot_return": {"mean": float(np.mean(zero)), "std": float(np.std(zero))},
                "zero_action_return": Summary.of(still).to_dict(),
                "curve": c,
            }
        )
    doc = {"pretrain_losses": pre_losses, "results": results}
    w.file("results.json").write_text(json.dumps(doc))
    keep = ("task_id", "policy_return", "zero_shot_return", "zero_action_return", "curve")
    w.metrics = {"results": [{k: r[k] for k in keep} for r in results]}
