"""PLDMM (§4): the meta-model's methods, with the transformer encoder (Algorithm 1, Eq. 2) and
Table 3's MLP encoder. :class:`MetaModelMethod` is the part every method that decodes with the
meta-model shares (build, restore, Algorithm 1's batches, Eq. 2's loss, Algorithm 2's fixed
latents); the ablations of :mod:`.ablations` change only where z comes from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from ..adaptation import Personalized, PersonalizedModel, context_rows
from ..data import Transitions
from ..device import device_of
from ..model import (
    Batch,
    ContextEncoder,
    Losses,
    MetaModel,
    MetaModelConfig,
    MLPContextEncoder,
    context_macs,
    weight_macs,
)
from ..training import ContextSampler, TrainConfig, build_model
from .protocol import OwnData, TaskInfo, TaskLabels, TaskSetting


@dataclass(frozen=True)
class MetaModelMethod:
    """The shared part of the methods that decode with PLDMM's meta-model: build, restore,
    Algorithm 1's trajectory-major batches, Eq. 2's loss and Algorithm 2's fixed latents.
    The ablations (:mod:`.ablations`) change only where z comes from."""

    code: str
    title: str
    needs: TaskInfo = "none"
    own_data: OwnData | None = None
    reads_context: bool = True
    encoder: Callable[[int, MetaModelConfig], nn.Module] = ContextEncoder

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> MetaModelConfig:
        return replace(base, encoder=self.code)

    def restore(
        self, obs_dim: int, action_dim: int, discrete: bool, config: dict[str, Any]
    ) -> MetaModel:
        cfg = MetaModelConfig(**config)
        return MetaModel(obs_dim, action_dim, discrete, cfg, encoder=self.encoder)

    def build(
        self,
        data: Transitions,
        action_dim: int,
        cfg: MetaModelConfig,
        seed: int,
        labels: TaskLabels,
    ) -> MetaModel:
        return build_model(data, action_dim, cfg, seed, encoder=self.encoder)

    def batches(
        self,
        model: MetaModel,
        data: Transitions,
        labels: TaskLabels | None,
        cfg: TrainConfig,
        device: str,
    ) -> Callable[[np.random.Generator], Batch]:
        labels = labels or TaskLabels()
        sampler = ContextSampler(
            data, model.cfg.context_length, device, labels.params, labels.index
        )
        t, n = cfg.transitions_per_trajectory, model.cfg.num_contexts
        if cfg.batch_size % t:
            raise ValueError("batch_size must be a multiple of transitions_per_trajectory")
        return lambda rng: sampler.sample(cfg.batch_size // t, n, t, rng)

    def steps(self, cfg: TrainConfig) -> int:
        return cfg.steps

    def step_macs(self, model: MetaModel, cfg: TrainConfig) -> float:
        """Algorithm 1's step: batch / T trajectories, each with N contexts encoded, and every
        target decoded once per context; a method whose z is not read from contexts decodes
        once (N = 1) and encodes nothing; the shared model sees each target once. (The
        supervised encoder's Eq. 3 steps are counted as these: an upper bound.)"""
        n = model.cfg.num_contexts if self.reads_context else 1
        contexts = cfg.batch_size // cfg.transitions_per_trajectory * n
        encode = contexts * context_macs(model.encoder, model.cfg) if self.reads_context else 0
        shared = model.dynamics_model if model.reward_varies else model.reward_model
        decode = cfg.batch_size * (n * weight_macs(model.decoder) + weight_macs(shared))
        return float(encode + decode)

    def latents(self, model: MetaModel, batch: Batch) -> torch.Tensor:
        """z of each (trajectory, context) of a training batch, (B, N, Z)."""
        ctx = (batch.ctx_obs, batch.ctx_action, batch.ctx_next_obs, batch.ctx_reward)
        return model.encode(*ctx)

    def loss(self, model: MetaModel, batch: Batch, step: int, cfg: TrainConfig) -> Losses:
        return model.loss(batch, self.latents(model, batch))

    def adapt(
        self,
        model: MetaModel,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        """Algorithm 2: one L-step context from each of the K trajectories -> K fixed latents.

        The context's position in its trajectory is drawn uniformly (§4.1: "fixed or randomly
        selected")."""
        model.eval()
        rows, starts = context_rows(test_data, model.cfg.context_length, rng)
        cols = columns(test_data, device_of(model))
        with torch.no_grad():
            z = model.encode(*(cols[k][rows] for k in ("obs", "action", "next_obs", "reward")))
        return {"z": z, "initial_states": cols["obs"][starts].clone()}

    def personalize(self, model: MetaModel, adapted: dict[str, torch.Tensor]) -> Personalized:
        return PersonalizedModel(model, adapted["z"], adapted["initial_states"])


def columns(data: Transitions, device: torch.device) -> dict[str, torch.Tensor]:
    """A test task's columns as tensors on the model's ``device`` (moved once)."""
    keys = ("obs", "action", "next_obs", "reward")
    return {k: torch.as_tensor(getattr(data, k), device=device) for k in keys}


def first_states(data: Transitions, device: torch.device) -> torch.Tensor:
    starts, _ = data.episode_bounds()
    return torch.as_tensor(data.obs[starts], device=device).clone()


PLDMM = MetaModelMethod("transformer", "PLDMM")
PLDMM_MLP = MetaModelMethod("mlp", "PLDMM-MLP", encoder=MLPContextEncoder)  # Table 3
