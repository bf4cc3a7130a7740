"""The ``pldmm`` command line: parses, prints, exits. No logic beyond wiring.

Exit codes: 0 success, 1 failure of the work, 2 bad usage or bad input (one clear line on
stderr, nothing written to the lake).
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import gymnasium as gym
import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from lake.bench import storage_benchmark
from lake.errors import LakeError
from lake.remote import open_lake
from lake.store import Lake
from pipelines.errors import PipelineError
from pipelines.progress import Reporter
from pipelines.runner import run_pipeline
from pipelines.sharing import export_minari, export_parquet, import_minari, import_parquet
from pipelines.spec import load_spec
from pipelines.stages import check_stage, make_context, run_stage
from pldmm_offline.bench import (
    behavior_benchmark,
    collection_benchmark,
    mpc_benchmark,
    paper_model,
    train_benchmark,
)
from pldmm_offline.data import DataError
from pldmm_offline.families import (
    UnknownFamilyError,
    get_family,
    list_families,
    load_plugin_families,
)
from pldmm_offline.planning import CEMConfig

DEFAULT_LAKE = "lake-data"
BAD_INPUT = (PipelineError, LakeError, UnknownFamilyError, DataError)

app = typer.Typer(
    name="pldmm",
    help="PLDMM offline meta-RL: staged pipelines over a file-based lake.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
lake_app = typer.Typer(help="Inspect the lake.", no_args_is_help=True)
app.add_typer(lake_app, name="lake")
bench_app = typer.Typer(
    help="Benchmarks of the hot loops (numbers for notes, not tests).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")
out = Console()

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
    Path, typer.Argument(help="Pipeline file (TOML), e.g. pipelines/quickstart.toml.")
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output on stderr.")]


def guarded(fn):
    """Turn bad-input errors into one line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BAD_INPUT as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def _fmt(s: dict) -> str:
    return f"{s['mean']:.4g} ± {s['std']:.3g}"


def print_results(results: list[dict]) -> None:
    table = Table(title="PLDMM on the test dynamics")
    extra = [f for f in ("ppo_return", "combo_return") if any(f in r for r in results)]
    cols = ["param", "range", "prediction error", "per-step error", "MPC return"]
    for col in cols + [f.split("_")[0].upper() + " return" for f in extra]:
        table.add_column(col, justify="right")
    for r in results:
        row = [
            f"{r['param']:g}",
            "inside" if r["in_range"] else "outside",
            _fmt(r["prediction_error"]),
            _fmt(r["prediction_error_per_step"]),
            _fmt(r["mpc_return"]),
        ]
        table.add_row(*row, *[_fmt(r[f]) for f in extra])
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
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """Run every stage of PIPELINE in order, reusing cached artifacts."""
    spec = load_spec(pipeline, set_ or [])
    for s in force or []:
        check_stage(s)
    result = run_pipeline(spec, open_lake(lake), force or [], Reporter(enabled=not quiet))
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
    ) -> None:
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

    command.__doc__ = doc
    command.__name__ = stage
    app.command(name=stage)(command)


for _stage, _doc in {
    "behavior": "Train the behavior policy on the nominal task (SB3) and record its return.",
    "collect": "Collect ε-mixed trajectories in every train and test task (Parquet, per task).",
    "train": "Train the meta-model (encoder, decoder, reward model); resumes from checkpoints.",
    "adapt": "Infer K fixed latents per test task from its K test trajectories.",
    "evaluate": "Prediction error (§5.3) and MPC return (§5.4) on every test task.",
    "ppo": "Train PPO inside each test task's personalized model; evaluate it in the true env.",
    "combo": "COMBO per test task with the personalized model; evaluate it in the true env.",
}.items():
    _stage_command(_stage, _doc)


@app.command()
def families(as_json: Annotated[bool, typer.Option("--json")] = False) -> None:
    """List the registered task families."""
    rows = []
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
        fmt = lambda ts: ", ".join(",".join(f"{v:g}" for v in t.values()) for t in ts)  # noqa: E731
        table.add_row(
            r["name"],
            ",".join(r["params"]),
            fmt(r["train_tasks"]),
            fmt(r["test_tasks"]),
            r["varies"],
        )
    out.print(table)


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
) -> None:
    """Print an artifact's manifest: inputs (config, upstream keys, versions), files, row
    counts and metrics."""
    art = _open_lake(lake).find(key)
    doc = {"path": str(art.path), **art.manifest}
    if art.kind == "datasets":  # the data's provenance lives in its sidecar
        doc["provenance"] = json.loads(art.file("tasks.json").read_text())["provenance"]
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")


