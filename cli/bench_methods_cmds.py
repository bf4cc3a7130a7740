"""`pldmm bench methods`: the training step of every task-inference method of a pipeline, side
by side on the pipeline's own data (a module of its own: bench_cmds holds the benchmarks that
need no lake)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from pldmm.bench.method import methods_benchmark
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import load_spec
from pldmm.lake.remote import open_lake
from pldmm.stages import make_context

from .common import DEFAULT_LAKE, LakeOpt, PipelineArg, SetOpt, bench_app, guarded, out, print_json


@bench_app.command("methods")
@guarded
def bench_methods(
    pipeline: PipelineArg,
    lake: LakeOpt = DEFAULT_LAKE,
    set_: SetOpt = None,
    stage: Annotated[
        list[str] | None,
        typer.Option(
            "--stage",
            help="A model stage to time: train, train:CODE (repeatable; default: train and "
            "every [baselines] method's).",
        ),
    ] = None,
    steps: Annotated[int, typer.Option(help="Timed training steps per stage.")] = 50,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """CPU seconds per training step of PLDMM and each [baselines] method of PIPELINE at its
    own settings (batch, networks), on its training data from --lake (run `pldmm collect`
    first), one after another in this run, each beside its ratio to the first stage's. The
    figures behind `sweep plan`'s per-method training costs (pldmm/engine/estimate.py)."""
    if steps < 1:
        raise PipelineError("--steps must be at least 1")
    spec = load_spec(pipeline, set_ or [])
    stages = stage or ["train", *(f"train:{code}" for code in spec.baseline_codes())]
    for s in stages:
        spec.model_stage(s)  # an unknown stage is one line of bad input, before any work
    ctx = make_context(open_lake(lake, create=False), spec, Reporter(enabled=False))
    rows = methods_benchmark(ctx, stages, steps)
    if as_json:
        print_json({"pipeline": spec.name, "family": spec.family, "stages": rows})
        return
    table = Table(title=f"bench methods {spec.name} ({spec.family}, {steps} steps each)")
    for col in ("stage", "batch", "CPU-s per step", "wall-s per step", "ratio"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for r in rows:
        ratio = "" if r["ratio_to_first"] is None else f"{r['ratio_to_first']:.3g}"
        cells = (r["stage"], str(r["batch_size"]), f"{r['cpu_s_per_step']:.4g}")
        table.add_row(*cells, f"{r['wall_s_per_step']:.4g}", ratio)
    out.print(table)


__all__ = ["bench_methods"]
