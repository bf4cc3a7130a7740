"""Resumable state of an unfinished stage: per-task units of work and checkpoints.

Both live under ``_work/<kind>/<key>/`` of the key being built, which only the holder of the
key's lease writes (:mod:`pldmm.lake.lease`); the folder goes when the artifact is committed.

* A **unit** (one task's data, say) is written once: into a unique temporary folder, sealed by
  ``_unit.json`` (every file's size and sha256), fsynced and renamed into place. A unit that is
  there is complete; one whose files no longer match its seal is removed and redone.
* A **file unit** (one piece of an evaluation, say) is one file: its seal ``<name>.seal``
  (size and sha256) is written first, then the file is renamed into place; a file without a
  matching seal is removed and recomputed.
* A **checkpoint** is replaced again and again, so it is two steps: the state goes to a new
  file ``<name>.<nonce>.pt`` (fsynced), then the pointer ``<name>.json`` (file, bytes, sha256)
  is replaced atomically, then the previous file is deleted. A kill at any point leaves the
  pointer on a complete, hashed checkpoint (or on none yet).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from .durable import (
    TMP,
    file_entry,
    fsync_path,
    fsync_tree,
    remove_tree,
    sha256_file,
    unique_name,
    write_bytes,
)
from .errors import LakeError
from .limits import check_count, loads_json
from .names import KEY, check_file_name, inside
from .tensors import load_pt, save_pt

UNIT_SEAL = "_unit.json"
SEAL_BYTES = 4096  # a file unit's seal ({"bytes", "sha256"}) is far smaller
# a shelf's (``_units/<kind>/<identity>/``) file units ``_for/<key>``: the keys whose stages
# filled it, so that an unfinished stage's shelved units travel with its published work
USERS = "_for"


def holds_work(folder: Path) -> bool:
    """Whether ``folder`` holds finished units or a checkpoint (temporary entries aside)."""
    return folder.is_dir() and any(not p.name.startswith(".") for p in folder.iterdir())


def holds_units(folder: Path) -> bool:
    """Whether the shelf ``folder`` holds a finished unit: a sealed entry other than its
    users' markers (an empty task folder, a temporary entry or a marker alone is none)."""
    return any(not is_marker(name) for name, _ in _complete_entries(folder))


def entry_bytes(root: Path, name: str, kind: str) -> int:
    """The bytes of the complete entry ``name`` of the work folder ``root`` (kind as
    :func:`copy_complete` names it): a file unit's file, a unit's files, a checkpoint's
    file; symlinks are not followed (they are never copied either)."""
    if kind == "unit":
        folder = inside(root, name)
        return sum(p.lstat().st_size for p in folder.rglob("*") if not p.is_dir())
    if kind == "checkpoint":
        pointer = loads_json((root / f"{name}.json").read_bytes(), name)
        return int(pointer["bytes"]) if isinstance(pointer, dict) else 0
    return (root / name).lstat().st_size


def is_marker(name: str) -> bool:
    """Whether the entry ``name`` of a shelf is a user's marker (``_for/<key>``)."""
    return name.startswith(f"{USERS}/")


def shelf_users(folder: Path) -> list[str]:
    """The keys that the shelf ``folder`` names as its users (:meth:`WorkArea.add_user`):
    sealed markers only; symlinks and other names are not followed or listed (the shelf may
    come from a published lake, which is untrusted). The folder is only read."""
    users = folder / USERS
    if folder.is_symlink() or users.is_symlink() or not users.is_dir():
        return []
    return [
        p.name
        for p in sorted(users.iterdir())
        if KEY.fullmatch(p.name)
        and not p.is_symlink()
        and not p.with_name(p.name + ".seal").is_symlink()
        and WorkArea.ready_at(p)
    ]


