"""Training phase (paper §4.1, Algorithm 1): batches of contexts + targets, and the trainer.

Batch layout. Algorithm 1 gives every transition of a trajectory the same N contexts, so a
batch is *trajectory-major*: ``B = batch_size // transitions_per_trajectory`` trajectories
(drawn in proportion to their length, so transitions are drawn uniformly overall), each with N
contexts of L consecutive points and ``transitions_per_trajectory`` target transitions. The
encoder then runs B·N times per step instead of batch_size·N. Unlike Algorithm 1, which fixes
each trajectory's N positions once when the buffer is built, we redraw them every batch: the
same estimator with more context diversity.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Protocol

import numpy as np
import torch
from torch import nn

from .data import DataError, Transitions
from .device import seeded
from .model import Batch, MetaModel, MetaModelConfig
from .numerics import check_losses, check_parameters
from .ranges import COUNT, FRACTION, NONNEGATIVE, POSITIVE, RangedConfig


@dataclass(frozen=True)
class TrainConfig(RangedConfig):
    """Optimization settings; defaults from Table 7."""

    steps: Annotated[int, COUNT] = 200_000  # gradient steps; Table 7
    batch_size: Annotated[int, COUNT] = 256  # target transitions per step; Table 7
    lr: Annotated[float, POSITIVE] = 3e-4  # Adam learning rate; Table 7
    # targets sharing one trajectory's N contexts
    transitions_per_trajectory: Annotated[int, COUNT] = 8
    checkpoint_every: Annotated[int, COUNT] = 1000  # steps between checkpoints
    grad_clip: Annotated[float, POSITIVE] = 10.0  # global grad-norm clip; not in the paper
    # supervised encoder (Table 4): Eq. 3 pretraining steps, as a fraction of ``steps``, run
    # *before* the decoder's ``steps`` (so the decoder trains for all of them, as PLDMM's does)
    supervised_pretrain_fraction: Annotated[float, FRACTION] = 0.5
    seed: Annotated[int, NONNEGATIVE] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size % self.transitions_per_trajectory:
            raise ValueError(
                f"batch_size ({self.batch_size}) must be a multiple of "
                f"transitions_per_trajectory ({self.transitions_per_trajectory})"
            )


class LossTerms(Protocol):
    """One step's losses: a NamedTuple whose ``total`` is minimized; every field is logged."""

    @property
    def total(self) -> torch.Tensor: ...

    def _asdict(self) -> dict[str, Any]: ...


class Trainable(Protocol):
    """What the trainer asks of a method (the part of
    :class:`~pldmm_offline.methods.protocol.TaskInference` that training uses): a batch
    sampler, the number of steps and one step's loss. ``labels`` is passed through as given
    (the method's :class:`~pldmm_offline.methods.protocol.TaskLabels`, or ``None``)."""

    def batches(
        self, model: Any, data: Transitions, labels: Any, cfg: TrainConfig, device: str
    ) -> Callable[[np.random.Generator], Any]: ...

    def steps(self, cfg: TrainConfig) -> int: ...

    def loss(self, model: Any, batch: Any, step: int, cfg: TrainConfig) -> LossTerms: ...


