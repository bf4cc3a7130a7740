"""Storage benchmark: Parquet against HDF5 on a HalfCheetah-shaped dataset.

Numbers for notes, never for tests. Both formats write and read the same columns in the same
process; sizes are compared with the raw float32/int arrays.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from pldmm.lake.transitions import read_task, write_any


def synthetic_columns(
    transitions: int, obs_dim: int = 18, action_dim: int = 6, length: int = 1000, seed: int = 0
) -> dict[str, np.ndarray]:
    """Chained random-walk episodes of ``length`` steps (HalfCheetah: 18-dim obs, 6-dim action)."""
    rng = np.random.default_rng(seed)
    episodes = transitions // length
    walk = np.cumsum(rng.normal(0, 0.05, size=(episodes, length + 1, obs_dim)), axis=1)
    walk = walk.astype(np.float32)
    n = episodes * length
    step = np.tile(np.arange(length, dtype=np.int32), episodes)
    return {
        "episode": np.repeat(np.arange(episodes, dtype=np.int64), length),
        "step": step,
        "obs": walk[:, :-1].reshape(n, obs_dim),
        "action": rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32),
        "next_obs": walk[:, 1:].reshape(n, obs_dim),
        "reward": rng.normal(size=n).astype(np.float32),
        "terminated": np.zeros(n, bool),
        "truncated": step == length - 1,
    }


def storage_benchmark(transitions: int = 500_000, repeats: int = 2) -> dict:
    cols = synthetic_columns(transitions)
    n = len(cols["obs"])
    raw_bytes = sum(c.nbytes for c in cols.values())
    out: dict = {"transitions": n, "raw_mb": raw_bytes / 1e6}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("parquet", "hdf5"):
            folder = Path(tmp) / fmt
            t0 = time.perf_counter()
            for _ in range(repeats):
                path = write_any(folder, "train-00", cols, {}, fmt)
            write_s = (time.perf_counter() - t0) / repeats
            t0 = time.perf_counter()
            for _ in range(repeats):
                back, _ = read_task(folder, "train-00")
            read_s = (time.perf_counter() - t0) / repeats
            assert np.array_equal(back["obs"], cols["obs"])
            size = path.stat().st_size
            out[fmt] = {
                "write_transitions_per_s": n / write_s,
                "write_mb_per_s": raw_bytes / 1e6 / write_s,
                "read_transitions_per_s": n / read_s,
                "read_mb_per_s": raw_bytes / 1e6 / read_s,
                "file_mb": size / 1e6,
                "size_vs_raw": size / raw_bytes,
            }
    return out
