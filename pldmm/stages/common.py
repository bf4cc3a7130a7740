"""What several stages share: the paper's planners from ``[evaluate]`` (:func:`planner_for`),
sealed units of work in the lake's scratch space (:class:`WorkUnits`) and reproducible
``.npz`` files (:func:`write_npz`)."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from pldmm.engine import stopping
from pldmm.lake.work import WorkArea
from pldmm_offline.device import generator_on
from pldmm_offline.evaluation import (
    EvaluateConfig,
)
from pldmm_offline.families import TaskFamily
from pldmm_offline.families.base import RewardFn
from pldmm_offline.planning import (
    CEMConfig,
    CEMPlanner,
    Dynamics,
    EpisodeModels,
    RandomShootingConfig,
    RandomShootingMPC,
)


def planner_for(
    cfg: EvaluateConfig,
    fam: TaskFamily,
    model: Dynamics | EpisodeModels,
    reward_fn: RewardFn | None,
    seed: int | Sequence[int],
    group_size: int = 0,
    device: torch.device | str = "cpu",
) -> RandomShootingMPC | CEMPlanner:
    """PerSim's planners (§4.3, §5.4) under ``[evaluate]`` ``cfg``: random shooting for
    discrete action spaces, CEM for boxes; zero ``candidates``/``horizon`` leave the planner's
    own default. ``reward_fn=None`` plans with the model's own reward (a reward-varying model;
    an :class:`EpisodeModels` brings each episode's reward and ignores ``reward_fn``);
    ``model`` is planned as given (a caller wanting ``planning_precision`` passes
    ``pm.for_planning(...)``). A list of seeds plans that many groups of ``group_size``
    episodes at once, each group drawing as a planner of its seed alone would. The planner
    draws and plans on ``device``, where ``model`` must be."""
    space = fam.env(fam.nominal).action_space
    generator: torch.Generator | list[torch.Generator]
    if isinstance(seed, int):
        generator = generator_on(device, seed)
    else:
        generator = [generator_on(device, int(s)) for s in seed]
    sizes: dict[str, Any] = {
        k: v for k, v in (("candidates", cfg.candidates), ("horizon", cfg.horizon)) if v
    }
    bonus = fam.planning_bonus
    if isinstance(space, gym.spaces.Discrete):
        rs = dataclasses.replace(RandomShootingConfig(warm_start=cfg.warm_start), **sizes)
        return RandomShootingMPC(
            model, reward_fn, fam.termination_fn, int(space.n), rs, generator, bonus, group_size
        )
    cem = CEMConfig(
        elites=cfg.elites,
        iterations=cfg.iterations,
        init_std=cfg.init_std,
        smoothing=cfg.smoothing,
        warm_start=cfg.warm_start,
    )
    cem = dataclasses.replace(cem, **sizes)
    assert isinstance(space, gym.spaces.Box)
    low, high = (torch.as_tensor(b, device=device) for b in (space.low, space.high))
    return CEMPlanner(
        model, reward_fn, fam.termination_fn, low, high, cem, generator, bonus, group_size
    )


class WorkUnits:
    """Finished pieces of a stage's work, kept in the lake's scratch space until the commit.

    Each unit is one sealed file (:meth:`pldmm.lake.work.WorkArea.file_unit`: written whole under a
    unique name, hashed, renamed), so a killed run resumes at the first missing unit:
    evaluate's units are one test task's prediction errors and one repeat of its MPC episodes.
    The value is computed only when the unit is missing.
    """

    def __init__(self, work: WorkArea) -> None:
        self.work = work

    def has(self, name: str, suffix: str = ".json") -> bool:
        """Whether the unit ``name`` (a JSON unit, or ``suffix`` ``.npz``) is finished and
        matches its seal."""
        return self.work.ready_file_unit(f"{name}{suffix}") is not None

    def put(self, name: str, value: dict) -> None:
        """Write the JSON unit ``name`` whole."""
        self.work.put_file_unit(f"{name}.json", lambda p: p.write_text(json.dumps(value)))

    def put_arrays(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Write the ``.npz`` unit ``name`` whole."""
        self.work.put_file_unit(f"{name}.npz", lambda p: write_npz(p, arrays))

    def _file(self, name: str, write: Callable[[Path], object]) -> Path:
        """:meth:`~pldmm.lake.work.WorkArea.file_unit`, with a stop point before a missing
        unit is computed (its seal checked once)."""
        if (path := self.work.ready_file_unit(name)) is not None:
            return path
        stopping.check(f"unit {name}")
        return self.work.put_file_unit(name, write)

    def json(self, name: str, compute: Callable[[], dict]) -> dict:
        """The JSON unit ``name``, computed first if it is missing."""
        path = self._file(f"{name}.json", lambda p: p.write_text(json.dumps(compute())))
        return json.loads(path.read_text())

    def arrays(self, name: str, compute: Callable[[], dict[str, np.ndarray]]) -> Path:
        """The ``.npz`` unit ``name``, computed first if it is missing."""
        return self._file(f"{name}.npz", lambda p: write_npz(p, compute()))


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A compressed ``.npz`` that ``np.load`` reads, with fixed entry dates, so the same arrays
    give the same bytes (``np.savez_compressed`` stamps each entry with the current time)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w") as f:
                np.lib.format.write_array(f, np.asarray(value), allow_pickle=False)
