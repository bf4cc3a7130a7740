"""Sharing datasets: export lake datasets as Minari or Parquet, import them back.

An imported dataset becomes a ``datasets`` artifact whose key is a hash of its content, so
importing the same data twice is a cache hit; a pipeline trains on it with
``[pipeline] dataset = "<key>"``.

What is imported is untrusted: every task id is checked against the lake's pattern
(:mod:`pldmm.lake.names`) before any path is built from it, HDF5 that maps onto other files is
refused (:func:`pldmm.lake.transitions.check_hdf5`), and the commit holds the key's lease.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np

from pldmm.engine.cache import KEY_LENGTH, canonical_json
from pldmm.engine.errors import PipelineError
from pldmm.lake.durable import TMP, fsync_tree, remove_tree, rename_durably, unique_name
from pldmm.lake.errors import LakeError
from pldmm.lake.layouts import LAYOUTS, read_corro, read_d4rl, read_rlkit
from pldmm.lake.limits import check_count, read_json
from pldmm.lake.minari_io import (
    ExportItem,
    check_dataset_id,
    checked_steps,
    export_datasets,
    read_dataset,
)
from pldmm.lake.names import check_task_id, plain
from pldmm.lake.store import SCHEMA_VERSION, Lake
from pldmm.lake.transitions import COLUMNS, declared_rows, read_task, write_task
from pldmm_offline.data import DataError, Transitions
from pldmm_offline.families import family_of_gym_id, get_family
from pldmm_offline.families.tasks import TaskSet, TaskSetError, check_task, training_hull


def _tasks(lake: Lake, key: str):
    art = lake.find(key)
    if art.kind != "datasets":
        raise PipelineError(f"{art.kind}/{art.key} is not a dataset; export takes a dataset key")
    doc = json.loads(art.file("tasks.json").read_text())
    return art, doc


def minari_id(family: str, quality: str, task_id: str, version: int = 0) -> str:
    return check_dataset_id(f"pldmm/{family}-{quality}-{check_task_id(task_id)}-v{version}")


def task_params(family, given: dict, where: str) -> dict[str, float]:
    """Task parameters from outside (a tasks.json, a Minari env spec's keyword arguments),
    checked by the family's own rules (:func:`check_task`: names it has, finite numbers, inside
    what its env accepts); one :class:`PipelineError` line naming ``where``."""
    if not isinstance(given, dict):
        raise PipelineError(f"{where}: the task parameters are not a table ({given!r})")
    try:
        return check_task(family, given)
    except TaskSetError as e:
        raise PipelineError(f"{where}: {e}") from None


def export_minari(lake: Lake, key: str, out: Path, data_format: str = "hdf5") -> list[str]:
    """One Minari dataset per task under the Minari root ``out``; returns the dataset ids.

    All or nothing for the set (:func:`pldmm.lake.minari_io.export_datasets`): every task's
    parameters are checked first, the datasets are staged together and renamed into place
    once all are whole, and a rerun after a kill completes the set."""
    art, doc = _tasks(lake, key)
    prov = doc["provenance"]
    family = get_family(prov["family"])
    if family.gym_id is None:
        raise PipelineError(f"family {family.name!r} has no gymnasium id; Minari needs an env spec")
    items = []
    for t in doc["tasks"]:
        params = task_params(family, t["params"], f"task {t['task_id']!r}")
        dataset_id = minari_id(family.name, prov.get("quality", "data"), t["task_id"])
        items.append((t, params, dataset_id))
    ready = []
    for t, params, dataset_id in items:
        cols, meta = read_task(art.path, t["task_id"])
        spec = dataclasses.replace(gym.spec(family.gym_id), kwargs=params)
        meta = {**meta, "split": t["split"], "source": art.key}
        ready.append(ExportItem(cols, meta, dataset_id, spec))
    export_datasets(ready, Path(out), art.key, data_format)
    return [item.dataset_id for item in ready]


def _export(out: Path, name: str, fill) -> Path:
    """Make ``out/name`` whole or not at all: ``fill(staging)`` writes into a unique staging
    folder beside it, which is fsynced and renamed into place."""
    target = Path(out) / name
    if target.exists():
        raise LakeError(f"{target} already exists")
    Path(out).mkdir(parents=True, exist_ok=True)
    staging = Path(out) / unique_name(TMP, name)
    try:
        fill(staging)
        fsync_tree(staging)
        rename_durably(staging, target)
    except BaseException:
        remove_tree(staging)
        raise
    return target


def export_parquet(lake: Lake, key: str, out: Path) -> Path:
    """The dataset as a plain hive-partitioned Parquet tree plus tasks.json under ``out/<key>``
    (HDF5 partitions are converted)."""
    art, doc = _tasks(lake, key)

    def fill(staging: Path) -> None:
        for t in doc["tasks"]:
            cols, meta = read_task(art.path, t["task_id"])
            write_task(staging, t["task_id"], cols, meta)
        shutil.copy2(art.file("tasks.json"), staging / "tasks.json")

    return _export(out, art.key, fill)


def export_artifact(lake: Lake, key: str, out: Path) -> Path:
    """Any artifact, verified (by the read), copied whole (manifest included) to
    ``out/<kind>-<key>``: e.g. a ``pldmm personalize`` model, which carries its own meta-model
    copy."""
    art = lake.find(key)
    return _export(out, f"{art.kind}-{art.key}", lambda staging: shutil.copytree(art.path, staging))


ENV_KWARGS = frozenset({"render_mode"})  # gymnasium's own keyword, never a task parameter
BOX_TOLERANCE = 1e-5
"""Continuous actions may leave their box by this much times max(1, |bound|) (float rounding
of a clipped action); beyond it they are refused."""


def _spaces(family) -> tuple[gym.Space, gym.Space]:
    env = family.env(family.nominal)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def check_spaces(spaces: tuple[gym.Space, gym.Space], cols: dict[str, np.ndarray], where: str):
    """The columns fit the family's spaces: as many state dimensions; discrete actions whole
    numbers inside ``Discrete(n, start)``; continuous actions of the box's width, inside it
    (:data:`BOX_TOLERANCE`). One :class:`DataError` line, else None."""
    obs_space, action_space = spaces
    obs_dim = int(np.prod(obs_space.shape or ()))
    if cols["obs"].shape[1] != obs_dim:
        raise DataError(
            f"{where}: states have {cols['obs'].shape[1]} dimensions, the family's {obs_dim}"
        )
    action = cols["action"]
    if isinstance(action_space, gym.spaces.Discrete):
        lo, n = int(action_space.start), int(action_space.n)
        if action.ndim != 1 or action.dtype.kind not in "iu":
            raise DataError(
                f"{where}: the family's actions are discrete (0..{n - 1}); got {action.dtype}"
                f"{tuple(action.shape)}"
            )
        bad = (action < lo) | (action >= lo + n)
        if bad.any():
            raise DataError(
                f"{where}: action {int(action[bad][0])} is outside the family's "
                f"{n} actions {lo}..{lo + n - 1} ({int(bad.sum())} rows)"
            )
    elif isinstance(action_space, gym.spaces.Box):
        width = int(np.prod(action_space.shape or ()))
        if action.ndim != 2 or action.shape[1] != width:
            raise DataError(
                f"{where}: the family's actions are vectors of {width}; got {action.dtype}"
                f"{tuple(action.shape)}"
            )
        low = np.asarray(action_space.low, np.float64).reshape(-1)
        high = np.asarray(action_space.high, np.float64).reshape(-1)
        slack_lo = BOX_TOLERANCE * np.maximum(1.0, np.abs(low))
        slack_hi = BOX_TOLERANCE * np.maximum(1.0, np.abs(high))
        bad = (action < low - slack_lo) | (action > high + slack_hi)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise DataError(
                f"{where}: action[{row}][{col}] = {float(action[row, col]):g} is outside the "
                f"family's box [{low[col]:g}, {high[col]:g}] ({int(bad.any(axis=1).sum())} rows)"
            )


def content_digest(cols: dict[str, np.ndarray]) -> str:
    """sha256 of the transition columns' bytes, in schema order."""
    h = hashlib.sha256()
    for name in COLUMNS:
        h.update(name.encode())
        h.update(np.ascontiguousarray(cols[name]).tobytes())
    return h.hexdigest()


