"""The task-inference seam: the Protocol every method implements, and its vocabulary.

Every method compared in the paper differs from PLDMM in one thing only: how the model learns
and infers the task (§5.6, Tables 3 and 4; §5.2 for the baselines). :class:`TaskInference` is
that seam. The trainer (:class:`~pldmm_offline.training.Trainer`) and the pipeline stages
(train, adapt, evaluate) ask the implementation; none of them compares a method's name.

An implementation answers, in pipeline order:

* **which training data it needs** (:attr:`TaskInference.own_data`): the pipeline's
  training split (``None``), or tasks of its own (:class:`OwnData`, PerSim's 100 tasks);
* **which task information it needs** (:attr:`TaskInference.needs`): ``"none"`` (PLDMM infers
  the task from transitions alone), ``"task_index"`` (the training task of each row: one-hot,
  supervised, PerSim) or ``"task_params"`` (the true parameters: the oracle). The train stage
  hands it only that (:class:`TaskLabels`);
* **its configuration for a setting** (:meth:`~TaskInference.configure`): from the pipeline's
  ``[model]`` table and the setting's shape (:class:`TaskSetting`), e.g. the oracle's z is the
  parameter vector; a bad combination raises ``ValueError`` (the pipeline reports it);
* **a fresh model** fitted to the training data's statistics (:meth:`~TaskInference.build`),
  and an empty one to load a saved state dict into (:meth:`~TaskInference.restore`);
* **what one training step sees and minimizes** (:meth:`~TaskInference.batches`,
  :meth:`~TaskInference.loss`): PLDMM's latents come from its encoder over N contexts,
  the one-hot code from the task index, the oracle's from the true parameters;
* **what one training step costs** (:meth:`~TaskInference.step_macs`), for the sweep planner;
* **how a test task is adapted from its trajectories** (:meth:`~TaskInference.adapt`,
  Algorithm 2 for PLDMM): the tensors that the adapt stage stores, and
  (:meth:`~TaskInference.personalize`) the personalized model that evaluate, the planners,
  PPO and COMBO run, any object with the :class:`~pldmm_offline.adaptation.Personalized` API.

Plugging in a new method (e.g. a baseline in ``pldmm_offline/methods/``): write a class with
the attributes and methods of :class:`TaskInference` (no subclassing needed: it is a Protocol),
then add an instance to :mod:`pldmm_offline.methods.registry` (a built-in method) or call
:func:`~pldmm_offline.methods.registry.register` with one (a plug-in). Its
``code`` is the name a pipeline file uses (``[model] encoder = CODE`` for PLDMM's own variants,
``[baselines] methods = [CODE, ...]`` for a method reported beside PLDMM). Its model is any
``torch.nn.Module`` whose ``state_dict`` round-trips through ``restore``; its configuration is
any frozen dataclass with ``to_dict()`` (the train stage's cache key hashes it). Run
``tests/test_inference.py``: it drives every registered method through this Protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, TypeVar

import numpy as np
import torch
from torch import nn

from ..adaptation import Personalized
from ..data import Transitions
from ..model import MetaModelConfig
from ..training import LossTerms, TrainConfig


@dataclass(frozen=True)
class TaskSetting:
    """What a method may know about the setting when it resolves its configuration."""

    num_params: int  # P, the family's hidden parameters
    num_train_tasks: int  # tasks of the training split
    varies: Literal["transition", "reward"] = "transition"  # what the parameters move (§5.1.2)


@dataclass(frozen=True)
class OwnData:
    """Training data a method collects for itself in place of the pipeline's training split
    (PerSim, §5.2: 100 tasks evenly spaced over the training range, one trajectory each). The
    pipeline collects it in a stage of its own (``collect:CODE``) with the pipeline's data
    quality and behavior policy; test tasks and their trajectories stay the pipeline's."""

    tasks: int  # training tasks, evenly spaced over the pipeline's training range
    trajectories: int  # per task

    def __post_init__(self) -> None:
        if self.tasks < 1 or self.trajectories < 1:
            raise ValueError(f"own data needs >= 1 task and trajectory, got {self}")


