"""Minari datasets in and out of the lake, with the real minari library.

Conventions to mind:

* Minari stores N+1 observations per episode of N steps; the lake stores (obs, next_obs) per
  step. Export appends each episode's last ``next_obs``; import splits them back.
* Dataset ids must read ``(namespace/)name-vN``; an id without its version is refused here with
  a clear message (minari's own parser fails on it with a TypeError).
* A failed ``create_dataset_from_buffers`` can leave a folder behind that breaks later listings,
  so the datasets of one export are all created in a staging root beside the targets and
  moved into place only when every one is whole (:func:`export_datasets`).
* Task parameters and provenance travel as JSON in the dataset metadata under ``pldmm``; the
  env spec (entry point and keyword arguments) lets ``recover_environment()`` rebuild the task.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from .durable import fsync_path, fsync_tree, remove_tree, unique_name
from .errors import LakeError
from .limits import check_count, loads_json, loads_object, read_json
from .names import check_relative_id, plain
from .transitions import check_columns, check_hdf5_path

_ID = re.compile(r"^(?:(?P<ns>[-_\w][-_\w/]*[-_\w]+)/)?(?P<name>[-_.\w]+?)-v(?P<version>\d+)$")


def check_dataset_id(dataset_id: str) -> str:
    if not _ID.fullmatch(dataset_id):
        raise LakeError(
            f"bad Minari dataset id {dataset_id!r}: expected (namespace/)name-vN, "
            "with a version such as -v0"
        )
    return check_relative_id(dataset_id, "Minari dataset id")


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def episode_buffers(cols: dict[str, np.ndarray]) -> list:
    """Lake columns -> minari EpisodeBuffers (N+1 observations per episode)."""
    from minari.data_collector import EpisodeBuffer

    change = np.flatnonzero(cols["episode"][1:] != cols["episode"][:-1]) + 1
    bounds = zip(np.r_[0, change], np.r_[change, len(cols["episode"])], strict=True)
    out = []
    for i, (a, b) in enumerate(bounds):
        obs = np.concatenate([cols["obs"][a:b], cols["next_obs"][b - 1 : b]])
        out.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=cols["action"][a:b],
                rewards=cols["reward"][a:b].astype(np.float64),
                terminations=cols["terminated"][a:b],
                truncations=cols["truncated"][a:b],
            )
        )
    return out


@dataclass(frozen=True)
class ExportItem:
    """One task to write as the Minari dataset ``dataset_id``; ``metadata`` (JSON) goes under
    the dataset's ``pldmm`` entry and must name the export's ``source`` (see
    :func:`export_datasets`)."""

    cols: dict[str, np.ndarray]
    metadata: dict
    dataset_id: str
    env_spec: EnvSpec


STAGING = ".pldmm-staging-"  # a hidden name: minari's listings skip it


def _exported_by(target: Path, source: str) -> bool:
    """Whether the dataset at ``target`` was written by an export of ``source``."""
    try:
        info = read_json(target / "data" / "metadata.json", f"{target.name}: metadata.json")
        meta = loads_json(info.get("pldmm", "{}"), "pldmm metadata")
        return isinstance(meta, dict) and meta.get("source") == source
    except (LakeError, AttributeError):
        return False


def _create(item: ExportItem, data_format: str) -> None:
    """``create_dataset_from_buffers`` for one item, under the current Minari root."""
    import minari

    env = gym.make(item.env_spec)
    try:
        dataset = minari.create_dataset_from_buffers(
            item.dataset_id,
            episode_buffers(item.cols),
            env=item.env_spec,
            eval_env=item.env_spec,
            observation_space=env.observation_space,
            action_space=env.action_space,
            algorithm_name=item.metadata.get("behavior", {}).get("algo"),
            description=f"pldmm-offline export of {item.metadata.get('family')} task "
            f"{item.metadata.get('task_id')} ({item.metadata.get('params')})",
            data_format=data_format,
        )
        dataset.storage.update_metadata({"pldmm": json.dumps(item.metadata, sort_keys=True)})
    finally:
        env.close()


def export_datasets(
    items: Sequence[ExportItem], root: Path, source: str, data_format: str = "hdf5"
) -> list[Path]:
    """Write every item as a Minari dataset under the root ``root``, all or nothing.

    ``source`` names the export (the lake dataset's key): each item's metadata carries it, so
    a rerun after a kill knows its own datasets. Under an exclusive ``flock`` on the root
    folder (one export into a root at a time): a dataset id already there from another source
    is refused before anything is written; one already there from this source is kept (a
    killed export's renamed part); the leftover staging folders of this source are removed;
    every missing dataset is created in one staging root beside the targets, fsynced, and only
    then renamed into place, one folder rename each. A failure before the renames leaves
    nothing in place; a kill during them leaves whole datasets only, and the rerun completes
    the set.
    """
    if data_format not in ("hdf5", "arrow"):
        raise LakeError(f"unknown Minari data format {data_format!r} (known: hdf5, arrow)")
    check_count("TASKS_PER_DATASET", len(items), "tasks to export")
    for item in items:
        check_dataset_id(item.dataset_id)
        if item.metadata.get("source") != source:
            raise LakeError(f"{item.dataset_id}: its metadata does not name the export {source}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    tag = re.sub(r"[^0-9A-Za-z]", "_", source)[:64]
    lock = os.open(root, os.O_RDONLY | os.O_DIRECTORY)  # an flock on the root folder itself
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        todo = []
        for item in items:
            target = root / item.dataset_id
            if target.exists() or target.is_symlink():
                if target.is_symlink() or not _exported_by(target, source):
                    raise LakeError(
                        f"a Minari dataset {item.dataset_id!r} already exists under {root} "
                        "(not from this export; remove it or export elsewhere)"
                    )
                continue
            todo.append(item)
        for old in root.glob(f"{STAGING}{tag}-*"):  # a killed run of this export
            remove_tree(old)
        staging = root / unique_name(f"{STAGING}{tag}-", "run")
        try:
            with _minari_root(staging):
                for item in todo:
                    _create(item, data_format)
            if todo:
                fsync_tree(staging)
            for ns_meta in sorted(staging.rglob("namespace_metadata.json")):  # minari's
                dst = root / ns_meta.relative_to(staging)
                if not dst.exists():
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(ns_meta, dst)
            for item in todo:
                target = root / item.dataset_id
                target.parent.mkdir(parents=True, exist_ok=True)
                os.rename(staging / item.dataset_id, target)
                fsync_path(target.parent)
        finally:
            remove_tree(staging)
    finally:
        os.close(lock)  # and with it the lock
    return [root / item.dataset_id for item in items]


def checked_steps(dataset_id: str, root: Path) -> int:
    """Check the Minari dataset ``dataset_id`` under ``root`` before minari opens any of it:
    plain files and folders only (no symlink, FIFO or device anywhere below ``root``), no HDF5
    that maps onto other files or loops, and its ``total_steps`` (from ``metadata.json``, 0
    where it gives none) within ``ROWS_PER_TASK``; returns that count."""
    check_dataset_id(dataset_id)
    root = Path(root)
    path = root / dataset_id
    data = path / "data"
    if not (data.is_dir() or data.is_symlink() or path.is_symlink()):
        raise LakeError(f"no Minari dataset {dataset_id!r} under {root}")
    where = f"Minari dataset {dataset_id!r}"
    try:
        plain(data, root, "dir")
        for p in sorted(data.rglob("*")):
            plain(p, root, "dir" if p.is_dir() and not p.is_symlink() else "file")
    except LakeError as e:
        raise LakeError(f"{where}: {e}") from None
    for p in sorted(data.rglob("*")):
        if p.suffix in (".h5", ".hdf5"):
            check_hdf5_path(p, where)
    steps = 0
    if (data / "metadata.json").is_file():  # the size minari will allocate, before it reads
        info = read_json(data / "metadata.json", f"{where}: metadata.json")
        declared = info.get("total_steps") if isinstance(info, dict) else None
        if isinstance(declared, int) and not isinstance(declared, bool):
            steps = check_count("ROWS_PER_TASK", declared, f"{where}: total_steps")
    return steps


def read_dataset(dataset_id: str, root: Path) -> tuple[dict[str, np.ndarray], dict, EnvSpec | None]:
    """A Minari dataset under ``root`` -> (checked lake columns, pldmm metadata, env spec)."""
    import minari

    checked_steps(dataset_id, root)
    path = Path(root) / dataset_id
    where = f"Minari dataset {dataset_id!r}"
    try:
        dataset = minari.MinariDataset(path / "data")
        episodes = list(dataset.iterate_episodes())
    except Exception as e:  # minari raises many types for a damaged dataset
        raise LakeError(f"Minari dataset {dataset_id!r} is unreadable: {e}") from None
    if not episodes:
        raise LakeError(f"Minari dataset {dataset_id!r} has no episodes")
    parts: dict[str, list] = {
        k: []
        for k in (
            "episode",
            "step",
            "obs",
            "action",
            "next_obs",
            "reward",
            "terminated",
            "truncated",
        )
    }
    for i, ep in enumerate(episodes):
        obs = np.asarray(ep.observations)
        n = len(ep.rewards)
        if not isinstance(ep.observations, np.ndarray) or obs.shape[0] != n + 1:
            raise LakeError(
                f"Minari dataset {dataset_id!r}: episode {i} needs flat array observations "
                f"with N+1 = {n + 1} rows, got shape {obs.shape}"
            )
        parts["episode"].append(np.full(n, i, np.int64))
        parts["step"].append(np.arange(n, dtype=np.int32))
        parts["obs"].append(obs[:-1])
        parts["next_obs"].append(obs[1:])
        parts["action"].append(np.asarray(ep.actions))
        parts["reward"].append(np.asarray(ep.rewards))
        parts["terminated"].append(np.asarray(ep.terminations, bool))
        parts["truncated"].append(np.asarray(ep.truncations, bool))
    raw = {k: np.concatenate(v) for k, v in parts.items()}
    cols = check_columns(raw, f"Minari dataset {dataset_id!r}")
    meta = loads_object(dataset.storage.metadata.get("pldmm", "{}"), f"{where}: pldmm metadata")
    return cols, meta, dataset.spec.env_spec
