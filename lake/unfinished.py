"""Unfinished stages in a published lake: their resumable state, carried by
``lake publish --work`` and brought back by ``lake restore`` (docs/lake.md, "A run under way
travels too").

One concept, one module: what a stage that has not finished leaves for the next machine, and
the rules for carrying it. Two areas of a lake hold it: a key's ``_work/<kind>/<key>/``
(checkpoints, per-task units: :mod:`pldmm.lake.work`) and the shelves of finished units
``_units/<kind>/<identity>/`` that name the key as a user (evaluate's episodes, PPO's runs:
:meth:`~pldmm.lake.work.WorkArea.add_user`). Only complete entries are copied, each re-hashed
against its seal or pointer, in both directions (a published lake is untrusted: symlinks and
entries whose bytes no longer match are skipped); a shelf carries only the markers of the keys
published unfinished, and units within the size rule of the artifacts. A key's published work
goes once its artifact is published, a shelf once all its users are (:func:`prune_work`).
The artifacts themselves are :mod:`pldmm.lake.publish`'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path

from .durable import TMP, TRASH, fsync_path, fsync_tree, remove_tree, unique_name
from .errors import LakeError
from .names import KEY
from .publish import MAX_FILE_BYTES, Copied, is_published
from .store import KINDS, Lake
from .work import copy_complete, entry_bytes, holds_units, holds_work, is_marker, shelf_users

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
    keep_of = {  # per kind: what of a shelf goes in (the markers of that kind's pending keys)
        kind: _shelf_entries({k for c, k in pending if c == kind}, max_unit_bytes)
        for kind in {c for c, _ in pending}
    }
    out: list[Copied] = []
    copied: set[tuple[str, str]] = set()
    for kind, key in pending:
        wanted = partial(_absent, src, kind, key)  # asked after the copy: committed meanwhile?
        if src.has_work(kind, key):
            out += _put_area(src, dst, WORK, kind, key, replace=True, wanted=wanted)
        for name in users.get((kind, key), []):
            if (kind, name) not in copied:
                got = _put_area(src, dst, UNITS, kind, name, True, wanted, keep_of[kind])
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
