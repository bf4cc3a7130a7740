"""`pldmm lake …`: inspect, verify, clean and share the lake."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from pldmm.engine.errors import PipelineError
from pldmm.lake.errors import LakeError
from pldmm.lake.remote import open_lake
from pldmm.lake.store import GRACE_S, Lake, not_published
from pldmm.report.table6 import beside_table6
from pldmm.sharing import (
    export_artifact,
    export_minari,
    export_parquet,
    import_layout,
    import_minari,
    import_parquet,
)

from .common import DEFAULT_LAKE, LakeOpt, guarded, lake_app, out


def _open_lake(lake: str) -> Lake:
    """An existing lake (a folder or an object-store URI); never creates one."""
    if "://" not in lake and not os.path.isdir(lake):
        raise LakeError(f"no lake at {lake!r}")
    return open_lake(lake, create=False)


def _summary(a) -> dict:
    inputs = a.manifest.get("inputs", {})
    config = inputs.get("config", {})
    return {
        "kind": a.kind,
        "key": a.key,
        "stage": inputs.get("stage"),
        "family": config.get("family"),
        "tasks": sorted(a.manifest.get("row_counts", {})) if a.kind == "datasets" else [],
        "bytes": sum(f["bytes"] for f in a.manifest["files"].values()),
        "created": a.manifest["created"],
    }


@lake_app.command("ls")
@guarded
def lake_ls(
    lake: LakeOpt = DEFAULT_LAKE, as_json: Annotated[bool, typer.Option("--json")] = False
) -> None:
    """List the committed artifacts: key, kind, family, tasks, size, created."""
    rows = [_summary(a) for a in _open_lake(lake).list(fetch=False)]
    if as_json:
        sys.stdout.write(json.dumps(rows, indent=2) + "\n")
        return
    table = Table(title=f"lake {lake}")
    for col in ("kind", "key", "stage", "family", "tasks", "bytes", "created"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["kind"],
            r["key"],
            str(r["stage"]),
            str(r["family"] or ""),
            str(len(r["tasks"]) or ""),
            str(r["bytes"]),
            r["created"],
        )
    out.print(table)


@lake_app.command("show")
@guarded
def lake_show(
    key: Annotated[str, typer.Argument(help="Artifact key (a unique prefix is enough).")],
    lake: LakeOpt = DEFAULT_LAKE,
    as_json: Annotated[
        bool, typer.Option("--json", help="The same JSON document (show always prints JSON).")
    ] = False,
) -> None:
    """Print an artifact's manifest as JSON: inputs (config, upstream keys, versions), files,
    row counts and metrics; for a dataset also its provenance and, under ``table6``, each
    training task's mean return and length beside Table 6's row for its setting and quality."""
    art = _open_lake(lake).find(key)
    doc = {"path": str(art.path), **art.manifest}
    if art.kind == "datasets":  # the data's provenance lives in its sidecar
        tasks_doc = json.loads(art.file("tasks.json").read_text())
        doc["provenance"] = tasks_doc["provenance"]
        doc["table6"] = beside_table6(tasks_doc)
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")


@lake_app.command("verify")
@guarded
def lake_verify(
    key: Annotated[str | None, typer.Argument(help="Only this artifact (key or prefix).")] = None,
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Re-hash files against their manifests; report every mismatch; exit 1 on any."""
    store = _open_lake(lake)
    arts = [store.find(key, check=False)] if key else store.list(fetch=False)
    problems = store.verify(arts)
    for line in problems:
        typer.echo(line)
    absent = [a for a in arts if not_published(a.manifest)]
    note = (
        f", {len(absent)} not published in full ("
        f"{sum(len(not_published(a.manifest)) for a in absent)} files left out by the "
        "publish rule: size, or --lean)"
        if absent
        else ""
    )
    typer.echo(f"{len(arts)} artifacts checked, {len(problems)} problems{note}", err=True)
    if problems:
        raise typer.Exit(1)


