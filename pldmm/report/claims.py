"""The paper's claims, decided by the rule of docs/claims-protocol.md, stated before the data.

Every claim is a set of **comparisons**; a comparison pairs two methods (or a method's two
variants) at the same seed on the same data and test tasks, computes one paired effect per
seed (:class:`Comparison`'s ``effects``), and decides by the 95 % Student-t interval of their
mean over the seeds:

* *holds* when the whole interval lies on the claimed side of the threshold;
* *fails* when the whole interval lies on the other side;
* *inconclusive* otherwise, and always with fewer than 2 seeds (one run is never enough);
* *not run* without a single paired seed.

A claim holds when every one of its comparisons holds, fails when any fails, and is
inconclusive otherwise (not run when none ran). The per-seed values are the report's
(:func:`pldmm.report.gather.gather`, one value per method, task and seed as the tables pick it:
most episodes, then newest). Error comparisons use log10 of the error ratio, averaged over the
group's test tasks, under the default reading of §5.3 (``prediction_error_reading``) for the
verdict, with the accumulated error (``prediction_error``) shown beside it; return comparisons
use the difference of the returns (C5: relative to MPC's, a non-inferiority margin of 10 %).
C7 reads the adapt artifacts' latents, C8 their task-inference diagnostic.

Choices the paper leaves open, made in the protocol and repeated here: the groups (in and out
of the training range) are decided separately; C2 is out of range only, as the paper says it.
C6 compares returns through the protocol's gate: on each test task a method counts with its
own mean return only where that beats the zero-action policy's (on the method's own episodes)
by more than that policy's spread across them, and with the zero-action return otherwise; where
no method passes the gate on any task and seed, C6 is *floor*, with the numbers, not a verdict.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import cast

from scipy import stats

from pldmm.report import gather as rp
from pldmm.report import latents as lt
from pldmm_offline.methods.registry import PLDMM, methods

DEFAULT = "prediction_error_reading"  # the verdict's reading of §5.3 (pldmm metrics' default)
ACCUMULATED = "prediction_error"  # the evaluate stage's literal, accumulated error
GROUPS = {"in range": True, "out of range": False}
CONFIDENCE = 0.95
BASELINES = ("vanilla_cadm", "pets_cadm", "persim", "persim_m")
OFFLINE_META_RL = ("focal", "macaw", "merpo")  # C6: against PLDMM + COMBO
FLOOR = ":zero_action"  # the report's method suffix of a policy's zero-action return (C6's gate)
C5_MARGIN = -0.1  # PPO's return may fall 10 % below MPC's and still count as comparable


def interval(effects: Sequence[float]) -> tuple[float, float] | None:
    """The 95 % t interval of the mean of ``effects`` (None below two values)."""
    n = len(effects)
    if n < 2:
        return None
    mean = statistics.fmean(effects)
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * statistics.stdev(effects) / math.sqrt(n)
    return mean - half, mean + half


def verdict(effects: Sequence[float], threshold: float, below: bool) -> str:
    """The rule (module doc) for effects claimed ``below`` (else above) ``threshold``."""
    if not effects:
        return "not run"
    ci = interval(effects)
    if ci is None:
        return "inconclusive"
    lo, hi = ci
    if (hi < threshold) if below else (lo > threshold):
        return "holds"
    if (lo > threshold) if below else (hi < threshold):
        return "fails"
    return "inconclusive"


@dataclass(frozen=True)
class Comparison:
    """One paired comparison of a claim: the effect per seed and its verdict."""

    label: str  # e.g. "PLDMM vs Vanilla CaDM, out of range"
    statistic: str  # what an effect is, e.g. "log10 error ratio"
    seeds: tuple[int, ...]
    effects: tuple[float, ...]
    threshold: float
    below: bool  # the claimed side: effects below the threshold (else above)
    accumulated: Comparison | None = None  # the same on the accumulated error, shown beside

    @property
    def n(self) -> int:
        return len(self.effects)

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.effects) if self.effects else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return interval(self.effects)

    @property
    def verdict(self) -> str:
        return verdict(self.effects, self.threshold, self.below)


@dataclass(frozen=True)
class ClaimResult:
    code: str
    setting: str  # "setting / data"
    text: str
    comparisons: tuple[Comparison, ...] = field(default_factory=tuple)
    floor: str = ""  # C6: why no method counts (no method beat the zero-action policy)

    @property
    def verdict(self) -> str:
        if self.floor:
            return "floor"
        found = [c.verdict for c in self.comparisons]
        if not found or all(v == "not run" for v in found):
            return "not run"
        if "fails" in found:
            return "fails"
        return "holds" if all(v == "holds" for v in found) else "inconclusive"


# ----- per-seed values --------------------------------------------------------------------
Values = dict[tuple, dict[int, dict[str, float]]]  # (setting, data, method, variant, metric)
#                                                    -> seed -> task -> value


def per_seed(rows: list[dict]) -> tuple[Values, dict[tuple, dict[str, bool]]]:
    """The long-form rows as one value per method, task and seed (the tables' pick), and the
    in-range flag of every (setting, data) task."""
    best: dict[tuple, dict] = {}
    in_range: dict[tuple, dict[str, bool]] = defaultdict(dict)
    for r in rows:
        if r["seed"] is None:
            continue
        task = r["dynamic_index"] if r["dynamic_index"] is not None else r["task_id"]
        k = (r["setting"], r["data"], r["method"], r["variant"], r["metric"], r["seed"], task)
        if (held := best.get(k)) is None or rp._weight(r) > rp._weight(held):
            best[k] = r
        in_range[(r["setting"], r["data"])][str(task)] = bool(r["in_range"])
    out: Values = defaultdict(lambda: defaultdict(dict))
    for (setting, data, method, variant, metric, seed, task), r in best.items():
        if rp._finite(r["mean"]):
            out[(setting, data, method, variant, metric)][seed][str(task)] = float(r["mean"])
        if method.endswith(FLOOR) and rp._finite(r["std"]):  # C6's gate: the floor's spread
            out[(setting, data, method, variant, "spread")][seed][str(task)] = float(r["std"])
    return out, in_range


def _log_ratio(a: float, b: float) -> float | None:
    return math.log10(a / b) if a > 0 and b > 0 else None


def paired(
    values: Values,
    where: tuple[str, str | None],
    a: tuple[str, str],
    b: tuple[str, str],
    metric: str,
    tasks: set[str],
    effect: Callable[[float, float], float | None],
) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """(seeds, effects): per seed where both sides hold every task of ``tasks``, the mean of
    ``effect(a's value, b's value)`` over those tasks."""
    va = values.get((*where, *a, metric), {})
    vb = values.get((*where, *b, metric), {})
    seeds, effects = [], []
    for seed in sorted(set(va) & set(vb)):
        if not tasks or not tasks <= set(va[seed]) or not tasks <= set(vb[seed]):
            continue
        ds = [effect(va[seed][t], vb[seed][t]) for t in sorted(tasks)]
        if any(d is None or not math.isfinite(d) for d in ds):
            continue
        seeds.append(seed)
        effects.append(statistics.fmean(d for d in ds if d is not None))
    return tuple(seeds), tuple(effects)


# the report's method codes (PLDMM's own is "pldmm") named by the registry's titles
NAMES = {
    "pldmm": PLDMM.title,
    "pldmm_ppo": f"{PLDMM.title} + PPO",
    "pldmm_combo": f"{PLDMM.title} + COMBO",
    **{code: code.upper() if code != "merpo" else "MerPO" for code in OFFLINE_META_RL},
    **{code: m.title for code, m in methods().items() if m is not PLDMM},
}


def _name(method: str, variant: str) -> str:
    n = NAMES.get(method, method)
    return f"{n} ({variant})" if variant else n


class _Decider:
    """Builds the comparisons of one (setting, data) from the per-seed values."""

    def __init__(self, values: Values, where: tuple[str, str | None], flags: dict[str, bool]):
        self.values, self.where = values, where
        self.groups = {g: {t for t, f in flags.items() if f == inside} for g, inside in
                       GROUPS.items()}  # fmt: skip

    def has(self, method: str, variant: str, metric: str) -> bool:
        return bool(self.values.get((*self.where, method, variant, metric)))

    def error(self, a: tuple[str, str], b: tuple[str, str], groups=tuple(GROUPS)) -> list:
        """``a``'s error below ``b``'s, per group, when either side was measured at all."""
        if not (self.has(*a, DEFAULT) or self.has(*b, DEFAULT)):
            return []
        out = []
        for g in groups:
            tasks = self.groups[g]
            if not tasks:
                continue
            label = f"{_name(*a)} vs {_name(*b)}, {g}"
            acc = paired(self.values, self.where, a, b, ACCUMULATED, tasks, _log_ratio)
            seeds, effects = paired(self.values, self.where, a, b, DEFAULT, tasks, _log_ratio)
            extra = Comparison(label, "log10 error ratio (accumulated)", *acc, 0.0, True)
            out.append(Comparison(label, "log10 error ratio", seeds, effects, 0.0, True, extra))
        return out

    def ret(
        self,
        a: tuple[str, str],
        b: tuple[str, str],
        effect: Callable[[float, float], float | None],
        threshold: float,
        statistic: str,
        groups=tuple(GROUPS),
    ) -> list:
        """``a``'s return above ``b``'s (``effect`` of the two), per group."""
        if not (self.has(*a, "return") and self.has(*b, "return")):
            return []
        out = []
        for g in groups:
            if tasks := self.groups[g]:
                seeds, effects = paired(self.values, self.where, a, b, "return", tasks, effect)
                label = f"{_name(*a)} vs {_name(*b)} (return), {g}"
                out.append(Comparison(label, statistic, seeds, effects, threshold, False))
        return out

    def gated(self, method: str, seed: int, task: str) -> tuple[float, bool] | None:
        """C6's gate: ``method``'s mean return on ``task`` where it beats its zero-action
        floor by more than the floor's spread, else the floor's mean; and whether it passed."""
        get = self.values.get
        mean = get((*self.where, method, "", "return"), {}).get(seed, {}).get(task)
        floor = get((*self.where, method + FLOOR, "", "return"), {}).get(seed, {}).get(task)
        spread = get((*self.where, method + FLOOR, "", "spread"), {}).get(seed, {}).get(task)
        if mean is None or floor is None or spread is None:
            return None
        passed = mean - floor > spread
        return (mean if passed else floor), passed

    def c6(self) -> tuple[list[Comparison], str]:
        """PLDMM + COMBO's gated return above each offline meta-RL baseline's, per group, and
        the floor note when no method passed the gate anywhere."""
        a = "pldmm_combo"
        rivals = [b for b in OFFLINE_META_RL if self.has(b, "", "return")]
        if not (self.has(a, "", "return") and rivals):
            return [], ""
        out, passed, best = [], False, None
        for b in rivals:
            for g, tasks in self.groups.items():
                if not tasks:
                    continue
                seeds, effects = [], []
                for seed in sorted(self.values.get((*self.where, a, "", "return"), {})):
                    pairs = [
                        (self.gated(a, seed, t), self.gated(b, seed, t)) for t in sorted(tasks)
                    ]
                    if any(x is None or y is None for x, y in pairs):
                        continue
                    seeds.append(seed)
                    effects.append(statistics.fmean(x[0] - y[0] for x, y in pairs))  # type: ignore[index]
                    passed |= any(x[1] or y[1] for x, y in pairs)  # type: ignore[index]
                label = f"{_name(a, '')} vs {_name(b, '')} (gated return), {g}"
                out.append(Comparison(label, "gated return difference", tuple(seeds),
                                      tuple(effects), 0.0, False))  # fmt: skip
        for m in (a, *rivals):  # the closest any method came to its floor, for the note
            for seed, by_task in self.values.get((*self.where, m, "", "return"), {}).items():
                for task, mean in by_task.items():
                    gate = self.gated(m, seed, task)
                    floor = self.values[(*self.where, m + FLOOR, "", "return")][seed].get(task)
                    if (
                        gate is not None
                        and floor is not None
                        and (best is None or mean - floor > best[0])
                    ):
                        best = (mean - floor, m, seed, task, mean, floor)
        if passed or best is None:
            return out, ""
        margin, m, seed, task, mean, floor = best
        note = (f"no method beats the zero-action policy by more than its spread on any test "
                f"task and seed; the closest: {_name(m, '')} on {task} (seed {seed}), return "
                f"{mean:.4g} against the zero-action policy's {floor:.4g}")  # fmt: skip
        return out, note


def _positive(x: object) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _relative(a: float, b: float) -> float:
    return (a - b) / max(abs(b), 1.0)


def decide(
    rows: list[dict], found: Sequence[rp.Run] = (), latents: Sequence[lt.LatentSet] | None = None
) -> list[ClaimResult]:
    """Every claim of the protocol on every (setting, data) that the rows hold. ``latents``:
    the runs' adapt latents (:func:`~pldmm.report.latents.latent_sets` of ``found``, which the
    report has read already; read here when not given)."""
    values, flags = per_seed(rows)
    latent = _latent_effects(found, lt.latent_sets(None, found) if latents is None else latents)
    out = []
    for where in sorted(flags, key=lambda w: (w[0], str(w[1]))):
        d = _Decider(values, where, flags[where])
        name = f"{where[0]} / {where[1]}"
        pl = ("pldmm", "")
        c1 = [c for b in BASELINES for c in d.error(pl, (b, ""))]
        c1 += [c for b in BASELINES for c in d.ret(pl, (b, ""), lambda x, y: x - y, 0.0,
                                                    "return difference")]  # fmt: skip
        c2 = [c for b in ("supervised", "onehot")
              for c in d.error(pl, (b, ""), groups=("out of range",))]  # fmt: skip
        c3 = [c for v in ("", "L=10", "L=20") for c in d.error(("pldmm", v), ("mlp", v))]
        c3 += [c for v in ("L=10", "L=20") for c in d.error(("pldmm", v), pl)]
        c4 = d.error(pl, ("pldmm", "beta=0"))
        c4 += [c for v in ("beta=0.2", "beta=0.6", "beta=1") for c in d.error(pl, ("pldmm", v))]
        c5 = d.ret(("pldmm_ppo", ""), pl, _relative, C5_MARGIN, "relative return difference")
        c6, floor = d.c6()
        out += [
            ClaimResult("C1", name, "PLDMM predicts unseen dynamics better than CaDM and "
                        "PerSim, and plans higher returns with them", tuple(c1)),
            ClaimResult("C2", name, "Unsupervised task inference beats one-hot and supervised "
                        "out of range", tuple(c2)),
            ClaimResult("C3", name, "The transformer encoder beats the MLP encoder, and a "
                        "longer context helps", tuple(c3)),
            ClaimResult("C4", name, "beta > 0 (L_meta) lowers the error, best near 0.4",
                        tuple(c4)),
            ClaimResult("C5", name, "PLDMM + PPO is comparable to or better than PLDMM with "
                        "MPC", tuple(c5)),
            ClaimResult("C6", name, "PLDMM + COMBO beats FOCAL, MACAW and MerPO (offline "
                        "meta-RL, Figs. 3-4)", tuple(c6), floor),
            ClaimResult("C7", name, "The latents encode the task", latent[("C7", where)]),
            ClaimResult("C8", name, "Each test task's own latents predict it best",
                        latent[("C8", where)]),
        ]  # fmt: skip
    return [
        c for c in out if c.verdict != "not run" or c.floor
    ]  # a claim with no paired seed at all
    # is not listed (its comparisons that ran nowhere stay listed beside those that ran)


def _latent_effects(
    found: Sequence[rp.Run], latents: Sequence[lt.LatentSet]
) -> dict[tuple, tuple[Comparison, ...]]:
    """C7 (from the latents) and C8 (from the adapt artifacts' diagnostic) per (setting, data),
    PLDMM's own at Table 7's L and β: one value per seed (the first adapt artifact of that
    seed; every grid shares it)."""
    c7: dict[tuple, dict[int, float]] = defaultdict(dict)
    c8: dict[tuple, dict[str, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    for ls in latents:
        if ls.method != "pldmm" or ls.variant or ls.seed is None:
            continue
        n, tasks = len(ls.labels), len(set(ls.labels))
        if tasks > 1 and n > tasks:
            chance = (n / tasks - 1) / (n - 1)
            c7[ls.where].setdefault(ls.seed, ls.same_task_neighbour() - chance)
    for run in found:
        if run.method != "pldmm" or run.variant or run.seed is None or run.adapt is None:
            continue
        where = (run.setting, run.data)
        diag = run.adapt.metrics.get("task_inference") or {}
        for group in GROUPS:
            rows = [r for r in (diag.get("tasks") or {}).values()
                    if bool(r.get("in_range")) == GROUPS[group]]  # fmt: skip
            ratios = []
            for r in rows:
                un = r.get("unrefined") or {}
                own, other = un.get("one_step_error"), un.get("best_other_error")
                if _positive(own) and _positive(other):
                    ratios.append(math.log10(cast(float, other) / cast(float, own)))
            if ratios and len(ratios) == len(rows):
                c8[where][group].setdefault(run.seed, statistics.fmean(ratios))
    out: dict[tuple, tuple[Comparison, ...]] = defaultdict(tuple)
    for where, by_seed in c7.items():
        seeds = tuple(sorted(by_seed))
        out[("C7", where)] = (Comparison(
            "same-task nearest-neighbour rate of the test latents, minus chance",
            "rate - chance", seeds, tuple(by_seed[s] for s in seeds), 0.0, False),)  # fmt: skip
    for where, groups in c8.items():
        comps = []
        for group, by_seed in groups.items():
            seeds = tuple(sorted(by_seed))
            comps.append(Comparison(
                f"own latents vs the best other task's, one-step error, {group}",
                "log10(best other / own)", seeds, tuple(by_seed[s] for s in seeds), 0.0,
                False))  # fmt: skip
        out[("C8", where)] = tuple(comps)
    return out
