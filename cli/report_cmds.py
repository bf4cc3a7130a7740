"""``pldmm report``: the paper's tables and figures, ours beside theirs, from the lake."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pldmm.engine.errors import PipelineError
from pldmm.engine.estimate import recorded_seconds
from pldmm.engine.evidence import planned_keys
from pldmm.engine.spec import named_file
from pldmm.lake.remote import open_lake
from pldmm.lake.union import read_lakes
from pldmm.report.render import build

from .common import DEFAULT_LAKE, app, guarded


def _keys(files: list[Path]) -> tuple[set[str], set[str]] | tuple[None, None]:
    """The evaluate and collect keys of the named pipelines and sweeps (paths, or built-in
    names such as ``claims``; None: every one)."""
    if not files:
        return None, None
    evals, datasets = set(), set()
    for f in files:
        path = named_file(f)
        if path is None or not path.is_file():
            raise PipelineError(f"{str(f)!r}: no such pipeline or sweep file")
        for keys in planned_keys(path):
            evals.add(keys["evaluate"].key)
            datasets |= {k.key for s, k in keys.items() if s.partition(":")[0] == "collect"}
    return evals, datasets


def _progress(files: list[Path], lake) -> str | None:
    """How many cells of the named pipelines and sweeps ``lake`` holds every artifact of (a
    published lake holds them without their payload where it was left out), and the CPU time
    their units' manifests record, as one line for claims.md; None without files."""
    if not files:
        return None
    cells = [keys for f in files if (p := named_file(f)) for keys in planned_keys(p)]
    done = sum(all(lake.exists(k.kind, k.key) for k in keys.values()) for keys in cells)
    units = {k.key: k for keys in cells for k in keys.values()}
    held = [lake.get(k.kind, k.key).manifest for k in units.values() if lake.exists(k.kind, k.key)]
    spent = sum(recorded_seconds(m) or 0.0 for m in held)
    resumed = sum(isinstance(t := m.get("timing"), dict) and bool(t.get("partial")) for m in held)
    return (
        f"Progress: {done} of {len(cells)} cells complete ({len(held)} of {len(units)} units, "
        f"{spent / 3600:.1f} CPU hours by their manifests, {resumed} of them resumed: their time "
        "after the resume only) in the lake read."
    )


@app.command()
@guarded
def report(
    files: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Pipeline or sweep files (or built-in names) whose results to report "
            "(default: all)."
        ),
    ] = None,
    lakes: Annotated[
        list[str] | None,
        typer.Option(
            "--lake",
            envvar="PLDMM_LAKE",
            help="Lake to read (repeatable: several lakes are read as one, a key held by "
            "several counted once, the first named answering). Default ./lake-data.",
        ),
    ] = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Folder to write the report into.")] = Path(
        "report"
    ),
    fmt: Annotated[
        list[str] | None,
        typer.Option("--format", help="html and/or md (repeatable; default: both)."),
    ] = None,
) -> None:
    """Every table and figure of the paper, ours beside theirs, from what the lake holds:
    DIR/index.html, DIR/report.md, DIR/figures/, DIR/results.parquet. Runs no stage."""
    formats = tuple(fmt or ("html", "md"))
    bad = sorted(set(formats) - {"html", "md"})
    if bad:
        raise PipelineError(f"--format {bad[0]!r} is not one of html, md")
    evals, datasets = _keys(files or [])
    opened = [open_lake(uri, create=False) for uri in (lakes or [DEFAULT_LAKE])]
    lake = read_lakes(opened)
    rep = build(lake, out_dir, evals, datasets, formats, _progress(files or [], lake))
    for line in rep.skipped:
        typer.echo(f"warning: {line}", err=True)
    n = rep.counts
    typer.echo(
        f"report: {out_dir} ({rep.rows} numbers, {len(rep.figures)} figures; cells within "
        f"{n['within']}, better {n['better']}, worse {n['worse']}, not run {n['not run']})"
    )
