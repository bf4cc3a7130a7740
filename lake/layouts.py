"""The offline meta-RL community's dataset layouts -> checked transition columns per task.

Three layouts, as their public code reads them (we read the files, we run none of that code):

* ``rlkit`` (FOCAL and other rlkit-based offline meta-RL code): one folder per task,
  ``goal_idx<i>/``, holding one ``trj_evalsample<n>_step<k>.npy`` per trajectory. Each file is
  an array of transitions, one row per step: ``[obs, action, reward, next_obs]`` (some writers
  add ``done``). Those writers save a (T, 4|5) *object* array, which numpy can only load by
  unpickling; pickle runs code, so such files are refused unless the user passes
  ``allow_pickle`` for files they trust. A float (T, 2S + A + 1 [+ 1]) array with the same
  fields side by side loads without pickle. The task parameters are not in the files (the
  generating env holds them): the user names them.
* ``corro`` (CORRO-style): one folder per task with one ``.npy`` per field: ``obs``,
  ``actions``, ``rewards``, ``next_obs``, ``terminals`` (optional ``timeouts``). Episodes break
  where a step does not chain into the next or an end is marked. A folder named like
  ``..._goal_<value>`` carries a one-parameter family's value, used when the user names none.
* ``d4rl``: one HDF5 file per task with D4RL's keys ``observations``, ``actions``,
  ``rewards``, ``terminals``, ``timeouts`` and, when present, ``next_observations`` (without
  it, the next state is the following row of the same episode and each episode's last step is
  dropped, as D4RL's own ``qlearning_dataset`` does). Parameters are read from
  ``metadata/<param>`` datasets (or file attributes) when the file has them.

Every reader returns ``[(task name, columns, parameters found or None)]``; the columns have
passed :func:`pldmm.lake.transitions.check_columns` (through :func:`complete_columns`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from .errors import LakeError
from .limits import check_count
from .names import plain
from .trajectories import complete_columns, npy_rows
from .transitions import check_hdf5, check_hdf5_rows

LAYOUTS = ("rlkit", "corro", "d4rl")
_TRJ = re.compile(r"^trj_evalsample(\d+)_step(\d+)\.npy$")
_GOAL = re.compile(r"goal_(-?\d+(?:\.\d+)?(?:e-?\d+)?)$")

TaskData = tuple[str, dict[str, np.ndarray], dict[str, float] | None]


class _Rows:
    """Rows of one dataset so far, checked against ``ROWS_PER_DATASET`` before each read."""

    def __init__(self) -> None:
        self.total = 0

    def add(self, rows: int, where: str) -> None:
        self.total += check_count("ROWS_PER_TASK", rows, f"{where}: rows")
        check_count("ROWS_PER_DATASET", self.total, "rows of the dataset in all")


def _npy_rows(path: Path) -> int:
    """The rows ``path``'s header declares (capped), without loading it."""
    try:
        with open(path, "rb") as f:
            return npy_rows(f, path.name)
    except OSError as e:
        raise LakeError(f"{path.name} is not a readable .npy file: {e}") from None


def _load_npy(path: Path, allow_pickle: bool) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=allow_pickle)
    except ValueError as e:
        if "pickle" in str(e):
            raise LakeError(
                f"{path.name} holds Python objects, which load only by unpickling (it can run "
                "code); pass --allow-pickle for files you trust"
            ) from None
        raise LakeError(f"{path.name} is not a readable .npy file: {e}") from None
    except OSError as e:
        raise LakeError(f"{path.name} is not a readable .npy file: {e}") from None


def _task_folder(root: Path, name: str) -> Path:
    folder = root / name
    if "/" in name or name in (".", "..") or not (folder.is_dir() or folder.is_symlink()):
        known = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise LakeError(f"no task folder {name!r} under {root} (found: {', '.join(known)})")
    return plain(folder, root, "dir")


