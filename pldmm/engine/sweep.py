"""Sweeps: a grid (or list) of ordinary pipelines whose stages fan out over an executor.

A sweep file (``pipelines/sweeps/<name>.toml``) names a base pipeline and axes::

    [sweep]
    name = "smoke"
    base = "../quickstart.toml"        # relative to the sweep file; may hold "{setting}"

    [base]                             # optional: tables merged over the base file
    train = {steps = 50}

    [axes]                             # a grid: every combination of the values
    setting = ["cartpole_force", "mountaincar_gravity"]
    seed = [0, 1]
    "collect.quality" = ["eps20", "random"]

    [[grids]]                          # and/or more grids (their cells are added)
    "model.encoder" = ["transformer", "mlp"]

    [[cells]]                          # and/or an explicit list of cells
    setting = "cartpole_length"
    "train.steps" = 100

A cell that two grids both produce is refused (name the difference in one of them).

Axes:

* ``setting`` picks the base file when ``base`` holds ``{setting}`` (the paper's settings
  differ in more than the family: Table 7's models, B.1.5's behavior budgets), else it sets
  ``[pipeline] family`` (and ``preset``, where the base names one).
* ``seed`` is a *repeat* of the model side (§5.4 "repeated five times"): it sets the seed of
  every model-side stage table (train, adapt, evaluate, ppo, combo, and the offline meta-RL
  baselines' focal, macaw, merpo), never the
  data's, so every repeat shares one behavior and one collect artifact. ``pipeline.seed``
  varies the data too.
* ``section.key`` sets one field of one table (``baselines.methods`` included); the pipeline
  loader checks it like any ``--set``.

A cell is an ordinary :class:`~pldmm.engine.spec.PipelineSpec`; its stages go through the stage
cache, so cells share every artifact whose key they share. The units of work are the distinct
(stage, key) pairs of all cells; a unit runs once its upstream units are committed. The lake is
the only shared state: a killed driver is rerun and does only the missing work; a unit killed in
a worker is rerun (Ray retries it, or the next run of the driver does) and the stage's own
resumable state (checkpoints, per-task units) picks up where it stopped.

Not built here (said so in docs/scale.md): units finer than a stage (a collect stage's per-task
units run inside their stage's unit, one after another).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
from collections.abc import Iterable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from pathlib import Path

from pldmm.engine.cache import OMRL_CODES, STAGES, StageKey, plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import (
    OPTIONAL_SECTIONS,
    SECTIONS,
    PipelineSpec,
    find_file,
    read_toml_file,
    spec_from_dict,
)
from pldmm.lake.limits import limit

# the sections a repeat reseeds
MODEL_SIDE = ("train", "adapt", "evaluate", "ppo", "combo", *OMRL_CODES)
SWEEP_KEYS = {"name", "base"}


# ----- sweep files ------------------------------------------------------------------------
@dataclass(frozen=True)
class Cell:
    """One pipeline of a sweep: the axis values that made it and its resolved spec."""

    name: str
    values: dict
    doc: dict  # the pipeline document (tables), what a worker rebuilds the spec from
    spec: PipelineSpec

    @property
    def keys(self) -> dict[str, StageKey]:
        return plan(self.spec)


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    cells: tuple[Cell, ...]


def _merge(base: dict, over: dict) -> dict:
    """Tables of ``over`` merged key by key over ``base`` (one level: pipeline tables)."""
    out = copy.deepcopy(base)
    for section, table in over.items():
        if isinstance(table, dict) and isinstance(out.get(section), dict):
            out[section] = {**out[section], **copy.deepcopy(table)}
        else:
            out[section] = copy.deepcopy(table)
    return out


def _seeded_sections(doc: dict) -> list[str]:
    """The model-side tables of ``doc`` whose config has a ``seed`` field."""
    tables = {**SECTIONS, **OPTIONAL_SECTIONS}
    out = []
    for s in MODEL_SIDE:
        cls = tables.get(s)
        if cls is None or not any(f.name == "seed" for f in dataclasses.fields(cls)):
            continue
        if s in SECTIONS or s in doc:  # an optional stage is reseeded only where it runs
            out.append(s)
    return out


def _apply(doc: dict, axis: str, value, base_template: str | None) -> dict:
    doc = copy.deepcopy(doc)
    if axis == "setting":
        if base_template is None or "{setting}" not in base_template:
            head = doc.setdefault("pipeline", {})
            head["family"] = value
            if "preset" in head:  # the paper's settings follow the setting they are for
                head["preset"] = value
    elif axis == "seed":
        if not isinstance(value, int) or isinstance(value, bool):
            raise PipelineError(f"axis seed: expected integers, got {value!r}")
        for s in _seeded_sections(doc):
            doc.setdefault(s, {})["seed"] = value
    elif "." in axis:
        section, key = axis.split(".", 1)
        if not section or not key:
            raise PipelineError(f"unknown axis {axis!r}: expected setting, seed or section.key")
        table = doc.setdefault(section, {})
        if not isinstance(table, dict):
            raise PipelineError(f"axis {axis!r}: [{section}] is not a table")
        table[key] = value
    else:
        raise PipelineError(f"unknown axis {axis!r}: expected setting, seed or section.key")
    return doc


def _cell_name(values: dict) -> str:
    return ",".join(
        f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in values.items()
    )


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep file (a path, or a built-in sweep's name such as ``claims``) and expand
    it into cells; :class:`PipelineError` on bad input."""
    path = find_file(path, "sweep")
    doc = read_toml_file(path, "sweep file")
    unknown = sorted(set(doc) - {"sweep", "base", "axes", "grids", "cells"})
    if unknown:
        raise PipelineError(
            f"sweep file has unknown tables {unknown} (known: sweep, base, axes, grids, cells)"
        )
    head = doc.get("sweep", {})
    if not isinstance(head, dict) or sorted(set(head) - SWEEP_KEYS):
        raise PipelineError(f"[sweep] takes only {sorted(SWEEP_KEYS)}")
    name = head.get("name", path.stem)
    template = head.get("base")
    if template is not None and not isinstance(template, str):
        raise PipelineError("[sweep] base must be a path (a string)")
    inline = doc.get("base", {})
    if not isinstance(inline, dict):
        raise PipelineError("[base] must be a table of pipeline tables")

    grids = doc.get("grids", [])
    if not isinstance(grids, list) or not all(isinstance(g, dict) for g in grids):
        raise PipelineError("[[grids]] must be an array of tables: axis = [values, ...]")
    axes = doc.get("axes", {})
    if not isinstance(axes, dict):
        raise PipelineError("[axes] must be a table: axis = [values, ...]")
    listed = doc.get("cells", [])
    if not isinstance(listed, list) or not all(isinstance(c, dict) for c in listed):
        raise PipelineError("[[cells]] must be an array of tables")
    combos: list[dict] = []
    count, cap = len(listed), limit("SWEEP_CELLS")
    for grid in [*([axes] if axes else []), *grids, {}]:  # {}: the listed cells alone
        for axis, values in grid.items():
            if not isinstance(values, list) or not values:
                raise PipelineError(f"axis {axis!r} must be a non-empty list of values")
        count += math.prod(len(values) for values in grid.values()) if grid else 0
        if count > cap:  # counted before a single cell is built
            raise PipelineError(
                f"sweep {str(path)!r} has {count:,} cells or more, over the cap of {cap:,} "
                "(sweep cells; raise it with PLDMM_LIMIT_SWEEP_CELLS)"
            )
        if not grid:
            continue
        combos += [dict(zip(grid, vs)) for vs in itertools.product(*grid.values())]
    combos += [dict(c) for c in listed]
    if not combos:
        raise PipelineError(
            f"sweep {str(path)!r} has no cells: give [axes], [[grids]] or [[cells]]"
        )

    cells, seen = [], set()
    for values in combos:
        base_doc: dict = {}
        if template is not None:
            base_path = template
            if "{setting}" in template:
                if "setting" not in values:
                    raise PipelineError(f"base {template!r} needs a setting axis or cell value")
                base_path = template.replace("{setting}", str(values["setting"]))
            base_doc = read_toml_file(path.parent / base_path, "base pipeline")
        cell_doc = _merge(base_doc, inline)
        for axis, value in values.items():
            cell_doc = _apply(cell_doc, axis, value, template)
        cname = _cell_name(values)
        if cname in seen:
            raise PipelineError(f"sweep {str(path)!r} lists the cell {cname!r} twice")
        seen.add(cname)
        cell_doc.setdefault("pipeline", {}).setdefault("name", f"{name}[{cname}]")
        try:
            spec = spec_from_dict(copy.deepcopy(cell_doc))
        except PipelineError as e:
            raise PipelineError(f"cell {cname!r}: {e}") from None
        cells.append(Cell(cname, values, cell_doc, spec))
    return Sweep(name, path, tuple(cells))


