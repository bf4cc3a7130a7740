"""What every stage shares: the stage context and the loaders of upstream artifacts.

Stages (:mod:`pldmm.stages`, :mod:`pldmm.stages.policies`) read their inputs only through
these helpers, so every read goes through :meth:`StageContext.upstream`: the lake checks the
artifact's files against its manifest (once per process, :meth:`pldmm.lake.store.Lake.get`), and the
context checks that each artifact it recorded as made from another (``upstream_manifests``) was
made from the one in the lake now, so an artifact swapped in under a known key is caught by the
first stage that reads anything downstream of it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from pldmm.engine.cache import KEY_LENGTH, StageKey, canonical_json
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import PipelineSpec
from pldmm.lake.durable import remove_tree
from pldmm.lake.errors import LakeError, MissingArtifactError
from pldmm.lake.store import Artifact, Lake
from pldmm.lake.tensors import load_pt
from pldmm.lake.transitions import read_task
from pldmm.lake.work import WorkArea, holds_units
from pldmm_offline.adaptation import Personalized
from pldmm_offline.data import DataError, Transitions
from pldmm_offline.families import TaskFamily, get_family
from pldmm_offline.families.tasks import TaskSet
from pldmm_offline.methods.protocol import TaskInference


@dataclass
class StageContext:
    lake: Lake
    spec: PipelineSpec
    keys: dict[str, StageKey]
    reporter: Reporter
    read: dict[str, str] = field(default_factory=dict)  # "kind/key" -> digest of what was read
    forced: set[str] = field(default_factory=set)  # the stage being redone with --force, if any
    renewed: set[str] = field(default_factory=set)  # unit shelves that --force emptied
    reused: bool = False  # a shelf held finished units when the running stage opened it

    @property
    def family(self) -> TaskFamily:
        return get_family(self.spec.family)

    @property
    def device(self) -> torch.device:
        """``[pipeline] device``, where every stage's models and tensors live (checked against
        this machine when the context was made, :func:`~pldmm.stages.make_context`)."""
        return torch.device(self.spec.device)

    def upstream(self, stage: str):
        """The committed artifact of ``stage``; a clear error if it has not been run."""
        k = self.keys[stage]
        try:
            art = self.lake.get(k.kind, k.key)
        except MissingArtifactError:
            if k.inputs.get("stage") == "import":
                hint = "bring it in with `pldmm lake import`"
            else:
                hint = f"run `pldmm {stage}` or `pldmm run` first"
            raise MissingArtifactError(
                f"missing upstream artifact: stage {stage!r} ({k.kind}/{k.key}) is not in the "
                f"lake; {hint}"
            ) from None
        self._check_lineage(art)
        return art

    def _check_lineage(self, art: Artifact) -> None:
        """``art`` was made from the artifacts it names in ``upstream_manifests``: are those
        still the ones in the lake? (Checked once per artifact and context.)"""
        ref = f"{art.kind}/{art.key}"
        if self.read.get(ref) == art.digest:
            return
        for up, digest in sorted(art.manifest.get("upstream_manifests", {}).items()):
            kind, _, key = up.partition("/")
            try:
                now = self.read.get(up) or self.lake.manifest_digest_of(kind, key)
            except LakeError as e:
                raise LakeError(f"{ref} names a bad upstream {up!r}: {e}") from None
            if now is not None and now != digest:
                raise LakeError(
                    f"{up} is not the artifact that {ref} was made from (swapped in or rebuilt "
                    f"since); `pldmm lake verify` lists it; if the change is yours, redo "
                    f"{art.manifest['inputs'].get('stage')} with --force"
                )
        self.read[ref] = art.digest

    def upstream_digests(self, stage: str) -> dict[str, str]:
        """``"kind/key"`` -> digest of every upstream artifact of ``stage`` (its manifest's
        ``upstream_manifests``)."""
        out = {}
        for up in self.keys[stage].inputs.get("upstream", {}):
            art = self.upstream(up)
            out[f"{art.kind}/{art.key}"] = art.digest
        return out


@contextlib.contextmanager
def shelf(
    ctx: StageContext, stage: str, what: dict[str, Any], made_of: Sequence[str]
) -> Iterator[WorkArea]:
    """Finished units of ``stage`` that outlive its commit (:meth:`pldmm.lake.store.Lake.units`),
    held under the shelf's lease while the caller fills it.

    The shelf is named by what decides its units: the stage's version, libraries and family
    (from its key's inputs), ``what`` (the settings that matter, as the caller picks them) and
    the manifest digests of the artifacts ``made_of`` (a rebuilt model is another shelf, even
    under its old key). So another key of the stage that shares those, a run that adds a
    method or grows its repeats, reuses the units; ``--force`` on the stage empties the
    shelves it uses once and redoes them. The shelf names the stage's key as a user, so
    ``lake publish --work`` of the key unfinished publishes the shelf with it."""
    k = ctx.keys[stage]
    identity = {
        **{f: k.inputs[f] for f in ("stage_version", "schema_version", "libraries", "family")},
        **what,
        "made_of": {s: ctx.upstream(s).digest for s in sorted(made_of)},
    }
    name = hashlib.sha256(canonical_json(identity).encode()).hexdigest()[:KEY_LENGTH]
    with ctx.lake.unit_lease(k.kind, name, on_wait=ctx.reporter.log):
        area = ctx.lake.units(k.kind, name)
        if stage in ctx.forced and name not in ctx.renewed:  # --force: redo, not reuse
            remove_tree(area.path)
            area = ctx.lake.units(k.kind, name)
            ctx.renewed.add(name)
        ctx.reused |= holds_units(area.path)
        area.add_user(k.key)  # publishing this key unfinished carries the shelf along
        yield area


@dataclass(frozen=True)
class StageOutcome:
    stage: str
    key: str
    cached: bool
    seconds: float
    # False: missing, but every stage that reads it is cached, so it did not run
    # (pldmm.engine.runner.run_pipeline; a lake restored from a lean published one)
    needed: bool = True


def task_ids(tasks: TaskSet) -> list[tuple[str, str, dict]]:
    """``(task_id, split, params)`` of every train and test task, in order."""
    out = [(f"train-{i:02d}", "train", dict(t)) for i, t in enumerate(tasks.train)]
    out += [(f"test-{i:02d}", "test", dict(t)) for i, t in enumerate(tasks.test)]
    return out


def seed_for(base: int, *salt: int) -> int:
    return int(np.random.SeedSequence([base, *salt]).generate_state(1)[0])


def dataset_tasks(ctx: StageContext, split: str, source: str = "collect") -> list[dict]:
    """The task entries (task_id, split, params, ...) of ``split`` in the tasks.json of the
    dataset that stage ``source`` collected."""
    art = ctx.upstream(source)
    tasks = json.loads(art.file("tasks.json").read_text())["tasks"]
    return [t for t in tasks if t["split"] == split]


def load_split(
    ctx: StageContext, split: str, source: str = "collect"
) -> list[tuple[dict, Transitions]]:
    """``(task entry, validated Transitions)`` of every task of ``split`` in the dataset that
    stage ``source`` collected."""
    path = ctx.upstream(source).path
    out = []
    for t in dataset_tasks(ctx, split, source):
        cols, _ = read_task(path, t["task_id"])
        try:
            out.append((t, Transitions(**cols).validate()))
        except DataError as e:
            raise DataError(f"task {t['task_id']!r}: {e}") from None
    if not out:
        raise DataError(f"the dataset has no {split} tasks")
    return out


def task_vector(family: TaskFamily, params: dict) -> np.ndarray:
    """A task's parameters as a float32 vector in the family's parameter order."""
    return np.array([float(params[p]) for p in family.params], np.float32)


def action_dim(space: gym.Space) -> int:
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    return int(np.prod(space.shape or ()))


def load_model(
    ctx: StageContext, stage: str = "train"
) -> tuple[TaskInference[Any, Any], nn.Module]:
    """The method of ``stage`` (``train``, or ``oracle``) and the model it trained, in eval mode,
    on the pipeline's device."""
    method = ctx.spec.model_stage(stage).method
    return method, model_from_artifact(ctx.upstream(stage), method).to(ctx.device)


def model_from_artifact(art: Artifact, method: TaskInference[Any, Any]) -> nn.Module:
    """The model that ``method`` trained, stored in ``art`` (``model.json`` + ``model.pt``),
    in eval mode."""
    info = json.loads(art.file("model.json").read_text())
    model = method.restore(info["obs_dim"], info["action_dim"], info["discrete"], info["config"])
    model.load_state_dict(load_pt(art.file("model.pt")))
    return model.eval()


def load_personalized(
    ctx: StageContext, stage: str = "adapt", refined: bool = True
) -> dict[str, Personalized]:
    """The personalized model of every test task, from ``stage``'s adapted artifact: with the
    stored (refined) latents, or with the encoder's when ``refined`` is false (the same when
    ``[adapt] refine_steps = 0``). Models and latents are on the pipeline's device."""
    method, model = load_model(ctx, ctx.spec.adapted_from(stage))
    stored = load_pt(ctx.upstream(stage).file("latents.pt"))  # CPU tensors (the lake's)
    adapted = {tid: {k: t.to(ctx.device) for k, t in v.items()} for tid, v in stored.items()}
    if not refined:
        adapted = {tid: {**v, "z": v["z_encoder"]} for tid, v in adapted.items()}
    return {tid: method.personalize(model, v) for tid, v in adapted.items()}
