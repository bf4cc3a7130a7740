"""Caps on what the lake and the pipelines read from outside: the one place they are declared.

An input may be small on disk and huge once read (a Parquet file of constant columns compresses
40 million rows into a few MB), or nested so deeply that a recursive reader overflows Python's
stack. Each cap is checked **before** the expensive read, from what a file says about itself
(Parquet metadata, HDF5 shapes, ``.npy`` headers, a Minari dataset's ``total_steps``), and is
refused with one line naming the cap and its environment variable (exit 2, nothing written):

==========================  ===========  ====================================================
cap                          default      what it bounds
==========================  ===========  ====================================================
``ROWS_PER_TASK``            10,000,000   transitions of one task (one file or partition)
``ROWS_PER_DATASET``         50,000,000   transitions of one imported dataset, all tasks
``TASKS_PER_DATASET``        1,000        tasks of one dataset (import, export)
``DOCUMENT_DEPTH``           32           nesting of a TOML or JSON document (tables, lists)
``DOCUMENT_BYTES``           16,000,000   size of a JSON sidecar read from outside
``NUMBER_CHARS``             64           characters of one number given with ``--set``
``SWEEP_CELLS``              20,000       cells of one sweep, counted before they are built
``HDF5_OBJECTS``             100,000      groups and datasets one HDF5 file may hold
==========================  ===========  ====================================================

A machine with the memory for more raises a cap with ``PLDMM_LIMIT_<NAME>`` (a positive
integer, e.g. ``PLDMM_LIMIT_ROWS_PER_TASK=40000000``); the environment is trusted, the files
are not.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .errors import LakeError

DEFAULTS: dict[str, int] = {
    "ROWS_PER_TASK": 10_000_000,
    "ROWS_PER_DATASET": 50_000_000,
    "TASKS_PER_DATASET": 1_000,
    "DOCUMENT_DEPTH": 32,
    "DOCUMENT_BYTES": 16_000_000,
    "NUMBER_CHARS": 64,
    "SWEEP_CELLS": 20_000,
    "HDF5_OBJECTS": 100_000,
}
ENV_PREFIX = "PLDMM_LIMIT_"


class LimitError(LakeError):
    """An input beyond one of the caps above (bad input: exit 2)."""


def limit(name: str) -> int:
    """The cap ``name`` (one of :data:`DEFAULTS`), or its ``PLDMM_LIMIT_<NAME>`` override."""
    default = DEFAULTS[name]
    raw = os.environ.get(ENV_PREFIX + name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise LimitError(f"{ENV_PREFIX}{name}={raw!r}: expected a positive integer")
    return value


def check_count(name: str, count: int, what: str) -> int:
    """``count`` if it is within the cap ``name``, else :class:`LimitError` naming ``what``."""
    cap = limit(name)
    if count > cap:
        raise LimitError(
            f"{what}: {count:,} is over the cap of {cap:,} ({name.lower().replace('_', ' ')}; "
            f"raise it with {ENV_PREFIX}{name})"
        )
    return count


def check_depth(doc: Any, where: str) -> Any:
    """``doc`` (parsed TOML or JSON) if its tables and lists nest at most ``DOCUMENT_DEPTH``
    deep, else :class:`LimitError`. Walks without recursion."""
    cap = limit("DOCUMENT_DEPTH")
    todo: list[tuple[object, int]] = [(doc, 0)]
    while todo:
        node, depth = todo.pop()
        children: Iterable[object]
        if isinstance(node, dict):
            children = node.values()
        elif isinstance(node, list | tuple):
            children = node
        else:
            continue
        if depth >= cap:
            raise LimitError(
                f"{where}: nested more than {cap} levels deep (document depth; raise it with "
                f"{ENV_PREFIX}DOCUMENT_DEPTH)"
            )
        todo.extend((child, depth + 1) for child in children)
    return doc


def loads_json(text: str | bytes, where: str) -> Any:
    """A JSON document from outside: size and depth capped, one :class:`LakeError` line for
    anything malformed (a document too deep for Python's parser included)."""
    check_count("DOCUMENT_BYTES", len(text), f"{where} (bytes)")
    try:
        doc = json.loads(text)
    except RecursionError:
        raise LimitError(
            f"{where}: nested too deeply to parse (document depth; the cap is "
            f"{limit('DOCUMENT_DEPTH')})"
        ) from None
    except (ValueError, TypeError) as e:
        raise LakeError(f"{where} is not valid JSON: {e}") from None
    return check_depth(doc, where)


def read_json(path: Path, where: str) -> Any:
    """:func:`loads_json` of the file at ``path`` (its size checked before it is read)."""
    try:
        size = path.stat().st_size
        check_count("DOCUMENT_BYTES", size, f"{where} (bytes)")
        return loads_json(path.read_bytes(), where)
    except OSError as e:
        raise LakeError(f"{where} is unreadable: {e.strerror or e}") from None


def loads_object(text: str | bytes, where: str) -> dict:
    """:func:`loads_json` of a document that must be a JSON object (metadata)."""
    doc = loads_json(text, where)
    if not isinstance(doc, dict):
        raise LakeError(f"{where} is not a JSON object")
    return doc
