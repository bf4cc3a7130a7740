"""The latents that adapt artifacts fixed, read back for the report: one set per run (the
t-SNE figures, C7's nearest-neighbour rate) and where a linear probe places each test task.

**The probe** (a diagnostic of ours beside C3 and C7; the paper has none). For one run's test
latents (K per test task), take the tasks inside the training range, centre their latents and
find their main axis (the first principal component); map the position along it to the task
parameter by least squares over those latents. A test task's *reading* is the mean of that map
over its K latents. In range the readings fit by construction (the fit's R² says how well one
axis carries the parameter); out of range they say whether the encoder extrapolates: latents
that move on along the axis as the parameter does read near the task's own parameter, latents
that stay inside what training showed read near the range's edge. One axis, because the in-range
test tasks are few (three on CartPole(force)) and a fit in all Z dimensions would pass through
them exactly whatever the latents do outside. It needs two in-range parameters at least, and it
reads the family's first parameter.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from pldmm.lake.store import Artifact, Lake
from pldmm.lake.tensors import load_pt
from pldmm.lake.union import LakeSet
from pldmm.report.gather import Run


@dataclass(frozen=True)
class Probe:
    """Where the probe places each test task (:mod:`module docs <pldmm.report.latents>`)."""

    r2: float  # of the in-range fit
    reading: dict[str, float]  # test task -> the parameter its latents read as


@dataclass(frozen=True)
class LatentSet:
    """The fixed latents of one adapt artifact: one row per member, labelled by test task."""

    run: str  # "setting / data / method [variant] seed"
    z: list[list[float]]
    labels: list[str]  # task id per row
    params: list[float]  # the task's (first) parameter per row
    method: str = "pldmm"  # whose latents: the run's model, or a [baselines] method's code
    where: tuple[str, str | None] = ("", None)  # (setting, data)
    variant: str = ""
    seed: int | None = None
    in_range: frozenset[str] = field(default_factory=frozenset)  # the in-range test tasks

    def same_task_neighbour(self) -> float:
        """Share of latents whose nearest other latent (Euclidean) is of the same task."""
        import numpy as np

        z = np.asarray(self.z, dtype=np.float64)
        d = ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        nearest = d.argmin(1)
        labels = np.asarray(self.labels)
        return float((labels[nearest] == labels).mean())

    def probe(self) -> Probe | None:
        """The one-axis probe; None with fewer than two in-range parameters, or latents that
        do not vary in range."""
        import numpy as np

        z = np.asarray(self.z, dtype=np.float64)
        p = np.asarray(self.params, dtype=np.float64)
        inside = np.asarray([t in self.in_range for t in self.labels])
        if len(set(p[inside].tolist())) < 2:
            return None
        centre = z[inside].mean(0)
        _, s, vt = np.linalg.svd(z[inside] - centre, full_matrices=False)
        if not s.size or s[0] <= 0:
            return None
        axis = (z - centre) @ vt[0]
        slope, offset = np.polyfit(axis[inside], p[inside], 1)
        read = slope * axis + offset
        spread = ((p[inside] - p[inside].mean()) ** 2).sum()
        r2 = 1.0 - float(((read[inside] - p[inside]) ** 2).sum() / spread)
        labels = np.asarray(self.labels)
        return Probe(r2, {t: float(read[labels == t].mean()) for t in sorted(set(self.labels))})


def latent_sets(lake: Lake | LakeSet | None, found: Sequence[Run]) -> list[LatentSet]:
    """The latents each run's adapt artifact fixed (methods with a latent per member only)."""
    return _sets((run, run.method, run.adapt) for run in found)


def baseline_latent_sets(found: Sequence[Run]) -> list[LatentSet]:
    """The latents of the [baselines] methods' adapt artifacts each run read (PLDMM's
    ablations keep theirs; CaDM and PerSim store none)."""
    return _sets((run, code, adapt) for run in found for code, adapt in run.baseline_adapts.items())


def _sets(adapts: Iterable[tuple[Run, str, Artifact | None]]) -> list[LatentSet]:
    return [
        got for run, method, adapt in adapts if (got := _latent_set(run, method, adapt)) is not None
    ]


def _latent_set(run: Run, method: str, adapt: Artifact | None) -> LatentSet | None:
    import torch

    if adapt is None or "latents.pt" not in adapt.manifest.get("files", {}):
        return None
    try:
        saved = load_pt(adapt.file("latents.pt"))
    except Exception:  # noqa: BLE001  (an artifact of another version: no figure)
        return None
    results = run.evaluate.metrics["results"]
    params = {r["task_id"]: float(r["param"]) for r in results}
    inside = frozenset(r["task_id"] for r in results if r.get("in_range"))
    z, labels, ps = [], [], []
    for tid, entry in saved.items():
        lat = entry.get("z") if isinstance(entry, dict) else None
        if not isinstance(lat, torch.Tensor) or lat.ndim != 2 or tid not in params:
            continue
        z += lat.double().tolist()
        labels += [tid] * lat.shape[0]
        ps += [params[tid]] * lat.shape[0]
    if len(z) < 4:
        return None
    name = f"{run.setting} / {run.data} / {method}" + (f" [{run.variant}]" if run.variant else "")
    where = (run.setting, run.data)
    return LatentSet(
        f"{name} seed {run.seed}", z, labels, ps, method, where, run.variant, run.seed, inside
    )


@dataclass(frozen=True)
class ProbeRow:
    """The probe over the seeds of one (setting, data, method, variant)."""

    where: tuple[str, str | None]
    method: str
    variant: str
    seeds: tuple[int, ...]
    r2: float  # the lowest in-range R² among the seeds
    params: dict[str, float]  # test task -> its parameter
    in_range: frozenset[str]
    readings: dict[str, tuple[float, float, float]]  # test task -> (mean, min, max) over seeds


def probe_rows(sets: Sequence[LatentSet]) -> list[ProbeRow]:
    """One row per (setting, data, method, variant) whose latents the probe reads, with the
    first set of each seed (grids share a seed's models)."""
    groups: dict[tuple, dict[int, tuple[LatentSet, Probe]]] = defaultdict(dict)
    for ls in sets:
        if ls.seed is None or (found := ls.probe()) is None:
            continue
        groups[(ls.where, ls.method, ls.variant)].setdefault(ls.seed, (ls, found))
    rows = []

    def order(item: tuple) -> tuple:  # per setting, PLDMM's own first
        (where, method, variant), _ = item
        return (str(where), method != "pldmm", method, variant)

    for (where, method, variant), by_seed in sorted(groups.items(), key=order):
        seeds = tuple(sorted(by_seed))
        first = by_seed[seeds[0]][0]
        params = dict(zip(first.labels, first.params))
        tasks = sorted(set.intersection(*(set(p.reading) for _, p in by_seed.values())))
        readings = {}
        for t in tasks:
            values = [by_seed[s][1].reading[t] for s in seeds]
            readings[t] = (statistics.fmean(values), min(values), max(values))
        r2 = min(p.r2 for _, p in by_seed.values())
        rows.append(ProbeRow(where, method, variant, seeds, r2, params, first.in_range, readings))
    return rows
