"""What to publish and restore: the artifacts that pipeline files, sweep files or keys name.

``pldmm lake publish`` and ``pldmm lake restore`` (:mod:`pldmm.lake.publish` does the copying)
take targets of three kinds: an artifact key (or a unique prefix of one), a pipeline file, or a
sweep file. A file names every stage key it plans (:func:`pldmm.engine.cache.plan`; a sweep,
every cell's), and of those the artifacts the lake holds are taken;
:func:`pldmm.lake.publish.closure` adds everything upstream. A stage of a file that has not run
yet is simply not there: publishing a sweep in the middle of its run publishes what finished,
and, with ``work=True``, the resumable state (checkpoints, finished units) of its stages that
were under way (:func:`pldmm.lake.unfinished.publish_work`), which ``restore`` brings back.
Each evaluate artifact's published note carries its §5.3 readings
(:func:`pldmm.report.metrics.readings_note`), so the report reads it whole even where the size
rule left its per-step error files out.
"""

from __future__ import annotations

from pathlib import Path

from pldmm.engine.cache import StageKey, plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.estimate import recorded_seconds
from pldmm.engine.spec import load_spec, named_file
from pldmm.engine.sweep import load_sweep
from pldmm.lake.errors import MissingArtifactError
from pldmm.lake.publish import Copied, PublishRule, publish, restore
from pldmm.lake.store import Artifact, Lake
from pldmm.lake.unfinished import prune_work, publish_work, restore_work
from pldmm.report.metrics import readings_note


def is_sweep_file(path: Path) -> bool:
    """Whether ``path`` is a sweep file (it has a ``[sweep]`` table), else a pipeline file."""
    try:
        text = path.read_text()
    except OSError as e:
        raise PipelineError(f"cannot read {str(path)!r}: {e}") from None
    return text.lstrip().startswith("[sweep]") or "\n[sweep]" in text


def planned_keys(path: Path) -> list[dict[str, StageKey]]:
    """The stage keys of a pipeline file, or of every cell of a sweep file."""
    if is_sweep_file(path):
        return [c.keys for c in load_sweep(path).cells]
    return [plan(load_spec(path))]


def _files(targets: list[str]) -> list[Path]:
    """The pipeline and sweep files among ``targets`` (built-in names resolved)."""
    return [p for t in targets if (p := named_file(t)) is not None and p.is_file()]


def unfinished(lake: Lake, targets: list[str]) -> list[tuple[str, str]]:
    """``(kind, key)`` of every stage that the files among ``targets`` plan and ``lake`` does
    not hold yet (its work, if any, is what :func:`publish_targets` shares with ``work``)."""
    return [
        (k.kind, k.key)
        for path in _files(targets)
        for keys in planned_keys(path)
        for k in keys.values()
        if not lake.exists(k.kind, k.key)
    ]


def resolve(lake: Lake, targets: list[str]) -> list[Artifact]:
    """The artifacts of ``lake`` that ``targets`` name (module doc), each once, in order."""
    if not targets:
        raise PipelineError("name what to publish: artifact keys, pipeline files or sweep files")
    out: dict[str, Artifact] = {}
    for t in targets:
        path = named_file(t)  # a file, or a built-in pipeline's or sweep's name
        if path is not None:
            if not path.is_file():
                raise PipelineError(f"{t!r}: no such pipeline or sweep file")
            for keys in planned_keys(path):
                for k in keys.values():
                    if lake.exists(k.kind, k.key):
                        out.setdefault(f"{k.kind}/{k.key}", lake.get(k.kind, k.key))
            continue
        try:
            a = lake.find(t)
        except MissingArtifactError:
            raise PipelineError(f"{t!r}: no artifact with that key in {lake.root}") from None
        out.setdefault(f"{a.kind}/{a.key}", a)
    return list(out.values())


# what a lean publish leaves out of an artifact that every planned stage has read: all but the
# report's files (JSON, latents), of the kinds whose payload only feeds later stages
LEAN = PublishRule(max_file_bytes=0)
LEAN_KINDS = ("models", "policies", "datasets")
# ... and of one that can be remade, with everything it was made from, in less CPU time than
# this (by the manifests of whole runs on the CPU), needed or not: a stage that still reads it
# remakes it, byte for byte, in minutes (the claims protocol's HalfCheetah Random data: 30 MB
# in two datasets, made in 86 CPU-s)
LEAN_REMAKE_S = 300.0