def _commit_import(
    lake: Lake, family_name: str, tasks: list[tuple[dict, dict]], source: dict
) -> str:
    """Validate and commit ``[(entry, cols)]`` as a datasets artifact keyed by content."""
    family = get_family(family_name)
    check_count("TASKS_PER_DATASET", len(tasks), "tasks")
    total = sum(len(cols["obs"]) for _, cols in tasks)
    check_count("ROWS_PER_DATASET", total, "rows of the dataset in all")
    spaces = _spaces(family)
    # in range: inside the hull of the dataset's own training tasks (as for a [tasks] table)
    train = [e["params"] for e, _ in tasks if e["split"] == "train"]
    hull = TaskSet((), (), training_hull(family.params, train)) if train else None
    entries = []
    for entry, _ in tasks:
        check_task_id(entry["task_id"])
    for entry, cols in tasks:
        where = f"task {entry.get('source_name', entry['task_id'])!r}"
        check_spaces(spaces, cols, where)
        try:
            Transitions(**cols).validate()
        except DataError as e:
            raise DataError(f"{where}: {e}") from None
        entries.append(
            {
                **entry,
                "in_range": hull.in_range(entry["params"]) if hull else False,
                "digest": content_digest(cols),
            }
        )
    splits = {e["split"] for e in entries}
    if not {"train", "test"} <= splits:
        raise PipelineError("an imported dataset needs at least one train and one test task")
    content = {"family": family_name, "tasks": entries, "schema_version": SCHEMA_VERSION}
    key = hashlib.sha256(canonical_json(content).encode()).hexdigest()[:KEY_LENGTH]
    if lake.exists("datasets", key):
        return key
    provenance = {"family": family_name, "imported_from": source, "schema_version": SCHEMA_VERSION}
    inputs = {"stage": "import", "config": {"family": family_name}, "upstream": {}, **content}
    with lake.lease("datasets", key), lake.commit("datasets", key, inputs) as w:
        for entry, cols in tasks:
            meta = {
                **provenance,
                "task_id": entry["task_id"],
                "split": entry["split"],
                "params": entry["params"],
            }
            write_task(w.path, entry["task_id"], cols, meta)
            w.row_counts[entry["task_id"]] = int(len(cols["obs"]))
        rows = [
            {k: e[k] for k in ("task_id", "split", "params", "in_range")}
            | {"transitions": int(len(c["obs"])), "episodes": int(len(np.unique(c["episode"])))}
            for e, (_, c) in zip(entries, tasks, strict=True)
        ]
        w.file("tasks.json").write_text(
            json.dumps({"provenance": provenance, "tasks": rows}, indent=2)
        )
    return key


