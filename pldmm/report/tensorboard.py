"""The training curves of a pipeline's artifacts as TensorBoard event files.

``pldmm run PIPELINE --tensorboard DIR`` (or ``[pipeline] tensorboard = "DIR"``) writes, after
the run, one event-file folder per stage under ``DIR/<pipeline name>/``, from what the
committed artifacts hold, so a cached stage is written as well as one that just ran:

* ``train``, ``oracle``, ``train:CODE``: every logged row of the training history
  (``history.json``: the total loss and each of its terms) at its gradient step;
* ``combo``: each test task's learning curve (Figs. 3-4: the return in the true test env, its
  std, at each gradient step from the zero-shot step 0);
* ``focal``, ``macaw``, ``merpo``: the same curve per test task.

PPO's curves are SB3's own (its ``tensorboard_log``). The writer is torch's
:class:`~torch.utils.tensorboard.SummaryWriter`, which needs the ``tensorboard`` package
(``pip install pldmm-offline[tensorboard]``); without it the export is one clear error. The
event files are a view of the lake, never an input: nothing reads them back. ``pldmm sweep``
writes none (a sweep's cells are many pipelines; run one with ``--tensorboard`` for its curves).
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterator, Mapping
from pathlib import Path

from pldmm.engine.cache import OMRL_CODES, StageKey
from pldmm.engine.errors import PipelineError
from pldmm.lake.store import Lake

Scalar = tuple[str, float, int]  # (tag, value, step)


def stage_scalars(lake: Lake, stage: str, key: StageKey) -> Iterator[Scalar]:
    """The scalars of one committed artifact (none for a stage without a curve)."""
    art = lake.get(key.kind, key.key)
    base = stage.partition(":")[0]
    if base in ("train", "oracle"):
        for row in json.loads(art.file("history.json").read_text()):
            step = int(row["step"])
            for name, value in row.items():
                if name != "step" and isinstance(value, int | float):
                    yield f"loss/{name}", float(value), step
    elif base == "combo" or base in OMRL_CODES:
        doc = json.loads(art.file("results.json").read_text())
        rows = doc["results"] if isinstance(doc, dict) else doc
        for row in rows:
            for step, mean, std in row["combo_curve" if base == "combo" else "curve"]:
                yield f"return/{row['task_id']}", float(mean), int(step)
                yield f"return_std/{row['task_id']}", float(std), int(step)


def check_writer() -> None:
    """One clear error, before any work, where the ``tensorboard`` package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise PipelineError(
            "--tensorboard needs the tensorboard package: pip install 'pldmm-offline[tensorboard]'"
        )


def write_curves(lake: Lake, keys: Mapping[str, StageKey], out: str | Path, run: str) -> list[Path]:
    """Write the curves of every committed artifact in ``keys`` under ``out/run/<stage>/``,
    the event files of an earlier export replaced (a rerun shows each curve once); return the
    folders written."""
    check_writer()
    from torch.utils.tensorboard import SummaryWriter

    written = []
    for stage, key in keys.items():
        if not lake.exists(key.kind, key.key):
            continue
        scalars = list(stage_scalars(lake, stage, key))
        if not scalars:
            continue
        folder = Path(out) / run / stage.replace(":", "-")
        for old in folder.glob("events.out.tfevents.*"):  # only the event files it wrote
            if old.is_file() and not old.is_symlink():
                old.unlink()
        with SummaryWriter(log_dir=str(folder)) as writer:
            for tag, value, step in scalars:
                writer.add_scalar(tag, value, step)
        written.append(folder)
    return written