# ----- units of work ----------------------------------------------------------------------
@dataclass(frozen=True)
class Unit:
    """One stage of one or more cells (cells that share a key share the unit)."""

    stage: str
    key: str
    kind: str
    cell: int  # the first cell that needs it: the one whose spec a worker builds
    deps: tuple[str, ...]  # keys of the upstream units
    imported: bool = False  # an imported dataset: never built, must be in the lake


def units_of(sweep: Sweep) -> dict[str, Unit]:
    """The distinct (stage, key) units of every cell, upstream before downstream."""
    units: dict[str, Unit] = {}
    for i, cell in enumerate(sweep.cells):
        for stage, k in cell.keys.items():
            if k.key in units:
                continue
            imported = k.inputs.get("stage") == "import"
            deps = tuple(k.inputs.get("upstream", {}).values())
            units[k.key] = Unit(stage, k.key, k.kind, i, deps, imported)
    return units


# ----- scheduling -------------------------------------------------------------------------
NOT_NEEDED = "not needed"  # missing, but everything made from it is committed
PUBLISHED = "published"  # missing here, held by a published lake, and nothing left reads it
FINISHED = ("done", "cached", NOT_NEEDED, PUBLISHED)


def unit_status(
    units: dict[str, Unit],
    cached: AbstractSet[str],
    held: AbstractSet[str] = frozenset(),
    wanted: AbstractSet[str] = frozenset(),
) -> dict[str, str]:
    """Each unit's status before anything runs: ``cached`` (in the working lake), else
    ``pending`` (to be made) when a unit to be made lies downstream of it (a stage may read
    any artifact upstream of its inputs), or when it is a product
    (nothing reads it: an evaluate, a policy stage) that no lake holds, or when it is
    ``wanted`` (to be made whatever reads it: a stage redone with ``--force``); else ``published``
    (``held``: a published lake has it, its payload perhaps left out, and nothing left to
    make reads it), else ``not needed`` (every unit that reads it is finished).

    This is what lets a lake restored from a published one (:mod:`pldmm.lake.publish`,
    whose size rule and ``--lean`` leave bulky payloads out, so those artifacts are not
    restored) resume a sweep without remaking what its finished cells were made from; a unit
    is remade as soon as something that reads it is to be made."""
    dependents: dict[str, list[str]] = {}
    for key, u in units.items():
        for d in u.deps:
            dependents.setdefault(d, []).append(key)
    status: dict[str, str] = {}
    read: dict[str, bool] = {}  # whether a unit to be made reads it, directly or through others
    for key in reversed(list(units)):  # units_of lists upstream first: dependents decide first
        below = dependents.get(key, [])
        # a stage may read any artifact upstream of its own inputs (evaluate reads the model
        # through adapt's), so what a pending unit needs is its whole upstream closure
        read[key] = any(status[d] == "pending" or read[d] for d in below)
        if key in cached:
            status[key] = "cached"
        elif read[key] or key in wanted:
            status[key] = "pending"
        elif key in held:
            status[key] = PUBLISHED
        elif below:
            status[key] = NOT_NEEDED
        else:
            status[key] = "pending"
    return status


