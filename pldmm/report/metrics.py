"""§5.3's readings of an evaluate artifact, next to the paper's rows (``pldmm metrics``).

The evaluate stage stores every test task's per-step squared errors
(``errors/<task>-<model>-<actions>.npz``); :func:`artifact_readings` computes every reading of
:mod:`pldmm_offline.metrics` from them. The paper's rows come from its Tables 9-15 as a CSV
(``setting,data,method,dynamic_index,param,mean,std``), matched by setting (the family's name),
data quality and the test task's position (the packaged copy, :mod:`pldmm_offline.paper`, unless
a CSV is given).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from pldmm.engine.errors import PipelineError
from pldmm.lake.errors import LakeError
from pldmm.lake.store import Artifact, Lake, not_published
from pldmm.lake.union import LakeSet
from pldmm_offline import paper
from pldmm_offline.metrics import READINGS


def _upstream(lake: Lake | LakeSet, art: Artifact, stage: str, kind: str) -> Artifact:
    key = art.manifest["inputs"]["upstream"][stage]
    return lake.get(kind, key)


def setting_of(lake: Lake | LakeSet, art: Artifact) -> tuple[str, str | None]:
    """(family, data quality) of an evaluate artifact, from its inputs and its dataset."""
    family = art.manifest["inputs"]["config"]["family"]
    try:
        adapted = _upstream(lake, art, "adapt", "adapted")
        dataset = _upstream(lake, adapted, "collect", "datasets")
        quality = json.loads(dataset.file("tasks.json").read_text())["provenance"]["quality"]
    except (LakeError, KeyError, OSError, ValueError):
        quality = None  # an imported dataset, or one no longer in the lake
    return family, quality


def artifact_readings(art: Artifact) -> list[dict]:
    """Every reading of every stored error file: one entry per (task, model, actions). A file
    that a published lake left out (too large to publish: HalfCheetah's) is read from the
    readings its publisher derived into the manifest's published note (:func:`readings_note`),
    checked as untrusted input."""
    if art.kind != "evals" or "results.json" not in art.manifest["files"]:
        raise PipelineError(f"{art.kind}/{art.key} is not an evaluate artifact")
    results = {r["task_id"]: r for r in json.loads(art.file("results.json").read_text())}
    names = sorted(n for n in art.manifest["files"] if n.startswith("errors/"))
    if not names:
        raise PipelineError(
            f"evaluate artifact {art.key} stores no per-step errors (made before evaluate "
            "version 3): rerun `pldmm evaluate`"
        )
    absent = set(not_published(art.manifest))
    noted = _noted_readings(art) if absent & set(names) else {}
    out = []
    for name in names:
        task_id, model, actions = Path(name).stem.rsplit("-", 2)
        if name in absent:
            if name not in noted:
                raise PipelineError(
                    f"evals/{art.key}: {name} was left out when it was published, and its "
                    "readings are not in the published note"
                )
            readings, episodes = noted[name]
        else:
            readings, episodes = _file_readings(art.file(name))
        row = results.get(task_id, {})
        out.append(
            {
                "task_id": task_id,
                "param": row.get("param"),
                "model": model,
                "actions": actions,
                "episodes": episodes,
                "readings": readings,
            }
        )
    return out


def _file_readings(path: Path) -> tuple[dict[str, dict], int]:
    with np.load(path) as z:
        sq, lengths, std = z["squared"], z["lengths"], z["obs_std"]
        readings = {n: r.summary(sq, lengths, std).to_dict() for n, r in READINGS.items()}
        return readings, int(len(lengths))


def readings_note(art: Artifact) -> dict:
    """What a published copy of the evaluate artifact ``art`` carries in its note so that the
    report and ``pldmm metrics`` need none of its error files: every reading of each
    (``{"readings": {file name: {"episodes": n, "readings": {reading: summary}}}}``); empty
    for other artifacts."""
    if art.kind != "evals":
        return {}
    names = sorted(n for n in art.manifest.get("files", {}) if n.startswith("errors/"))
    out = {}
    for name in names:
        readings, episodes = _file_readings(art.file(name))
        out[name] = {"episodes": episodes, "readings": readings}
    return {"readings": out} if out else {}


def _number(x: object) -> bool:
    """A summary's mean or std: a number (not a bool; NaN where it was not finite) or None."""
    return x is None or (isinstance(x, (int, float)) and not isinstance(x, bool))


def _noted_readings(art: Artifact) -> dict[str, tuple[dict[str, dict], int]]:
    """The published note's readings (:func:`readings_note`) that are well formed: every
    reading's summary with a number or None as mean and std, a count of episodes."""
    note = art.manifest.get("published")
    doc = note.get("readings") if isinstance(note, dict) else None
    out: dict[str, tuple[dict[str, dict], int]] = {}
    for name, entry in (doc or {}).items() if isinstance(doc, dict) else []:
        if not isinstance(entry, dict) or not isinstance(entry.get("readings"), dict):
            continue
        readings, episodes = entry["readings"], entry.get("episodes")
        if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 0:
            continue
        if set(readings) != set(READINGS):
            continue
        if all(
            isinstance(r, dict) and all(k in r and _number(r[k]) for k in ("mean", "std"))
            for r in readings.values()
        ):
            out[name] = ({n: dict(r) for n, r in readings.items()}, episodes)
    return out


def paper_rows(
    setting: str, quality: str | None, method: str, csv_path: Path | None = None
) -> list[dict]:
    """The paper's prediction-error rows of (setting, data quality, method), by task index:
    from the packaged Tables 9-15 (:mod:`pldmm_offline.paper`), or from ``csv_path``."""
    if csv_path is None:
        rows = list(paper.rows("prediction_error"))
    else:
        try:
            with open(csv_path, newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as e:
            raise PipelineError(f"cannot read the paper's table {str(csv_path)!r}: {e}") from None
    need = {"setting", "data", "method", "dynamic_index", "param", "mean", "std"}
    if rows and not need <= set(rows[0]):
        raise PipelineError(f"{str(csv_path)!r} lacks the columns {sorted(need)}")
    try:
        return [
            {
                "index": int(r["dynamic_index"]),
                "param": float(r["param"]),
                "mean": float(r["mean"]),
                "std": float(r["std"]),
            }
            for r in rows
            if r["setting"] == setting and r["data"] == quality and r["method"] == method
        ]
    except ValueError as e:
        raise PipelineError(f"{str(csv_path)!r} holds a malformed number: {e}") from None


def fit_to_paper(entries: list[dict], paper: list[dict]) -> dict[str, dict]:
    """Per reading, how far our test-task means lie from the paper's: the mean of
    log10(ours / paper) over tasks (signed: > 0 means ours are larger) and of its absolute
    value; tasks are matched by position (test-00 is the paper's dynamic index 1)."""
    by_index = {p["index"]: p["mean"] for p in paper}
    fits = {}
    for name in READINGS:
        logs = []
        for e in entries:
            index = int(e["task_id"].split("-")[1]) + 1
            ours, theirs = e["readings"][name]["mean"], by_index.get(index)
            if theirs and ours and math.isfinite(ours) and ours > 0 and theirs > 0:
                logs.append(math.log10(ours / theirs))
        fits[name] = {
            "log10_ratio": float(np.mean(logs)) if logs else None,
            "abs_log10_ratio": float(np.mean(np.abs(logs))) if logs else None,
            "tasks": len(logs),
        }
    return fits