class WorkArea:
    """The scratch folder of one key (see the module doc)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)

    # ----- units ------------------------------------------------------------------------
    def unit(self, name: str) -> Path | None:
        """The folder of a complete unit ``name``, or None (a damaged one is removed)."""
        folder = self.path / check_file_name(name)
        seal = folder / UNIT_SEAL
        if not seal.is_file():
            return None
        try:
            files = json.loads(seal.read_text())["files"]
            ok = all(file_entry(inside(folder, f)) == entry for f, entry in files.items()) and {
                str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()
            } == {
                *files,
                UNIT_SEAL,
            }
        except (OSError, ValueError, KeyError, TypeError, LakeError):
            ok = False
        if not ok:
            remove_tree(folder)
            return None
        return folder

    @contextlib.contextmanager
    def write_unit(self, name: str) -> Iterator[Path]:
        """Yield a fresh temporary folder; on success seal it and rename it to ``name``."""
        final = self.path / check_file_name(name)
        tmp = self.path / unique_name(TMP, name.replace("/", "_"))
        tmp.mkdir()
        try:
            yield tmp
            files = {
                str(p.relative_to(tmp)): file_entry(p)
                for p in sorted(tmp.rglob("*"))
                if p.is_file()
            }
            (tmp / UNIT_SEAL).write_text(json.dumps({"files": files}, sort_keys=True))
            fsync_tree(tmp)
            final.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(tmp, final)
            except OSError:
                if self.unit(name) is None:
                    raise
                remove_tree(tmp)  # a complete unit is already there: keep it
            fsync_path(final.parent)
        except BaseException:
            remove_tree(tmp)
            raise

    # ----- file units -------------------------------------------------------------------
    def file_unit(self, name: str, write: Callable[[Path], object]) -> Path:
        """The unit file ``name``: the sealed one if it is there, else ``write(tmp)`` makes it
        (:meth:`put_file_unit`)."""
        return self.ready_file_unit(name) or self.put_file_unit(name, write)

    def ready_file_unit(self, name: str) -> Path | None:
        """The unit file ``name`` if it is there and matches its seal (else None)."""
        path = self.path / check_file_name(name)
        return path if self.ready_at(path) else None

    @staticmethod
    def ready_at(path: Path) -> bool:
        """Whether the unit file ``path`` is there and matches its seal."""
        seal = path.with_name(path.name + ".seal")
        if path.is_file() and seal.is_file():
            try:  # a seal is ~100 bytes: a bigger one (an untrusted lake's) is not read
                if seal.stat().st_size > SEAL_BYTES:
                    return False
                entry = loads_json(seal.read_bytes(), seal.name)
                if not isinstance(entry, dict) or entry.get("bytes") != path.stat().st_size:
                    return False  # the size first: no file of the wrong size is hashed
                return bool(entry == file_entry(path))
            except (OSError, ValueError, LakeError):
                pass
        return False

    def add_user(self, key: str) -> None:
        """Name the key ``key`` as a user of this shelf (a sealed marker ``_for/<key>``), so
        that publishing ``key``'s unfinished stage carries the shelf along
        (:func:`pldmm.lake.unfinished.publish_work`)."""
        if not KEY.fullmatch(key):
            raise LakeError(f"bad key {key!r}")
        self.file_unit(f"{USERS}/{key}", lambda p: p.write_bytes(b""))

    def put_file_unit(self, name: str, write: Callable[[Path], object]) -> Path:
        """``write(tmp)`` into a unique temporary file, fsync, seal, rename to ``name``."""
        path = self.path / check_file_name(name)
        seal = path.with_name(path.name + ".seal")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(unique_name(TMP, path.name))
        try:
            write(tmp)
            fsync_path(tmp)
            write_bytes(seal, json.dumps(file_entry(tmp)).encode())
            os.rename(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_path(path.parent)
        return path

    # ----- sharing ----------------------------------------------------------------------
    def copy_complete(self, dest: Path) -> int:
        """Copy every complete entry of this area into the empty folder ``dest``: each sealed
        unit, each sealed file unit, and each checkpoint with the file its pointer names, every
        copy re-hashed against its seal or pointer. Temporary entries, symlinks, unsealed or
        damaged entries and anything else are skipped: they are work to redo, not to share.
        ``self`` is only read (its writer may be running: a checkpoint replaced mid-copy no
        longer matches its pointer and is skipped). Returns the bytes copied.

        Publishing and restoring unfinished stages (:mod:`pldmm.lake.publish`) use it in both
        directions, so what comes from a published lake passes the same checks."""
        return copy_complete(self.path, dest)

    # ----- checkpoints ------------------------------------------------------------------
    def _pointer(self, name: str) -> Path:
        return self.path / f"{check_file_name(name)}.json"

    def load_checkpoint(self, name: str, map_location="cpu"):
        """The last checkpoint saved under ``name`` (hash checked), or None."""
        pointer = self._pointer(name)
        if not pointer.is_file():
            return None
        try:
            doc = json.loads(pointer.read_text())
            path = inside(self.path, doc["file"])
            if path.stat().st_size != doc["bytes"] or sha256_file(path) != doc["sha256"]:
                raise LakeError("hash mismatch")
        except (OSError, ValueError, KeyError, TypeError, LakeError):
            pointer.unlink(missing_ok=True)  # damaged: start over rather than resume from it
            return None
        return load_pt(path, map_location)

    def save_checkpoint(self, name: str, state) -> None:
        """Save ``state`` as the checkpoint ``name`` (see the module doc for the two steps)."""
        pointer = self._pointer(name)
        file = f"{name}.{uuid.uuid4().hex[:12]}.pt"
        path = self.path / file
        try:  # a full disk mid-save leaves no partial checkpoint file behind
            save_pt(state, path)
            write_bytes(pointer, json.dumps({"file": file, **file_entry(path)}).encode())
        except BaseException as e:
            path.unlink(missing_ok=True)
            if isinstance(e, RuntimeError) and isinstance(e.__context__, OSError):
                raise e.__context__ from None  # torch's writer hides the full disk behind it
            raise
        for stale in self.path.glob(f"{name}.*.pt"):  # the previous checkpoint, and leftovers
            if stale.name != file:
                stale.unlink(missing_ok=True)


# ----- copying complete entries (WorkArea.copy_complete) ------------------------------------
def copy_complete(
    root: Path, dest: Path, keep: Callable[[Path, str, str], bool] | None = None
) -> int:
    """:meth:`WorkArea.copy_complete` of the work folder ``root``, which it neither makes nor
    changes (it may be gone: then nothing is copied); with ``keep``, only the entries for
    which ``keep(root, name, kind)`` is true (kind: "unit", "file" or "checkpoint")."""
    size = 0
    for rel, kind in _complete_entries(root):
        if keep is not None and not keep(root, rel, kind):
            continue
        try:
            size += _COPY[kind](root, rel, dest)
        except (OSError, ValueError, KeyError, TypeError, LakeError):
            continue  # changed or damaged while read: not shared
    return size


def _complete_entries(root: Path) -> Iterator[tuple[str, str]]:
    """``(name, "unit" | "file" | "checkpoint")`` of every entry under ``root`` that has its
    seal or pointer; temporary entries and symlinks are neither listed nor followed."""
    if root.is_symlink() or not root.is_dir():
        return
    for dirpath, dirnames, filenames in os.walk(root):  # symlinked folders are not descended
        here = Path(dirpath)
        rel = here.relative_to(root)
        if here != root and UNIT_SEAL in filenames:
            dirnames.clear()
            yield rel.as_posix(), "unit"
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        names = set(filenames)
        for f in sorted(names):
            if f.startswith(".") or (here / f).is_symlink():
                continue
            name = (rel / f).as_posix()
            if f.endswith(".seal") and f.removesuffix(".seal") in names:
                yield name.removesuffix(".seal"), "file"
            elif f.endswith(".json") and f"{f}.seal" not in names:
                yield name.removesuffix(".json"), "checkpoint"


def _copy_checked(source: Path, target: Path, entry: dict) -> int:
    """Copy the plain file ``source`` to ``target`` and check the copy against ``entry``."""
    if source.is_symlink() or not source.is_file():
        raise LakeError(f"{source.name}: not a plain file")
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        shutil.copyfile(source, target)
        if file_entry(target) != {"bytes": entry["bytes"], "sha256": entry["sha256"]}:
            raise LakeError(f"{source.name} does not match its seal")
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    return int(entry["bytes"])


def _read_seal(root: Path, name: str) -> tuple[bytes, Any]:
    """A seal or pointer under ``root``: a plain file with no symlink on its way, its size
    capped, read once, so the bytes written with a copy are the bytes it was checked against
    (a checkpoint replaced while it is copied leaves a copy that fails its check, never a
    pointer to a file the copy does not hold)."""
    path = inside(root, name)
    if not path.is_file():
        raise LakeError(f"{name}: not a plain file")
    check_count("DOCUMENT_BYTES", path.stat().st_size, f"{name} (bytes)")
    data = path.read_bytes()
    return data, loads_json(data, name)


def _write_seal(dest: Path, name: str, data: bytes) -> int:
    target = inside(dest, name)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(data)
    return len(data)


def _copy_unit(root: Path, name: str, dest: Path) -> int:
    folder, target = inside(root, name), inside(dest, name)
    data, seal = _read_seal(root, f"{name}/{UNIT_SEAL}")
    files = seal["files"]
    held = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir()}
    if not isinstance(files, dict) or held != {*files, UNIT_SEAL}:
        raise LakeError(f"{name}: its files are not the ones its seal lists")
    try:
        size = sum(_copy_checked(inside(folder, f), inside(target, f), e) for f, e in files.items())
        return size + _write_seal(dest, f"{name}/{UNIT_SEAL}", data)
    except BaseException:
        remove_tree(target)  # no half unit: a folder without its seal would block a rewrite
        raise


def _copy_file_unit(root: Path, name: str, dest: Path) -> int:
    data, entry = _read_seal(root, f"{name}.seal")
    size = _copy_checked(inside(root, name), inside(dest, name), entry)
    return size + _write_seal(dest, f"{name}.seal", data)


def _copy_checkpoint(root: Path, name: str, dest: Path) -> int:
    data, doc = _read_seal(root, f"{name}.json")
    file = check_file_name(doc["file"])
    size = _copy_checked(inside(root, file), inside(dest, file), doc)
    return size + _write_seal(dest, f"{name}.json", data)


_COPY: dict[str, Callable[[Path, str, Path], int]] = {
    "unit": _copy_unit,
    "file": _copy_file_unit,
    "checkpoint": _copy_checkpoint,
}
