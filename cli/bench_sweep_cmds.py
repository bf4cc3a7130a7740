"""`pldmm bench sweep`: a whole sweep's wall time at several worker counts (a module of its own:
sweep_cmds holds the commands that run and plan sweeps on a lake)."""

from __future__ import annotations

import os
import time
from typing import Annotated

import typer

from pldmm.engine.executors import make_executor
from pldmm.engine.scheduler import run_sweep
from pldmm.engine.sweep import load_sweep
from pldmm.lake.remote import open_lake

from .common import bench_app, guarded, out, print_json
from .sweep_cmds import JsonOpt, SweepArg, _plan_doc


@bench_app.command("sweep")
@guarded
def bench_sweep(
    sweep_file: SweepArg,
    jobs: Annotated[
        list[int] | None, typer.Option("--jobs", help="Worker counts to compare (repeatable).")
    ] = None,
    executor: Annotated[str, typer.Option("--executor", help="local or ray.")] = "local",
    as_json: JsonOpt = False,
) -> None:
    """Wall time of a whole sweep from an empty lake at each worker count, one after another
    in this run (the speed-up is their ratio), beside `sweep plan`'s estimate for it."""
    import tempfile

    sweep = load_sweep(sweep_file)
    counts = jobs or [1, 2]
    rows = []
    for n in counts:
        with tempfile.TemporaryDirectory(prefix="pldmm-bench-sweep-") as tmp:
            root = os.path.join(tmp, "lake")
            lake = open_lake(root)
            estimate = _plan_doc(sweep, lake)["estimated_cpu_seconds"]
            ex = make_executor(executor, n, None)
            t0 = time.perf_counter()
            try:
                state = run_sweep(sweep, lake, root, ex)
            finally:
                ex.close()
            wall = time.perf_counter() - t0
            failed = [k for k, v in state.status.items() if v in ("failed", "blocked")]
            if failed:
                raise typer.Exit(1)
            rows.append({"jobs": n, "wall_s": round(wall, 1), "estimate_cpu_s": estimate,
                         "units": len(state.status)})  # fmt: skip
    base = rows[0]["wall_s"]
    for r in rows:
        r["speedup_vs_first"] = round(base / r["wall_s"], 3) if r["wall_s"] else None
    doc = {"sweep": sweep.name, "executor": executor, "cores": os.cpu_count(),
           "load_avg_1m": round(os.getloadavg()[0], 2), "runs": rows}  # fmt: skip
    if as_json:
        print_json(doc)
        return
    for r in rows:
        out.print(
            f"--jobs {r['jobs']}: {r['wall_s']} s ({r['speedup_vs_first']}x), "
            f"plan estimated {r['estimate_cpu_s']} CPU-s"
        )