@lake_app.command("verify")
@guarded
def lake_verify(
    key: Annotated[str | None, typer.Argument(help="Only this artifact (key or prefix).")] = None,
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Re-hash files against their manifests; report every mismatch; exit 1 on any."""
    store = _open_lake(lake)
    arts = [store.find(key)] if key else store.list(fetch=False)
    problems = store.verify(arts)
    for line in problems:
        typer.echo(line)
    typer.echo(f"{len(arts)} artifacts checked, {len(problems)} problems", err=True)
    if problems:
        raise typer.Exit(1)


@lake_app.command("gc")
@guarded
def lake_gc(
    lake: LakeOpt = DEFAULT_LAKE,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only list what would go.")] = False,
) -> None:
    """Remove temporary and orphaned folders left by killed runs (keeps resumable checkpoints).
    Do not run it while a stage is writing to the same lake."""
    store = _open_lake(lake)
    for p in store.collect_garbage(dry_run=dry_run):
        where = p if isinstance(p, str) else str(p.relative_to(store.root))
        typer.echo(("would remove " if dry_run else "removed ") + where)


@lake_app.command("export")
@guarded
def lake_export(
    key: Annotated[str, typer.Argument(help="Dataset key (a unique prefix is enough).")],
    out: Annotated[Path, typer.Option("--out", help="Target folder (for Minari: its root).")],
    fmt: Annotated[str, typer.Option("--format", help="minari | parquet")] = "minari",
    minari_format: Annotated[
        str, typer.Option("--minari-format", help="Minari storage: hdf5 | arrow")
    ] = "hdf5",
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Export a dataset: one Minari dataset per task, or a plain Parquet tree."""
    store = _open_lake(lake)
    if fmt == "minari":
        for dataset_id in export_minari(store, key, out, minari_format):
            typer.echo(dataset_id)
    elif fmt == "parquet":
        typer.echo(str(export_parquet(store, key, out)))
    else:
        raise PipelineError(f"unknown export format {fmt!r} (known: minari, parquet)")


@lake_app.command("import")
@guarded
def lake_import(
    minari_root: Annotated[
        Path | None, typer.Option("--minari-root", help="Minari root holding the datasets.")
    ] = None,
    train: Annotated[
        list[str] | None, typer.Option("--train", help="Minari id of a training task.")
    ] = None,
    test: Annotated[
        list[str] | None, typer.Option("--test", help="Minari id of a test task.")
    ] = None,
    parquet: Annotated[
        Path | None,
        typer.Option("--parquet", help="A folder made by `lake export --format parquet`."),
    ] = None,
    lake: LakeOpt = DEFAULT_LAKE,
) -> None:
    """Bring a shared dataset into the lake; prints its key for `[pipeline] dataset = KEY`."""
    store = open_lake(lake)
    if parquet is not None:
        key = import_parquet(store, parquet)
    elif minari_root is not None and train and test:
        key = import_minari(store, minari_root, train, test)
    else:
        raise PipelineError("give --parquet DIR, or --minari-root DIR with --train and --test ids")
    typer.echo(key)


def _bench_shapes(setting: str):
    family = get_family(setting)
    env = family.env(family.nominal)
    obs_dim = int(np.prod(env.observation_space.shape))
    space = env.action_space
    env.close()
    return obs_dim, space


SettingOpt = Annotated[str, typer.Option("--setting", help="A family name, e.g. halfcheetah_mass.")]


@bench_app.command("train")
@guarded
def bench_train(
    setting: SettingOpt = "halfcheetah_mass",
    steps: Annotated[int, typer.Option(help="Timed steps of the fast path.")] = 100,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Meta-model training steps/s at the paper's configuration for SETTING (Table 7/8), and
    the naive reference (contexts encoded per target transition) in the same run."""
    obs_dim, space = _bench_shapes(setting)
    if not isinstance(space, gym.spaces.Box):
        raise PipelineError("bench train uses continuous actions; pick a MuJoCo setting")
    result = {
        "setting": setting,
        **train_benchmark(obs_dim, space.shape[0], paper_model(setting), steps=steps),
    }
    _print_bench(result, as_json)


@bench_app.command("mpc")
@guarded
def bench_mpc(
    setting: SettingOpt = "halfcheetah_mass",
    episodes: Annotated[int, typer.Option(help="Parallel episodes planned at once.")] = 1,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """CEM planning cost per action at CaDM/PerSim settings (h 30, 200 candidates, 50 elites,
    5 iterations) over K = 5 members, against this machine's fp32 matmul rate."""
    obs_dim, space = _bench_shapes(setting)
    if not isinstance(space, gym.spaces.Box):
        raise PipelineError("bench mpc measures CEM; pick a setting with continuous actions")
    result = {
        "setting": setting,
        **mpc_benchmark(
            obs_dim, space.shape[0], paper_model(setting), CEMConfig(), episodes=episodes
        ),
    }
    _print_bench(result, as_json)


@bench_app.command("collect")
@guarded
def bench_collect(
    setting: SettingOpt = "halfcheetah_mass",
    trajectories: Annotated[int, typer.Option(help="Parallel episodes collected.")] = 16,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """ε-mixed collection throughput (behavior policy included) next to raw gymnasium stepping
    with random actions, measured in the same run."""
    result = {"setting": setting, **collection_benchmark(get_family(setting), trajectories)}
    _print_bench(result, as_json)


@bench_app.command("behavior")
@guarded
def bench_behavior(
    setting: SettingOpt = "halfcheetah_mass",
    algo: Annotated[str, typer.Option(help="dqn | ppo | sac")] = "sac",
    timesteps: Annotated[int, typer.Option(help="Training budget in env steps.")] = 20_000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Wall time and return reached by one behavior-policy budget on the nominal task."""
    result = {"setting": setting, **behavior_benchmark(get_family(setting), algo, timesteps)}
    _print_bench(result, as_json)


@bench_app.command("lake")
@guarded
def bench_lake(
    transitions: Annotated[
        int, typer.Option(help="Rows of the HalfCheetah-shaped dataset.")
    ] = 500_000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Parquet against HDF5: write/read throughput and size on disk against raw arrays."""
    result = {"setting": "halfcheetah-shaped", **storage_benchmark(transitions)}
    if as_json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
        return
    for fmt in ("parquet", "hdf5"):
        _print_bench({"setting": fmt, **result[fmt]}, False)


def _print_bench(result: dict, as_json: bool) -> None:
    if as_json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
        return
    table = Table(title=f"bench {result['setting']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in result.items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    out.print(table)


def main() -> None:
    load_plugin_families()
    app()


if __name__ == "__main__":
    main()
