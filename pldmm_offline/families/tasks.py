"""Task sets: the parameter values a pipeline trains and tests on.

By default a pipeline uses its family's split (paper Table 5, or the seeded draws of §5.1.2).
A :class:`TaskSet` replaces it with any values the family accepts: listed one by one, spaced
evenly between two points, or drawn from the family's task distribution. Whether a test task is
"in range" is then judged against the training tasks actually used: per parameter, inside the
smallest box holding every training task (the paper's Table 5 ranges are exactly that box for
its own split). Choices the paper leaves open, made here: a listed task may leave parameters out
(they take the family's ``nominal`` value); ``evenly`` spaces points on the segment from ``low``
to ``high`` (the family's training range by default); ``sample`` uses the family's
``sample_task`` where it has one and otherwise draws each parameter uniformly from its training
range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import Params, TaskFamily


class TaskSetError(ValueError):
    """A task the family does not know or refuses (one readable line)."""


@dataclass(frozen=True)
class TaskSet:
    """The train and test tasks of a pipeline and the range that ``in_range`` judges against.

    Attributes:
        train: parameter values of the training tasks.
        test: parameter values of the test tasks.
        train_range: inclusive ``(low, high)`` per parameter.
    """

    train: tuple[Params, ...]
    test: tuple[Params, ...]
    train_range: Mapping[str, tuple[float, float]]

    def in_range(self, task: Params) -> bool:
        """True when every parameter of ``task`` lies inside ``train_range``."""
        return all(lo <= float(task[p]) <= hi for p, (lo, hi) in self.train_range.items())

    def to_dict(self) -> dict[str, Any]:
        return {"train": [dict(t) for t in self.train], "test": [dict(t) for t in self.test]}


def family_tasks(family: TaskFamily) -> TaskSet:
    """The family's own split and training range."""
    return TaskSet(tuple(family.train_tasks), tuple(family.test_tasks), dict(family.train_range))


def training_hull(params: Sequence[str], train: Sequence[Params]) -> dict[str, tuple[float, float]]:
    """Per parameter, ``(min, max)`` over the training tasks."""
    return {p: (min(float(t[p]) for t in train), max(float(t[p]) for t in train)) for p in params}


DOMAIN_SPAN = 1000.0
"""How far beyond its declared tasks a family without a ``domain`` accepts a parameter."""


def param_domain(family: TaskFamily) -> dict[str, tuple[float, float]]:
    """The inclusive ``(low, high)`` that :func:`check_task` accepts per parameter.

    The family's own :attr:`TaskFamily.domain` where it gives one. Otherwise a rule from what
    the family declares (its nominal task, training range, train and test tasks): a parameter
    whose declared values are all positive (a mass, a force, a length, a scale factor) must
    stay positive, within ``DOMAIN_SPAN`` times below the smallest and above the largest of
    them; any other parameter within ``DOMAIN_SPAN`` times the largest magnitude, either sign.
    So ``force = -1e30`` for CartPole (declared 3 to 18) is refused: its env would accept it
    and produce nothing but diverging states.
    """
    own = dict(family.domain or {})
    out = {}
    for p in family.params:
        if p in own:
            lo, hi = own[p]
            out[p] = (float(lo), float(hi))
            continue
        values = [float(family.nominal[p]), *(float(b) for b in family.train_range[p])]
        values += [float(t[p]) for t in (*family.train_tasks, *family.test_tasks) if p in t]
        if min(values) > 0:
            out[p] = (min(values) / DOMAIN_SPAN, max(values) * DOMAIN_SPAN)
        else:
            big = max(abs(v) for v in values) or 1.0
            out[p] = (-big * DOMAIN_SPAN, big * DOMAIN_SPAN)
    return out


def check_task(family: TaskFamily, task: Mapping[str, object]) -> dict[str, float]:
    """``task`` with every parameter of ``family`` (missing ones at ``nominal``), as floats.

    Raises :class:`TaskSetError` for an unknown parameter name, a value that is not a finite
    number, or a value the family refuses (its ``make_env`` raises, or the value lies outside
    :func:`param_domain`).
    """
    unknown = sorted(set(task) - set(family.params))
    if unknown:
        raise TaskSetError(
            f"family {family.name!r} has no parameter {', '.join(map(repr, unknown))} "
            f"(parameters: {', '.join(family.params)})"
        )
    out = {}
    for p in family.params:
        value = task.get(p, family.nominal[p])
        number = isinstance(value, int | float) and not isinstance(value, bool)
        try:
            finite = number and math.isfinite(value)  # type: ignore[arg-type]
        except OverflowError:  # an int too large for a float
            finite = False
        if not finite:
            shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
            raise TaskSetError(f"family {family.name!r}: {p} = {shown} is not a finite number")
        out[p] = float(value)  # type: ignore[arg-type]
    try:
        family.env(out).close()
    except Exception as e:  # the family's own check, whatever it raises
        raise TaskSetError(f"family {family.name!r} refuses the task {out}: {e}") from None
    for p, (lo, hi) in param_domain(family).items():
        if not lo <= out[p] <= hi:
            raise TaskSetError(
                f"family {family.name!r} refuses the task {out}: {p} = {out[p]:g} is outside "
                f"[{lo:g}, {hi:g}], the values it accepts"
            )
    return out


