"""Transition tables, one partition per task: ``transitions/task=<task_id>/part-0.<ext>``.

Two storage formats hold the same content: hive-partitioned **Parquet** (``.parquet``, the
default, readable by pyarrow.dataset, pandas, polars or duckdb without our code) and **HDF5**
(``.h5``, one dataset per column, float vectors as 2-D arrays). The format is chosen at
collect time; every reader accepts both.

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
wrong types or shapes and non-finite values with a :class:`~pldmm.lake.errors.LakeError`.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import LakeError
from .limits import check_count, limit, loads_object
from .names import check_task_id, inside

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
    path = _part(folder, task_id, "parquet")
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


def check_columns(raw: dict[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    """Raw arrays of any source -> columns with the schema's dtypes and shapes, or LakeError.

    ``where`` names the source in the one-line error message.
    """
    missing = [c for c in COLUMNS if c not in raw]
    if missing:
        raise LakeError(f"{where}: missing columns {missing}")
    n = len(raw["obs"])
    for name in COLUMNS:
        if len(raw[name]) != n:
            raise LakeError(f"{where}: column {name!r} has {len(raw[name])} rows, expected {n}")
    cols: dict[str, np.ndarray] = {}
    for name in ("obs", "next_obs"):
        x = np.asarray(raw[name])
        if x.ndim != 2 or not np.issubdtype(x.dtype, np.floating):
            raise LakeError(
                f"{where}: column {name!r} must be (T, S) floats, got {x.dtype}{x.shape}"
            )
        cols[name] = x.astype(np.float32)
    if cols["obs"].shape != cols["next_obs"].shape:
        raise LakeError(
            f"{where}: obs has shape {cols['obs'].shape} but next_obs {cols['next_obs'].shape}"
        )
    action = np.asarray(raw["action"])
    if action.ndim == 1 and np.issubdtype(action.dtype, np.integer):
        cols["action"] = action.astype(np.int64)
    elif action.ndim == 2 and np.issubdtype(action.dtype, np.floating):
        cols["action"] = action.astype(np.float32)
    else:
        raise LakeError(
            f"{where}: column 'action' must be (T,) integers or (T, A) floats, "
            f"got {action.dtype}{action.shape}"
        )
    for name, dtype in (("episode", np.int64), ("step", np.int32), ("reward", np.float32)):
        x = np.asarray(raw[name])
        if x.ndim != 1 or not (
            np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)
        ):
            raise LakeError(
                f"{where}: column {name!r} must be (T,) numbers, got {x.dtype}{x.shape}"
            )
        cols[name] = x.astype(dtype)
    for name in ("terminated", "truncated"):
        x = np.asarray(raw[name])
        if x.ndim != 1 or x.dtype != np.bool_:
            raise LakeError(f"{where}: column {name!r} must be (T,) bool, got {x.dtype}{x.shape}")
        cols[name] = x
    for name in ("obs", "next_obs", "reward") + (("action",) if cols["action"].ndim == 2 else ()):
        if not np.isfinite(cols[name]).all():
            raise LakeError(f"{where}: column {name!r} contains NaN or inf values")
    return cols


def from_table(table: pa.Table, where: str) -> dict[str, np.ndarray]:
    """An Arrow table -> checked numpy columns. ``where`` names the source in error messages."""
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise LakeError(f"{where}: missing columns {missing}")
    raw: dict[str, np.ndarray] = {}
    for name in COLUMNS:
        col = table[name]
        if pa.types.is_fixed_size_list(col.type):
            raw[name] = _unpack_list(col, f"{where}: {name}")
        elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
            raise LakeError(f"{where}: column {name!r} has variable-length lists ({col.type})")
        else:
            if col.null_count:
                raise LakeError(f"{where}: column {name!r} has null values")
            raw[name] = col.to_numpy(zero_copy_only=False)
    return check_columns(raw, where)


FORMATS = {"parquet": ".parquet", "hdf5": ".h5"}


def _part(folder: Path, task_id: str, fmt: str) -> Path:
    check_task_id(task_id)  # a task id is a partition name: never a path
    return inside(folder, f"transitions/task={task_id}/part-0{FORMATS[fmt]}")


def check_hdf5(f: h5py.File, where: str) -> None:
    """Refuse an HDF5 file whose data lives elsewhere: external links, external raw storage or
    virtual datasets can map a column onto any file of the reader's machine, whose bytes an
    import would then copy into the lake. The walk is a loop over a stack, never recursive:
    a group reached a second time (a hard-link cycle, or a group linked under two names) is
    refused, and so is a file of more than ``HDF5_OBJECTS`` groups and datasets, or with a
    dataset longer than ``ROWS_PER_TASK`` (:mod:`pldmm.lake.limits`)."""
    cap = limit("HDF5_OBJECTS")

    def ident(group: h5py.Group) -> tuple[int, int]:
        return group.id.fileno, h5py.h5o.get_info(group.id).addr

    seen = {ident(f["/"])}
    todo: list[tuple[h5py.Group, str]] = [(f, "")]
    count = 0
    while todo:
        group, prefix = todo.pop()
        for name in group:
            count += 1
            if count > cap:
                check_count("HDF5_OBJECTS", count, f"{where}: HDF5 objects")
            link = group.get(name, getlink=True)
            path = f"{prefix}/{name}"
            if isinstance(link, h5py.ExternalLink):
                raise LakeError(f"{where}: {path} is an external link (refused)")
            if isinstance(link, h5py.SoftLink):
                raise LakeError(f"{where}: {path} is a soft link (refused)")
            obj = group[name]
            if isinstance(obj, h5py.Group):
                if ident(obj) in seen:
                    raise LakeError(
                        f"{where}: {path} links back to a group already seen (a hard-link "
                        "cycle, refused)"
                    )
                seen.add(ident(obj))
                todo.append((obj, path))
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    raise LakeError(f"{where}: {path} is a virtual dataset (refused)")
                if obj.external:
                    raise LakeError(f"{where}: {path} uses external storage (refused)")
                if obj.shape:  # from the shape alone: nothing is read
                    check_count("ROWS_PER_TASK", int(obj.shape[0]), f"{where}: rows of {path}")


def check_hdf5_rows(f: h5py.File, names, where: str) -> None:
    """Refuse, from the shapes alone, columns longer than ``ROWS_PER_TASK`` (before any is
    read)."""
    for name in names:
        obj = f.get(name)
        if isinstance(obj, h5py.Dataset) and obj.shape:
            check_count("ROWS_PER_TASK", int(obj.shape[0]), f"{where}: rows of {name!r}")


def parquet_rows(path: Path, where: str) -> int:
    """The row count a Parquet file's metadata declares, checked against ``ROWS_PER_TASK``
    (nothing but the footer is read)."""
    try:
        rows = pq.ParquetFile(path).metadata.num_rows
    except (OSError, pa.ArrowException) as e:
        raise LakeError(f"{where} is unreadable: {e}") from None
    return check_count("ROWS_PER_TASK", rows, f"{where}: rows")


def read_parquet_file(path: Path, where: str) -> pa.Table:
    """A Parquet file's table, its row count checked against ``ROWS_PER_TASK`` from the file's
    metadata before any column is read; a damaged file is one :class:`LakeError` line."""
    rows = parquet_rows(path, where)
    try:
        return pq.read_table(path, partitioning=None)
    except MemoryError as e:  # pyarrow's ArrowMemoryError: the file decodes to more than fits
        raise LakeError(f"{where} does not fit in memory ({rows:,} rows): {e}") from None
    except (OSError, pa.ArrowException) as e:
        raise LakeError(f"{where} is unreadable: {e}") from None


def check_hdf5_path(path: Path, where: str) -> None:
    """:func:`check_hdf5` on the file at ``path``."""
    try:
        with h5py.File(path, "r") as f:
            check_hdf5(f, where)
    except OSError as e:
        raise LakeError(f"{where}: {path.name} is unreadable: {e}") from None


def write_task_hdf5(
    folder: Path, task_id: str, cols: dict[str, np.ndarray], metadata: dict
) -> Path:
    """Write one task's transitions as HDF5: one dataset per column, metadata as an attribute."""
    path = _part(folder, task_id, "hdf5")
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for name in COLUMNS:
            f.create_dataset(name, data=cols[name], compression="gzip", compression_opts=4)
        f.attrs["pldmm"] = json.dumps(metadata, sort_keys=True)
    return path


