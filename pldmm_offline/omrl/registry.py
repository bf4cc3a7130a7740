"""The offline meta-RL baselines by code: the only module that imports their implementations."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from ..offpolicy import Batch
from .focal import FOCAL, FOCALConfig
from .macaw import MACAW, MACAWConfig
from .merpo import MerPO, MerPOConfig
from .protocol import OfflineMetaPolicy

__all__ = ["CODES", "FOCALConfig", "MACAWConfig", "MerPOConfig", "methods"]  # the configs: the
# pipeline's [focal], [macaw] and [merpo] tables

Constructor = Callable[[Sequence[Batch], Any], OfflineMetaPolicy]

CODES: tuple[str, ...] = ("focal", "macaw", "merpo")  # the one list of codes: methods()'s keys,
# each a pipeline stage and table of that name (pldmm.engine.cache.OMRL_CODES is this tuple)


def methods() -> dict[str, tuple[type, Constructor]]:
    """The offline meta-RL baselines by code (:data:`CODES`): (config dataclass, constructor
    from the training tasks' batches and that config). The pipeline section of each is
    ``[CODE]``."""
    found: dict[str, tuple[type, Constructor]] = {
        "focal": (FOCALConfig, FOCAL),
        "macaw": (MACAWConfig, MACAW),
        "merpo": (MerPOConfig, MerPO),
    }
    assert tuple(found) == CODES
    return found
