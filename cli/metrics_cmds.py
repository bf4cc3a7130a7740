"""`pldmm metrics`: every reading of §5.3's prediction error for an evaluate artifact."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from pldmm.engine.cache import plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import load_spec, named_file
from pldmm.lake.remote import open_lake
from pldmm.lake.store import Artifact, Lake
from pldmm.report.metrics import artifact_readings, fit_to_paper, paper_rows, setting_of
from pldmm_offline.metrics import DEFAULT_READING, READINGS, REPORTED

from .common import DEFAULT_LAKE, LakeOpt, SetOpt, app, guarded, out, print_json


def _evaluate_artifact(lake: Lake, target: str, overrides: list[str]) -> Artifact:
    """The evaluate artifact named by a key (prefix) or by a pipeline file's evaluate key (a
    path, or a built-in pipeline's name)."""
    path = named_file(target)
    if path is not None:
        key = plan(load_spec(path, overrides))["evaluate"].key
        if not lake.exists("evals", key):
            raise PipelineError(f"the pipeline's evaluate artifact {key} is not in the lake")
        return lake.get("evals", key)
    art = lake.find(target)
    if art.kind != "evals":
        raise PipelineError(f"{art.kind}/{art.key} is not an evaluate artifact")
    return art


@app.command()
@guarded
def metrics(
    target: Annotated[
        str, typer.Argument(help="An evaluate artifact's key, a pipeline file or a built-in name.")
    ],
    lake: LakeOpt = DEFAULT_LAKE,
    paper: Annotated[
        Path | None,
        typer.Option(help="A CSV of the paper's prediction errors instead of the packaged one."),
    ] = None,
    method: Annotated[str, typer.Option(help="The paper's method column to compare.")] = "pldmm",
    set_: SetOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document.")] = False,
) -> None:
    """Every reading of §5.3 (raw/normalized × MSE/RMSE × accumulated/per-step × full
    episode/first 50 steps) from an evaluate artifact's stored per-step errors."""
    if "://" not in lake and not os.path.isdir(lake):
        raise PipelineError(f"no lake at {lake!r}")
    store = open_lake(lake, create=False)
    art = _evaluate_artifact(store, target, set_ or [])
    family, quality = setting_of(store, art)
    entries = artifact_readings(art)
    ours = [e for e in entries if e["model"] == "pldmm" and e["actions"] == "random"]
    rows = paper_rows(family, quality, method, paper)
    fit = fit_to_paper(ours, rows) if rows else {}
    if as_json:
        print_json(
            {
                "key": art.key,
                "family": family,
                "quality": quality,
                "default_reading": DEFAULT_READING,
                "reported": REPORTED,
                "entries": entries,
                "paper": {"method": method, "rows": rows},
                "fit": fit,
            }
        )
        return
    table = Table(title=f"§5.3 readings: {family} ({quality or 'imported data'}), evals/{art.key}")
    table.add_column("reading", no_wrap=True)
    for e in ours:
        table.add_column(f"{e['task_id']} ({e['param']:g})", justify="right")
    if fit:
        table.add_column("log10(ours/paper)", justify="right")
    if rows:
        by_index = {r["index"]: r for r in rows}
        cells = []
        for e in ours:
            r = by_index.get(int(e["task_id"].split("-")[1]) + 1)
            cells.append(f"{r['mean']:.4g} ± {r['std']:.3g}" if r else "-")
        table.add_row(f"paper ({method})", *cells, *([""] if fit else []))
    for name in READINGS:
        cells = [
            f"{e['readings'][name]['mean']:.4g} ± {e['readings'][name]['std']:.3g}" for e in ours
        ]
        extra = []
        if fit:
            f = fit[name]["log10_ratio"]
            extra = [f"{f:+.2f}" if f is not None else "-"]
        mark = " (reported)" if name in REPORTED.values() else ""
        label = name + (" (default)" if name == DEFAULT_READING else mark)
        table.add_row(label, *cells, *extra)
    out.print(table)
