"""`pldmm lake publish` and `pldmm lake restore`: the published results lake (docs/lake.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from pldmm.engine.errors import PipelineError
from pldmm.engine.evidence import publish_targets, restore_targets
from pldmm.lake.publish import BUDGET_BYTES, Copied, PublishRule, is_published, open_published
from pldmm.lake.remote import open_lake
from pldmm.lake.store import Lake

from .common import DEFAULT_LAKE, LakeOpt, guarded, lake_app

Targets = Annotated[
    list[str] | None,
    typer.Argument(
        help="Artifact keys (or unique prefixes), pipeline or sweep files, or built-in names."
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]


def folder_bytes(root: Path) -> int:
    """Bytes of every plain file under ``root`` (symlinks not followed)."""
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and not p.is_symlink())


def _report(done: list[Copied], as_json: bool, extra: dict) -> None:
    rows = [
        {"kind": c.kind, "key": c.key, "status": c.status, "bytes": c.bytes,
         "left_out": list(c.left_out), **({"why": c.why} if c.why else {})}
        for c in done
    ]  # fmt: skip
    if as_json:
        sys.stdout.write(json.dumps({"artifacts": rows, **extra}, indent=2) + "\n")
        return
    count = {s: sum(c.status == s for c in done) for s in ("copied", "present", "skipped")}
    gone = sum(len(c.left_out) for c in done if c.status == "copied")
    copied = sum(c.bytes for c in done if c.status == "copied")
    typer.echo(
        f"{count['copied']} copied ({copied / 1e6:.2f} MB, {gone} files "
        f"left out by the publish rule), {count['present']} already there, "
        f"{count['skipped']} skipped (payload not published)"
    )
    if work := [c for c in done if c.status == "work"]:
        typer.echo(
            f"{len(work)} unfinished stages' resumable state "
            f"({sum(c.bytes for c in work) / 1e6:.2f} MB): "
            + ", ".join(f"{c.kind}/{c.key[:12]}" for c in work)
        )
    if units := [c for c in done if c.status == "units"]:
        typer.echo(
            f"{len(units)} shelves of unfinished stages' finished units "
            f"({sum(c.bytes for c in units) / 1e6:.2f} MB): "
            + ", ".join(f"_units/{c.kind}/{c.key[:12]}" for c in units)
        )
    for k, v in extra.items():
        typer.echo(f"{k}: {v}")


@lake_app.command("publish")
@guarded
def lake_publish(
    targets: Targets = None,
    lake: LakeOpt = DEFAULT_LAKE,
    to: Annotated[Path, typer.Option("--to", help="The published lake, e.g. results.")] = Path(
        "results"
    ),
    max_file_mb: Annotated[
        float, typer.Option("--max-file-mb", help="Keep other files up to this size.")
    ] = 2.0,
    work: Annotated[
        bool,
        typer.Option(
            "--work",
            help="Also the resumable state of the files' unfinished stages (a run under "
            "way): their checkpoints and units under _work, and the shelves of finished units "
            "under _units they filled (evaluate's episodes, PPO's runs), so that the next "
            "machine resumes them after restore.",
        ),
    ] = False,
    lean: Annotated[
        bool,
        typer.Option(
            "--lean",
            help="Leave out the weights and transitions of the files' models, policies and "
            "datasets that every stage reading them has read (the report needs none of them).",
        ),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Copy what TARGETS name, and everything upstream, into the published lake --to: every
    file the report and `pldmm metrics` read, other files up to --max-file-mb; the rest is
    listed in the manifest as left out. With --work, also the resumable state of the stages
    they plan that have not finished. Runs no stage."""
    if max_file_mb < 0:
        raise PipelineError("--max-file-mb must be >= 0")
    src = open_lake(lake, create=False)
    dst = open_published(to)
    rule = PublishRule(max_file_bytes=int(max_file_mb * 1024 * 1024))
    done = publish_targets(src, dst, list(targets or []), rule, work, lean)
    size = folder_bytes(dst.root)
    _report(done, as_json, {"published_bytes": size, "budget_bytes": BUDGET_BYTES})
    if size > BUDGET_BYTES:
        typer.echo(
            f"warning: {to} holds {size / 1e6:.1f} MB, over its budget of "
            f"{BUDGET_BYTES / 1e6:.0f} MB (docs/lake.md, 'Published lakes')",
            err=True,
        )


@lake_app.command("restore")
@guarded
def lake_restore(
    targets: Targets = None,
    source: Annotated[
        Path, typer.Option("--from", help="The published lake to restore from.")
    ] = Path("results"),
    lake: LakeOpt = DEFAULT_LAKE,
    as_json: JsonOpt = False,
) -> None:
    """Copy the complete artifacts of a published lake (all, or what TARGETS name) into the
    working lake --lake, and the published state of unfinished stages, so that rerunning the
    same pipelines or sweeps resumes there."""
    src = Lake(source, create=False)
    if not is_published(src):
        raise PipelineError(f"{str(source)!r} is not a published lake")
    if "://" in lake:
        raise PipelineError("restore writes a local working lake; --lake must be a folder")
    done = restore_targets(src, Lake(lake), list(targets or []))
    _report(done, as_json, {})
