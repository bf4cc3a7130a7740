"""Seeded task samplers for the offline meta-RL families (paper §5.1.2, Appendix B.2).

Each such family draws 20 training and 20 test tasks from its task distribution (B.2.2). The
draws use a fixed seed written in the family's module, so the two lists are the same on every
import; they are stored as plain tuples on the family.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .base import Params

N_TRAIN = 20
N_TEST = 20


def sample_split(
    seed: int, draw: Callable[[np.random.Generator], dict[str, float]]
) -> tuple[tuple[Params, ...], tuple[Params, ...]]:
    """``N_TRAIN`` training tasks, then ``N_TEST`` test tasks, all drawn i.i.d. by ``draw``
    from one generator seeded with ``seed``."""
    rng = np.random.default_rng(seed)
    tasks = [{k: float(v) for k, v in draw(rng).items()} for _ in range(N_TRAIN + N_TEST)]
    return tuple(tasks[:N_TRAIN]), tuple(tasks[N_TRAIN:])
