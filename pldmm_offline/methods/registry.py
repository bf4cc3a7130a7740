"""The registry of task-inference methods: the only module that imports their implementations.

Pipelines name a method by its ``code`` (``[model] encoder = CODE`` for PLDMM's own variants,
``[baselines] methods = [CODE, ...]`` for the paper's baselines). The built-in methods are listed
here in the order the report shows them; a plug-in adds its own with :func:`register`. PLDMM
and the oracle are named here too: the pipeline's default method, and the method of its
``[oracle]`` stage.
"""

from __future__ import annotations

from typing import Any

from .ablations import ONEHOT, ORACLE, SUPERVISED
from .cadm import PETS_CADM, VANILLA_CADM
from .persim import PERSIM, PERSIM_M
from .pldmm import PLDMM, PLDMM_MLP
from .protocol import TaskInference

__all__ = ["BUILTIN", "ORACLE", "PLDMM", "get_method", "methods", "register"]

BUILTIN: tuple[TaskInference[Any, Any], ...] = (
    PLDMM,
    PLDMM_MLP,
    ONEHOT,
    SUPERVISED,
    ORACLE,
    VANILLA_CADM,
    PETS_CADM,
    PERSIM,
    PERSIM_M,
)
_REGISTRY: dict[str, TaskInference[Any, Any]] = {m.code: m for m in BUILTIN}


def register(method: TaskInference[Any, Any]) -> TaskInference[Any, Any]:
    """Add ``method`` to the registry under its ``code`` (a second method of one code fails)."""
    if method.code in _REGISTRY and _REGISTRY[method.code] is not method:
        raise ValueError(f"a task-inference method {method.code!r} is already registered")
    _REGISTRY[method.code] = method
    return method


def methods() -> dict[str, TaskInference[Any, Any]]:
    """Every registered method by code."""
    return dict(_REGISTRY)


def get_method(code: str) -> TaskInference[Any, Any]:
    """The method registered as ``code``; ``KeyError`` with the known codes otherwise."""
    if code not in _REGISTRY:
        raise KeyError(f"unknown task-inference method {code!r} (known: {', '.join(_REGISTRY)})")
    return _REGISTRY[code]
