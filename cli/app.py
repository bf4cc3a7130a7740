"""The ``pldmm`` command line: parses, prints, exits. No logic beyond wiring.

Exit codes: 0 success, 1 failure of the work, 2 bad usage or bad input (one clear line on
stderr, nothing written to the lake). Subcommand groups live in the ``*_cmds`` modules
(``bench`` in ``bench_cmds``, ``bench_methods_cmds`` and ``bench_policy_cmds``); shared options
and error handling in ``common``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from pldmm.engine import stopping
from pldmm.engine.cache import OMRL_CODES
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import load_spec, named_file
from pldmm.lake.remote import open_lake
from pldmm.stages import check_stage, make_context, run_stage
from pldmm_offline.families import PluginError, list_families, load_plugin_families
from pldmm_offline.methods.registry import get_method
from pldmm_offline.omrl.registry import methods as omrl_methods

from . import (  # noqa: F401  (register the subcommand groups)
    bench_cmds,
    bench_methods_cmds,
    bench_policy_cmds,
    bench_sweep_cmds,
    lake_cmds,
    metrics_cmds,
    publish_cmds,
    report_cmds,
    sweep_cmds,
)
from .common import (
    DEFAULT_LAKE,
    LakeOpt,
    PipelineArg,
    PipelineError,
    QuietOpt,
    SetOpt,
    StopAfterOpt,
    app,
    guarded,
    out,
)
from .personal_cmds import RewardOpt, ppo_personalized


def _fmt(s: dict) -> str:
    return f"{s['mean']:.4g} ± {s['std']:.3g}"


def _compared(r: dict) -> dict[str, dict]:
    """The methods a result row reports next to PLDMM, by table name: the oracle, then each
    [baselines] method in order."""
    rows = {"oracle": r["oracle"]} if "oracle" in r else {}
    models = {c: v for c, v in r.get("baselines", {}).items() if c not in OMRL_CODES}
    return rows | {get_method(c).title: v for c, v in models.items()}


def _policies(r: dict) -> dict[str, dict]:
    """The offline meta-RL policies' final returns in a result row (their rows sit under
    "baselines" too, without an error), by their class names."""
    names = {code: cls.__name__ for code, (_, cls) in omrl_methods().items()}
    got = r.get("baselines", {})
    return {f"{names[c]} return": got[c]["policy_return"] for c in OMRL_CODES if c in got}


def print_results(results: list[dict]) -> None:
    table = Table(title="PLDMM on the test dynamics")
    extra = [
        f for f in ("ceiling_return", "ppo_return", "combo_return") if any(f in r for r in results)
    ]
    others = list(_compared(results[0])) if results else []  # one column group per method
    cols = ["task", "range", "prediction error", "per-step error", "MPC return"]
    cols += [f"{name} {what}" for name in others for what in ("error", "MPC")]
    policies = list(_policies(results[0])) if results else []
    for col in cols + [f.split("_")[0].upper() + " return" for f in extra] + policies:
        table.add_column(col, justify="right")
    for r in results:
        row = [
            ",".join(f"{p}={v:g}" for p, v in r["params"].items()),
            "inside" if r["in_range"] else "outside",
            _fmt(r["prediction_error"]),
            _fmt(r["prediction_error_per_step"]),
            _fmt(r["mpc_return"]) if "mpc_return" in r else "-",
        ]
        for o in _compared(r).values():
            row += [
                _fmt(o["prediction_error"]),
                _fmt(o["mpc_return"]) if "mpc_return" in o else "-",
            ]
        table.add_row(*row, *[_fmt(r[f]) for f in extra], *map(_fmt, _policies(r).values()))
    out.print(table)


@app.command()
@guarded
def run(
    pipeline: PipelineArg,
    lake: LakeOpt = DEFAULT_LAKE,
    force: Annotated[
        list[str] | None,
        typer.Option("--force", help="Redo this stage even if cached (repeatable)."),
    ] = None,
    set_: SetOpt = None,
    until: Annotated[
        str | None,
        typer.Option(
            "--until", help="Run only this stage and the stages it reads (e.g. evaluate)."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document.")] = False,
    quiet: QuietOpt = False,
    tensorboard: Annotated[
        Path | None,
        typer.Option(
            "--tensorboard",
            help="Write the training, COMBO and offline meta-RL curves as TensorBoard event "
            "files under DIR/<pipeline>/ (as [pipeline] tensorboard = DIR).",
        ),
    ] = None,
    stop_after: StopAfterOpt = None,
) -> None:
    """Run every stage of PIPELINE in order, reusing cached artifacts. A missing stage whose
    every reader is cached does not run (not needed: a lake restored from a lean published
    one); `pldmm STAGE PIPELINE` makes it."""
    spec = load_spec(pipeline, set_ or [])
    if tensorboard is not None:
        spec = dataclasses.replace(spec, tensorboard=str(tensorboard))
    for s in force or []:
        check_stage(s)
    with stopping.on_request(stop_after):
        result = run_pipeline(
            spec, open_lake(lake), force or [], Reporter(enabled=not quiet), until=until
        )
    if as_json:
        sys.stdout.write(json.dumps(result.to_json(), indent=2) + "\n")
    else:
        print_results(result.results)


def _stage_command(stage: str, doc: str):
    @guarded
    def command(
        pipeline: PipelineArg,
        lake: LakeOpt = DEFAULT_LAKE,
        force: Annotated[bool, typer.Option("--force", help="Redo even if cached.")] = False,
        set_: SetOpt = None,
        quiet: QuietOpt = False,
        stop_after: StopAfterOpt = None,
    ) -> None:
        with stopping.on_request(stop_after):
            _run_stage_command(stage, pipeline, lake, force, set_, quiet)

    command.__doc__ = doc
    command.__name__ = stage
    app.command(name=stage)(command)


def _run_stage_command(stage, pipeline, lake, force, set_, quiet) -> None:
    """One stage of a pipeline file; prints its key, path and metrics as JSON."""
    spec = load_spec(pipeline, set_ or [])
    ctx = make_context(open_lake(lake), spec, Reporter(enabled=not quiet))
    o = run_stage(ctx, stage, force=force)
    art = ctx.lake.get(ctx.keys[stage].kind, o.key)
    sys.stdout.write(
        json.dumps(
            {
                "stage": stage,
                "key": o.key,
                "cached": o.cached,
                "seconds": round(o.seconds, 3),
                "path": str(art.path),
                "metrics": art.metrics,
            },
            indent=2,
        )
        + "\n"
    )


for _stage, _doc in {
    "behavior": "Train the behavior policy on the nominal task (SB3) and record its return.",
    "collect": "Collect ε-mixed trajectories in every train and test task (Parquet, per task).",
    "train": "Train the meta-model (encoder, decoder, reward model); resumes from checkpoints.",
    "oracle": "Train the oracle baseline: the same decoder fed the true task parameters as z.",
    "adapt": "Infer K fixed latents per test task from its K test trajectories.",
    "evaluate": "Prediction error (§5.3) and MPC return (§5.4) on every test task.",
    "combo": "COMBO per test task with the personalized model; evaluate it in the true env.",
    "focal": "FOCAL (offline meta-RL baseline) on the training tasks; evaluate per test task.",
    "macaw": "MACAW (offline meta-RL baseline) on the training tasks; adapt, evaluate per task.",
    "merpo": "MerPO (offline meta-RL baseline): meta-model, meta-policy; RAC per test task.",
}.items():
    _stage_command(_stage, _doc)


@app.command("ppo")
@guarded
def ppo(
    target: Annotated[str, typer.Argument(help="A pipeline file, or a personalized model's key.")],
    lake: LakeOpt = DEFAULT_LAKE,
    force: Annotated[bool, typer.Option("--force", help="Redo even if cached.")] = False,
    set_: SetOpt = None,
    reward: RewardOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train PPO inside each test task's personalized model and evaluate it in the true env; or,
    given a `pldmm personalize` key, PPO inside that model (--set ppo.timesteps=...)."""
    if (path := named_file(target)) is not None:
        target = str(path)
        if reward is not None:
            raise PipelineError(
                "--reward is for a personalized model; a pipeline uses its family's"
            )
        _run_stage_command("ppo", Path(target), lake, force, set_, quiet)
    else:
        ppo_personalized(target, lake, reward, set_ or [])