def _discrete(action: np.ndarray, where: str) -> np.ndarray:
    """Discrete actions stored as numbers -> int64, refused unless every one is a finite whole
    number (``rint`` of a NaN is the int64 minimum; of 0.4 a silent 0)."""
    action = np.asarray(action)
    if action.dtype.kind in "iub":
        return action.astype(np.int64)
    if action.dtype.kind != "f":
        raise LakeError(f"{where}: discrete actions must be numbers, got {action.dtype}")
    whole = np.isfinite(action) & (np.rint(action) == action)
    if not whole.all():
        bad = action[~whole].reshape(-1)[0]
        raise LakeError(
            f"{where}: discrete actions must be whole numbers, found {bad!r} "
            f"({int((~whole).sum())} such values)"
        )
    return action.astype(np.int64)


def _rlkit_rows(trj: np.ndarray, obs_dim: int, action_dim: int, where: str) -> dict:
    """One trajectory file -> raw columns (obs, action, reward, next_obs[, terminated])."""
    if trj.dtype == object:
        if trj.ndim != 2 or trj.shape[1] not in (4, 5):
            raise LakeError(f"{where}: expected rows [obs, action, reward, next_obs(, done)]")
        fields = [
            np.stack([np.asarray(x, dtype=np.float64) for x in trj[:, i]])
            for i in range(trj.shape[1])
        ]
        obs, action, reward, nxt = fields[:4]
        done = fields[4] if len(fields) == 5 else None
    else:
        width = 2 * obs_dim + action_dim + 1
        if trj.ndim != 2 or trj.shape[1] not in (width, width + 1):
            raise LakeError(
                f"{where}: rows must hold obs ({obs_dim}), action ({action_dim}), reward, "
                f"next_obs ({obs_dim}) [, done]: {width} or {width + 1} columns, got "
                f"shape {trj.shape}"
            )
        obs, rest = trj[:, :obs_dim], trj[:, obs_dim:]
        action, reward = rest[:, :action_dim], rest[:, action_dim]
        nxt = rest[:, action_dim + 1 : action_dim + 1 + obs_dim]
        done = rest[:, -1] if trj.shape[1] == width + 1 else None
    raw: dict[str, np.ndarray] = {
        "obs": obs,
        "action": action.reshape(len(obs), -1),
        "reward": reward.reshape(-1),
    }
    raw["next_obs"] = nxt
    if done is not None:
        raw["terminated"] = np.asarray(done).reshape(-1) > 0.5
    return raw


def read_rlkit(
    root: Path, names: Sequence[str], obs_dim: int, action_dim: int, discrete: bool,
    allow_pickle: bool = False,
) -> list[TaskData]:  # fmt: skip
    """``goal_idx*/trj_evalsample<n>_step<k>.npy`` task folders -> columns per task (one
    episode per file, files in (step, sample) order)."""
    out: list[TaskData] = []
    rows = _Rows()
    check_count("TASKS_PER_DATASET", len(names), "tasks")
    for name in names:
        folder = _task_folder(root, name)
        files = sorted(
            (plain(p, root) for p in folder.iterdir() if _TRJ.match(p.name)),
            key=lambda p: tuple(int(g) for g in _TRJ.findall(p.name)[0][::-1]),
        )
        if not files:
            raise LakeError(f"{folder.name}: no trj_evalsample<n>_step<k>.npy files")
        rows.add(sum(_npy_rows(p) for p in files), name)
        parts = []
        for e, path in enumerate(files):
            raw = _rlkit_rows(_load_npy(path, allow_pickle), obs_dim, action_dim, path.name)
            n = len(raw["obs"])
            raw["episode"] = np.full(n, e, np.int64)
            raw.setdefault("terminated", np.zeros(n, bool))
            raw["truncated"] = np.zeros(n, bool)
            raw["truncated"][-1] = not raw["terminated"][-1]
            parts.append(raw)
        raw = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        if discrete:
            raw["action"] = _discrete(raw["action"], name)
        else:
            raw["action"] = raw["action"].astype(np.float32)
        out.append((name, complete_columns(raw, f"{name}"), None))
    return out


CORRO_FIELDS = {"obs": "obs", "actions": "action", "rewards": "reward", "next_obs": "next_obs"}


