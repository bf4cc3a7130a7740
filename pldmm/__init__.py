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

Run from a source checkout that is not installed (``PYTHONPATH=.``, ``python -m`` in the
repository root), ``pldmm.lake`` and ``pldmm.cli`` are found in ``lake/`` and ``cli/`` as the
installed package has them (:class:`_Checkout`, the same map as pyproject's package-dir).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import gymnasium as gym


class _Checkout(importlib.abc.MetaPathFinder):
    """``pldmm.lake`` -> ``lake/``, ``pldmm.cli`` -> ``cli/`` of the checkout around this
    package; consulted after the regular finders, so an installed or editable package wins."""

    ROOT = Path(__file__).resolve().parent.parent
    FOLDERS = {"pldmm.lake": "lake", "pldmm.cli": "cli"}

    def find_spec(
        self, name: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        folder = self.FOLDERS.get(name)
        init = self.ROOT / folder / "__init__.py" if folder else None
        if init is None or not init.is_file():
            return None
        return importlib.util.spec_from_file_location(
            name, init, submodule_search_locations=[str(init.parent)]
        )


if not (Path(__file__).resolve().parent / "lake").is_dir():  # not an installed wheel
    if not any(isinstance(f, _Checkout) for f in sys.meta_path):
        sys.meta_path.append(_Checkout())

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


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


def __getattr__(name: str) -> Any:  # PEP 562: the API loads when first named
    if name in __all__:
        return getattr(importlib.import_module("pldmm.api"), name)
    raise AttributeError(f"module 'pldmm' has no attribute {name!r}")
