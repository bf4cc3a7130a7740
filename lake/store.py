"""The lake: a folder of artifacts, each committed atomically with a manifest written last.

Layout under the root::

    _lake.json                      marker with the schema version (what makes a folder a lake)
    <kind>/<key>/                   one committed artifact: its files and _manifest.json
    <kind>/.tmp-<key>-<t>-<nonce>/  an artifact being written (never read)
    <kind>/.trash-<key>-<t>-<n>/    an artifact being replaced by ``--force``
    _work/<kind>/<key>/             resumable scratch state of an unfinished stage (pldmm.lake.work)
    _units/<kind>/<identity>/       finished units of work that outlive a commit, named by what
                                    decides them (evaluate's per-method units; pldmm.lake.work)
    _leases/<kind>/<key>.lock       the per-key writer lease (pldmm.lake.lease)

Commit protocol (docs/lake.md): the writer holds the key's lease; files are written into a
temporary sibling with a unique name; the manifest (inputs, file list with sizes and sha256,
the digests of the upstream manifests, metrics) is written last; every file and folder is
fsynced; the folder is renamed into place and the parent fsynced. Readers trust only folders
with a manifest, so a stage killed at any moment leaves nothing that looks complete. If
another process committed the same key first, the rename fails and the first commit is kept.
``replace`` (``--force``) renames the old artifact to a trash name, then the new one into
place; a kill between the two leaves the trash, which the next reader renames back (when no
writer holds the lease): the key always has the old or the new artifact.

Reading (:meth:`Lake.get`) checks the manifest (kind, key, file names) and every file's size
and sha256, once per process for as long as the files are unchanged.

One concept, one module: the local lake's artifacts (layout, commit protocol, manifests and
their checks, listing, verify, gc). The durable steps, leases, scratch space, remote mirror and
published copies are modules of their own; what is here is the commit protocol they all rely
on, kept in one place so it is read whole.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import json
import os
import re
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from .durable import (
    TMP,
    TRASH,
    age_of,
    file_entry,
    fsync_path,
    fsync_tree,
    remove_tree,
    rename_durably,
    sha256_file,
    unique_name,
    write_bytes,
)
from .errors import LakeError, MissingArtifactError
from .lease import LocalLeases, Waiting, _Leases
from .names import KEY, BadNameError, check_file_name, check_key, inside
from .work import WorkArea, holds_work

__all__ = ["Artifact", "ArtifactWriter", "Lake", "manifest_digest", "sha256_file"]

SCHEMA_VERSION = 1
MARKER = "_lake.json"
MANIFEST = "_manifest.json"
KINDS = ("policies", "datasets", "models", "adapted", "evals", "reports")
_KEY = KEY
GRACE_S = 3600.0  # gc leaves temporary entries younger than this alone
_IDENTITY = ("kind", "key", "inputs", "files", "row_counts", "version")


def manifest_digest(manifest: dict) -> str:
    """sha256 of what makes an artifact what it is: kind, key, inputs, every file's sha256 and
    the row counts (not the creation time, nor metrics such as timings, so a deterministic redo
    of an upstream stage is the same artifact)."""
    ident = {k: manifest.get(k) for k in _IDENTITY}
    return hashlib.sha256(
        json.dumps(ident, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


def manifest_problems(kind: str, key: str, manifest: object) -> builtins.list[str]:
    """What is wrong with a manifest found at ``kind/key`` (empty: nothing)."""
    where = f"{kind}/{key}"
    if not isinstance(manifest, dict):
        return [f"{where}: the manifest is not a JSON object"]
    out = []
    if manifest.get("kind") != kind:
        out.append(f"{where}: the manifest names kind {manifest.get('kind')!r}, not {kind!r}")
    if manifest.get("key") != key:
        out.append(f"{where}: the manifest names key {manifest.get('key')!r}, not {key!r}")
    files = manifest.get("files")
    if not isinstance(files, dict):
        return [*out, f"{where}: the manifest has no file list"]
    if "published" in manifest:  # a published copy's note (pldmm.lake.publish): what it left out
        published = manifest["published"]
        left = published.get("left_out") if isinstance(published, dict) else None
        if not isinstance(left, list) or not all(isinstance(n, str) and n in files for n in left):
            out.append(f"{where}: the manifest's published note is malformed")
    for name, entry in files.items():
        try:
            check_file_name(name)
        except BadNameError as e:
            out.append(f"{where}: {e}")
            continue
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("bytes"), int)
            or not isinstance(entry.get("sha256"), str)
        ):
            out.append(f"{where}/{name}: the manifest entry is malformed")
    return out


def not_published(manifest: dict) -> builtins.list[str]:
    """The files a published lake left out of this artifact (``pldmm.lake.publish``; empty: none,
    or a malformed list, which :func:`manifest_problems` reports)."""
    published = manifest.get("published")
    names = published.get("left_out") if isinstance(published, dict) else None
    return [n for n in names if isinstance(n, str)] if isinstance(names, list) else []


@dataclass(frozen=True)
class Artifact:
    """A committed artifact: its folder and its manifest."""

    kind: str
    key: str
    path: Path
    manifest: dict

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})

    @property
    def digest(self) -> str:
        return manifest_digest(self.manifest)


class ArtifactWriter:
    """Handed out by :meth:`Lake.commit`: a temporary folder plus the metrics to record."""

    SENTINEL = ".pldmm-writer"  # proves the folder is still the one this writer made

    def __init__(self, path: Path) -> None:
        self.path = path
        self.metrics: dict = {}
        self.row_counts: dict[str, int] = {}
        self.timing: dict = {}  # how long the work took (seconds, cpu_seconds, threads)
        self.provenance: dict = {}  # where it came from (pldmm.engine.provenance); not identity
        self._nonce = uuid.uuid4().hex
        (path / self.SENTINEL).write_text(self._nonce)

    def check_alive(self) -> None:
        """Raise if the temporary folder is gone or was replaced by another one."""
        try:
            alive = (self.path / self.SENTINEL).read_text() == self._nonce
        except OSError:
            alive = False
        if not alive:
            raise LakeError(
                f"the temporary folder {self.path.name} vanished while the stage wrote into it "
                "(removed by another process?); nothing was committed"
            )

    def seal(self) -> None:
        """Check the folder one last time and drop the sentinel (before the file list)."""
        self.check_alive()
        (self.path / self.SENTINEL).unlink()

    def file(self, name: str) -> Path:
        self.check_alive()
        p = self.path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


_RECORD_TRIES = 20  # Lake.record_writer's attempts, 50 ms apart


class Lake:
    """A local lake rooted at ``root``.

    Args:
        root: the lake folder. A missing or empty folder becomes a new lake; an existing folder
            must carry the lake marker, so that a typo never scatters artifacts in a random place.
    """

    def __init__(self, root: str | os.PathLike, create: bool = True) -> None:
        self.root = Path(root)
        self.leases: _Leases = LocalLeases(self.root)
        self._unit_leases = LocalLeases(self.root / "_units")  # units stay on this machine
        self._record_leases = LocalLeases(self.root / "_records")  # as the records do
        self._verified: dict[tuple[str, str], tuple] = {}
        self.published = False  # a published lake (pldmm.lake.publish): payloads may be left out
        marker = self.root / MARKER
        if self.root.exists() and not self.root.is_dir():
            raise LakeError(f"lake path {str(self.root)!r} is a file, not a lake folder")
        if marker.is_file():
            try:
                info = json.loads(marker.read_text())
            except (OSError, ValueError) as e:
                raise LakeError(f"lake marker {marker} is unreadable: {e}") from None
            self.published = isinstance(info, dict) and bool(info.get("published"))
            if info.get("schema_version") != SCHEMA_VERSION:
                raise LakeError(
                    f"lake {str(self.root)!r} has schema version {info.get('schema_version')}, "
                    f"this pldmm reads version {SCHEMA_VERSION}"
                )
        elif self.root.is_dir() and any(self.root.iterdir()):
            raise LakeError(
                f"{str(self.root)!r} is not a lake (no {MARKER}) and is not empty; "
                "pass an empty or new folder with --lake"
            )
        elif create:
            self.root.mkdir(parents=True, exist_ok=True)
            write_bytes(marker, (json.dumps({"schema_version": SCHEMA_VERSION}) + "\n").encode())
        else:
            raise LakeError(f"no lake at {str(self.root)!r}")

    # ----- paths -----------------------------------------------------------------------
    def _check(self, kind: str, key: str) -> None:
        if kind not in KINDS:
            raise LakeError(f"unknown artifact kind {kind!r} (known: {', '.join(KINDS)})")
        check_key(key)

    def path(self, kind: str, key: str) -> Path:
        self._check(kind, key)
        return self.root / kind / key

    def work_dir(self, kind: str, key: str) -> Path:
        """Scratch space that survives a killed run (checkpoints); removed on commit."""
        return self.work(kind, key).path

    def has_work(self, kind: str, key: str) -> bool:
        """Whether ``kind/key`` has scratch state left by an earlier, unfinished run (without
        making the folder)."""
        self._check(kind, key)
        return holds_work(self.root / "_work" / kind / key)

    def work(self, kind: str, key: str) -> WorkArea:
        """The units and checkpoints of the unfinished ``kind/key`` (hold its lease)."""
        self._check(kind, key)
        return WorkArea(self.root / "_work" / kind / key)

    def units(self, kind: str, identity: str) -> WorkArea:
        """Finished units of work named by ``identity`` (a hash of everything that decides
        them), kept after the artifact that used them is committed, so another key made from
        the same pieces reuses them (evaluate: a run that adds a method or grows its repeats).
        Writers hold :meth:`unit_lease`; ``pldmm lake gc --units`` removes them."""
        self._check(kind, identity)
        return WorkArea(self.root / "_units" / kind / identity)

    def unit_lease(self, kind: str, identity: str, on_wait: Waiting = None):
        """Context manager: hold the writer lease of the units ``kind/identity`` (a file lock
        on this machine, also for a remote lake: its units live in the local cache)."""
        self._check(kind, identity)
        return self._unit_leases.hold(kind, identity, on_wait)

    def lease(self, kind: str, key: str, on_wait: Waiting = None):
        """Context manager: hold the writer lease of ``kind/key`` (waits for another holder)."""
        self._check(kind, key)
        return self.leases.hold(kind, key, on_wait)

    # ----- reading ---------------------------------------------------------------------
    def exists(self, kind: str, key: str) -> bool:
        return (self.path(kind, key) / MANIFEST).is_file() or self._recover(kind, key)

    def _recover(self, kind: str, key: str) -> bool:
        """The recovery rule of ``--force``: a key without an artifact but with a complete
        trash folder (a replace killed between its renames) gets that folder back, if no
        writer holds the key's lease. True if the key has an artifact now."""
        folder = self.path(kind, key).parent
        if not folder.is_dir():
            return False
        trash = sorted(
            (p for p in folder.glob(f"{TRASH}{key}-*") if (p / MANIFEST).is_file()),
            key=lambda p: age_of(p.name),
        )
        if not trash:
            return False
        with self.leases.try_hold(kind, key) as free:
            final = self.path(kind, key)
            if not free or (final / MANIFEST).is_file():
                return (final / MANIFEST).is_file()
            if final.exists():  # an empty or partial folder in the way: set it aside
                os.rename(final, folder / unique_name(TMP, key))
            rename_durably(trash[0], final)
            return True

    def _read_manifest(self, kind: str, key: str) -> dict:
        path = self.path(kind, key)
        try:
            manifest = json.loads((path / MANIFEST).read_text())
        except FileNotFoundError:
            if not self._recover(kind, key):
                raise MissingArtifactError(
                    f"no {kind} artifact {key} in lake {self.root}"
                ) from None
            manifest = json.loads((path / MANIFEST).read_text())
        except ValueError as e:
            raise LakeError(f"manifest of {kind}/{key} is corrupt: {e}") from None
        return manifest

    def get(self, kind: str, key: str) -> Artifact:
        """The committed artifact ``kind/key``, its manifest and files checked (see module)."""
        art = Artifact(kind, key, self.path(kind, key), self._read_manifest(kind, key))
        problems = self._problems(art)
        if problems:
            raise LakeError(
                f"artifact {kind}/{key} is damaged ({problems[0]}); "
                "`pldmm lake verify` lists every problem"
            )
        return art

    def _listed(self, kind: str, key: str) -> Artifact:
        """An artifact with its manifest only (nothing checked): for catalogs and verify."""
        return Artifact(kind, key, self.path(kind, key), self._read_manifest(kind, key))

    def list(self, kind: str | None = None, fetch: bool = True) -> builtins.list[Artifact]:
        """Committed artifacts (of ``kind``), manifests read but files not re-hashed;
        ``fetch=False`` matters for a remote lake only (no download)."""
        kinds = [kind] if kind else list(KINDS)
        out = []
        for k in kinds:
            folder = self.root / k
            if not folder.is_dir():
                continue
            for p in sorted(folder.iterdir()):
                if _KEY.fullmatch(p.name) and (p / MANIFEST).is_file():
                    out.append(self._listed(k, p.name))
        return out

    def _problems(self, a: Artifact, rehash: bool = False) -> builtins.list[str]:
        """Every mismatch between ``a``'s folder and its manifest. Files are re-hashed unless
        this process checked them already and their size, mtime and inode are unchanged."""
        problems = manifest_problems(a.kind, a.key, a.manifest)
        if problems:
            return problems
        if a.path.is_symlink() or not a.path.resolve().is_relative_to(
            self.root.resolve() / a.kind
        ):  # its files are not the lake's: never read through it (verify names which)
            return [f"{a.kind}/{a.key}: the artifact folder is a symlink or leaves the lake"]
        listed = a.manifest["files"]
        absent = set(not_published(a.manifest))  # a published lake's left-out payload
        if absent and not self.published:  # a working lake holds whole artifacts only
            return [f"{a.kind}/{a.key}: files were left out when it was published "
                    f"({len(absent)}); a working lake holds complete artifacts only"]  # fmt: skip
        stats, out = [], []
        for name, entry in sorted(listed.items()):
            where = f"{a.kind}/{a.key}/{name}"
            try:
                p = inside(a.path, name)
            except BadNameError as e:
                out.append(f"{where}: {e}")
                continue
            if not p.is_file():
                if name not in absent:
                    out.append(f"{where}: missing")
                continue
            st = p.stat()
            stats.append((name, st.st_size, st.st_mtime_ns, st.st_ino))
            if st.st_size != entry["bytes"]:
                out.append(f"{where}: {st.st_size} bytes, manifest says {entry['bytes']}")
        for p in sorted(a.path.rglob("*")):
            rel = str(p.relative_to(a.path))
            if p.is_symlink():
                out.append(f"{a.kind}/{a.key}/{rel}: a symlink (an artifact holds plain files)")
            elif p.is_file() and rel != MANIFEST and rel not in listed:
                out.append(f"{a.kind}/{a.key}/{rel}: not in the manifest")
        if out:
            return out
        signature = (a.digest, tuple(stats))
        if not rehash and self._verified.get((a.kind, a.key)) == signature:
            return []
        for name, entry in sorted(listed.items()):
            if name in absent and not (a.path / name).is_file():
                continue
            if sha256_file(a.path / name) != entry["sha256"]:
                out.append(f"{a.kind}/{a.key}/{name}: sha256 mismatch")
        if not out:
            self._verified[(a.kind, a.key)] = signature
        return out

    # ----- writing ---------------------------------------------------------------------
    def _new_version(self) -> str | None:
        """A fresh version id for an artifact's files (object stores only; see remote)."""
        return None

    @contextlib.contextmanager
    def commit(
        self,
        kind: str,
        key: str,
        inputs: dict,
        replace: bool = False,
        upstream: dict[str, str] | None = None,
    ) -> Iterator[ArtifactWriter]:
        """Write an artifact atomically. On an exception nothing is committed.

        ``inputs`` (the key's inputs, JSON-able) are recorded in the manifest, and
        ``upstream`` (``"kind/key"`` -> :func:`manifest_digest` of each artifact the stage
        read) beside them. With ``replace`` an existing artifact of this key is swapped out
        only once the new one is complete (``--force``), so a failed redo keeps the old one.
        """
        if self.published:
            raise LakeError(
                f"{self.root} is a published lake: nothing is made in it (publish into it with "
                "`pldmm lake publish`, work in a working lake)"
            )
        final = self.path(kind, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / unique_name(TMP, key)
        tmp.mkdir()
        try:  # the sentinel too: a disk that cannot take it leaves no empty folder behind
            writer = ArtifactWriter(tmp)
            yield writer
            writer.seal()
            files = {}
            for p in sorted(tmp.rglob("*")):
                if p.is_symlink():
                    raise LakeError(f"{p.relative_to(tmp)}: a stage wrote a symlink")
                if p.is_file():
                    files[check_file_name(str(p.relative_to(tmp)))] = file_entry(p)
            manifest = {
                "schema_version": SCHEMA_VERSION,
                "kind": kind,
                "key": key,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "inputs": inputs,
                "upstream_manifests": dict(upstream or {}),
                "files": files,
                "row_counts": writer.row_counts,
                "metrics": writer.metrics,
                "timing": writer.timing,
            }
            if writer.provenance:
                manifest["provenance"] = writer.provenance
            if (version := self._new_version()) is not None:
                manifest["version"] = version
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
            fsync_tree(tmp)
            self._publish(kind, key, tmp, replace)
        except BaseException:
            remove_tree(tmp)
            raise
        remove_tree(self.root / "_work" / kind / key)

    def _publish(self, kind: str, key: str, tmp: Path, replace: bool) -> None:
        """Move a complete temporary folder (manifest included) into place."""
        final = self.path(kind, key)
        if replace and (final / MANIFEST).is_file():
            trash = final.parent / unique_name(TRASH, key)
            os.rename(final, trash)  # from here until the next rename: recovered on read
            os.rename(tmp, final)
            fsync_path(final.parent)
            remove_tree(trash)
            return
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / MANIFEST).is_file():
                raise
            remove_tree(tmp)  # another process committed this key first: keep theirs
            return
        fsync_path(final.parent)

    # ----- records ---------------------------------------------------------------------
    _RECORD = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")

    def _record_name(self, name: str) -> str:
        if not self._RECORD.match(name) or name.startswith("."):
            raise LakeError(f"bad record name {name!r}: letters, digits, '_', '-', '.' only")
        return name

    def write_record(self, name: str, doc: dict) -> None:
        """A small JSON document beside the artifacts (``_records/NAME.json``), replaced
        atomically: bookkeeping such as a sweep's last known state. Never an artifact."""
        folder = self.root / "_records"
        folder.mkdir(exist_ok=True)
        path = folder / f"{self._record_name(name)}.json"
        write_bytes(path, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())

    @contextlib.contextmanager
    def record_writer(self, name: str) -> Iterator[bool]:
        """Context manager: hold the lease of the record ``name`` while its writer runs (a
        sweep's driver), if no other writer holds it (yields whether this one does); a reader
        asks :meth:`record_alive` whether the state a record reports is still being made."""
        leases, record = self._record_leases, self._record_name(name)
        for attempt in range(_RECORD_TRIES):  # a reader's probe holds the lock for an instant
            with leases.try_hold("records", record) as held:
                if held or attempt == _RECORD_TRIES - 1:
                    yield held
                    return
            time.sleep(0.05)

    def record_alive(self, name: str) -> bool:
        """Whether a live writer on this machine holds the record ``name``
        (:meth:`record_writer`): a record that says a unit is running but has no live writer
        is what a killed driver left. Only this machine's writers are seen (a remote lake's
        record may come from a driver elsewhere: the caller checks the host it names)."""
        return self._record_leases.is_held("records", self._record_name(name))

    def read_record(self, name: str) -> dict | None:
        path = self.root / "_records" / f"{self._record_name(name)}.json"
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except ValueError as e:
            raise LakeError(f"record {name!r} is corrupt: {e}") from None

    # ----- catalog ---------------------------------------------------------------------
    def find(self, key_prefix: str, check: bool = True) -> Artifact:
        """The one committed artifact whose key starts with ``key_prefix`` (any kind), read
        with :meth:`get` (``check=False``: its manifest only, for ``verify``)."""
        if not re.fullmatch(r"[0-9a-f]{4,64}", key_prefix):
            raise LakeError(f"bad artifact key {key_prefix!r}: expected 4-64 lowercase hex digits")
        hits = [a for a in self.list(fetch=False) if a.key.startswith(key_prefix)]
        if not hits:
            raise MissingArtifactError(f"no artifact with key {key_prefix!r} in lake {self.root}")
        if len(hits) > 1:
            names = ", ".join(f"{a.kind}/{a.key}" for a in hits)
            raise LakeError(f"key {key_prefix!r} is ambiguous: {names}")
        return self.get(hits[0].kind, hits[0].key) if check else hits[0]

    def verify(self, artifacts: builtins.list[Artifact] | None = None) -> builtins.list[str]:
        """Re-hash every file against its manifest, check each manifest's kind, key and file
        names, and that every recorded upstream is still the artifact it was made from; one
        line per problem (empty: all good)."""
        return self.verify_local(self.list() if artifacts is None else artifacts)

    def verify_local(self, artifacts: builtins.list[Artifact]) -> builtins.list[str]:
        """:meth:`verify` on the local copies of ``artifacts`` (for a remote lake: its mirror).
        An artifact folder that is a symlink, or resolves outside ``<root>/<kind>/``, is
        refused as such (its files are not read: they are not the lake's)."""
        problems, base = [], self.root.resolve()
        for a in artifacts:
            where = f"{a.kind}/{a.key}"
            if a.path.is_symlink():
                problems.append(f"{where}: the artifact folder is a symlink (refused)")
            elif not a.path.resolve().is_relative_to(base / a.kind):
                problems.append(f"{where}: the artifact folder resolves outside the lake (refused)")
            else:
                problems += self._problems(a, rehash=True)
        return problems + self._lineage_problems(artifacts)

    def manifest_digest_of(self, kind: str, key: str) -> str | None:
        """:func:`manifest_digest` of the committed ``kind/key`` now (None: not in the lake)."""
        try:
            return self._listed(kind, key).digest
        except MissingArtifactError:
            return None

    def _lineage_problems(self, artifacts: builtins.list[Artifact]) -> builtins.list[str]:
        out, known = [], {f"{a.kind}/{a.key}": a.digest for a in artifacts}
        for a in artifacts:
            for ref, digest in sorted(a.manifest.get("upstream_manifests", {}).items()):
                kind, _, key = ref.partition("/")
                if kind not in KINDS or not _KEY.fullmatch(key):
                    out.append(f"{a.kind}/{a.key}: bad upstream reference {ref!r}")
                    continue
                now = known.get(ref) or self.manifest_digest_of(kind, key)
                if now is not None and now != digest:
                    out.append(
                        f"{ref}: not the artifact that {a.kind}/{a.key} was made from (its "
                        "manifest changed since: swapped in, or rebuilt differently)"
                    )
        return out

    def _tmp_key(self, name: str) -> str:
        """The key in a ``.tmp-<key>-...`` or ``.trash-<key>-...`` name ('' if none)."""
        rest = name.removeprefix(TMP).removeprefix(TRASH)
        return rest.split("-", 1)[0]

    def garbage(
        self, grace: float = GRACE_S, units: bool = False, on_skip=None
    ) -> builtins.list[Path]:
        """What killed runs left behind and no writer uses: temporary and trash folders older
        than ``grace`` seconds whose key no live lease holds, and the scratch state under
        ``_work/`` of keys that are committed (and not being redone). Scratch state of an
        unfinished stage (a checkpoint to resume from) is kept. With ``units``, also every
        folder of reusable units (``_units/``) that no writer holds: nothing is lost but time,
        as each unit is redone when a stage needs it again. An entry under ``_work/<kind>/``
        that is not a key's folder (a stray file, a symlink, another name) is left alone and
        named in one line to ``on_skip`` (default: stderr)."""
        import sys

        def _stderr_line(line: str) -> None:
            print(line, file=sys.stderr)

        out = []
        for kind in KINDS:
            if units and (shelf := self.root / "_units" / kind).is_dir():
                out += [
                    p
                    for p in sorted(shelf.iterdir())
                    if not (_KEY.fullmatch(p.name) and self._unit_leases.is_held(kind, p.name))
                ]
            folder = self.root / kind
            if folder.is_dir():
                for p in sorted(folder.iterdir()):
                    if not p.name.startswith((TMP, TRASH)):
                        continue
                    key = self._tmp_key(p.name)
                    held = _KEY.fullmatch(key) and self.leases.is_held(kind, key)
                    if held or age_of(p.name, p) < grace:
                        continue
                    if p.name.startswith(TRASH) and _KEY.fullmatch(key):
                        self.exists(kind, key)  # a --force killed midway: restore the old one
                        if not p.exists():
                            continue
                    out.append(p)
            work = self.root / "_work" / kind
            if work.is_dir() and not work.is_symlink():
                for p in sorted(work.iterdir()):
                    if not _KEY.fullmatch(p.name) or p.is_symlink() or not p.is_dir():
                        # not a key's scratch folder: nothing a stage writes, so not ours to
                        # remove (nor to descend into)
                        line = f"gc: left {p.relative_to(self.root)} alone (not a key's folder)"
                        (on_skip or _stderr_line)(line)
                        continue
                    if self.leases.is_held(kind, p.name):
                        continue
                    if self.exists(kind, p.name):
                        out.append(p)
                    else:  # an unfinished stage: only its stale temporary entries
                        out += sorted(
                            q
                            for q in p.iterdir()
                            if q.name.startswith(TMP) and age_of(q.name, q) >= grace
                        )
        return out

    def collect_garbage(
        self, dry_run: bool = False, grace: float = GRACE_S, units: bool = False
    ) -> builtins.list[Path]:
        """Remove :meth:`garbage` (unless ``dry_run``); return what was (or would be) removed.
        Safe while stages write: a live lease or a young temporary entry is never touched."""
        found = self.garbage(grace, units)
        if not dry_run:
            for p in found:
                if p.is_dir():
                    remove_tree(p)
                else:
                    p.unlink(missing_ok=True)
        return found