def read_corro(
    root: Path, names: Sequence[str], params: Sequence[str], discrete: bool
) -> list[TaskData]:
    """One folder per task with ``obs/actions/rewards/next_obs/terminals.npy``; a folder name
    ending in ``goal_<value>`` gives a one-parameter family's value."""
    out = []
    rows = _Rows()
    check_count("TASKS_PER_DATASET", len(names), "tasks")
    for name in names:
        folder = _task_folder(root, name)
        paths = {}
        for field in (*CORRO_FIELDS, "terminals", "timeouts"):
            path = folder / f"{field}.npy"
            if path.exists() or path.is_symlink():
                paths[field] = plain(path, root)
            elif field != "timeouts":
                raise LakeError(f"{name}: missing {field}.npy")
        rows.add(max(_npy_rows(p) for p in paths.values()), name)
        raw = {}
        for field, column in {**CORRO_FIELDS, "terminals": "terminated"}.items():
            raw[column] = _load_npy(paths[field], False)
        if "timeouts" in paths:
            raw["truncated"] = _load_npy(paths["timeouts"], False)
        raw["reward"] = raw["reward"].reshape(-1)
        if discrete:
            raw["action"] = raw["action"].reshape(len(raw["action"]), -1)
            raw["action"] = _discrete(raw["action"], name)
        match = _GOAL.search(name)
        found = {params[0]: float(match.group(1))} if match and len(params) == 1 else None
        out.append((name, complete_columns(raw, name), found))
    return out


D4RL_KEYS = {"observations": "obs", "actions": "action", "rewards": "reward"}


def read_d4rl(root: Path, names: Sequence[str], params: Sequence[str]) -> list[TaskData]:
    """One D4RL-style HDF5 file per task; parameters from ``metadata/<param>`` or attributes."""
    out = []
    rows = _Rows()
    check_count("TASKS_PER_DATASET", len(names), "tasks")
    for name in names:
        path = root / name
        if "/" in name or name in (".", "..") or not (path.exists() or path.is_symlink()):
            raise LakeError(f"no HDF5 file {name!r} under {root}")
        plain(path, root)
        try:
            with h5py.File(path, "r") as f:
                check_hdf5(f, name)  # nothing mapped onto other files (pldmm.lake.transitions)
                missing = [k for k in (*D4RL_KEYS, "terminals", "timeouts") if k not in f]
                if missing:
                    raise LakeError(f"{name}: missing D4RL keys {missing}")
                check_hdf5_rows(f, (*D4RL_KEYS, "terminals", "timeouts"), name)
                obs = f["observations"]
                rows.add(len(obs) if isinstance(obs, h5py.Dataset) and obs.shape else 0, name)
                raw = {col: f[key][()] for key, col in D4RL_KEYS.items()}
                terminated = f["terminals"][()].astype(bool).reshape(-1)
                timeouts = f["timeouts"][()].astype(bool).reshape(-1)
                nxt = f["next_observations"][()] if "next_observations" in f else None
                found = {}
                for p in params:
                    if f"metadata/{p}" in f:
                        found[p] = float(np.asarray(f[f"metadata/{p}"][()]).reshape(-1)[0])
                    elif p in f.attrs:
                        found[p] = float(f.attrs[p])
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise LakeError(f"{name} is not a readable HDF5 file: {e}") from None
        if nxt is None:  # D4RL's qlearning_dataset: s' is the next row of the same episode
            # an episode's last row has no s' in the file: it is dropped (its end then shows as
            # a break in the chain of the rows kept)
            n = len(terminated)
            keep = np.flatnonzero(~(terminated | timeouts)[: max(n - 1, 0)])
            nxt = raw["obs"][keep + 1]
            raw = {k: v[keep] for k, v in raw.items()}
            terminated, timeouts = np.zeros(len(keep), bool), np.zeros(len(keep), bool)
        raw.update(next_obs=nxt, terminated=terminated, truncated=timeouts)
        if raw["action"].ndim == 1 and raw["action"].dtype.kind == "f":
            raw["action"] = raw["action"].reshape(-1, 1)
        raw["reward"] = raw["reward"].reshape(-1)
        out.append((name, complete_columns(raw, name), found or None))
    return out
