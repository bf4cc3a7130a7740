"""``pldmm bench scale``: how the lake, training and sweeps behave as the work grows.

Numbers for notes, never for tests (the suite runs it once at a tiny size, for its shape).
Each part measures its operation at every size it is given and reports each figure beside its
ratio to the smallest size, so a growth faster than the work is visible (a ratio per 10× of
work well above 10):

* **lake**: a lake holding N artifacts (small evaluate-shaped ones, committed through the real
  commit protocol, plus the tiny pipeline of the tests, run once): seconds of ``lake ls``
  (:meth:`~pldmm.lake.store.Lake.list`), ``lake verify`` (every file re-hashed, every lineage
  checked), ``lake gc --dry-run`` (:meth:`~pldmm.lake.store.Lake.garbage`), a key lookup by prefix
  (what ``pldmm metrics KEY`` does) and a fully cached ``pldmm run`` of the tiny pipeline.
  The lake timings are the fastest of three calls.
* **train**: steps/s of the meta-model's training on T synthetic transitions (CartPole-shaped
  chained random walks, 200-step episodes, continuous actions), each size in a fresh process,
  and the resident memory that the dataset and the trainer add (``VmRSS`` after the timed
  steps less before the data), beside the dataset's own bytes: memory must grow no faster than
  the data, and the steps/s must not fall with T (a batch is sampled by index, never by
  copying the dataset).
* **sweep**: seconds of ``pldmm sweep plan``'s expansion (load the file, build every cell's
  spec and keys, the distinct units) for C cells.
"""

from __future__ import annotations

import copy
import json
import multiprocessing
import resource
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.engine.sweep import load_sweep, units_of
from pldmm.lake.store import Lake

# the tests' tiny pipeline (tests/conftest.py): a real one whose stages take seconds
TINY: dict[str, dict[str, Any]] = {
    "pipeline": {"name": "scale", "family": "cartpole_force", "seed": 0},
    "behavior": {"timesteps": 300, "eval_episodes": 2},
    "collect": {"quality": "eps20", "train_trajectories": 4, "test_trajectories": 2},
    "model": {"latent_dim": 4, "decoder_width": 32, "encoder_width": 16,
              "encoder_ff_width": 32, "encoder_layers": 1},
    "train": {"steps": 20, "batch_size": 32, "checkpoint_every": 10},
    "evaluate": {"prediction_repeats": 3, "mpc_episodes": 0},
}  # fmt: skip


def _seconds(fn, repeats: int = 3) -> float:
    """The fastest of ``repeats`` calls (the least disturbed by other work on the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _rss_mib() -> float:
    """This process's resident memory now (Linux ``VmRSS``; the peak where it is unreadable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _with_ratios(rows: list[dict], size: str, fields: Sequence[str]) -> list[dict]:
    """Each row gains ``FIELD_ratio``: its value over the smallest size's."""
    base = rows[0]
    for r in rows:
        r["work_ratio"] = r[size] / base[size]
        for f in fields:
            r[f"{f}_ratio"] = r[f] / base[f] if base[f] else None
    return rows


def lake_scale(sizes: Sequence[int], root: Path | None = None) -> list[dict]:
    """The lake part (module doc), one row per size."""
    rows = []
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        lake = Lake(Path(tmp) / "lake")
        spec = spec_from_dict(copy.deepcopy(TINY))
        run_pipeline(spec, lake, reporter=Reporter(enabled=False))
        made = len(lake.list(fetch=False))
        for n in sorted(sizes):
            while made < n:  # small evaluate-shaped artifacts, through the commit protocol
                key = f"{made:024x}"
                with lake.commit("evals", key, {"stage": "scale", "i": made}) as w:
                    w.file("results.json").write_text(json.dumps([{"task_id": "t", "i": made}]))
                    w.metrics = {"results": []}
                made += 1
            probe = lake.list(fetch=False)[-1].key
            rows.append({
                "artifacts": made,
                "ls_s": _seconds(lambda: lake.list(fetch=False)),
                "verify_s": _seconds(lake.verify),
                "gc_s": _seconds(lake.garbage),
                "find_s": _seconds(lambda k=probe: lake.find(k[:12])),
                "cached_run_s": _seconds(
                    lambda: run_pipeline(spec, lake, reporter=Reporter(enabled=False))
                ),
            })  # fmt: skip
    return _with_ratios(rows, "artifacts", ("ls_s", "verify_s", "gc_s", "find_s", "cached_run_s"))


def _train_in_process(transitions: int, steps: int, queue: Any) -> None:
    import torch

    from pldmm.bench.method import synthetic_transitions
    from pldmm_offline.methods.registry import PLDMM
    from pldmm_offline.model import MetaModelConfig
    from pldmm_offline.training import TrainConfig, Trainer, build_model

    torch.set_num_threads(1)
    rss_start = _rss_mib()  # the imports
    length = 200
    data = synthetic_transitions(4, 1, episodes=max(1, transitions // length), length=length)
    data_bytes = sum(v.nbytes for v in vars(data).values() if hasattr(v, "nbytes"))
    rss_data = _rss_mib()
    cfg = MetaModelConfig(latent_dim=20, decoder_width=200)
    model = build_model(data, 1, cfg, seed=0)
    trainer = Trainer(PLDMM, model, data, TrainConfig(seed=0), "cpu")
    trainer.train_step()  # warm up
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.train_step()
    rate = steps / (time.perf_counter() - t0)
    now = _rss_mib()
    queue.put({
        "transitions": len(data.obs), "data_mib": data_bytes / 2**20, "steps_per_s": rate,
        "data_rss_mib": rss_data - rss_start,  # the dataset in memory, as loaded
        "growth_mib": now - rss_start,  # the dataset and the trainer (its tensors, the model)
        "growth_per_data": (now - rss_start) / (data_bytes / 2**20),
    })  # fmt: skip


def train_scale(sizes: Sequence[int], steps: int = 30) -> list[dict]:
    """The train part (module doc): each size in a fresh spawned process (its own peak RSS)."""
    ctx = multiprocessing.get_context("spawn")
    rows = []
    for n in sorted(sizes):
        queue = ctx.Queue()
        p = ctx.Process(target=_train_in_process, args=(n, steps, queue))
        p.start()
        try:
            rows.append(queue.get(timeout=3600))
        except Exception as e:  # queue.Empty: the child died (memory?) or hangs
            p.kill()
            raise RuntimeError(f"bench scale: training at {n} transitions gave no result "
                               f"(exit code {p.exitcode})") from e  # fmt: skip
        p.join()
    return _with_ratios(rows, "transitions", ("data_mib", "steps_per_s", "growth_mib"))


def sweep_scale(sizes: Sequence[int], root: Path | None = None) -> list[dict]:
    """The sweep part (module doc): a sweep of C seeds of the tiny pipeline."""
    rows = []
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        base = Path(tmp) / "base.toml"
        lines = []
        for section, table in TINY.items():
            lines += [f"[{section}]", *(f"{k} = {json.dumps(v)}" for k, v in table.items())]
        base.write_text("\n".join(lines) + "\n")
        for n in sorted(sizes):
            path = Path(tmp) / f"sweep-{n}.toml"
            path.write_text(
                f'[sweep]\nname = "scale"\nbase = "base.toml"\n[axes]\nseed = {list(range(n))}\n'
            )
            t0 = time.perf_counter()
            units = units_of(load_sweep(path))
            rows.append({"cells": n, "units": len(units), "plan_s": time.perf_counter() - t0})
    return _with_ratios(rows, "cells", ("plan_s",))