def write_any(
    folder: Path, task_id: str, cols: dict[str, np.ndarray], metadata: dict, fmt: str
) -> Path:
    if fmt == "parquet":
        return write_task(folder, task_id, cols, metadata)
    if fmt == "hdf5":
        return write_task_hdf5(folder, task_id, cols, metadata)
    raise LakeError(f"unknown storage format {fmt!r} (known: {', '.join(FORMATS)})")


def declared_rows(folder: Path, task_id: str) -> int:
    """The rows one task's partition declares (Parquet metadata, HDF5 shapes), capped, without
    reading a column; 0 if the task has no partition (:func:`read_task` then says so)."""
    where = f"task {task_id!r}"
    path = _part(folder, task_id, "parquet")
    if path.is_file():
        return parquet_rows(path, f"{path.name} of {where}")
    path = _part(folder, task_id, "hdf5")
    if path.is_file():
        try:
            with h5py.File(path, "r") as f:
                check_hdf5(f, where)  # every dataset's rows capped, no loop, no link out
                obs = f.get("obs")
                return len(obs) if isinstance(obs, h5py.Dataset) and obs.shape else 0
        except OSError as e:
            raise LakeError(f"{path.name} of {where} is unreadable: {e}") from None
    return 0


def read_task(folder: Path, task_id: str) -> tuple[dict[str, np.ndarray], dict]:
    """One task's checked columns and its metadata, from Parquet or HDF5."""
    where = f"task {task_id!r}"
    path = _part(folder, task_id, "parquet")
    if path.is_file():
        table = read_parquet_file(path, f"{path.name} of task {task_id!r}")
        meta = loads_object((table.schema.metadata or {}).get(META_KEY, b"{}"), f"{where} metadata")
        return from_table(table, where), meta
    path = _part(folder, task_id, "hdf5")
    if path.is_file():
        try:
            with h5py.File(path, "r") as f:
                check_hdf5(f, where)
                missing = [c for c in COLUMNS if c not in f]
                if missing:
                    raise LakeError(f"{where}: missing columns {missing}")
                check_hdf5_rows(f, COLUMNS, where)
                raw = {name: f[name][()] for name in COLUMNS}
                meta = loads_object(f.attrs.get("pldmm", "{}"), f"{where} metadata")
        except (OSError, ValueError, KeyError) as e:
            raise LakeError(f"{path.name} of task {task_id!r} is unreadable: {e}") from None
        return check_columns(raw, where), meta
    raise LakeError(f"dataset {folder.name} has no task {task_id!r}")
