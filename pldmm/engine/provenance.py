"""Where a committed artifact came from: enough to rerun exactly that artifact.

Every stage's manifest carries a ``provenance`` block beside its ``timing``, written by
:func:`pldmm.stages.run_stage` and never part of the artifact's identity (the key and
:func:`pldmm.lake.store.manifest_digest` ignore it, so two machines that compute the same artifact
agree on it):

* ``project``: the package version; the git commit of the checkout the code ran from, and
  whether its tracked source differed from that commit (``dirty``), where the code runs from a
  git checkout; and always ``source_digest``, the sha256 of the project's Python sources (the
  packages ``pldmm_offline`` and ``pldmm``, named by their installed paths), so an installed
  copy without git history can still be matched to a commit.
* ``command``: the command line that asked for the work (for a sweep unit, the driver's, with
  the cell's name in ``pipeline``), with the program named by its basename.
* ``machine``: CPU count and model, torch version and build, the device and its name, Python
  and OS. Never the host name, the user or a path.
* ``started``: the UTC time the stage began (the manifest's ``created`` is when it committed).

Wall and CPU seconds are the manifest's ``timing`` (``seconds``, ``cpu_seconds``, and for a
stage of some length :func:`speed_probe`'s ``probe_cpu_s``). The module
imports torch only when a block is made, so a sweep driver that records its command stays light.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]  # the checkout, when the code runs from one
PACKAGES = ("pldmm_offline", "pldmm", "lake", "cli", "pipelines")  # its folders git checks

_command: str | None = None  # set by the CLI or a sweep worker; else this process's argv


def set_command(command: str | None) -> None:
    """Record ``command`` as the command line of the work this process does from now on."""
    global _command
    _command = command


def command_line(argv: list[str] | None = None) -> str:
    """``argv`` (default: this process's) as a shell-quoted line, the program by basename."""
    argv = list(sys.argv if argv is None else argv)
    if argv:
        argv[0] = os.path.basename(argv[0])
    return shlex.join(argv)


def current_command() -> str:
    return _command if _command is not None else command_line()


def source_files() -> dict[str, Path]:
    """The project's Python sources by their installed path (``pldmm/lake/store.py``), found
    through the import system (``find_spec``: where each package lives; only ``pldmm`` itself
    is imported), so a checkout and an installed wheel name them alike."""
    out: dict[str, Path] = {}
    for package in ("pldmm_offline", "pldmm", "pldmm.lake", "pldmm.cli"):
        spec = importlib.util.find_spec(package)
        if spec is None or spec.origin is None:
            raise RuntimeError(f"the project's package {package} is not importable")
        folder, prefix = Path(spec.origin).resolve().parent, package.replace(".", "/")
        for p in folder.rglob("*.py"):
            out[f"{prefix}/{p.relative_to(folder).as_posix()}"] = p
    return dict(sorted(out.items()))


@functools.cache
def source_digest() -> str:
    """sha256 over the project's Python sources (installed path and bytes, in sorted order)."""
    h = hashlib.sha256()
    for name, p in source_files().items():
        h.update(name.encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return h.hexdigest()


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@functools.cache
def project() -> dict:
    """The project block (module doc), computed once per process."""
    try:
        ver = version("pldmm-offline")
    except PackageNotFoundError:
        ver = None
    out: dict = {"version": ver, "source_digest": source_digest()}
    if (ROOT / ".git").exists() and (commit := _git("rev-parse", "HEAD")):
        changed = _git("status", "--porcelain", "--untracked-files=no", "--", *PACKAGES)
        out |= {"commit": commit, "dirty": bool(changed) if changed is not None else None}
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.cache
def _machine_static() -> dict:
    import torch

    return {
        "cpus": os.cpu_count(),
        "cpu": _cpu_model(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "os": f"{platform.system()} {platform.release()}",
    }


def machine(device: Any = "cpu") -> dict:
    """This machine as the block records it, for work on ``device`` (a torch device or name)."""
    import torch

    from pldmm_offline.device import describe

    return {**_machine_static(), **describe(device), "torch_threads": torch.get_num_threads()}


def speed_probe() -> float:
    """CPU seconds of a fixed fp32 workload on one thread, the fastest of three runs: a 4-layer,
    256-wide tanh MLP's forward and backward pass over 256 rows (about 2e8 multiply-accumulates,
    a few hundredths of a second). A stage records it beside its timing, and ``sweep plan``
    scales each unit's recorded seconds by the probe now over the probe then
    (:class:`pldmm.engine.estimate.RateBook`), so units timed on a machine twice as slow
    forecast half their seconds here. It draws from its own generator, never torch's global
    one, and leaves the thread count as it found it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(256, 256, generator=g)
        ws = [(torch.randn(256, 256, generator=g) / 16).requires_grad_() for _ in range(4)]
        best = math.inf
        for _ in range(3):
            t0 = time.process_time()
            h = x
            for w in ws:
                h = torch.tanh(h @ w)
            h.sum().backward()  # type: ignore[no-untyped-call]
            best = min(best, time.process_time() - t0)
        return round(best, 6)
    finally:
        torch.set_num_threads(threads)


def provenance(device: Any, started: float, pipeline: str) -> dict:
    """The provenance block of one stage of the pipeline named ``pipeline`` (a sweep's cell
    is named ``SWEEP[CELL]``) that began at ``started`` (``time.time()``)."""
    return {
        "project": project(),
        "command": current_command(),
        "machine": machine(device),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "pipeline": pipeline,
    }
