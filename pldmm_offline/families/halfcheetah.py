"""HalfCheetah with scaled link masses or joint damping (paper Appendix B.1.3, Table 5).

The env is gymnasium's ``HalfCheetah-v5`` (its class, default arguments) inside a
:class:`~._mujoco.MujocoTaskWrapper`:

* observation: gymnasium's 17 dims (``qpos[1:]``, ``qvel``) plus, appended at index 17, the
  x velocity of the whole model's centre of mass at the state *after* the step (18 dims; the
  paper appends "the center of mass velocity ... to enable computing the reward from
  observations");
* reward: ``v - 0.05 ||a||^2`` (B.1.3) with ``v = next_obs[17]`` and ``a`` clipped to
  ``[-1, 1]^6``; gymnasium's own reward (torso finite-difference velocity, 0.1 control
  weight) is replaced;
* no termination; 1000 steps (gymnasium's limit; B.1 gives none for HalfCheetah).

``mass`` multiplies ``model.body_mass`` of every body; ``body_inertia`` is *not* scaled, as in
CaDM's environments that the paper says it follows ("we scale the mass of every link").
``damping`` multiplies ``model.dof_damping`` of every dof (the three root dofs have damping 0,
so this is every joint's damping). At scale 1 the first 17 observation dims and the
termination are exactly HalfCheetah-v5's.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.wrappers import TimeLimit

from ._mujoco import MujocoTaskWrapper, clipped_square_norm, sq_norm_np
from .base import TaskFamily, register_family

MAX_EPISODE_STEPS = 1000
CTRL_COST = 0.05  # paper B.1.3
VEL_INDEX = 17  # appended centre-of-mass x velocity

TRAIN = (0.5, 0.76, 1.0, 1.24, 1.5)  # Table 5
TEST = (0.3, 0.6, 1.0, 1.4, 1.7)


class HalfCheetahComVel(MujocoTaskWrapper):
    """HalfCheetah-v5 with the centre-of-mass x velocity appended and the B.1.3 reward."""

    extra_obs_names = ("com_x_velocity",)

    def _extra_obs(self, qpos_before):
        return self.com_velocity()[:1]

    def _reward(self, obs, action, env_reward, info):
        return float(obs[VEL_INDEX]) - CTRL_COST * sq_norm_np(action)


def make_halfcheetah(
    mass: float = 1.0,
    damping: float = 1.0,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    render_mode: str | None = None,
) -> gym.Env:
    """HalfCheetah-v5 with every body mass times ``mass`` and every dof damping times
    ``damping``, 18-dim observation and reward ``v_com - 0.05 ||a||^2``."""
    env = HalfCheetahComVel(
        HalfCheetahEnv(render_mode=render_mode),
        {"body_mass": mass, "dof_damping": damping},
    )
    return TimeLimit(env, max_episode_steps=max_episode_steps)


def halfcheetah_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
    """``next_obs[17] - 0.05 ||clip(a, -1, 1)||^2``. Shape (B,)."""
    return next_obs[..., VEL_INDEX] - CTRL_COST * clipped_square_norm(action, -1.0, 1.0)


def halfcheetah_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
    """HalfCheetah never terminates. Shape (B,) bool."""
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)


def _mass_env(mass: float = 1.0, **kwargs) -> gym.Env:
    return make_halfcheetah(mass=mass, **kwargs)


def _damping_env(damping: float = 1.0, **kwargs) -> gym.Env:
    return make_halfcheetah(damping=damping, **kwargs)


_OBS = "18 dims: HalfCheetah-v5's 17 (qpos[1:], qvel) + centre-of-mass x velocity after the step"
_REWARD = "next_obs[17] - 0.05*||clip(a,-1,1)||^2 (B.1.3); no termination"

HALFCHEETAH_MASS = register_family(
    TaskFamily(
        name="halfcheetah_mass",
        params=("mass",),
        train_tasks=tuple({"mass": v} for v in TRAIN),
        test_tasks=tuple({"mass": v} for v in TEST),
        train_range={"mass": (0.5, 1.5)},
        make_env=_mass_env,
        reward_fn=halfcheetah_reward,
        termination_fn=halfcheetah_termination,
        max_episode_steps=MAX_EPISODE_STEPS,
        nominal={"mass": 1.0},
        varies="transition",
        gym_id="pldmm/HalfCheetahMass-v0",
        counterpart="HalfCheetah-v5",
        description="HalfCheetah, every link's mass scaled (paper B.1.3, Table 5)",
        extra={
            "base_env": "HalfCheetah-v5",
            "scaled_fields": {"mass": ("body_mass",)},
            "not_scaled": ("body_inertia",),
            "observation": _OBS,
            "reward": _REWARD,
        },
    )
)

HALFCHEETAH_DAMPING = register_family(
    TaskFamily(
        name="halfcheetah_damping",
        params=("damping",),
        train_tasks=tuple({"damping": v} for v in TRAIN),
        test_tasks=tuple({"damping": v} for v in TEST),
        train_range={"damping": (0.5, 1.5)},
        make_env=_damping_env,
        reward_fn=halfcheetah_reward,
        termination_fn=halfcheetah_termination,
        max_episode_steps=MAX_EPISODE_STEPS,
        nominal={"damping": 1.0},
        varies="transition",
        gym_id="pldmm/HalfCheetahDamping-v0",
        counterpart="HalfCheetah-v5",
        description="HalfCheetah, every joint's damping scaled (paper B.1.3, Table 5)",
        extra={
            "base_env": "HalfCheetah-v5",
            "scaled_fields": {"damping": ("dof_damping",)},
            "observation": _OBS,
            "reward": _REWARD,
        },
    )
)