class ContextSampler:
    """Draws :class:`Batch` es from :class:`Transitions` by vectorized indexing."""

    def __init__(
        self,
        data: Transitions,
        context_length: int,
        device: str = "cpu",
        task_params: np.ndarray | None = None,
        task_index: np.ndarray | None = None,
    ) -> None:
        if len(data) == 0:
            raise DataError("cannot train on an empty dataset")
        self.L = context_length
        self.starts, self.lengths = data.episode_bounds()
        self.p = self.lengths / self.lengths.sum()
        self.discrete = data.discrete
        self.cols = {
            name: torch.as_tensor(getattr(data, name), device=device)
            for name in ("obs", "action", "next_obs", "reward")
        }
        # (T, P) true task parameters of every row, used by the oracle only
        self.task = None if task_params is None else torch.as_tensor(task_params, device=device)
        # (T,) training-task index of every row, used by the onehot and supervised baselines
        self.task_index = None if task_index is None else torch.as_tensor(task_index, device=device)

    def context_rows(self, episodes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """Row indices (len(episodes), n, L) of n contexts of L consecutive steps per episode.

        Episodes shorter than L repeat their last step (harmless: the encoder is a set function).
        """
        starts, lengths = self.starts[episodes], self.lengths[episodes]
        first = rng.integers(0, np.maximum(lengths - self.L, 0) + 1, size=(n, len(episodes))).T
        local = np.minimum(first[..., None] + np.arange(self.L), lengths[:, None, None] - 1)
        rows: np.ndarray = starts[:, None, None] + local
        return rows

    def sample(self, num_trajectories: int, n: int, t: int, rng: np.random.Generator) -> Batch:
        episodes = rng.choice(len(self.starts), size=num_trajectories, p=self.p)
        device = self.cols["obs"].device  # the drawn rows move there (the data already are)
        ctx = torch.as_tensor(self.context_rows(episodes, n, rng), device=device)
        local = rng.integers(0, self.lengths[episodes][:, None], size=(num_trajectories, t))
        tgt = torch.as_tensor(self.starts[episodes][:, None] + local, device=device)
        c = self.cols
        return Batch(
            ctx_obs=c["obs"][ctx],
            ctx_action=c["action"][ctx],
            ctx_next_obs=c["next_obs"][ctx],
            ctx_reward=c["reward"][ctx],
            obs=c["obs"][tgt],
            action=c["action"][tgt],
            next_obs=c["next_obs"][tgt],
            reward=c["reward"][tgt],
            task=None if self.task is None else self.task[tgt[:, 0]],
            task_index=None if self.task_index is None else self.task_index[tgt[:, 0]],
        )


def build_model(
    data: Transitions,
    action_dim: int,
    cfg: MetaModelConfig,
    seed: int = 0,
    encoder: Callable[[int, MetaModelConfig], nn.Module] | None = None,
) -> MetaModel:
    """A fresh :class:`MetaModel` initialized from ``seed``, normalizers fitted on ``data``.

    ``encoder`` builds E_d (PLDMM's transformer by default); the methods of
    :mod:`pldmm_offline.methods` add what their latents need (label statistics, codes)."""
    with seeded(seed):
        model = MetaModel(data.obs_dim, action_dim, data.discrete, cfg, encoder=encoder)
    model.fit_normalizers(data.obs, data.action, data.next_obs, data.reward)
    return model


class Trainer:
    """Runs Algorithm 1's training loop with resumable state (weights, optimizer, step, RNG).

    A checkpoint is one dict (:meth:`state_dict`), loadable with ``torch.load(weights_only=True)``.
    """

    def __init__(
        self,
        method: Trainable,
        model: nn.Module,
        data: Transitions,
        cfg: TrainConfig,
        device: str = "cpu",
        labels: Any = None,
    ):
        self.method, self.model, self.cfg, self.device = method, model.to(device), cfg, device
        self.sample = method.batches(self.model, data, labels, cfg, device)
        # fused Adam: one kernel for all parameters (+13 % steps/s at the HalfCheetah config)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, fused=True)
        self.rng = np.random.default_rng(cfg.seed)
        self.step = 0
        self.history: list[dict[str, Any]] = []  # one row per logged step
        # the open log row: loss sums and their count since the last logged step (state, so
        # that a run resumed from a checkpoint at any step logs the uninterrupted run's rows)
        self._acc: dict[str, float] = {}
        self._count = 0

    @property
    def total_steps(self) -> int:
        """The run's length, as the method counts it: ``cfg.steps``, plus the supervised
        encoder's Eq. 3 pretraining before them."""
        return self.method.steps(self.cfg)

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "rng": json.dumps(self.rng.bit_generator.state),
            "history": json.dumps(self.history),
            "open_row": json.dumps({"sums": self._acc, "count": self._count}),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.history = json.loads(state["history"])
        # a checkpoint from before the open row was saved: taken at a logged step (none open)
        row: dict[str, Any] = json.loads(state.get("open_row", '{"sums": {}, "count": 0}'))
        self._acc = {str(k): float(v) for k, v in row["sums"].items()}
        self._count = int(row["count"])

    def train_step(self) -> dict[str, float]:
        batch = self.sample(self.rng)
        losses = self.method.loss(self.model, batch, self.step, self.cfg)
        row = {k: float(v.detach()) for k, v in losses._asdict().items()}
        check_losses("training", self.step + 1, row)  # nothing diverged is ever applied
        self.optimizer.zero_grad(set_to_none=True)
        losses.total.backward()  # type: ignore[no-untyped-call]
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip, foreach=True)
        self.optimizer.step()
        check_parameters("training", self.step + 1, [self.model])  # nor saved
        self.step += 1
        return row

    def run(
        self,
        on_checkpoint: Callable[[Trainer], None] | None = None,
        on_progress: Callable[[int, dict[str, Any]], None] | None = None,
        log_every: int = 100,
        checkpoint_s: float | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> list[dict[str, Any]]:
        """Train until :attr:`total_steps`; call ``on_checkpoint`` every
        ``cfg.checkpoint_every`` steps and, with ``checkpoint_s``, also at the first step once
        that many seconds have passed since the last call (a slow method's long interval, e.g.
        PE-TS CaDM's 5,000 steps of 35 CPU minutes, then loses little to a kill). The open log
        row is part of the state, so a run resumed from any checkpoint gives the uninterrupted
        run's weights and history.

        ``stop`` is asked after every step: once it says True, the run checkpoints and returns
        early (:attr:`step` below :attr:`total_steps` tells the caller), a batch job's graceful
        stop that loses no step."""
        self.model.train()
        saved_at = time.monotonic()
        while self.step < self.total_steps:
            row = self.train_step()
            for k, v in row.items():
                self._acc[k] = self._acc.get(k, 0.0) + v
            self._count += 1
            if self.step % log_every == 0 or self.step == self.total_steps:
                mean = {k: v / self._count for k, v in self._acc.items()}
                self.history.append({"step": self.step, **mean})
                self._acc, self._count = {}, 0
            if on_progress is not None:
                on_progress(self.step, row)
            due = self.step % self.cfg.checkpoint_every == 0 or self.step == self.total_steps
            late = checkpoint_s is not None and time.monotonic() - saved_at >= checkpoint_s
            stopping = stop is not None and self.step < self.total_steps and stop()
            if on_checkpoint is not None and (due or late or stopping):
                on_checkpoint(self)
                saved_at = time.monotonic()
            if stopping:
                break
        check_parameters("training", self.step, [self.model])  # also after a resume at the end
        self.model.eval()
        return self.history


def final_loss(history: list[dict[str, Any]]) -> float:
    return history[-1]["total"] if history else math.nan