def import_minari(lake: Lake, root: Path, train: Sequence[str], test: Sequence[str]) -> str:
    """Minari datasets under ``root`` -> one lake dataset (train and test tasks); its key.

    The family is found from each dataset's env spec id, the task parameters from its keyword
    arguments, so a dataset recorded by minari's own DataCollector around one of our family
    envs imports as well as one we exported.
    """
    tasks, families = [], set()
    check_count("TASKS_PER_DATASET", len(train) + len(test), "tasks")
    total = 0
    for dataset_id in [*train, *test]:  # every dataset checked, and rows counted, before any read
        total += checked_steps(dataset_id, root)
        check_count("ROWS_PER_DATASET", total, "rows of the dataset in all")
    for split, ids in (("train", train), ("test", test)):
        for i, dataset_id in enumerate(ids):
            cols, meta, env_spec = read_dataset(dataset_id, root)
            if env_spec is None:
                raise LakeError(f"Minari dataset {dataset_id!r} has no env spec to name its family")
            family = family_of_gym_id(env_spec.id)
            kwargs = {k: v for k, v in dict(env_spec.kwargs).items() if k not in ENV_KWARGS}
            params = task_params(family, kwargs, f"Minari dataset {dataset_id!r}")
            families.add(family.name)
            tasks.append(({"task_id": f"{split}-{i:02d}", "split": split, "params": params}, cols))
    if len(families) != 1:
        raise PipelineError(
            f"the datasets mix families {sorted(families)}; import one family at a time"
        )
    return _commit_import(lake, families.pop(), tasks, {"minari": list(train) + list(test)})


