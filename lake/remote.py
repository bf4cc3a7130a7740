"""A lake on object storage (any URI that ``pyarrow.fs`` opens: ``s3://bucket/prefix?...``).

The remote store holds the artifacts; a local mirror (``$PLDMM_CACHE``, default
``~/.cache/pldmm/<hash of the URI>``) holds what this machine has read or written, plus the
scratch state of unfinished stages (checkpoints resume on the machine that wrote them).

Layout: ``<kind>/<key>/_manifest.json`` and the files under ``<kind>/<key>/<version>/``, where
``version`` (``v-<time>-<nonce>``) is named by the manifest. Lakes written before versions
existed keep their files directly under ``<kind>/<key>/`` (a manifest without ``version``).

Commit: the writer holds the key's lease object (:mod:`pldmm.lake.lease`); the stage writes into a
local temporary folder as on a local lake; every file is uploaded under a fresh version prefix
and the manifest is uploaded **last**. Object stores have no atomic rename, so the manifest is
the commit marker, and a single PUT replaces it atomically: readers follow the manifest to one
version whose files are all there, so a replaced artifact (``--force``) never looks cached
with a mix of old and new files. The old version is deleted after the new manifest is up; a
killed upload leaves a version prefix without a manifest that names it, which ``gc`` removes
once its lease has expired and the grace period has passed. If the manifest is already there
(another machine committed the same key), nothing is uploaded.

Read: :meth:`RemoteLake.get` checks the manifest (kind, key, file names), downloads every file
the mirror lacks into a temporary folder, checks each file's sha256 while it streams, and swaps
the complete copy into the mirror.
"""

from __future__ import annotations

import builtins
import hashlib
import json
import os
import re
import shutil
import time
from pathlib import Path

import pyarrow.fs as pafs

from .durable import TMP, age_of, fsync_tree, remove_tree, sha256_file, unique_name
from .errors import LakeError, MissingArtifactError
from .lease import LEASES, RemoteLeases
from .store import (
    _KEY,
    GRACE_S,
    KINDS,
    MANIFEST,
    MARKER,
    SCHEMA_VERSION,
    Artifact,
    Lake,
    manifest_problems,
)

CHUNK = 1 << 20
VERSION_PREFIX = "v-"
VERSION = re.compile(r"v-[0-9]{1,20}-[0-9a-f]{12}")  # exactly what _new_version writes


def default_cache(uri: str) -> Path:
    base = Path(os.environ.get("PLDMM_CACHE", Path.home() / ".cache" / "pldmm"))
    return base / hashlib.sha256(uri.encode()).hexdigest()[:16]


