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
* **Unfinished stages travel as their resumable state** when asked (:func:`publish_work`): the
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
from functools import partial
from pathlib import Path

from .durable import (
    TMP,
    TRASH,
    fsync_path,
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
from .work import copy_complete, entry_bytes, holds_units, holds_work, is_marker, shelf_users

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


WORK, UNITS = "_work", "_units"  # an unfinished key's state; the shelves of finished units


def _area_folder(lake: Lake, area: str, kind: str) -> Path:
    """``lake``'s ``<area>/<kind>`` folder (``_work`` or ``_units``), refused if it or
    ``<area>`` is a symlink (a published lake comes from a clone: what it links to is not the
    lake's)."""
    for folder in (lake.root / area, lake.root / area / kind):
        if folder.is_symlink():
            raise LakeError(f"{folder} is a symlink; a lake's work folders are plain folders")
    return lake.root / area / kind


def _put_complete(
    src: Path,
    folder: Path,
    name: str,
    replace: bool,
    wanted=lambda: True,
    keep: Callable[[Path, str, str], bool] | None = None,
    holds: Callable[[Path], bool] = holds_work,
) -> int:
    """Copy the complete entries of the work folder ``src`` (those ``keep`` keeps, all by
    default) into ``folder/name`` (a key's ``_work`` folder or a shelf) through a temporary
    folder and one rename (the previous state, if ``replace``, goes to the trash first); 0
    when the copy ``holds`` nothing, or ``wanted()`` says no after it (and nothing is
    written). A folder that ``holds`` nothing counts as absent."""
    folder.mkdir(parents=True, exist_ok=True)
    final, tmp = folder / name, folder / unique_name(TMP, name)
    tmp.mkdir()
    try:
        size = copy_complete(src, tmp, keep)
        if size == 0 or not holds(tmp) or not wanted():
            remove_tree(tmp)
            return 0
        fsync_tree(tmp)
        if final.is_symlink():  # not a key's folder: never followed
            final.unlink()
        elif final.exists() and not holds(final):  # an empty one holds nothing to keep
            remove_tree(final)
        if final.exists():
            if not replace:
                remove_tree(tmp)
                return 0
            trash = folder / unique_name(TRASH, name)
            os.rename(final, trash)
            os.rename(tmp, final)
            remove_tree(trash)
        else:
            os.rename(tmp, final)
        fsync_path(folder)
    except BaseException:
        remove_tree(tmp)
        raise
    return size


def _put_area(
    src: Lake,
    dst: Lake,
    area: str,
    kind: str,
    name: str,
    replace: bool,
    wanted=lambda: True,
    keep: Callable[[Path, str, str], bool] | None = None,
) -> list[Copied]:
    """:func:`_put_complete` of ``src``'s ``<area>/<kind>/<name>`` into ``dst``'s, under
    ``dst``'s lease of it (not ``src``'s: its writer may be running, and is only read), so
    ``wanted`` is asked under that lease; the entry of what was copied, if anything."""
    work = area == WORK
    with (dst.lease if work else dst.unit_lease)(kind, name):
        size = _put_complete(
            src.root / area / kind / name,
            _area_folder(dst, area, kind),
            name,
            replace,
            wanted,
            keep,
            holds_work if work else holds_units,
        )
    return [Copied(kind, name, "work" if work else "units", size)] if size else []


def _absent(lake: Lake, kind: str, key: str) -> bool:
    return not lake.exists(kind, key)


def _shelf_entries(users: set[str], max_bytes: int) -> Callable[[Path, str, str], bool]:
    """What of a shelf a publish copies: the markers of the ``users`` being published
    unfinished (so the published shelf goes once they are published, not when every key
    that ever shared it is), and the units up to ``max_bytes`` (the size rule of the
    artifacts: HalfCheetah's per-step error files are left out, and redone on resume)."""

    def keep(root: Path, name: str, kind: str) -> bool:
        if is_marker(name):
            return name.split("/", 1)[1] in users
        return entry_bytes(root, name, kind) <= max_bytes

    return keep


def _listed(lake: Lake, area: str) -> list[tuple[str, str]]:
    """``(kind, name)`` of every key-named folder under ``lake``'s ``<area>/<kind>/``
    (symlinks, stray files and other names are not listed)."""
    out: list[tuple[str, str]] = []
    if (lake.root / area).is_symlink():
        return out
    for kind in KINDS:
        folder = lake.root / area / kind
        if folder.is_dir() and not folder.is_symlink():
            out += [
                (kind, p.name)
                for p in sorted(folder.iterdir())
                if KEY.fullmatch(p.name) and p.is_dir() and not p.is_symlink()
            ]
    return out


def published_work(lake: Lake) -> list[tuple[str, str]]:
    """``(kind, key)`` of every key folder under ``lake``'s ``_work/``."""
    return _listed(lake, WORK)


def shelves(lake: Lake) -> dict[tuple[str, str], list[str]]:
    """``(kind, identity)`` of every shelf of finished units under ``lake``'s ``_units/``
    that holds units, with the keys it names as its users (:func:`~pldmm.lake.work.shelf_users`)."""
    return {
        (kind, name): shelf_users(path)
        for kind, name in _listed(lake, UNITS)
        if holds_units(path := lake.root / UNITS / kind / name)
    }


def publish_work(
    src: Lake, dst: Lake, refs: Iterable[tuple[str, str]], max_unit_bytes: int = MAX_FILE_BYTES
) -> list[Copied]:
    """Copy the resumable state of the unfinished stages ``refs`` (``(kind, key)`` that
    ``src`` does not hold) into the published lake ``dst``, replacing what an earlier publish
    left of them: each key's checkpoints and units under ``_work``, and the shelves under
    ``_units`` that name the key as a user (its stage's finished units that outlive a commit:
    evaluate's episodes, PPO's runs; units over ``max_unit_bytes`` stay out, as the size rule
    leaves an artifact's bulky files out). Then remove the published work and shelves that no
    unfinished key of ``dst`` uses. ``src``'s writers may be running: only complete entries
    are copied."""
    if not is_published(dst):
        raise LakeError(f"{dst.root} is not a published lake (open it with open_published)")
    pending = [
        (kind, key)
        for kind, key in dict.fromkeys(refs)
        if not (src.exists(kind, key) or dst.exists(kind, key))
    ]
    users: dict[tuple[str, str], list[str]] = {}  # (kind, key) -> the shelves it filled
    for (kind, name), keys in shelves(src).items():
        for key in keys:
            users.setdefault((kind, key), []).append(name)
    out: list[Copied] = []
    copied: set[tuple[str, str]] = set()
    for kind, key in pending:
        wanted = partial(_absent, src, kind, key)  # asked after the copy: committed meanwhile?
        if src.has_work(kind, key):
            out += _put_area(src, dst, WORK, kind, key, replace=True, wanted=wanted)
        mine = {k for c, k in pending if c == kind}
        for name in users.get((kind, key), []):
            if (kind, name) not in copied:
                keep = _shelf_entries(mine, max_unit_bytes)
                got = _put_area(src, dst, UNITS, kind, name, True, wanted, keep)
                copied |= {(kind, name)} if got else set()
                out += got
    prune_work(dst)
    return out


def prune_work(dst: Lake) -> None:
    """Remove the published work of every key whose artifact the published lake ``dst`` now
    holds (stale: the stage finished and was published since), and every published shelf
    that holds no unit or none of whose users is unfinished."""
    for kind, key in published_work(dst):
        if dst.exists(kind, key):
            with dst.lease(kind, key):
                remove_tree(dst.root / WORK / kind / key)
    for kind, name in _listed(dst, UNITS):
        shelf = dst.root / UNITS / kind / name
        if not holds_units(shelf) or all(dst.exists(kind, k) for k in shelf_users(shelf)):
            with dst.unit_lease(kind, name):
                remove_tree(shelf)


def restore_work(
    src: Lake, dst: Lake, refs: Iterable[tuple[str, str]] | None = None
) -> list[Copied]:
    """Copy the published resumable state of unfinished stages (all, or those of ``refs``)
    from ``src`` into the working lake ``dst``, where the next run of their stage resumes from
    it: each key's work, and the shelves of finished units its stage filled. A key ``dst``
    holds, or has work of its own for (a shelf that holds units there), is left as it is
    ("present")."""
    if is_published(dst):
        raise LakeError(f"{dst.root} is a published lake: restore into a working lake")
    wanted = None if refs is None else set(refs)

    def pending(kind: str, key: str) -> bool:
        return (wanted is None or (kind, key) in wanted) and not src.exists(kind, key)
        # (work of a key published since is stale)

    out: list[Copied] = []
    for kind, key in published_work(src):
        if not pending(kind, key):
            continue
        if dst.exists(kind, key) or dst.has_work(kind, key):
            out.append(Copied(kind, key, "present", 0))
        else:  # asked again under the lease: a run there may commit the key meanwhile
            out += _put_area(src, dst, WORK, kind, key, False, partial(_absent, dst, kind, key))
    for (kind, name), keys in shelves(src).items():
        if not any(pending(kind, key) and not dst.exists(kind, key) for key in keys):
            continue
        if holds_units(dst.root / UNITS / kind / name):
            out.append(Copied(kind, name, "present", 0))
        else:
            out += _put_area(src, dst, UNITS, kind, name, replace=False)
    return out
