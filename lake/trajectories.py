"""Trajectory files from outside the lake -> checked transition columns.

A user's own recordings (a real system's logs, another simulator) arrive as one of:

* a Parquet file, or a folder of Parquet files, in the lake's transitions schema
  (:mod:`pldmm.lake.transitions`);
* a Minari dataset id (under a Minari root);
* an ``.npz`` archive with ``obs``, ``action``, ``next_obs`` and ``reward`` arrays, and
  optionally ``episode``, ``step``, ``terminated`` and ``truncated`` (D4RL's ``terminals`` and
  ``timeouts`` are accepted as the last two).

Columns the source leaves out are completed by :func:`complete_columns`: episodes break where
a step does not chain into the next (``obs[t+1] != next_obs[t]``) or where the source marks an
end; a missing ``truncated`` marks each episode's last step that did not terminate. Everything
then goes through :func:`pldmm.lake.transitions.check_columns`, the lake's one schema
check. Archives are opened without pickle support: they are untrusted input.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import IO

import numpy as np

from .errors import LakeError
from .limits import check_count
from .minari_io import read_dataset
from .names import plain
from .transitions import check_columns, from_table, parquet_rows, read_parquet_file

NPZ_REQUIRED = ("obs", "action", "next_obs", "reward")
ALIASES = {"terminals": "terminated", "timeouts": "truncated"}  # D4RL's names


def complete_columns(raw: dict[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    """Fill in ``episode``, ``step``, ``terminated`` and ``truncated`` where ``raw`` lacks
    them, then check every column (:func:`check_columns`)."""
    missing = [c for c in NPZ_REQUIRED if c not in raw]
    if missing:
        raise LakeError(f"{where}: missing arrays {missing} (needs {', '.join(NPZ_REQUIRED)})")
    raw = {ALIASES.get(k, k): np.asarray(v) for k, v in raw.items()}
    obs, nxt = raw["obs"], raw["next_obs"]
    n = len(obs)
    if n == 0:
        raise LakeError(f"{where}: no transitions")
    if obs.ndim != 2 or nxt.shape != obs.shape:
        raise LakeError(
            f"{where}: obs and next_obs must both be (T, S), got {obs.shape}, {nxt.shape}"
        )
    for name in ("terminated", "truncated"):
        if name in raw:
            x = raw[name].reshape(-1)
            if len(x) != n:
                raise LakeError(f"{where}: {name} has {len(x)} rows, expected {n}")
            raw[name] = x.astype(bool)
    if "episode" not in raw:
        ends = np.zeros(n, bool)
        ends[-1] = True
        with np.errstate(invalid="ignore"):
            ends[:-1] |= np.any(obs[1:] != nxt[:-1], axis=1)
        for name in ("terminated", "truncated"):
            if name in raw:
                ends |= raw[name]
        raw["episode"] = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)
    episode = np.asarray(raw["episode"]).reshape(-1)
    if len(episode) != n:
        raise LakeError(f"{where}: episode has {len(episode)} rows, expected {n}")
    last = np.ones(n, bool)
    last[:-1] = episode[1:] != episode[:-1]
    if "step" not in raw:
        first = np.flatnonzero(np.concatenate([[True], last[:-1]]))
        raw["step"] = (np.arange(n) - np.repeat(first, np.diff(np.append(first, n)))).astype(
            np.int32
        )
    raw.setdefault("terminated", np.zeros(n, bool))
    if "truncated" not in raw:
        raw["truncated"] = last & ~raw["terminated"]
    if raw["action"].ndim == 2 and raw["action"].shape[1] == 1 and raw["action"].dtype.kind in "iu":
        raw["action"] = raw["action"][:, 0]  # discrete actions stored as a column vector
    return check_columns(raw, where)


def npy_rows(f: IO[bytes], where: str) -> int:
    """The leading dimension an ``.npy`` stream declares in its header (read without loading
    the array), checked against ``ROWS_PER_TASK``; the stream is left at its start."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape = np.lib.format.read_array_header_1_0(f)[0]
        else:
            shape = np.lib.format.read_array_header_2_0(f)[0]
    except (ValueError, OSError, SyntaxError) as e:
        raise LakeError(f"{where} is not a readable .npy array: {e}") from None
    finally:
        f.seek(0)
    rows = int(shape[0]) if shape else 1
    return check_count("ROWS_PER_TASK", rows, f"{where}: rows")


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """An ``.npz`` archive: each member's row count is read from its header and capped before
    any array is decompressed (a small archive can expand to any size)."""
    where = f"{path.name}"
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                with z.open(info) as member:
                    npy_rows(member, f"{where}: {info.filename}")
        with np.load(path, allow_pickle=False) as archive:
            raw = {k: archive[k] for k in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise LakeError(f"{where} is not a readable .npz archive: {e}") from None
    return complete_columns(raw, where)


def read_parquet(path: Path) -> dict[str, np.ndarray]:
    """A Parquet file, or every ``*.parquet`` under a folder (in path order; episode ids are
    offset per file so that files never share one). Symlinks and special files are refused,
    rows are capped per file and in all (:mod:`pldmm.lake.limits`) before each file is read."""
    if path.is_dir():
        files = sorted(plain(f, path) for f in path.rglob("*.parquet"))
    else:
        files = [path]  # the file the user named
    if not files:
        raise LakeError(f"no .parquet files under {path}")
    parts, offset, total = [], 0, 0
    for f in files:
        total += parquet_rows(f, f.name)
        check_count("ROWS_PER_DATASET", total, f"{path.name}: rows in all")
        cols = from_table(read_parquet_file(f, f.name), f.name)
        cols["episode"] = cols["episode"] - cols["episode"].min() + offset
        offset = int(cols["episode"].max()) + 1
        parts.append(cols)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def read_trajectories(source: str, minari_root: Path | None = None) -> dict[str, np.ndarray]:
    """The checked columns of ``source``: a ``.npz`` file, a Parquet file or folder, or (when
    no such path exists) a Minari dataset id under ``minari_root``."""
    path = Path(source)
    if path.is_file() and path.suffix == ".npz":
        return read_npz(path)
    if path.is_file() and path.suffix == ".parquet" or path.is_dir():
        return read_parquet(path)
    if path.exists():
        raise LakeError(f"{source}: expected a .npz or .parquet file, or a folder of .parquet")
    if minari_root is None:
        raise LakeError(
            f"{source!r} is no file or folder; to read a Minari dataset id, give its Minari root"
        )
    cols, _, _ = read_dataset(source, minari_root)
    return cols