def import_parquet(lake: Lake, folder: Path) -> str:
    """A folder in the lake's dataset layout (tasks.json + transitions/task=*/) -> its key."""
    folder = Path(folder)
    sidecar = folder / "tasks.json"
    if sidecar.exists() or sidecar.is_symlink():
        plain(sidecar, folder)
    doc = read_json(sidecar, f"{folder.name}/tasks.json")
    try:
        family_name = doc["provenance"]["family"]
        listed = doc["tasks"]
        check_count("TASKS_PER_DATASET", len(listed), "tasks")
        entries = [{k: t[k] for k in ("task_id", "split", "params")} for t in listed]
        if not isinstance(family_name, str):
            raise TypeError(f"family {family_name!r} is not a name")
    except (KeyError, TypeError) as e:
        raise LakeError(f"{folder} is not an exported pldmm dataset (tasks.json: {e})") from None
    family = get_family(family_name)
    for t in entries:  # names are data: checked before any path is built from them
        check_task_id(t["task_id"])
        if t["split"] not in ("train", "test"):
            raise LakeError(f"task {t['task_id']!r}: split {t['split']!r} is not train or test")
        t["params"] = task_params(family, t["params"], f"task {t['task_id']!r}")
    total = 0
    for t in entries:  # rows from each file's metadata, before any column is read
        total += declared_rows(folder, t["task_id"])
        check_count("ROWS_PER_DATASET", total, "rows of the dataset in all")
    tasks = [(e, read_task(folder, e["task_id"])[0]) for e in entries]
    return _commit_import(lake, family_name, tasks, {"parquet": folder.name})


def parse_task_spec(text: str) -> tuple[str, dict[str, float] | None]:
    """``NAME`` or ``NAME:param=value,param=value`` (a task of an imported layout)."""
    name, sep, rest = text.partition(":")
    if not name:
        raise PipelineError(f"bad task {text!r}: expected NAME or NAME:param=value,...")
    if not sep:
        return name, None
    params = {}
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        try:
            params[key.strip()] = float(value)
        except ValueError:
            eq = ""
        if not eq or not key.strip():
            raise PipelineError(f"bad task {text!r}: expected NAME:param=value,...")
    return name, params


def import_layout(
    lake: Lake,
    layout: str,
    root: Path,
    family_name: str,
    train: Sequence[str],
    test: Sequence[str],
    allow_pickle: bool = False,
) -> str:
    """A dataset in one of the community's layouts (:mod:`pldmm.lake.layouts`) -> one lake dataset.

    ``train``/``test`` name the tasks (``goal_idx0:force=5``); parameters a task leaves out are
    read where the layout stores them, and a task whose parameters are nowhere is refused."""
    if layout not in LAYOUTS:
        raise PipelineError(f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    family = get_family(family_name)
    obs_space, action_space = _spaces(family)
    obs_dim = int(np.prod(obs_space.shape or ()))
    discrete = isinstance(action_space, gym.spaces.Discrete)
    action_dim = 1 if discrete else int(np.prod(action_space.shape or ()))
    specs = [
        (split, *parse_task_spec(t)) for split, ts in (("train", train), ("test", test)) for t in ts
    ]
    names = [name for _, name, _ in specs]
    root = Path(root)
    if layout == "rlkit":
        read = read_rlkit(root, names, obs_dim, action_dim, discrete, allow_pickle)
    elif layout == "corro":
        read = read_corro(root, names, family.params, discrete)
    else:
        read = read_d4rl(root, names, family.params)
    tasks, counters = [], {"train": 0, "test": 0}
    for (split, name, given), (_, cols, found) in zip(specs, read, strict=True):
        params = given or found
        if params is None:
            example = ",".join(f"{p}=..." for p in family.params)
            raise PipelineError(
                f"task {name!r}: the {layout} layout does not store its parameters; name them: "
                f"{name}:{example}"
            )
        params = task_params(family, params, f"task {name!r}")
        task_id = f"{split}-{counters[split]:02d}"
        counters[split] += 1
        entry = {"task_id": task_id, "split": split, "params": params, "source_name": name}
        tasks.append((entry, cols))
    return _commit_import(lake, family_name, tasks, {layout: root.name})