@app.command()
def families(as_json: Annotated[bool, typer.Option("--json")] = False) -> None:
    """List the registered task families."""
    rows: list[dict[str, Any]] = []
    for f in list_families():
        env = f.env(f.nominal)
        rows.append(
            {
                "name": f.name,
                "params": list(f.params),
                "train_tasks": [dict(t) for t in f.train_tasks],
                "test_tasks": [dict(t) for t in f.test_tasks],
                "observation_space": str(env.observation_space),
                "action_space": str(env.action_space),
                "varies": f.varies,
                "gym_id": f.gym_id,
                "train_range": {p: list(r) for p, r in f.train_range.items()},
                "nominal": dict(f.nominal),
                "max_episode_steps": f.max_episode_steps,
            }
        )
        env.close()
    if as_json:
        sys.stdout.write(json.dumps(rows, indent=2) + "\n")
        return
    table = Table(title="task families")
    for col in ("name", "params", "train", "test", "varies"):
        table.add_column(col)
    for r in rows:
        params = r["params"]
        many = len(params) > 4  # Walker/Hopper-Param: 32/41 factors, listed by --json

        def fmt(ts: list[dict], many: bool = many, one: bool = len(params) == 1) -> str:
            if many:
                return f"{len(ts)} tasks (--json lists them)"
            if one:
                return ", ".join(f"{v:g}" for t in ts for v in t.values())
            return "; ".join(",".join(f"{p}={v:g}" for p, v in t.items()) for t in ts)

        table.add_row(
            r["name"],
            f"{len(params)}: {params[0]}, …, {params[-1]}" if many else ",".join(params),
            fmt(r["train_tasks"]),
            fmt(r["test_tasks"]),
            r["varies"],
        )
    out.print(table)


def main() -> None:
    try:  # a plug-in that fails to import is skipped with one line; a bad family stops here
        load_plugin_families(on_skip=lambda line: typer.echo(f"warning: {line}", err=True))
    except PluginError as e:
        typer.echo(f"error: {' '.join(str(e).split())}", err=True)
        raise SystemExit(2) from None
    app()


if __name__ == "__main__":
    main()