def _point(family: TaskFamily, value, which: str) -> dict[str, float]:
    """``low``/``high`` of ``evenly``: a number (one-parameter families) or a table."""
    if value is None:
        index = 0 if which == "low" else 1
        return {p: float(family.train_range[p][index]) for p in family.params}
    if isinstance(value, Mapping):
        return check_task(family, value)
    if len(family.params) != 1:
        raise TaskSetError(
            f"family {family.name!r} has parameters {', '.join(family.params)}: give {which} as "
            f"a table, e.g. {which} = {{{family.params[0]} = ...}}"
        )
    return check_task(family, {family.params[0]: value})


def evenly(family: TaskFamily, n: int, low=None, high=None) -> tuple[dict[str, float], ...]:
    """``n`` tasks evenly spaced from ``low`` to ``high`` (both included; ``n = 1``: the
    midpoint). ``low``/``high`` default to the family's training range."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise TaskSetError(f"evenly must be a positive integer, got {n!r}")
    a, b = _point(family, low, "low"), _point(family, high, "high")
    fractions = [0.5] if n == 1 else np.linspace(0.0, 1.0, n).tolist()
    return tuple({p: a[p] + f * (b[p] - a[p]) for p in family.params} for f in fractions)


def sample(family: TaskFamily, n: int, seed: int) -> tuple[dict[str, float], ...]:
    """``n`` tasks drawn i.i.d. from the family's task distribution with a generator seeded by
    ``seed`` (``sample_task`` if the family has one, else uniform over the training range)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise TaskSetError(f"sample must be a positive integer, got {n!r}")
    rng = np.random.default_rng(seed)
    draw = family.sample_task or (
        lambda g: {p: g.uniform(*family.train_range[p]) for p in family.params}
    )
    return tuple({p: float(v) for p, v in draw(rng).items()} for _ in range(n))


def resolve_tasks(family: TaskFamily, table, split: str, seed: int) -> tuple[dict[str, float], ...]:
    """One split of a ``[tasks]`` table: a list of tasks, ``{evenly = n, low = .., high = ..}``
    or ``{sample = n, seed = ..}`` (``seed`` defaults to ``seed``). Every task is checked."""
    if isinstance(table, Sequence) and not isinstance(table, str):
        if not table:
            raise TaskSetError(f"[tasks].{split} is empty")
        bad = [t for t in table if not isinstance(t, Mapping)]
        if bad:
            raise TaskSetError(
                f"[tasks].{split}: each task is a table, e.g. {{x = 1.0}}; got {bad[0]!r}"
            )
        return tuple(check_task(family, t) for t in table)
    if not isinstance(table, Mapping):
        raise TaskSetError(
            f"[tasks].{split} must be a list of tasks or a table with evenly or sample"
        )
    kinds = {"evenly": {"evenly", "low", "high"}, "sample": {"sample", "seed"}}
    kind = [k for k in kinds if k in table]
    if len(kind) != 1:
        raise TaskSetError(
            f"[tasks].{split} needs exactly one of evenly, sample; got {sorted(table)}"
        )
    unknown = sorted(set(table) - kinds[kind[0]])
    if unknown:
        raise TaskSetError(f"[tasks].{split} has unknown keys {unknown}")
    if kind[0] == "evenly":
        tasks = evenly(family, table["evenly"], table.get("low"), table.get("high"))
    else:
        task_seed = table.get("seed", seed)
        if isinstance(task_seed, bool) or not isinstance(task_seed, int) or task_seed < 0:
            raise TaskSetError(f"[tasks].{split}.seed must be a non-negative integer")
        tasks = sample(family, table["sample"], task_seed)
    return tuple(check_task(family, t) for t in tasks)


def task_set(family: TaskFamily, table: Mapping[str, Any], seed: int) -> TaskSet:
    """The :class:`TaskSet` of a ``[tasks]`` table (``train`` and/or ``test``; a split left out
    is the family's). ``in_range`` judges against the training hull when ``train`` is given."""
    unknown = sorted(set(table) - {"train", "test"})
    if unknown:
        raise TaskSetError(f"[tasks] has unknown keys {unknown} (known: train, test)")
    own = family_tasks(family)
    train = resolve_tasks(family, table["train"], "train", seed) if "train" in table else own.train
    test = resolve_tasks(family, table["test"], "test", seed + 1) if "test" in table else own.test
    rng = training_hull(family.params, train) if "train" in table else own.train_range
    return TaskSet(train, test, rng)
