"""Transition tables as hive-partitioned Parquet: ``transitions/task=<task_id>/part-0.parquet``.

Columns (schema version 1):

==============  ==========================================  ===================================
column          Arrow type                                  meaning
==============  ==========================================  ===================================
episode         int64                                       episode id, unique within a dataset
step            int32                                       step within the episode, from 0
obs             fixed_size_list<float32>[S]                 state before the step
action          int64 (discrete) | fixed_size_list<f32>[A]  action taken
next_obs        fixed_size_list<float32>[S]                 state after the step
reward          float32
terminated      bool                                        gymnasium's terminated
truncated       bool                                        gymnasium's truncated (time limit)
==============  ==========================================  ===================================

Task ids carry a non-numeric prefix (``train-00``, ``test-03``) so that hive-partition
inference keeps them as strings. Task parameters and provenance are stored in the Parquet
schema metadata under ``pldmm`` and, per dataset, in the ``tasks.json`` sidecar.

The lake is the boundary where data is checked: :func:`read_task` rejects missing columns,
wrong types or shapes and non-finite values with a :class:`~lake.errors.LakeError`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import LakeError

COLUMNS = ("episode", "step", "obs", "action", "next_obs", "reward", "terminated", "truncated")
META_KEY = b"pldmm"


def _fixed_list(x: np.ndarray) -> pa.FixedSizeListArray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def to_table(cols: dict[str, np.ndarray], metadata: dict) -> pa.Table:
    """Columns (as in :class:`pldmm_offline.data.Transitions`) -> an Arrow table."""
    action = cols["action"]
    arrays = {
        "episode": pa.array(cols["episode"].astype(np.int64)),
        "step": pa.array(cols["step"].astype(np.int32)),
        "obs": _fixed_list(cols["obs"]),
        "action": pa.array(action.astype(np.int64)) if action.ndim == 1 else _fixed_list(action),
        "next_obs": _fixed_list(cols["next_obs"]),
        "reward": pa.array(cols["reward"].astype(np.float32)),
        "terminated": pa.array(cols["terminated"].astype(bool)),
        "truncated": pa.array(cols["truncated"].astype(bool)),
    }
    table = pa.table(arrays)
    return table.replace_schema_metadata({META_KEY: json.dumps(metadata, sort_keys=True)})


def write_task(folder: Path, task_id: str, cols: dict[str, np.ndarray], metadata: dict) -> Path:
    """Write one task's transitions as ``folder/transitions/task=<task_id>/part-0.parquet``."""
    path = folder / "transitions" / f"task={task_id}" / "part-0.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(to_table(cols, metadata), path, compression="zstd")
    return path


def _unpack_list(col: pa.ChunkedArray, name: str) -> np.ndarray:
    col = col.combine_chunks()
    if not pa.types.is_fixed_size_list(col.type):
        raise LakeError(f"column {name!r} has type {col.type}, expected fixed_size_list<float>")
    if col.null_count:
        raise LakeError(f"column {name!r} has null values")
    values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    return values.reshape(len(col), col.type.list_size)


def from_table(table: pa.Table, where: str) -> dict[str, np.ndarray]:
    """An Arrow table -> checked numpy columns. ``where`` names the source in error messages."""
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise LakeError(f"{where}: missing columns {missing}")
    cols: dict[str, np.ndarray] = {}
    for name in ("obs", "next_obs"):
        cols[name] = _unpack_list(table[name], f"{where}: {name}")
    if cols["obs"].shape != cols["next_obs"].shape:
        raise LakeError(
            f"{where}: obs has shape {cols['obs'].shape} but next_obs {cols['next_obs'].shape}"
        )
    action = table["action"]
    if pa.types.is_fixed_size_list(action.type):
        cols["action"] = _unpack_list(action, f"{where}: action")
    elif pa.types.is_integer(action.type):
        cols["action"] = action.to_numpy().astype(np.int64)
    else:
        raise LakeError(f"{where}: column 'action' has unsupported type {action.type}")
    for name, dtype in (("episode", np.int64), ("step", np.int32), ("reward", np.float32)):
        col = table[name]
        if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
            raise LakeError(f"{where}: column {name!r} has type {col.type}, expected a number")
        if col.null_count:
            raise LakeError(f"{where}: column {name!r} has null values")
        cols[name] = col.to_numpy().astype(dtype)
    for name in ("terminated", "truncated"):
        if not pa.types.is_boolean(table[name].type):
            raise LakeError(f"{where}: column {name!r} has type {table[name].type}, expected bool")
        cols[name] = table[name].to_numpy(zero_copy_only=False).astype(bool)
    for name in ("obs", "next_obs", "reward") + (("action",) if cols["action"].ndim == 2 else ()):
        if not np.isfinite(cols[name]).all():
            raise LakeError(f"{where}: column {name!r} contains NaN or inf values")
    return cols


def read_task(folder: Path, task_id: str) -> tuple[dict[str, np.ndarray], dict]:
    """One task's checked columns and its metadata."""
    path = folder / "transitions" / f"task={task_id}" / "part-0.parquet"
    if not path.is_file():
        raise LakeError(f"dataset {folder.name} has no task {task_id!r}")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise LakeError(f"{path.name} of task {task_id!r} is unreadable: {e}") from None
    meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    return from_table(table, f"task {task_id!r}"), meta
