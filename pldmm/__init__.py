"""``import pldmm``: the framework around the method package ``pldmm_offline``.

Its sub-packages are the layers of ``docs/architecture.md`` above the method:

- :mod:`pldmm.lake` (source folder ``lake/``): storage, manifests, sharing formats;
- :mod:`pldmm.engine`: pipeline files, stage keys, the stage context, runs and sweeps;
- :mod:`pldmm.stages`: one module per stage (data, train, adapt, evaluate, policies, ...);
- :mod:`pldmm.report`: the report, the claims rule and §5.3's readings (read-only);
- :mod:`pldmm.bench`: the benchmarks, which only the CLI imports;
- :mod:`pldmm.cli` (source folder ``cli/``): the ``pldmm`` command.

The names below are the Python API (``docs/api.md``, :mod:`pldmm.api`). They load on first
use, so ``import pldmm.lake`` does not pull in the stages. Importing ``pldmm`` registers
``pldmm/Personalized-v0`` with gymnasium (its entry point loads the API when made).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import gymnasium as gym

GYM_ID = "pldmm/Personalized-v0"

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="pldmm.api:_make_env")

if TYPE_CHECKING:
    from pldmm.api import (
        artifacts,
        load,
        mpc_policy,
        open_lake,
        personalize,
        personalized_env,
        results,
        run,
    )

__all__ = [
    "GYM_ID",
    "artifacts",
    "load",
    "mpc_policy",
    "open_lake",
    "personalize",
    "personalized_env",
    "results",
    "run",
]


def __getattr__(name: str) -> Any:  # PEP 562: the API loads when first named
    if name in __all__:
        return getattr(importlib.import_module("pldmm.api"), name)
    raise AttributeError(f"module 'pldmm' has no attribute {name!r}")
