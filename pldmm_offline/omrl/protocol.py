"""The offline meta-RL seam: :class:`OfflineMetaPolicy`, which FOCAL, MACAW and MerPO
implement, and :class:`Resumable`, the mixin that makes their meta-training resume after a kill."""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import torch

from ..offpolicy import Batch


@runtime_checkable
class OfflineMetaPolicy(Protocol):
    """A policy meta-learned offline on the training tasks' transitions (one :class:`Batch`
    per task, actions in [-1, 1]) and adapted to a test task from its trajectories.

    ``pretrain`` runs what the method trains before its policy (FOCAL: the encoder);
    ``train_step`` is one meta-training gradient step (``step`` counts them, the x-axis of the
    learning curves); ``adapt`` turns a test task's transitions into what ``act`` conditions
    on (FOCAL: the task vector, no gradient step; MACAW: the parameters after its inner
    steps; MerPO: the policy of its RAC run on the test task); ``act`` is deterministic, in
    [-1, 1]."""

    step: int

    def pretrain(self) -> list[float]: ...

    def train_step(self) -> dict[str, float]: ...

    def adapt(self, context: Batch) -> Any: ...

    def unadapted(self, context: Batch) -> Any:
        """What ``act`` conditions on before any update on the test task (the zero-shot
        return's policy): FOCAL's inferred vector (it takes no step), MACAW's meta-parameters,
        MerPO's meta-policy."""
        ...

    def act(self, obs: torch.Tensor, adapted: Any) -> torch.Tensor: ...

    def state_dict(self) -> dict[str, Any]: ...


class Resumable:
    """Mixin of a meta-trainer whose training resumes after a kill: ``RESUMABLE`` names the
    attributes that meta-training changes (dotted for a part's, e.g. ``"rac.actor"``).

    :meth:`training_state` holds each as the lake stores tensors (a module's, an optimizer's or
    a buffer's ``state_dict``, a generator's state, a tensor, a number, None), so it loads with
    ``torch.load(weights_only=True)``; :meth:`restore_training_state` puts them back into a
    trainer built and pretrained afresh from the same data and seed (pretraining is
    deterministic, and what it made is then overwritten), so the resumed run continues as the
    killed one would have, draw for draw."""

    RESUMABLE: ClassVar[tuple[str, ...]] = ()

    def pretraining_state(self) -> dict[str, Any] | None:
        """What pretraining made that ``RESUMABLE`` does not hold, and its losses, for a
        resumed run to skip pretraining (:meth:`restore_pretraining`); None (the default, and
        before pretraining): a resumed run pretrains again, which is deterministic. Worth it
        where pretraining is long (MerPO's meta-model: about 1,100 CPU-s on Point-Robot)."""
        return None

    def restore_pretraining(self, state: dict[str, Any]) -> list[float]:
        """In place of ``pretrain``: the trainer as pretraining left it, from
        :meth:`pretraining_state`, up to what :meth:`restore_training_state` then puts back;
        returns pretraining's losses."""
        raise NotImplementedError(f"{type(self).__name__} pretrains again on resume")

    def training_state(self) -> dict[str, Any]:
        return {name: _capture(_part(self, name)) for name in self.RESUMABLE}

    def restore_training_state(self, state: dict[str, Any]) -> None:
        missing = set(self.RESUMABLE) - set(state)
        if missing:
            raise ValueError(f"the checkpoint lacks {sorted(missing)}")
        for name in self.RESUMABLE:
            owner_name, _, attr = name.rpartition(".")
            owner = _part(self, owner_name) if owner_name else self
            current, saved = getattr(owner, attr), state[name]
            if hasattr(current, "load_state_dict"):
                current.load_state_dict(saved)
            elif isinstance(current, torch.Generator):
                current.set_state(saved.cpu())  # a generator's state is a CPU byte tensor
            elif isinstance(current, torch.Tensor):
                current.copy_(saved)
            else:  # a number, or None before pretraining set it
                setattr(owner, attr, saved)


def _part(obj: Any, dotted: str) -> Any:
    for attr in dotted.split("."):
        obj = getattr(obj, attr)
    return obj


def _capture(value: Any) -> Any:
    if hasattr(value, "state_dict"):
        return value.state_dict()
    if isinstance(value, torch.Generator):
        return value.get_state()
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if value is None or isinstance(value, (bool, int, float)):
        return value
    raise TypeError(f"cannot checkpoint a {type(value).__name__}")