@lake_app.command("gc")
@guarded
def lake_gc(
    lake: LakeOpt = DEFAULT_LAKE,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only list what would go.")] = False,
    grace: Annotated[
        float,
        typer.Option(
            "--grace", min=0, help="Leave temporary entries younger than this (seconds) alone."
        ),
    ] = GRACE_S,
    units: Annotated[
        bool,
        typer.Option(
            "--units",
            help="Also remove the reusable units (_units/: evaluate's per-method episodes and "
            "errors, PPO's trained runs, which a later run that adds a method or repeats "
            "would reuse).",
        ),
    ] = False,
) -> None:
    """Remove temporary and orphaned folders left by killed runs (keeps resumable checkpoints).
    Safe while stages write: entries under a live writer lease, or younger than --grace, stay."""
    store = _open_lake(lake)
    for p in store.collect_garbage(dry_run=dry_run, grace=grace, units=units):
        where = p if isinstance(p, str) else str(p.relative_to(store.root))
        typer.echo(("would remove " if dry_run else "removed ") + where)


@lake_app.command("export")
@guarded
def lake_export(
    key: Annotated[str, typer.Argument(help="Artifact key (a unique prefix is enough).")],
    out: Annotated[Path, typer.Option("--out", help="Target folder (for Minari: its root).")],
    fmt: Annotated[
        str, typer.Option("--format", help="minari | parquet (datasets) | artifact (any)")
    ] = "minari",
    minari_format: Annotated[
        str, typer.Option("--minari-format", help="Minari storage: hdf5 | arrow")
    ] = "hdf5",
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Export a dataset (one Minari dataset per task, or a plain Parquet tree), or any artifact
    as its verified folder (e.g. a personalized model)."""
    store = _open_lake(lake)
    if fmt == "minari":
        for dataset_id in export_minari(store, key, out, minari_format):
            typer.echo(dataset_id)
    elif fmt == "parquet":
        typer.echo(str(export_parquet(store, key, out)))
    elif fmt == "artifact":
        typer.echo(str(export_artifact(store, key, out)))
    else:
        raise PipelineError(f"unknown export format {fmt!r} (known: minari, parquet, artifact)")


@lake_app.command("import")
@guarded
def lake_import(
    path: Annotated[
        Path | None, typer.Argument(help="With --layout: the dataset's folder.")
    ] = None,
    layout: Annotated[
        str | None,
        typer.Option("--layout", help="rlkit | corro | d4rl: a community layout at PATH."),
    ] = None,
    family: Annotated[
        str | None, typer.Option("--family", help="With --layout: the task family.")
    ] = None,
    minari_root: Annotated[
        Path | None, typer.Option("--minari-root", help="Minari root holding the datasets.")
    ] = None,
    train: Annotated[
        list[str] | None,
        typer.Option(
            "--train",
            help="A training task: a Minari id, or with --layout NAME[:param=value,...].",
        ),
    ] = None,
    test: Annotated[
        list[str] | None,
        typer.Option("--test", help="A test task: a Minari id, or NAME[:param=value,...]."),
    ] = None,
    parquet: Annotated[
        Path | None,
        typer.Option("--parquet", help="A folder made by `lake export --format parquet`."),
    ] = None,
    allow_pickle: Annotated[
        bool,
        typer.Option("--allow-pickle", help="rlkit: unpickle object .npy files you trust."),
    ] = False,
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Bring a shared dataset into the lake; prints its key for `[pipeline] dataset = KEY`."""
    store = open_lake(lake)
    if layout is not None:
        if path is None or family is None or not train or not test:
            raise PipelineError("--layout needs PATH, --family and --train/--test tasks")
        key = import_layout(store, layout, path, family, train, test, allow_pickle)
    elif parquet is not None:
        key = import_parquet(store, parquet)
    elif minari_root is not None and train and test:
        key = import_minari(store, minari_root, train, test)
    else:
        raise PipelineError(
            "give --parquet DIR, --minari-root DIR with --train and --test ids, or --layout "
            "rlkit|corro|d4rl PATH --family F with --train and --test tasks"
        )
    typer.echo(key)
