"""Where a run's tensors live: ``cpu`` or ``cuda[:N]`` (``[pipeline] device``, ``--device``).

The convention of the method package: a computation runs on the device of what it is given.
A model is moved to the device once (the pipeline's loaders do it); what adaptation, the
planners, PPO's model env, COMBO and the offline meta-RL baselines create is created on the
device of that model or of the data handed to them (:func:`device_of`), and the data are moved
there once, not per step. Results go back to the CPU only at the edge: a real env's step, a
number for JSON, an array or a tensor file for the lake. Nothing falls back to the CPU
silently: a device that this machine lacks is refused, with one line, before anything runs
(:func:`runtime_device`, which the pipelines call in one place for every stage).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn

KINDS = ("cpu", "cuda")  # the device types pldmm runs on


class DeviceError(ValueError):
    """A device string that names no supported device, or one this machine lacks."""


def parse_device(name: str) -> torch.device:
    """``name`` as a torch device of a supported kind (``cpu``, ``cuda``, ``cuda:1``, ...);
    :class:`DeviceError` otherwise. Availability is not checked (:func:`runtime_device`)."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise DeviceError(f"{name!r} is not a torch device (cpu, cuda, cuda:1, ...)") from None
    if device.type not in KINDS:
        raise DeviceError(f"{name!r}: pldmm runs on cpu or cuda[:N], not on {device.type}")
    return device


def runtime_device(name: str) -> torch.device:
    """:func:`parse_device`, and a :class:`DeviceError` when this machine has no such device
    (no CUDA, or fewer GPUs than the index asks for): the one check before a run starts."""
    device = parse_device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
            raise DeviceError(
                f"{name!r}: this machine has no CUDA device (torch {torch.__version__}, {build})"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise DeviceError(f"{name!r}: this machine has {count} CUDA device(s)")
    return device


def device_of(module: nn.Module) -> torch.device:
    """The device of ``module``'s first parameter or buffer (the CPU for an empty module)."""
    for p in module.parameters():
        return p.device
    for b in module.buffers():
        return b.device
    return torch.device("cpu")


def generator_on(device: torch.device | str, seed: int) -> torch.Generator:
    """A generator on ``device`` seeded with ``seed``: random draws are made where they are
    used (a CUDA generator's stream differs from the CPU's, so results depend on the device,
    which the stage keys hash)."""
    return torch.Generator(device=device).manual_seed(seed)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Inside, the global CPU generator draws as seeded with ``seed``; outside, its state is
    what it was (every network is initialized this way, on the CPU, then moved to its device,
    so its initial weights do not depend on the device or on what ran before)."""
    with torch.random.fork_rng(devices=[]):
        torch.random.default_generator.manual_seed(seed)
        yield


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in it (nested dicts, lists, tuples) on the CPU: what goes
    into the lake (a tensor file must load on any machine)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def synchronize(device: torch.device | str) -> None:
    """Wait for the work queued on ``device`` (a CUDA stream runs ahead of Python): what a
    timer reads after it is the work's time. A no-op on the CPU."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def describe(device: torch.device | str) -> dict[str, Any]:
    """``{"device", "device_name"}`` for a benchmark's record: the GPU's name on CUDA."""
    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return {"device": str(device), "device_name": name}