TaskInfo = Literal["none", "task_index", "task_params"]
"""What a method reads about the training tasks besides their transitions."""


@dataclass(frozen=True)
class TaskLabels:
    """Per-row task information of the training data; only what the method needs is set."""

    index: np.ndarray | None = None  # (T,) int64: the training task of each row
    params: np.ndarray | None = None  # (T, P) float32: the true parameters of each row

    @classmethod
    def keep(cls, needs: TaskInfo, index: np.ndarray, params: np.ndarray) -> TaskLabels:
        """The labels a method that ``needs`` this may see (PLDMM sees none)."""
        return cls(
            index=index if needs == "task_index" else None,
            params=params if needs == "task_params" else None,
        )


class MethodConfig(Protocol):
    """A method's resolved configuration: a frozen dataclass that the cache key hashes."""

    def to_dict(self) -> dict[str, Any]: ...


ModelT = TypeVar("ModelT", bound=nn.Module)
ConfigT = TypeVar("ConfigT", bound=MethodConfig)


class TaskInference(Protocol[ModelT, ConfigT]):
    """How a method learns the task in training and infers it for a test task (module docs)."""

    @property
    def code(self) -> str:
        """Registry key and the name pipeline files use."""
        ...

    @property
    def title(self) -> str:
        """How tables name the method (Tables 3 and 4)."""
        ...

    @property
    def needs(self) -> TaskInfo: ...

    @property
    def reads_context(self) -> bool:
        """z is read from transitions by an encoder, so a deployed model can re-read it from
        the episode's own recent ones (online task inference, :mod:`pldmm_offline.drift`)."""
        ...

    @property
    def own_data(self) -> OwnData | None:
        """None: the method trains on the pipeline's training split."""
        ...

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> ConfigT:
        """This method's configuration from the pipeline's ``[model]`` (raise ValueError)."""
        ...

    def build(
        self, data: Transitions, action_dim: int, cfg: ConfigT, seed: int, labels: TaskLabels
    ) -> ModelT:
        """A fresh model initialized from ``seed``, fitted to ``data``'s statistics."""
        ...

    def restore(
        self, obs_dim: int, action_dim: int, discrete: bool, config: dict[str, Any]
    ) -> ModelT:
        """An empty model of a saved ``cfg.to_dict()``, to load the saved state dict into."""
        ...

    def batches(
        self,
        model: ModelT,
        data: Transitions,
        labels: TaskLabels | None,
        cfg: TrainConfig,
        device: str,
    ) -> Callable[[np.random.Generator], Any]:
        """The training batch sampler: ``sample(rng) -> batch`` (``labels`` None: no task
        information was given; a method that needs some raises ``ValueError``)."""
        ...

    def steps(self, cfg: TrainConfig) -> int:
        """How many training steps the method runs (``cfg.steps`` for most)."""
        ...

    def step_macs(self, model: ModelT, cfg: TrainConfig) -> float:
        """Multiply-accumulates of one training step's forward pass (rows through weights,
        :func:`~pldmm_offline.model.weight_macs`): what ``sweep plan`` prices a training run
        by, steps × this × the seconds per MAC it learned for the method. The backward pass
        costs about twice the forward for every method, so the forward alone ranks them. A
        plug-in without it is priced as every weight of its model once per batch row."""
        ...

    def loss(self, model: ModelT, batch: Any, step: int, cfg: TrainConfig) -> LossTerms:
        """The loss of training step ``step`` (0-based, below :meth:`steps`) on ``batch``."""
        ...

    def adapt(
        self,
        model: ModelT,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        """What adaptation fixes for a test task, from its K trajectories ``test_data``;
        ``task_params`` (P,) are the task's true parameters, for a method that needs them."""
        ...

    def personalize(self, model: ModelT, adapted: dict[str, torch.Tensor]) -> Personalized:
        """The personalized model of a test task from what :meth:`adapt` returned."""
        ...
