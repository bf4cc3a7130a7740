"""Task families (HiP-MDPs). Importing this package registers the built-in families."""

from . import cartpole  # noqa: F401  (registers cartpole_force)
from .base import (
    Params,
    TaskFamily,
    UnknownFamilyError,
    get_family,
    list_families,
    register_family,
    task_label,
)

__all__ = [
    "Params",
    "TaskFamily",
    "UnknownFamilyError",
    "get_family",
    "list_families",
    "register_family",
    "task_label",
]