def cheap_to_remake(lake: Lake, a: Artifact) -> bool:
    """Whether a lean publish leaves ``a``'s payload out for its cost (:data:`LEAN_REMAKE_S`):
    a model, policy or dataset whose :func:`remake_seconds` are under the bound."""
    if a.kind not in LEAN_KINDS:
        return False
    seconds = remake_seconds(lake, a)
    return seconds is not None and seconds < LEAN_REMAKE_S


def remake_seconds(lake: Lake, a: Artifact, seen: frozenset[str] = frozenset()) -> float | None:
    """CPU seconds to remake ``a`` and every model, policy and dataset upstream of it (whose
    payload may be left out too, so a remake of ``a`` may need them first), by their
    manifests; None where one cannot say it honestly: an import (never remade), a run resumed
    or from before the ``partial`` flag (its time is not the whole work), one not made on the
    CPU (elsewhere a remake need not give the same bytes), a lineage that is missing or loops
    (a manifest is untrusted input)."""
    m, ref = a.manifest, f"{a.kind}/{a.key}"
    timing, inputs, machine = m.get("timing"), m.get("inputs"), _machine(m)
    if not (isinstance(timing, dict) and isinstance(inputs, dict)) or ref in seen:
        return None
    seconds = recorded_seconds(m)
    whole = timing.get("partial") is False and machine.get("device") == "cpu"
    if seconds is None or not whole or inputs.get("stage") == "import":
        return None
    upstream = m.get("upstream_manifests") or {}
    if not isinstance(upstream, dict):
        return None
    for up in upstream:
        kind, _, key = str(up).partition("/")
        if kind not in LEAN_KINDS:
            continue
        if not lake.exists(kind, key):
            return None
        more = remake_seconds(lake, lake.get(kind, key), seen | {ref})
        if more is None:
            return None
        seconds += more
    return seconds


def _machine(manifest: dict) -> dict:
    provenance = manifest.get("provenance")
    machine = provenance.get("machine") if isinstance(provenance, dict) else None
    return machine if isinstance(machine, dict) else {}


def consumed(lake: Lake, targets: list[str]) -> set[str]:
    """Keys that the files among ``targets`` plan, that other planned stages read, and whose
    every such reader ``lake`` holds: nothing left to make needs them (the sweep counts them
    as not needed when they are missing, :func:`pldmm.engine.sweep.not_needed`)."""
    readers: dict[str, set[str]] = {}
    kinds: dict[str, str] = {}
    imported: set[str] = set()  # never remade: their payload always goes in
    for path in _files(targets):
        for keys in planned_keys(path):
            for k in keys.values():
                kinds[k.key] = k.kind
                if k.inputs.get("stage") == "import":
                    imported.add(k.key)
                for up in k.inputs.get("upstream", {}).values():
                    readers.setdefault(up, set()).add(k.key)
    return {
        key
        for key, below in readers.items()
        if key not in imported and all(lake.exists(kinds[r], r) for r in below)
    }


def publish_targets(
    src: Lake,
    dst: Lake,
    targets: list[str],
    rule: PublishRule | None = None,
    work: bool = False,
    lean: bool = False,
) -> list[Copied]:
    """Publish what ``targets`` name in ``src`` (and everything upstream) into ``dst``; with
    ``work``, also the resumable state of their unfinished stages; with ``lean``, a model,
    policy or dataset that every planned stage reading it has read (:func:`consumed`), or that
    is cheap to remake (:func:`cheap_to_remake`), goes in without its payload (:data:`LEAN`:
    the report reads none of it), as the size rule leaves bulky files out (module doc)."""
    base = rule or PublishRule()
    done_with = consumed(src, targets) if lean else set()

    def rule_of(a: Artifact) -> PublishRule:
        if a.kind in LEAN_KINDS and (a.key in done_with or (lean and cheap_to_remake(src, a))):
            return LEAN
        return base

    done = publish(src, dst, resolve(src, targets), rule_of, derive=readings_note)
    if not work:
        prune_work(dst)  # what an earlier --work left of stages published now
        return done
    return done + publish_work(src, dst, unfinished(src, targets), base.max_file_bytes)


def restore_targets(src: Lake, dst: Lake, targets: list[str]) -> list[Copied]:
    """Restore the complete artifacts of the published ``src`` that ``targets`` name (all of
    them when none are named) into the working lake ``dst``, and the published resumable state
    of the unfinished stages among them."""
    if not targets:
        return restore(src, dst, None) + restore_work(src, dst)
    done = restore(src, dst, resolve(src, targets))
    return done + restore_work(src, dst, unfinished(dst, targets))
