"""``pldmm sweep plan|run|status``: a matrix of pipelines over one lake (docs/scale.md)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Annotated, cast

import typer
from rich.table import Table

from pldmm.engine import stopping
from pldmm.engine.errors import PipelineError
from pldmm.engine.estimate import RateBook, cost_by_method, evaluate_parts
from pldmm.engine.executors import make_executor
from pldmm.engine.progress import Reporter
from pldmm.engine.provenance import speed_probe
from pldmm.engine.scheduler import run_sweep
from pldmm.engine.stopping import STOPPED_EXIT
from pldmm.engine.sweep import (
    FINISHED,
    NOT_NEEDED,
    PUBLISHED,
    Sweep,
    SweepState,
    Unit,
    lake_state,
    load_sweep,
    sweep_results,
    units_of,
)
from pldmm.lake.publish import is_published
from pldmm.lake.remote import open_lake
from pldmm.lake.store import Lake
from pldmm_offline.device import DeviceError, runtime_device

from .common import (
    DEFAULT_LAKE,
    LakeOpt,
    QuietOpt,
    StopAfterOpt,
    app,
    guarded,
    out,
    print_json,
)

sweep_app = typer.Typer(
    help="Sweeps: settings x data x methods x seeds, run locally or on a Ray cluster.",
    no_args_is_help=True,
)
app.add_typer(sweep_app, name="sweep")

SweepArg = Annotated[
    Path, typer.Argument(help="Sweep file (TOML), e.g. pipelines/sweeps/smoke.toml.")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]
PublishedOpt = Annotated[
    Path | None,
    typer.Option(
        "--published",
        help="A published lake (e.g. results) whose artifacts count as made where nothing "
        "left to make reads them: a machine restored from it remakes none of them.",
    ),
]


def _published(path: Path | None) -> Lake | None:
    if path is None:
        return None
    found = Lake(path, create=False)
    if not is_published(found):
        raise PipelineError(f"{str(path)!r} is not a published lake")
    return found


def _record_name(sweep: Sweep) -> str:
    return "sweep-" + "".join(c if c.isalnum() or c in "-_." else "_" for c in sweep.name)


def _lake_uri(lake: str) -> str:
    """Workers open the lake themselves: a local folder must be absolute for them."""
    if "://" in lake and not lake.startswith("file://"):
        return lake
    return str(Path(lake.removeprefix("file://")).resolve())


def _rates(sweep: Sweep, lake, published: Lake | None = None) -> RateBook:
    """The rates the lakes' timings teach for the units of ``sweep``, in this machine's
    seconds (each unit scaled by the speed probe now over the one its stage recorded)."""
    specs = {k: (u.stage, u.kind, sweep.cells[u.cell].spec) for k, u in units_of(sweep).items()}
    return RateBook.from_lake(lake, specs, published, probe=speed_probe())


def _plan_doc(
    sweep: Sweep, lake, published: Lake | None = None, rates: RateBook | None = None
) -> dict:
    units = units_of(sweep)
    rates = rates or _rates(sweep, lake, published)
    state = lake_state(sweep, lake, published)
    cells, missing_seconds = [], 0.0
    counted: set[str] = set()
    for cell in sweep.cells:
        stages = {}
        for stage, k in cell.keys.items():
            cached = state.status[k.key] == "cached"
            entry: dict = {"key": k.key, "cached": cached}
            if state.status[k.key] == NOT_NEEDED:  # everything made from it is in the lake
                entry["not_needed"] = True
            elif state.status[k.key] == PUBLISHED:  # held by the published lake, not re-made
                entry["published"] = True
            elif not cached and not units[k.key].imported:
                est = rates.estimate(stage, cell.spec)
                entry |= {"estimate_s": round(est.seconds, 1), "rate_from": est.source}
                if stage == "evaluate":  # its work by what it evaluates (cost_by_method)
                    entry["parts"] = evaluate_parts(cell.spec)
                if k.key not in counted:  # a shared unit is paid once
                    missing_seconds += est.seconds
                    counted.add(k.key)
            stages[stage] = entry
        cells.append({"cell": cell.name, "values": cell.values, "stages": stages})
    n_cached = sum(s == "cached" for s in state.status.values())
    n_skip = sum(s == NOT_NEEDED for s in state.status.values())
    n_held = sum(s == PUBLISHED for s in state.status.values())
    spent, timed, resumed = rates.spent
    return {
        "sweep": sweep.name,
        "cells": cells,
        "units": {
            "total": len(units),
            "cached": n_cached,
            "not_needed": n_skip,
            "published": n_held,
            "missing": len(units) - n_cached - n_skip - n_held,
        },
        "estimated_cpu_seconds": round(missing_seconds, 1),
        # what the cached units' manifests say they took (a resumed unit: after its resume)
        "spent_cpu_seconds": round(spent, 1),
        "spent_units": {"timed": timed, "resumed": resumed},
        # the seconds per work each stage's timed units show (what the estimates used)
        "rates": rates.learned(),
        # each whole unit forecast from the others, against what it took
        "backtest": rates.backtest(),
        # this machine's speed probe, which the rates' seconds were scaled to (their units'
        # own probes over it, where they recorded one)
        "probe_cpu_s": rates.probe,
    }


def _spent_line(doc: dict) -> str:
    timed, resumed = doc["spent_units"]["timed"], doc["spent_units"]["resumed"]
    line = f"spent so far: {_hms(doc['spent_cpu_seconds'])} of CPU time over {timed} timed units"
    partial = f" ({resumed} partial: resumed or fed by shelved units, only their own time)"
    line += partial if resumed else ""
    test = doc["backtest"]
    if not test:
        return line
    units = sum(g["units"] for g in test)
    predicted, recorded = (sum(g[k] for g in test) for k in ("predicted_s", "recorded_s"))
    return (
        f"{line}\nforecast of the {units} whole units, each from the others' rates: "
        f"{_hms(predicted)}, against {_hms(recorded)} recorded (--json: backtest)"
    )


@sweep_app.command("plan")
@guarded
def plan_cmd(
    sweep_file: SweepArg,
    lake: LakeOpt = DEFAULT_LAKE,
    published: PublishedOpt = None,
    as_json: JsonOpt = False,
    by_method: Annotated[
        bool,
        typer.Option(
            "--by-method",
            help="The estimated CPU hours per method, for each cell group across its seeds.",
        ),
    ] = False,
) -> None:
    """The cells, which stages are cached or missing, and the estimated CPU time left."""
    sweep = load_sweep(sweep_file)
    doc = _plan_doc(sweep, open_lake(lake), _published(published))
    if by_method:
        _print_by_method(doc, as_json)
        return
    if as_json:
        print_json(doc)
        return
    table = Table(title=f"sweep {sweep.name}: {len(sweep.cells)} cells")
    table.add_column("cell")
    table.add_column("missing stages")
    table.add_column("estimate", justify="right")
    for c in doc["cells"]:
        miss = [
            s
            for s, e in c["stages"].items()
            if not (e["cached"] or e.get("not_needed") or e.get("published"))
        ]
        secs = sum(e.get("estimate_s", 0.0) for e in c["stages"].values())
        table.add_row(c["cell"], ", ".join(miss) or "(all cached)", _hms(secs))
    out.print(table)
    u = doc["units"]
    out.print(
        f"{u['total']} units: {u['cached']} cached, {u['missing']} missing"
        + (
            f", {u['not_needed']} not needed (what they make is in the lake)"
            if u["not_needed"]
            else ""
        )
        + "; "
        f"estimated {_hms(doc['estimated_cpu_seconds'])} of CPU time left"
    )
    out.print(_spent_line(doc))


def _print_by_method(doc: dict, as_json: bool) -> None:
    """``sweep plan --by-method``: missing CPU hours per method and cell group (seeds summed;
    shared units counted once), from the same estimates as the plan."""
    groups = cost_by_method(doc)
    rows = [
        {
            "group": g["group"],
            "values": g["values"],
            "cpu_hours": {m: round(s / 3600, 2) for m, s in g["cpu_s"].items()},
            "total_cpu_hours": round(sum(g["cpu_s"].values()) / 3600, 2),
        }
        for g in groups
    ]
    if as_json:
        print_json({
            "sweep": doc["sweep"], "groups": rows, "gpu_hours": "not measured",
            "spent_cpu_hours": round(doc["spent_cpu_seconds"] / 3600, 2),
            "spent_units": doc["spent_units"],
        })  # fmt: skip
        return
    methods = sorted({m for r in rows for m in r["cpu_hours"]})
    table = Table(title=f"sweep {doc['sweep']}: estimated CPU hours per method")
    for col in ["group", *methods, "total"]:
        table.add_column(col, justify="left" if col == "group" else "right")
    for r in rows:
        cells = [f"{r['cpu_hours'].get(m, 0.0):.1f}" for m in methods]
        table.add_row(r["group"], *cells, f"{r['total_cpu_hours']:.1f}")
    out.print(table)
    out.print(_spent_line(doc))


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}h{rest // 60:02d}m" if h else f"{rest // 60}m{rest % 60:02d}s"


def _state_doc(sweep: Sweep, state: SweepState, finished: bool) -> dict:
    cells = state.cell_status(sweep)
    return {
        "sweep": sweep.name,
        "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "finished": finished,
        "driver": {"host": socket.gethostname(), "pid": os.getpid()},  # whose lease says alive
        "cells": cells,
        "units": {
            s.replace(" ", "_"): sum(v == s for v in state.status.values())
            for s in (
                "cached",
                "done",
                NOT_NEEDED,
                PUBLISHED,
                "running",
                "stopped",
                "failed",
                "blocked",
            )
        },
    }


def _other_driver(lake, name: str, record: str) -> str:
    """The line a second driver of one sweep on one lake prints: what it shares, and with whom
    (the record is untrusted input: its host and pid are shown cut short)."""
    other = (lake.read_record(record) or {}).get("driver")
    other = other if isinstance(other, dict) else {}
    who = f"pid {str(other.get('pid', '?'))[:12]} on {str(other.get('host', '?'))[:64]}"
    return (
        f"another driver of sweep {name} is running on this lake ({who}): the two share its "
        "units, each made once (a unit's lease), and `sweep status` shows whichever wrote last"
    )


@sweep_app.command("run")
@guarded
def run_cmd(
    sweep_file: SweepArg,
    lake: LakeOpt = DEFAULT_LAKE,
    published: PublishedOpt = None,
    executor: Annotated[
        str, typer.Option("--executor", help="local (worker processes) or ray (Ray tasks).")
    ] = "local",
    jobs: Annotated[
        int | None,
        typer.Option("--jobs", help="Units in flight (default: 1 locally, every CPU on Ray)."),
    ] = None,
    address: Annotated[
        str | None, typer.Option("--address", help="Ray cluster address (default: start one).")
    ] = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
    stop_after: StopAfterOpt = None,
) -> None:
    """Run every missing stage of every cell; resumes from the lake when rerun. Stopped on
    request (--stop-after, SIGTERM), it ends with the units at their checkpoints and exit 75."""
    sweep = load_sweep(sweep_file)
    if executor == "local":  # the workers are this machine: its devices, checked up front
        for cell in sweep.cells:
            try:
                runtime_device(cell.spec.device)
            except DeviceError as e:
                raise PipelineError(f"cell {cell.name}: [pipeline].device {e}") from None
    the_lake = open_lake(lake)
    uri = _lake_uri(lake)
    reporter = Reporter(enabled=not quiet)
    record = _record_name(sweep)
    ex = make_executor(executor, jobs, address)
    total = len(units_of(sweep))
    held = _published(published)
    rates = None
    if not quiet:  # what is left, and each unit's estimate as it starts (a batch job's log)
        rates = _rates(sweep, the_lake, held)
        plan = _plan_doc(sweep, the_lake, held, rates)
        left = plan["units"]["missing"]
        reporter.log(
            f"sweep {sweep.name}: {left} of {total} units to make, about "
            f"{_hms(plan['estimated_cpu_seconds'])} of CPU time by `sweep plan`"
        )
    t0 = time.monotonic()

    def on_event(event: str, unit: Unit, state: SweepState) -> None:
        finished = sum(s in (*FINISHED, "failed", "blocked") for s in state.status.values())
        cell = sweep.cells[unit.cell].name
        if event == "start":
            about = ""
            if rates is not None:
                est = rates.estimate(unit.stage, sweep.cells[unit.cell].spec).seconds
                about = f", about {_hms(est)} of CPU"
            reporter.log(f"[{finished}/{total}] {unit.stage} started ({cell}{about})")
        else:
            took = state.seconds.get(unit.key)
            why = state.reasons.get(unit.key, "")
            detail = f" in {took:.1f}s" if took is not None else f": {why}" if why else ""
            reporter.log(f"[{finished}/{total}] {unit.stage} {event}{detail} ({cell})")
        the_lake.write_record(record, _state_doc(sweep, state, finished=False))

    try:  # the record's lease says to `sweep status` that this driver is alive
        with the_lake.record_writer(record) as own, stopping.on_request(stop_after):
            if not own:
                typer.echo(f"warning: {_other_driver(the_lake, sweep.name, record)}", err=True)
            if (at := stopping.deadline()) is not None:  # a batch log says when it will end
                when = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(at))
                reporter.log(f"sweep {sweep.name}: stops at the next stop point after {when}")
            state = run_sweep(sweep, the_lake, uri, ex, on_event, held)
            why = stopping.requested()
    finally:
        ex.close()
    doc = _state_doc(sweep, state, finished=True)
    the_lake.write_record(record, doc)
    reporter.log(f"sweep {sweep.name}: {doc['units']} in {time.monotonic() - t0:.0f}s")
    failed = [c for c in doc["cells"] if c["state"] == "failed"]
    if as_json:
        done = {r["cell"]: r for r in sweep_results(sweep, the_lake)}
        for c in doc["cells"]:
            if c["cell"] in done:
                c["keys"] = done[c["cell"]]["keys"]
                c["results"] = done[c["cell"]]["results"]
        print_json(doc)
    else:
        _print_cells(doc["cells"])
    if failed:
        for c in failed:
            typer.echo(f"error: cell {c['cell']} failed: {c['reason']}", err=True)
        raise typer.Exit(1)
    if why is not None and doc["units"]["stopped"] + _left(doc) > 0:
        typer.echo(
            f"stopped ({why}): {doc['units']['stopped']} units stopped at their checkpoints, "
            f"{_left(doc)} cells not finished; run the same command again to resume",
            err=True,
        )
        raise typer.Exit(STOPPED_EXIT)


def _left(doc: dict) -> int:
    return sum(c["state"] != "done" for c in doc["cells"])


def _print_cells(cells: list[dict]) -> None:
    table = Table(title="sweep cells")
    for col in ("cell", "state", "stages", "reason"):
        table.add_column(col)
    for c in cells:
        table.add_row(
            c["cell"], c["state"], f"{c['stages_done']}/{c['stages']}", c.get("reason") or ""
        )
    out.print(table)


@sweep_app.command("status")
@guarded
def status_cmd(
    sweep_file: SweepArg,
    lake: LakeOpt = DEFAULT_LAKE,
    published: PublishedOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Cells done / running / stopped / failed / pending: the lake's artifacts, and the last
    driver's record for what is running, stopped on request, or why a cell failed. A cell the
    record says is running is pending when no live driver holds the record (its run was
    killed)."""
    sweep = load_sweep(sweep_file)
    the_lake = open_lake(lake)
    state = lake_state(sweep, the_lake, _published(published))
    name = _record_name(sweep)
    last = the_lake.read_record(name) or {}
    driver = last.get("driver")
    driver = driver if isinstance(driver, dict) else {}
    # its lease is an flock on the driver's machine: from another, whether it lives is unknown
    alive = the_lake.record_alive(name) if driver.get("host") == socket.gethostname() else None
    recorded = {c["cell"]: c for c in last.get("cells", []) if isinstance(c, dict)}
    cells = state.cell_status(sweep)
    for c in cells:
        r = recorded.get(c["cell"], {})
        if c["state"] == "done" or r.get("state") not in ("running", "failed", "stopped"):
            continue
        if r["state"] == "running" and alive is False:
            c["reason"] = "its run stopped before it finished (no live driver): run it again"
        else:
            c["state"], c["reason"] = r["state"], r.get("reason")
    doc = {
        "sweep": sweep.name,
        "cells": cells,
        "counts": {
            s: sum(c["state"] == s for c in cells)
            for s in ("done", "running", "stopped", "failed", "pending")
        },
        "last_run": (
            {**{k: last.get(k) for k in ("updated", "finished")}, "alive": alive} if last else None
        ),
    }
    if as_json:
        print_json(doc)
        return
    _print_cells(cells)
    n = cast(dict[str, int], doc["counts"])
    out.print(
        f"{n['done']} done, {n['running']} running, {n['stopped']} stopped, {n['failed']} "
        f"failed, {n['pending']} pending"
    )
