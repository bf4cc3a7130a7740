"""Behavior policies (paper Appendix B.1.5): an SB3 agent trained online on the nominal task.

The paper uses DQN for the discrete families. A trained policy is kept as its policy network's
weights plus the hyperparameters that rebuild it, loaded with ``torch.load(weights_only=True)``,
so loading never unpickles anything (SB3's own ``.zip`` format cloudpickles parts of its data).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from .ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, Range, RangedConfig, check_values

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"dqn": DQN, "ppo": PPO, "sac": SAC}

# RL-Zoo's tuned DQN settings for CartPole-v1.
DQN_CARTPOLE = {
    "learning_rate": 2.3e-3,
    "batch_size": 64,
    "buffer_size": 100_000,
    "learning_starts": 1000,
    "gamma": 0.99,
    "target_update_interval": 10,
    "train_freq": 256,
    "gradient_steps": 128,
    "exploration_fraction": 0.16,
    "exploration_final_eps": 0.04,
    "policy_kwargs": {"net_arch": [256, 256]},
}


# RL-Zoo's tuned DQN settings for MountainCar-v0.
DQN_MOUNTAINCAR = {
    "learning_rate": 4e-3,
    "batch_size": 128,
    "buffer_size": 10_000,
    "learning_starts": 1000,
    "gamma": 0.98,
    "target_update_interval": 600,
    "train_freq": 16,
    "gradient_steps": 8,
    "exploration_fraction": 0.2,
    "exploration_final_eps": 0.07,
    "policy_kwargs": {"net_arch": [256, 256]},
}
# SAC with SB3's defaults but an earlier start, so laptop budgets learn something.
SAC_DEFAULT = {"learning_starts": 1000}


def default_algo(discrete: bool) -> str:
    """DQN for discrete actions (as in the paper, B.1.5); SAC for continuous ones (the paper
    uses PPO; SAC reaches useful returns in far fewer environment steps on a CPU)."""
    return "dqn" if discrete else "sac"


def default_hyperparams(algo: str, family: str) -> dict[str, Any]:
    """Tuned settings where we have them, keyed by algorithm and family."""
    if algo == "dqn" and family.startswith("cartpole"):
        return dict(DQN_CARTPOLE)
    if algo == "dqn" and family.startswith("mountaincar"):
        return dict(DQN_MOUNTAINCAR)
    if algo == "sac":
        return dict(SAC_DEFAULT)
    return {}


@dataclass(frozen=True)
class BehaviorConfig(RangedConfig):
    """How the behavior policy is trained (B.1.5).

    ``algo = "auto"`` and ``hyperparams`` are resolved when a pipeline is read: the algorithm
    by the action space (:func:`default_algo`), the hyperparameters as
    :func:`default_hyperparams` updated with the ones given.

    B.1.5 trains each policy "to achieve rewards of approximately" a target (200 for CartPole).
    ``target_return`` says that: every ``check_every`` steps the policy is scored on
    ``eval_episodes`` deterministic episodes of the nominal task, the best-scoring weights are
    kept, and training stops at the first check that reaches the target (``timesteps`` is
    then a cap). Without a target the policy is the one of the last step, as before; the two
    target fields are then left out of :meth:`to_dict`, so the keys of pipelines without a
    target are what they were before the fields existed.
    """

    algo: str = "auto"  # auto | dqn | ppo | sac
    # environment steps of online training (a cap with a target)
    timesteps: Annotated[int, COUNT] = 50_000
    eval_episodes: Annotated[int, COUNT] = 20  # episodes used to measure the return it reached
    hyperparams: dict[str, Any] = field(default_factory=dict[str, Any])  # SB3 keyword arguments
    seed: Annotated[int, NONNEGATIVE] = 0
    # stop at the first check reaching it; keep the best
    target_return: Annotated[float | None, Range()] = None
    # environment steps between checks (with a target only)
    check_every: Annotated[int, COUNT] = 5000

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.target_return is None:
            del d["target_return"], d["check_every"]
        return d


class BehaviorPolicy:
    """A trained SB3 agent used as a batched, deterministic policy."""

    def __init__(self, agent: BaseAlgorithm) -> None:
        self.agent = agent

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs (B, S) -> actions (B,) or (B, A)."""
        actions, _ = self.agent.predict(obs, deterministic=True)
        return actions

    def save(self, path: Path) -> None:
        torch.save(self.agent.policy.state_dict(), path)

    @staticmethod
    def load(path: Path, env: gym.Env, cfg: BehaviorConfig) -> BehaviorPolicy:
        return BehaviorPolicy.from_state_dict(
            torch.load(path, weights_only=True, map_location="cpu"), env, cfg
        )

    @staticmethod
    def from_state_dict(state: dict[str, Any], env: gym.Env, cfg: BehaviorConfig) -> BehaviorPolicy:
        """The policy from the weights :meth:`save` wrote (loaded by the caller)."""
        agent = _make_agent(env, cfg)
        agent.policy.load_state_dict(state)
        return BehaviorPolicy(agent)


