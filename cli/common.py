"""Shared pieces of the CLI: the Typer apps, common options, error handling, output."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from pldmm.engine.errors import PipelineError
from pldmm.engine.stopping import STOPPED_EXIT, Stopped
from pldmm.lake.errors import LakeError
from pldmm_offline.data import DataError
from pldmm_offline.families import UnknownFamilyError
from pldmm_offline.numerics import NonFiniteError

DEFAULT_LAKE = "lake-data"
BAD_INPUT = (PipelineError, LakeError, UnknownFamilyError, DataError)
__all__ = ["PipelineError"]  # re-exported for the command modules
WORK_FAILED = (NonFiniteError,)  # the input was fine, the work diverged: exit 1, one line

app = typer.Typer(
    name="pldmm",
    help="PLDMM offline meta-RL: staged pipelines over a file-based lake.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
lake_app = typer.Typer(help="Inspect and share the lake.", no_args_is_help=True)
app.add_typer(lake_app, name="lake")
bench_app = typer.Typer(
    help="Benchmarks of the hot loops (numbers for notes, not tests).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")
# tables on stdout: a terminal's own width; piped into a file or a batch log, 160 columns
# rather than rich's 80, which truncate the wide ones (`sweep plan --by-method`, the cells)
out = Console() if sys.stdout.isatty() else Console(width=160)

LakeOpt = Annotated[
    str,
    typer.Option(
        "--lake",
        envvar="PLDMM_LAKE",
        help="Lake root: a folder (default ./lake-data, or $PLDMM_LAKE) or an object-store URI "
        "such as s3://bucket/prefix.",
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config value: section.key=value (repeatable)."),
]
PipelineArg = Annotated[
    Path,
    typer.Argument(
        help="Pipeline file (TOML), e.g. pipelines/quickstart.toml, or a built-in pipeline's "
        "name, e.g. quickstart."
    ),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output on stderr.")]
StopAfterOpt = Annotated[
    str | None,
    typer.Option(
        "--stop-after",
        help="Stop at the first checkpoint after this long (e.g. 2h30m, 90m, 3600) and exit "
        "75; SIGTERM or SIGUSR1 stops the same way. The same command resumes.",
    ),
]


def os_error_line(e: OSError) -> str:
    """One line for an error of the machine: what failed (``strerror``) and on which path."""
    what = e.strerror or str(e) or type(e).__name__
    paths = [str(p) for p in (e.filename, e.filename2) if p is not None]
    return f"{what}: {' -> '.join(paths)}" if paths else what


def guarded(fn):
    """Turn bad-input errors into one line on stderr and exit code 2; a diverged run
    (:class:`NonFiniteError`) and an error of the machine (a full disk, a refused permission,
    any other :class:`OSError`, memory exhausted) into one line and exit code 1; a stop on
    request (:class:`~pldmm.engine.stopping.Stopped`) into one line and exit code 75."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Stopped as e:
            typer.echo(f"stopped: {e}; run the same command again to resume", err=True)
            raise typer.Exit(STOPPED_EXIT) from None
        except BAD_INPUT as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except WORK_FAILED as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None
        except OSError as e:
            typer.echo(f"error: {os_error_line(e)}", err=True)
            raise typer.Exit(1) from None
        except MemoryError:
            typer.echo("error: out of memory", err=True)
            raise typer.Exit(1) from None

    return wrapper


def print_json(doc) -> None:
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")


def print_metrics(title: str, result: dict) -> None:
    """A two-column table of a flat result dict."""
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in result.items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    out.print(table)