def not_needed(units: dict[str, Unit], have: set[str]) -> set[str]:
    """The missing units (not in ``have``) whose every dependent unit is in ``have`` or itself
    not needed (:func:`unit_status`)."""
    return {k for k, s in unit_status(units, have).items() if s == NOT_NEEDED}


@dataclass
class SweepState:
    """Where a sweep stands: per unit ``done``/``cached``/``failed``/``blocked``/``pending``/
    ``stopped`` (on request, its saved state kept for the next run),
    or ``not needed`` (:func:`not_needed`), which counts as finished."""

    units: dict[str, Unit]
    status: dict[str, str] = field(default_factory=dict)
    reasons: dict[str, str] = field(default_factory=dict)  # key -> one line, for failures
    seconds: dict[str, float] = field(default_factory=dict)

    def cell_status(self, sweep: Sweep) -> list[dict]:
        rows = []
        for cell in sweep.cells:
            keys = [k.key for k in cell.keys.values()]
            states = [self.status.get(k, "pending") for k in keys]
            if all(s in FINISHED for s in states):
                state = "done"
            elif any(s == "failed" for s in states) or any(s == "blocked" for s in states):
                state = "failed"
            elif any(s == "running" for s in states):
                state = "running"
            elif any(s == "stopped" for s in states):
                state = "stopped"
            else:
                state = "pending"
            why = next((self.reasons[k] for k in keys if k in self.reasons), None)
            rows.append(
                {
                    "cell": cell.name,
                    "state": state,
                    "reason": why,
                    "stages_done": sum(s in FINISHED for s in states),
                    "stages": len(states),
                }
            )
        return rows


def sweep_results(sweep: Sweep, lake) -> list[dict]:
    """Every cell's results (the evaluate artifact's rows, plus ppo/combo returns) if done."""
    from pldmm.engine.runner import collect_results

    units = units_of(sweep)
    have = {k for k, u in units.items() if lake.exists(u.kind, k)}
    done = have | not_needed(units, have)  # what results read is a product: always in `have`
    out = []
    for cell in sweep.cells:
        keys = cell.keys
        if all(k.key in done for k in keys.values()):
            out.append(
                {
                    "cell": cell.name,
                    "values": cell.values,
                    "keys": {s: k.key for s, k in keys.items()},
                    "results": collect_results(lake, keys),
                }
            )
    return out


def lake_state(sweep: Sweep, lake, published=None) -> SweepState:
    """What the lakes alone say: each unit's :func:`unit_status` (``published``: a published
    lake whose artifacts count as made where nothing left reads them)."""
    units = units_of(sweep)
    state = SweepState(units)
    cached = {key for key, u in units.items() if lake.exists(u.kind, key)}
    held = {key for key, u in units.items() if published and published.exists(u.kind, key)}
    state.status.update(unit_status(units, cached, held))
    return state


def stage_order(stage: str) -> int:
    return STAGES.index(stage)


def iter_missing(state: SweepState) -> Iterable[Unit]:
    return (u for k, u in state.units.items() if state.status.get(k) not in FINISHED)
