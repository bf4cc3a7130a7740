"""Published lakes: the evidence a repository keeps, and the way back to a working lake.

A *published* lake (``results/`` in the repository) holds copies of a working lake's
artifacts under the same kinds and keys, with the same manifests, so every digest, every
upstream reference and ``pldmm lake verify`` mean what they mean in the lake they came from.
It differs in two ways:

* **Bulky payloads are left out by a declared rule** (:class:`PublishRule`): a file is kept
  when the report reads it (:data:`ALWAYS`: JSON documents, the latents ``latents.pt``), or
  when it is at most ``max_file_bytes`` (2 MiB by default: small models, small datasets and
  CartPole's per-step error arrays stay, so that a later stage on another machine can reuse
  them). Every other file is listed in the manifest's ``published.left_out``; its entry in
  ``files`` keeps its size and sha256, so the manifest's digest is the source's. ``verify``
  reports such files as *not published*, never as corrupt. What the report needs of a file
  left out goes into the published note instead, derived by the caller (``derive``: the
  evaluate artifacts' §5.3 readings, computed from the per-step errors that HalfCheetah's
  1000-step episodes make ~13 MB per task and model).
* **No path of the publishing machine goes in**: an absolute path in a manifest's
  ``provenance.command`` (the lake, a pipeline file) is written relative to the folder that
  holds the published lake, the repository (:func:`portable_command`). Provenance is not part
  of an artifact's identity, so its digest is unchanged.
* **Unfinished stages travel as their resumable state** when asked
  (:func:`pldmm.lake.unfinished.publish_work`): the
  complete checkpoints and units under ``_work/<kind>/<key>/`` of a key that is not committed
  yet, each re-hashed against its pointer or seal (:meth:`~pldmm.lake.work.WorkArea.copy_complete`),
  so a long stage killed by the end of a session resumes on the next machine, with the
  shelves of finished units (``_units/<kind>/<identity>/``) that name the key as a user
  (evaluate's episodes, PPO's runs: :meth:`~pldmm.lake.work.WorkArea.add_user`). A key's
  published work goes once its artifact is published, and a shelf once all its users are.
* **No stage runs on it**: its marker says ``"published": true`` and the pipelines refuse it
  (a stage would find a dataset without its transitions). :func:`restore` copies its
  *complete* artifacts into a working lake, where a rerun of the same pipelines or sweep finds
  them cached and does only what is missing.

The lake layer knows nothing of stages: which artifacts to publish (a pipeline's, a sweep's,
and everything upstream of them) is decided by the caller; :func:`closure` adds the upstream
artifacts that a manifest names.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shlex
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from .durable import (
    TMP,
    fsync_tree,
    remove_tree,
    sha256_file,
    unique_name,
    write_bytes,
)
from .errors import LakeError, MissingArtifactError
from .names import KEY, inside
from .store import KINDS, MANIFEST, MARKER, SCHEMA_VERSION, Artifact, Lake
from .store import not_published as left_out

ALWAYS = ("*.json", "latents.pt")  # what the report reads (errors/*.npz: see PublishRule)
MAX_FILE_BYTES = 2 * 1024 * 1024
BUDGET_BYTES = 100 * 1024 * 1024  # the whole of results/ (tests/test_publish.py enforces it)


@dataclass(frozen=True)
class PublishRule:
    """Which files of an artifact a published lake holds (module doc)."""

    max_file_bytes: int = MAX_FILE_BYTES
    always: tuple[str, ...] = ALWAYS

    def keeps(self, name: str, entry: dict) -> bool:
        if any(fnmatch.fnmatchcase(name, pattern) for pattern in self.always):
            return True
        return int(entry.get("bytes", 0)) <= self.max_file_bytes

    def to_dict(self) -> dict:
        return {"max_file_bytes": self.max_file_bytes, "always": list(self.always)}


def is_published(lake: Lake) -> bool:
    """Whether ``lake`` is a published lake (its marker says so)."""
    return bool(getattr(lake, "published", False))


def open_published(root) -> Lake:
    """The published lake at ``root``; a missing or empty folder becomes one. A working lake
    with artifacts is refused (publishing into it would leave partial artifacts where stages
    read)."""
    lake = Lake(root)
    if not is_published(lake):
        if lake.list(fetch=False):
            raise LakeError(
                f"{str(root)!r} is a working lake, not a published one; publish into a new "
                "folder (or into results/), or copy whole artifacts with `pldmm lake restore`"
            )
        doc = {"schema_version": SCHEMA_VERSION, "published": True}
        write_bytes(lake.root / MARKER, (json.dumps(doc) + "\n").encode())
        lake.published = True
    return lake


def closure(lake: Lake, artifacts: Iterable[Artifact]) -> list[Artifact]:
    """``artifacts`` and every artifact upstream of them that ``lake`` holds, upstream first."""
    seen: dict[str, Artifact] = {}
    order: list[Artifact] = []

    def visit(a: Artifact) -> None:
        ref = f"{a.kind}/{a.key}"
        if ref in seen:
            return
        seen[ref] = a
        for up in sorted(a.manifest.get("upstream_manifests", {})):
            kind, _, key = up.partition("/")
            if kind not in KINDS or not KEY.fullmatch(key):
                raise LakeError(f"{ref}: bad upstream reference {up!r}")
            try:
                visit(lake.get(kind, key))
            except MissingArtifactError:
                continue  # made from an artifact this lake no longer holds: publish the rest
        order.append(a)

    for a in artifacts:
        visit(a)
    return order


@dataclass(frozen=True)
class Copied:
    """What :func:`publish` or :func:`restore` did with one artifact."""

    kind: str
    key: str
    # "copied" | "present" | "skipped" | "work" (an unfinished stage's state; key: its key)
    # | "units" (a shelf of finished units an unfinished stage filled; key: its identity)
    status: str
    bytes: int
    left_out: tuple[str, ...] = ()
    why: str = ""


def portable_command(command: str, base: Path) -> str:
    """``command`` with every absolute path argument (``/x/y`` or ``--opt=/x/y``) written
    relative to ``base``; a path outside ``base`` keeps only its last part."""

    def portable(arg: str) -> str:
        opt, eq, value = arg.partition("=") if arg.startswith("-") else ("", "", arg)
        if not os.path.isabs(value):
            return arg
        path, root = Path(value), base.resolve()
        rel = os.path.relpath(path, root) if path.is_relative_to(root) else path.name
        return f"{opt}{eq}{rel}"

    try:
        args = shlex.split(command)
    except ValueError:  # not a shell line: leave it as it was recorded
        return command
    return shlex.join(portable(a) for a in args)


def _portable(manifest: dict, base: Path) -> dict:
    prov = manifest.get("provenance")
    if isinstance(prov, dict) and isinstance(prov.get("command"), str):
        return {
            **manifest,
            "provenance": {**prov, "command": portable_command(prov["command"], base)},
        }
    return manifest


def _copy(
    src: Artifact,
    dst: Lake,
    keep,
    note: dict | None,
    whole: bool = False,
    derive: Callable[[Artifact], dict] | None = None,
) -> Copied:
    """Copy ``src`` into ``dst`` under its own kind and key: the files ``keep`` accepts, each
    re-hashed against the manifest while copied, then the manifest, then one rename (the
    commit protocol of :class:`~pldmm.lake.store.Lake`). ``derive(src)`` adds its fields to
    the published note (only for an artifact that is copied)."""
    final = dst.path(src.kind, src.key)
    with dst.lease(src.kind, src.key):
        if dst.exists(src.kind, src.key):
            held = dst.get(src.kind, src.key)
            if held.digest != src.digest:
                raise LakeError(
                    f"{src.kind}/{src.key} is already in {dst.root} as a different artifact "
                    "(another manifest under the same key); nothing was copied"
                )
            return Copied(src.kind, src.key, "present", 0, tuple(left_out(held.manifest)))
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / unique_name(TMP, src.key)
        tmp.mkdir()
        try:
            out, size = [], 0
            for name, entry in sorted(src.manifest["files"].items()):
                source = inside(src.path, name)
                if whole and not source.is_file():
                    raise LakeError(f"{src.kind}/{src.key}/{name} vanished while it was copied")
                if not source.is_file() or not keep(name, entry):
                    out.append(name)
                    continue
                target = inside(tmp, name)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source, target)
                if sha256_file(target) != entry["sha256"]:
                    raise LakeError(f"{src.kind}/{src.key}/{name} changed while it was copied")
                size += entry["bytes"]
            manifest = dict(src.manifest)
            if note is not None:  # into a published lake: no path of this machine
                manifest = _portable(manifest, dst.root.parent)
                note = {**note, **(derive(src) if derive is not None else {})}
            manifest.pop("published", None)
            if out:
                manifest["published"] = {"left_out": out, **(note or {})}
            elif note:
                manifest["published"] = {"left_out": [], **note}
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
            fsync_tree(tmp)
            dst._publish(src.kind, src.key, tmp, replace=False)
        except BaseException:
            remove_tree(tmp)
            raise
    return Copied(src.kind, src.key, "copied", size, tuple(out))


def publish(
    src: Lake,
    dst: Lake,
    artifacts: Iterable[Artifact],
    rule: PublishRule | Callable[[Artifact], PublishRule] | None = None,
    derive: Callable[[Artifact], dict] | None = None,
) -> list[Copied]:
    """Copy ``artifacts`` and everything upstream of them from ``src`` into the published
    lake ``dst`` (:func:`open_published`) under ``rule`` (one for all, or one per artifact);
    each source artifact is read with :meth:`Lake.get` (its files checked first).
    ``derive(artifact)`` gives fields for the published note of each artifact copied (what a
    reader needs of the files left out)."""
    if not is_published(dst):
        raise LakeError(f"{dst.root} is not a published lake (open it with open_published)")
    if callable(rule):
        rule_of = rule
    else:
        fixed = rule or PublishRule()

        def rule_of(_: Artifact) -> PublishRule:
            return fixed

    at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    found = closure(src, [src.get(a.kind, a.key) for a in artifacts])
    out = []
    for a in found:
        r = rule_of(a)
        out.append(_copy(a, dst, r.keeps, {"rule": r.to_dict(), "at": at}, derive=derive))
    return out


def restore(src: Lake, dst: Lake, artifacts: Iterable[Artifact] | None = None) -> list[Copied]:
    """Copy the complete artifacts of the published lake ``src`` (all, or ``artifacts`` and
    their upstream) into the working lake ``dst``; a partial one (payload left out) is
    skipped, and the stage that made it will make it again where it is needed."""
    if is_published(dst):
        raise LakeError(f"{dst.root} is a published lake: restore into a working lake")
    chosen = src.list() if artifacts is None else closure(src, artifacts)
    out = []
    for a in chosen:
        art = src.get(a.kind, a.key)
        if missing := left_out(art.manifest):
            out.append(
                Copied(a.kind, a.key, "skipped", 0, tuple(missing), "its payload was not published")
            )
            continue
        copied = _copy(art, dst, lambda name, entry: True, None, whole=True)
        out.append(copied)
    return out
