"""PLDMM's ablations of task inference (§5.6, Table 4): the supervised encoder, a one-hot
task code, and the oracle that is given the true parameters. Each is PLDMM's meta-model with
z from somewhere else (:class:`~.pldmm.MetaModelMethod`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from ..data import Transitions
from ..device import device_of
from ..model import Batch, Losses, MetaModel, MetaModelConfig
from ..training import TrainConfig
from .pldmm import MetaModelMethod, columns, first_states
from .protocol import TaskInfo, TaskLabels, TaskSetting


@dataclass(frozen=True)
class SupervisedMethod(MetaModelMethod):
    """Table 4's supervised encoder: PLDMM's transformer trained first alone with the
    contrastive loss of Eq. 3 on task labels (``supervised_pretrain_fraction × steps`` steps,
    run *before* the decoder's ``steps``, so the decoder trains as long as PLDMM's), then
    frozen while the decoder trains with Eq. 2."""

    needs: TaskInfo = "task_index"

    def pretrain_steps(self, cfg: TrainConfig) -> int:
        return int(cfg.steps * cfg.supervised_pretrain_fraction)

    def steps(self, cfg: TrainConfig) -> int:
        return self.pretrain_steps(cfg) + cfg.steps

    def loss(self, model: MetaModel, batch: Batch, step: int, cfg: TrainConfig) -> Losses:
        pretrain = self.pretrain_steps(cfg)
        if step < pretrain:  # phase 1: Eq. 3 alone
            c = model.contrastive_loss(batch)
            zero = torch.zeros((), device=c.device)
            return Losses(c, zero, zero, zero)
        z = self.latents(model, batch)
        return model.loss(batch, z.detach() if pretrain > 0 else z)  # phase 2: encoder frozen


@dataclass(frozen=True)
class OneHotMethod(MetaModelMethod):
    """Table 4's one-hot baseline: z is the training task's index as a one-hot code; an unseen
    task takes the training code whose model predicts its trajectories best (our choice: the
    paper does not say how a one-hot model meets a new task). One latent for the task, hence a
    single member (K identical members would give the same predictions at K times the cost)."""

    needs: TaskInfo = "task_index"
    reads_context: bool = False

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> MetaModelConfig:
        if base.latent_dim < setting.num_train_tasks:
            raise ValueError(
                f'encoder = "{self.code}" needs latent_dim >= {setting.num_train_tasks} (one '
                f"code per training task); it is {base.latent_dim}"
            )
        return super().configure(base, setting)

    def build(
        self,
        data: Transitions,
        action_dim: int,
        cfg: MetaModelConfig,
        seed: int,
        labels: TaskLabels,
    ) -> MetaModel:
        model = super().build(data, action_dim, cfg, seed, labels)
        codes = 0 if labels.index is None else int(labels.index.max()) + 1
        if codes == 0 or codes > cfg.latent_dim:
            raise ValueError(f"one-hot codes for {codes} tasks need latent_dim >= {codes}")
        model.num_codes.fill_(codes)
        return model

    def latents(self, model: MetaModel, batch: Batch) -> torch.Tensor:
        # one z per task: its N contexts would all give the same z, predictions and loss
        # (L_meta = 0), so it is decoded once (N = 1)
        if batch.task_index is None:
            raise ValueError("the one-hot baseline needs task labels in the batch")
        return model.onehot_latent(batch.task_index)[:, None]  # (B, 1, Z)

    def adapt(
        self,
        model: MetaModel,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        model.eval()
        device = device_of(model)
        cols = columns(test_data, device)
        obs, act, nxt = cols["obs"], cols["action"], cols["next_obs"]
        with torch.no_grad():
            codes = model.onehot_latent(torch.arange(int(model.num_codes), device=device))  # (C, Z)
            errors = torch.stack(
                [
                    ((model.next_obs(c.expand(len(obs), -1), obs, act) - nxt) ** 2).mean()
                    for c in codes
                ]
            )
        z = codes[int(errors.argmin())][None]
        return {"z": z, "initial_states": first_states(test_data, device)}


@dataclass(frozen=True)
class OracleMethod(MetaModelMethod):
    """The oracle, the floor of task inference: the true task parameters (normalized with the
    training data's statistics) as z; latent_dim is their number. One latent for the task,
    hence a single member."""

    needs: TaskInfo = "task_params"
    reads_context: bool = False

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> MetaModelConfig:
        return replace(base, encoder=self.code, latent_dim=setting.num_params)

    def build(
        self,
        data: Transitions,
        action_dim: int,
        cfg: MetaModelConfig,
        seed: int,
        labels: TaskLabels,
    ) -> MetaModel:
        model = super().build(data, action_dim, cfg, seed, labels)
        if labels.params is None or labels.params.shape[1] != cfg.latent_dim:
            raise ValueError("the oracle needs (T, latent_dim) true task parameters")
        model.task_norm.fit(labels.params)
        return model

    def latents(self, model: MetaModel, batch: Batch) -> torch.Tensor:
        # one z per task, decoded once (N = 1) as for the one-hot code
        if batch.task is None:
            raise ValueError("the oracle needs the true task parameters in the batch")
        return model.oracle_latent(batch.task)[:, None]  # (B, 1, P)

    def adapt(
        self,
        model: MetaModel,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        device = device_of(model)
        with torch.no_grad():
            params = torch.as_tensor(task_params, dtype=torch.float32, device=device)
            z = model.oracle_latent(params[None])
        return {"z": z, "initial_states": first_states(test_data, device)}


ONEHOT = OneHotMethod("onehot", "one-hot")
SUPERVISED = SupervisedMethod("supervised", "supervised")
ORACLE = OracleMethod("oracle", "oracle")
