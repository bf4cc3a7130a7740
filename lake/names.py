"""Names are data, never paths: the one place that checks every name that comes from outside.

A lake names things with strings that end up in paths: artifact keys, task ids (a partition
``task=<id>``), the file names listed in a manifest, Minari dataset ids. Any of them may come
from a file or a bucket somebody else wrote, so each is checked where it enters, against a
pattern, before any path is built from it; and a path built inside an artifact folder is
checked to stay there (:func:`inside`), symlinks included.
"""

from __future__ import annotations

import re
import stat
from pathlib import Path

from .errors import LakeError

KEY = re.compile(r"[0-9a-f]{8,64}")
TASK_ID = re.compile(r"(?:train|test)-[0-9]{1,6}")
_PART = re.compile(r"[A-Za-z0-9_.=+-]{1,200}")


class BadNameError(LakeError):
    """A name from outside that would be a path (absolute, ``..``, empty parts, ...)."""


def check_key(key: object) -> str:
    if not isinstance(key, str) or not KEY.fullmatch(key):
        raise BadNameError(f"bad artifact key {key!r}: expected 8-64 lowercase hex digits")
    return key


def check_task_id(task_id: object) -> str:
    """``train-<digits>`` or ``test-<digits>``: the lake's task ids (and partition names)."""
    if not isinstance(task_id, str) or not TASK_ID.fullmatch(task_id):
        raise BadNameError(
            f"bad task id {task_id!r}: expected 'train-' or 'test-' and digits, e.g. train-00"
        )
    return task_id


def check_file_name(name: object) -> str:
    """A relative file name inside an artifact, such as ``transitions/task=x/part-0.parquet``:
    ``/``-separated parts of letters, digits and ``_.=+-``; no empty part, no ``.`` or ``..``
    part, not absolute."""
    if not isinstance(name, str) or not name:
        raise BadNameError(f"bad file name {name!r}: empty")
    parts = name.split("/")
    for part in parts:
        if part in ("", ".", "..") or not _PART.fullmatch(part):
            raise BadNameError(
                f"bad file name {name!r}: every part must be a plain name (no '..', no empty "
                "part, no absolute path)"
            )
    return name


def check_relative_id(name: str, what: str) -> str:
    """A ``/``-separated id used as a relative folder (a Minari dataset id)."""
    try:
        return check_file_name(name)
    except BadNameError:
        raise BadNameError(f"bad {what} {name!r}: it must be a plain relative name") from None


def inside(folder: Path, name: str) -> Path:
    """``folder / name`` for a checked ``name``, refused if the resolved path (after symlinks)
    leaves ``folder``."""
    check_file_name(name)
    path = folder / name
    base = folder.resolve()
    if not path.resolve().is_relative_to(base):
        raise BadNameError(f"{name!r} leaves its artifact folder (a symlink points outside)")
    probe = path
    while probe != folder and probe != probe.parent:  # no symlink at all inside an artifact
        if probe.is_symlink():
            raise BadNameError(f"{name!r} is a symlink; an artifact holds plain files only")
        probe = probe.parent
    return path


def plain(path: Path, root: Path, kind: str = "file") -> Path:
    """``path`` (under ``root``, the folder the user named) if neither it nor any folder
    between it and ``root`` is a symlink, and it is a regular file (``kind="file"``) or a
    folder (``kind="dir"``). What an import reads must be the bytes in front of it: a symlink
    can bring in any file of the machine, a FIFO or a device blocks or never ends."""
    rel = path.relative_to(root) if path.is_relative_to(root) else Path(path.name)
    probe = path
    while True:
        try:
            mode = probe.lstat().st_mode
        except FileNotFoundError:
            raise BadNameError(f"{rel}: not found under {root}") from None
        except OSError as e:
            raise BadNameError(f"{rel}: cannot be read ({e.strerror or e})") from None
        if stat.S_ISLNK(mode):
            what = "" if probe == path else f" (through {probe.relative_to(root)})"
            raise BadNameError(f"{rel} is a symlink{what}; an import reads plain files only")
        if probe == path:
            want = stat.S_ISDIR if kind == "dir" else stat.S_ISREG
            if not want(mode):
                expected = "a folder" if kind == "dir" else "a regular file"
                raise BadNameError(f"{rel} is not {expected} (a device, FIFO or socket is refused)")
        probe = probe.parent
        if probe == root or probe == probe.parent or not probe.is_relative_to(root):
            return path
