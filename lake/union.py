"""Several lakes read as one: ``pldmm report --lake results --lake lake-data``.

A :class:`LakeSet` answers the reading calls of :class:`~pldmm.lake.store.Lake` (``list``, ``get``,
``exists``, ``find``) over an ordered list of lakes. A key held by several lakes counts once:
the first lake that holds it answers (artifacts under one key are the same artifact wherever
they are, as the key hashes every input; ``verify`` in each lake checks its copy). It writes
nothing: stages run in one lake.
"""

from __future__ import annotations

import builtins
from collections.abc import Sequence
from pathlib import Path

from .errors import LakeError, MissingArtifactError
from .store import Artifact, Lake


class LakeSet:
    """Read-only union of ``lakes``, the first holding a key answering for it."""

    def __init__(self, lakes: Sequence[Lake]) -> None:
        if not lakes:
            raise LakeError("a set of lakes needs at least one lake")
        self.lakes = list(lakes)
        self.root: Path = self.lakes[0].root  # for messages

    def __repr__(self) -> str:
        return "LakeSet(" + ", ".join(str(lake.root) for lake in self.lakes) + ")"

    def exists(self, kind: str, key: str) -> bool:
        return any(lake.exists(kind, key) for lake in self.lakes)

    def get(self, kind: str, key: str) -> Artifact:
        for lake in self.lakes:
            if lake.exists(kind, key):
                return lake.get(kind, key)
        names = ", ".join(str(lake.root) for lake in self.lakes)
        raise MissingArtifactError(f"no {kind} artifact {key} in the lakes {names}")

    def list(self, kind: str | None = None, fetch: bool = True) -> builtins.list[Artifact]:
        seen: set[tuple[str, str]] = set()
        out = []
        for lake in self.lakes:
            for a in lake.list(kind, fetch=fetch):
                if (a.kind, a.key) not in seen:
                    seen.add((a.kind, a.key))
                    out.append(a)
        return out

    def find(self, key_prefix: str, check: bool = True) -> Artifact:
        hits: dict[tuple[str, str], Artifact] = {}
        for lake in self.lakes:
            try:
                a = lake.find(key_prefix, check=False)
            except MissingArtifactError:
                continue
            hits.setdefault((a.kind, a.key), a)
        if not hits:
            raise MissingArtifactError(f"no artifact with key {key_prefix!r} in {self!r}")
        if len(hits) > 1:
            raise LakeError(f"key {key_prefix!r} is ambiguous across the lakes")
        (kind, key), a = next(iter(hits.items()))
        return self.get(kind, key) if check else a


def read_lakes(lakes: Sequence[Lake]) -> Lake | LakeSet:
    """One lake as itself, several as a :class:`LakeSet`."""
    return lakes[0] if len(lakes) == 1 else LakeSet(lakes)