class RemoteLake(Lake):
    """A lake whose artifacts live under ``uri`` on an object store (see the module doc)."""

    def __init__(self, uri: str, create: bool = True, cache_dir: str | os.PathLike | None = None):
        self.uri = uri
        try:
            self.fs, base = pafs.FileSystem.from_uri(uri)
        except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
            raise LakeError(f"cannot open lake URI {uri!r}: {e}") from None
        self.base = base.rstrip("/")
        super().__init__(cache_dir or default_cache(uri), create=True)
        self.leases = RemoteLeases(self._read_or_none, self._write, self._delete, self._r)
        self._open_marker(create)

    # ----- remote paths ----------------------------------------------------------------
    def _r(self, *parts: str) -> str:
        return "/".join([self.base, *parts])

    def _info(self, path: str) -> pafs.FileInfo:
        try:
            return self.fs.get_file_info(path)
        except OSError as e:
            raise LakeError(f"lake {self.uri!r} is unreachable: {e}") from None

    def _ls(self, path: str, recursive: bool = False) -> builtins.list[pafs.FileInfo]:
        return self.fs.get_file_info(
            pafs.FileSelector(path, recursive=recursive, allow_not_found=True)
        )

    def _read(self, path: str) -> bytes:
        with self.fs.open_input_stream(path) as f:
            return f.read()

    def _read_or_none(self, path: str) -> bytes | None:
        try:
            return self._read(path)
        except FileNotFoundError:
            return None

    def _write(self, path: str, data: bytes) -> None:
        with self.fs.open_output_stream(path) as f:
            f.write(data)

    def _delete(self, path: str) -> None:
        try:
            self.fs.delete_file(path)
        except FileNotFoundError:
            pass

    def _open_marker(self, create: bool) -> None:
        marker = self._r(MARKER)
        if self._info(marker).type == pafs.FileType.File:
            info = json.loads(self._read(marker))
            if info.get("schema_version") != SCHEMA_VERSION:
                raise LakeError(
                    f"lake {self.uri!r} has schema version {info.get('schema_version')}, "
                    f"this pldmm reads version {SCHEMA_VERSION}"
                )
            return
        if self._ls(self.base):
            raise LakeError(f"{self.uri!r} is not a lake (no {MARKER}) and is not empty")
        if not create:
            raise LakeError(f"no lake at {self.uri!r}")
        self.fs.create_dir(self.base, recursive=True)
        self._write(marker, (json.dumps({"schema_version": SCHEMA_VERSION}) + "\n").encode())

    # ----- records ---------------------------------------------------------------------
    def write_record(self, name: str, doc: dict) -> None:
        """As :meth:`Lake.write_record`, on the store (one object put: atomic on S3)."""
        data = (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode()
        self._write(self._r("_records", f"{self._record_name(name)}.json"), data)

    def read_record(self, name: str) -> dict | None:
        path = self._r("_records", f"{self._record_name(name)}.json")
        if self._info(path).type != pafs.FileType.File:
            return None
        try:
            return json.loads(self._read(path))
        except ValueError as e:
            raise LakeError(f"record {name!r} is corrupt: {e}") from None

    def _files_prefix(self, kind: str, key: str, manifest: dict) -> str:
        version = manifest.get("version")
        if version is None:  # a lake written before versions
            return self._r(kind, key)
        if not isinstance(version, str) or not VERSION.fullmatch(version):
            raise LakeError(
                f"manifest of {kind}/{key} names a bad version {version!r} (expected "
                "v-<seconds>-<12 hex digits>, as a commit writes it)"
            )
        return self._r(kind, key, version)

    def _new_version(self) -> str:
        return unique_name(VERSION_PREFIX, "up").replace("-up-", "-", 1)

    # ----- reading ---------------------------------------------------------------------
    def exists(self, kind: str, key: str) -> bool:
        self._check(kind, key)
        return self._info(self._r(kind, key, MANIFEST)).type == pafs.FileType.File

    def _manifest_raw(self, kind: str, key: str) -> bytes:
        self._check(kind, key)
        try:
            return self._read(self._r(kind, key, MANIFEST))
        except FileNotFoundError:
            raise MissingArtifactError(f"no {kind} artifact {key} in lake {self.uri}") from None

    def _read_manifest(self, kind: str, key: str) -> dict:
        try:
            return json.loads(self._manifest_raw(kind, key))
        except ValueError as e:
            raise LakeError(f"manifest of {kind}/{key} is corrupt: {e}") from None

    def get(self, kind: str, key: str) -> Artifact:
        for _ in range(3):  # a replace between reading the manifest and its files: read again
            raw = self._manifest_raw(kind, key)
            try:
                manifest = json.loads(raw)
            except ValueError as e:
                raise LakeError(f"manifest of {kind}/{key} is corrupt: {e}") from None
            problems = manifest_problems(kind, key, manifest)
            if problems:
                raise LakeError(f"artifact {kind}/{key} in {self.uri} is refused ({problems[0]})")
            local = self.path(kind, key)
            try:
                if (local / MANIFEST).is_file() and (local / MANIFEST).read_bytes() == raw:
                    mirrored = Artifact(kind, key, local, manifest)
                    if not self._problems(mirrored):
                        return mirrored
                self._mirror(kind, key, manifest, raw)
            except FileNotFoundError:
                if self._manifest_raw(kind, key) != raw:
                    continue
                raise LakeError(
                    f"{kind}/{key} in {self.uri} lacks files its manifest lists"
                ) from None
            art = Artifact(kind, key, local, manifest)
            problems = self._problems(art)
            if problems:
                raise LakeError(f"the mirrored copy of {kind}/{key} is damaged ({problems[0]})")
            return art
        raise LakeError(f"{kind}/{key} in {self.uri} keeps changing while it is read")

    def _mirror(self, kind: str, key: str, manifest: dict, raw: bytes) -> None:
        """Download the artifact into a temporary folder of the mirror, then swap it in."""
        local = self.path(kind, key)
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.parent / unique_name(TMP, key)
        prefix = self._files_prefix(kind, key, manifest)
        try:
            for name, entry in manifest["files"].items():
                dst = tmp / name  # names were checked by manifest_problems
                dst.parent.mkdir(parents=True, exist_ok=True)
                old = local / name
                if (
                    old.is_file()
                    and not old.is_symlink()
                    and old.stat().st_size == entry["bytes"]
                    and sha256_file(old) == entry["sha256"]
                ):
                    shutil.copyfile(old, dst)
                    continue
                h = hashlib.sha256()
                with self.fs.open_input_stream(f"{prefix}/{name}") as src, open(dst, "wb") as f:
                    while block := src.read(CHUNK):
                        h.update(block)
                        f.write(block)
                if h.hexdigest() != entry["sha256"]:
                    raise LakeError(
                        f"{kind}/{key}/{name} in {self.uri} does not match its manifest"
                    )
            (tmp / MANIFEST).write_bytes(raw)
            fsync_tree(tmp)
            Lake._publish(self, kind, key, tmp, replace=True)
        except BaseException:
            remove_tree(tmp)
            raise

    def list(self, kind: str | None = None, fetch: bool = True) -> builtins.list[Artifact]:
        out = []
        for k in [kind] if kind else list(KINDS):
            for info in sorted(self._ls(self._r(k)), key=lambda i: i.base_name):
                if info.type == pafs.FileType.Directory and _KEY.fullmatch(info.base_name):
                    if self.exists(k, info.base_name):
                        if fetch:
                            out.append(self.get(k, info.base_name))
                        else:
                            manifest = self._read_manifest(k, info.base_name)
                            path = self.path(k, info.base_name)
                            out.append(Artifact(k, info.base_name, path, manifest))
        return out

    def _listed(self, kind: str, key: str) -> Artifact:
        return Artifact(kind, key, self.path(kind, key), self._read_manifest(kind, key))

    # ----- writing ---------------------------------------------------------------------
    def _publish(self, kind: str, key: str, tmp: Path, replace: bool) -> None:
        old = None
        if self.exists(kind, key):
            if not replace:  # another machine committed this key first: keep theirs
                remove_tree(tmp)
                return
            old = self._read_manifest(kind, key)
        manifest = json.loads((tmp / MANIFEST).read_bytes())
        prefix = self._files_prefix(kind, key, manifest)
        for p in sorted(p for p in tmp.rglob("*") if p.is_file() and p.name != MANIFEST):
            with (
                open(p, "rb") as src,
                self.fs.open_output_stream(f"{prefix}/{p.relative_to(tmp)}") as dst,
            ):
                while block := src.read(CHUNK):
                    dst.write(block)
        self._write(self._r(kind, key, MANIFEST), (tmp / MANIFEST).read_bytes())  # the commit
        if old is not None:  # the replaced version is unreachable now: delete it
            try:
                old_prefix = self._files_prefix(kind, key, old)
            except LakeError:
                old_prefix = None
            if old_prefix is not None and old_prefix != self._r(kind, key):
                self.fs.delete_dir(old_prefix)
            elif old_prefix is not None:  # an unversioned artifact: its listed files
                for name in old.get("files", {}):
                    self._delete(f"{old_prefix}/{name}")
        Lake._publish(self, kind, key, tmp, replace=True)  # the mirror gets what we wrote

    # ----- catalog ---------------------------------------------------------------------
    def verify(self, artifacts: builtins.list[Artifact] | None = None) -> builtins.list[str]:
        """Re-hash the *remote* files against their manifests (and check the manifests)."""
        arts = self.list(fetch=False) if artifacts is None else artifacts
        problems = []
        for a in arts:
            bad = manifest_problems(a.kind, a.key, a.manifest)
            if bad:
                problems += bad
                continue
            try:
                prefix = self._files_prefix(a.kind, a.key, a.manifest)
            except LakeError as e:  # a version that is not one: reported, never followed
                problems.append(f"{a.kind}/{a.key}: {e}")
                continue
            listed = a.manifest["files"]
            remote = {
                i.path[len(prefix) + 1 :]: i
                for i in self._ls(prefix, recursive=True)
                if i.type == pafs.FileType.File
            }
            if "version" not in a.manifest:  # unversioned: other versions are not its files
                remote = {n: i for n, i in remote.items() if not n.startswith(VERSION_PREFIX)}
            for name, entry in sorted(listed.items()):
                where = f"{a.kind}/{a.key}/{name}"
                if name not in remote:
                    problems.append(f"{where}: missing")
                    continue
                if remote[name].size != entry["bytes"]:
                    problems.append(
                        f"{where}: {remote[name].size} bytes, manifest says {entry['bytes']}"
                    )
                    continue
                h = hashlib.sha256()
                with self.fs.open_input_stream(f"{prefix}/{name}") as f:
                    while block := f.read(CHUNK):
                        h.update(block)
                if h.hexdigest() != entry["sha256"]:
                    problems.append(f"{where}: sha256 mismatch")
            for name in sorted(set(remote) - set(listed) - {MANIFEST}):
                problems.append(f"{a.kind}/{a.key}/{name}: not in the manifest")
        return problems + self._lineage_problems(arts)

    def _newest_age(self, prefix: str) -> float:
        """Seconds since the newest object under ``prefix`` was written."""
        infos = [i for i in self._ls(prefix, recursive=True) if i.type == pafs.FileType.File]
        mtimes = [i.mtime.timestamp() for i in infos if i.mtime is not None]
        if not mtimes:
            return float("inf")
        return time.time() - max(mtimes)

    def garbage(  # type: ignore[override]
        self, grace: float = GRACE_S, units: bool = False
    ) -> builtins.list[str | Path]:
        """Remote uploads that no manifest names (cut short, or replaced) once their lease has
        expired and they are older than ``grace``; and the mirror's leftovers (with ``units``,
        its shelved units too)."""
        out: builtins.list[str | Path] = []
        for k in KINDS:
            for info in self._ls(self._r(k)):
                if info.type != pafs.FileType.Directory:
                    continue
                key = info.base_name
                if _KEY.fullmatch(key) and self.leases.is_held(k, key):
                    continue
                if not _KEY.fullmatch(key) or not self.exists(k, key):
                    if self._newest_age(info.path) >= grace:
                        out.append(info.path)
                    continue
                version = self._read_manifest(k, key).get("version")
                for sub in self._ls(info.path):
                    if (
                        sub.type == pafs.FileType.Directory
                        and sub.base_name.startswith(VERSION_PREFIX)
                        and sub.base_name != version
                        and age_of(sub.base_name) >= grace
                        and self._newest_age(sub.path) >= grace
                    ):
                        out.append(sub.path)
        return out + super().garbage(grace, units)

    def collect_garbage(  # type: ignore[override]
        self, dry_run: bool = False, grace: float = GRACE_S, units: bool = False
    ) -> builtins.list[str | Path]:
        found = self.garbage(grace, units)
        if not dry_run:
            for p in found:
                if isinstance(p, str):
                    self.fs.delete_dir(p)
                elif p.is_dir():
                    remove_tree(p)
                else:
                    p.unlink(missing_ok=True)
        return found


__all__ = ["LEASES", "RemoteLake", "default_cache", "open_lake"]


def open_lake(root: str | os.PathLike, create: bool = True) -> Lake:
    """A :class:`Lake` for a folder, a :class:`RemoteLake` for a URI with a scheme."""
    if "://" in str(root) and not str(root).startswith("file://"):
        return RemoteLake(str(root), create=create)
    return Lake(str(root).removeprefix("file://"), create=create)