def _make_agent(env: gym.Env, cfg: BehaviorConfig) -> BaseAlgorithm:
    try:
        cls = ALGORITHMS[cfg.algo]
    except KeyError:
        raise ValueError(
            f"unknown behavior algo {cfg.algo!r} (known: {sorted(ALGORITHMS)})"
        ) from None
    return cls("MlpPolicy", env, seed=cfg.seed, verbose=0, device="cpu", **cfg.hyperparams)


# Ranges of the SB3 keyword arguments we know (DQN, SAC, PPO); any other number must be finite.
HYPERPARAM_RANGES = {
    "learning_rate": POSITIVE,
    "buffer_size": COUNT,
    "learning_starts": NONNEGATIVE,
    "batch_size": COUNT,
    "tau": FRACTION,
    "gamma": FRACTION,
    "train_freq": COUNT,
    "target_update_interval": COUNT,
    "exploration_fraction": FRACTION,
    "exploration_initial_eps": FRACTION,
    "exploration_final_eps": FRACTION,
    "max_grad_norm": POSITIVE,
    "n_steps": COUNT,
    "n_epochs": COUNT,
    "gae_lambda": FRACTION,
    "clip_range": POSITIVE,
    "ent_coef": NONNEGATIVE,
    "vf_coef": NONNEGATIVE,
}


def check_hyperparams(env: gym.Env, cfg: BehaviorConfig) -> None:
    """Raise :class:`ValueError` when ``cfg.hyperparams`` is not something SB3 trains with:
    a known number out of its range, or an agent that cannot be built on ``env`` (an unknown
    keyword, a wrong type). Builds the agent, trains nothing."""
    check_values(cfg.hyperparams, HYPERPARAM_RANGES, prefix="hyperparams.")
    try:
        _make_agent(env, cfg)
    except (TypeError, ValueError, AssertionError, KeyError) as e:
        raise ValueError(f"hyperparams: SB3 {cfg.algo.upper()} refuses them: {e}") from None


class TargetReturn(BaseCallback):
    """Score the policy every ``cfg.check_every`` steps on ``eval_env`` (deterministic, seeded
    the same at every check, so checks compare policies on the same episodes); keep the
    best-scoring weights; stop once a score reaches ``cfg.target_return``."""

    def __init__(self, eval_env: gym.Env[Any, Any], cfg: BehaviorConfig) -> None:
        super().__init__()
        self.eval_env, self.cfg = DummyVecEnv([lambda: Monitor(eval_env)]), cfg
        self.best_return, self.best_step = -float("inf"), 0
        self.best_state: dict[str, torch.Tensor] | None = None
        self.checks: list[tuple[int, float]] = []  # (step, mean return)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.cfg.check_every:
            return True
        self.eval_env.seed(self.cfg.seed + 1)
        scores = evaluate_policy(
            self.model, self.eval_env, n_eval_episodes=self.cfg.eval_episodes, deterministic=True
        )
        mean = float(np.mean(scores[0]))  # (mean, std) of the episodes' returns
        self.checks.append((self.num_timesteps, mean))
        if mean > self.best_return:
            self.best_return, self.best_step = mean, self.num_timesteps
            self.best_state = {
                k: v.detach().clone() for k, v in self.model.policy.state_dict().items()
            }
        assert self.cfg.target_return is not None
        return mean < self.cfg.target_return


def train_behavior(
    env: gym.Env[Any, Any],
    cfg: BehaviorConfig,
    callback: BaseCallback | None = None,
    eval_env: gym.Env[Any, Any] | None = None,
) -> tuple[BehaviorPolicy, dict[str, Any]]:
    """Train ``cfg.algo`` on ``env`` for ``cfg.timesteps`` steps, or, with
    ``cfg.target_return``, until a check on ``eval_env`` (the nominal task) reaches it, keeping
    the best-scoring weights. Returns the policy and what the checks found (``{}`` without a
    target): ``stopped_at``, ``best_check_return``, ``best_check_step`` and ``checks``."""
    agent = _make_agent(env, cfg)
    target = None
    if cfg.target_return is not None:
        if eval_env is None:
            raise ValueError("a behavior target_return needs an eval_env to check it on")
        target = TargetReturn(eval_env, cfg)
    callbacks = [c for c in (callback, target) if c is not None]
    agent.learn(total_timesteps=cfg.timesteps, callback=CallbackList(callbacks), progress_bar=False)
    if target is None:
        return BehaviorPolicy(agent), {}
    if target.best_state is not None:
        agent.policy.load_state_dict(target.best_state)
    info = {
        "stopped_at": int(agent.num_timesteps),
        "best_check_return": target.best_return,
        "best_check_step": target.best_step,
        "checks": [[s, r] for s, r in target.checks],
    }
    return BehaviorPolicy(agent), info
