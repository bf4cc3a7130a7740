"""``pldmm report``: the paper's tables and claims, ours beside theirs, from what a lake holds.

The report only *reads*: the evaluate artifacts (and the train, adapt, collect, ppo and combo
artifacts they name) of a lake; it never runs a stage. :func:`gather` turns them into one
long-form table (:data:`COLUMNS`: one row per setting × data × method × variant × test task ×
metric × seed); :func:`paper_tables` aggregates it over seeds and sets each cell beside the
paper's (``pldmm_offline.paper``); :mod:`pldmm.report.claims` decides the paper's claims from the
same numbers by the protocol's rule. :mod:`pldmm.report.render` writes the files.

Choices the paper leaves open, made here:

* **Which of our numbers a paper cell compares with.** Tables 9–15: the reading of §5.3 that
  docs/results.md chose from the measured table of readings
  (:data:`pldmm_offline.metrics.DEFAULT_READING`, what ``pldmm metrics`` sets beside the
  paper), computed from the per-step errors the evaluate artifact stores; for artifacts
  without them, the evaluate stage's literal ``prediction_error``. The long-form table keeps
  both (metrics ``prediction_error_reading`` and ``prediction_error``). Tables 16–22:
  ``mpc_return`` for the model methods, ``ppo_return`` for ``pldmm_ppo``. A cell of the
  paper's tables is PLDMM with Table 7's settings (L = 5, β = 0.4); runs with other L, β or
  encoders feed Tables 3–4 and Fig. 4c only.
* **Seeds.** A cell's mean is the mean over seeds (train seeds) of each run's mean; its spread
  is the standard deviation across seeds when there are two or more, else the run's own
  spread: of a return, the standard deviation of its repeats' means (the paper's ± is over
  repeats), or, for a run of one repeat, of that repeat's episodes (never the 0 of one value);
  of an error, over its episodes. We say how many seeds stand behind a cell.
* **One value per seed.** Several evaluate artifacts can hold the same seed's number for a
  cell: a run grown with more repeats, or rerun to add the oracle or a baseline (a new key
  that reuses the shelved units, ``pldmm.stages.evaluate.method_units``), or run with another
  planner. A cell takes one of them per seed: the one with the most episodes behind it
  (column ``episodes``), then the newest (``created``), never their mean as if they were
  seeds.
* **Verdict.** *within* when |ours − paper| ≤ the paper's ± (or equal, where it prints ± 0),
  else *better* or *worse* by the metric's direction (lower error, higher return).

One concept, one module: reading a lake into the report's long-form table. Each of the paper's
tables is a few lines over the same rows, readers and verdict rule; the output formats are in
:mod:`pldmm.report.render` and the claims rule in :mod:`pldmm.report.claims`.
"""

from __future__ import annotations

import json
import math
import statistics
from collections import defaultdict
from dataclasses import dataclass, field

from pldmm.engine.cache import OMRL_CODES
from pldmm.engine.errors import PipelineError
from pldmm.lake.errors import LakeError, MissingArtifactError
from pldmm.lake.store import Artifact, Lake
from pldmm.lake.union import LakeSet
from pldmm.report.metrics import artifact_readings, setting_of
from pldmm_offline import paper
from pldmm_offline.methods.registry import PLDMM, get_method
from pldmm_offline.metrics import DEFAULT_READING

COLUMNS = (
    "setting", "data", "method", "variant", "task_id", "dynamic_index", "param", "in_range",
    "metric", "mean", "std", "seed", "key", "episodes", "created",
)  # fmt: skip
DEFAULT_L, DEFAULT_BETA = 5, 0.4  # Table 7, every setting
ERROR_TABLES = {s: 9 + i for i, s in enumerate(paper.SETTINGS)}  # Tables 9-15
REWARD_TABLES = {s: 16 + i for i, s in enumerate(paper.SETTINGS)}  # Tables 16-22
PAPER_METHODS = ("persim", "persim_m", "vanilla_cadm", "pets_cadm", "pldmm", "pldmm_ppo")
LOWER_IS_BETTER = {
    "prediction_error": True,
    "prediction_error_per_step": True,
    "prediction_error_reading": True,
    "return": False,
}
TABLE3_ENVS = {  # Table 3's environments, read as the first setting of each
    "MountainCar": "mountaincar_gravity",
    "CartPole": "cartpole_force",
    "HalfCheetah": "halfcheetah_mass",
    "SlimHumanoid": "slimhumanoid_mass",
}


def _get(lake: Lake | LakeSet, kind: str, key: str | None) -> Artifact | None:
    if key is None:
        return None
    try:
        return lake.get(kind, key)
    except (MissingArtifactError, LakeError):
        return None


def _json(art: Artifact, name: str):
    try:
        return json.loads(art.file(name).read_text())
    except (OSError, ValueError):
        return None


# ----- gathering --------------------------------------------------------------------------
@dataclass
class Run:
    """One evaluate artifact and what it was made from."""

    evaluate: Artifact
    setting: str
    data: str | None
    method: str  # the main model's method code: pldmm, mlp, onehot, supervised, oracle
    variant: str  # "" for Table 7's L and β, else e.g. "L=10" or "beta=0.2"
    context_length: int | None
    beta: float | None
    seed: int | None
    train: Artifact | None
    adapt: Artifact | None
    # ppo / combo (trained in this run's personalized models), and the offline meta-RL
    # baselines trained on the same data with the same seed (focal / macaw / merpo)
    policies: dict[str, Artifact] = field(default_factory=dict)
    # the [baselines] methods' adapt artifacts this evaluate read, by code (adapt:CODE)
    baseline_adapts: dict[str, Artifact] = field(default_factory=dict)


def _variant(length: int | None, beta: float | None) -> str:
    parts = []
    if length is not None and length != DEFAULT_L:
        parts.append(f"L={length}")
    if beta is not None and not math.isclose(beta, DEFAULT_BETA):
        parts.append(f"beta={beta:g}")
    return ",".join(parts)


MALFORMED = (KeyError, TypeError, ValueError, AttributeError, IndexError)  # what a bad manifest
# or results row raises when read: the artifact is skipped with one line, the report goes on


def _skip(skipped: list[str] | None, art: Artifact, e: BaseException) -> None:
    line = f"skipped {art.kind}/{art.key}: malformed ({type(e).__name__}: {e})"
    if skipped is None:
        raise PipelineError(line) from None
    skipped.append(line)


def runs(
    lake: Lake | LakeSet, keys: set[str] | None = None, skipped: list[str] | None = None
) -> list[Run]:
    """The evaluate artifacts of ``lake`` (only those in ``keys`` if given), with their inputs;
    a malformed one is named in ``skipped`` (if given, else refused) and left out."""
    policies: dict[tuple, Artifact] = {}
    for art in lake.list("policies"):
        inputs = art.manifest.get("inputs", {})
        stage, upstream = inputs.get("stage"), inputs.get("upstream", {})
        if stage in ("ppo", "combo") and upstream.get("adapt"):
            policies[(stage, upstream["adapt"])] = art
        elif stage in OMRL_CODES and upstream.get("collect"):  # keyed by its data and seed
            seed = inputs.get("config", {}).get("seed")
            policies[(stage, upstream["collect"], seed)] = art
    out = []
    for art in lake.list("evals"):
        if keys is not None and art.key not in keys:
            continue
        if "results" not in art.metrics:
            continue
        try:
            out.append(_run(lake, art, policies))
        except MALFORMED as e:
            _skip(skipped, art, e)
    return out


def _run(lake: Lake | LakeSet, art: Artifact, policies: dict[tuple, Artifact]) -> Run:
    setting, data = setting_of(lake, art)
    adapt_key = art.manifest["inputs"]["upstream"].get("adapt")
    adapt = _get(lake, "adapted", adapt_key)
    train_key = adapt.manifest["inputs"]["upstream"].get("train") if adapt else None
    train = _get(lake, "models", train_key)
    cfg = train.manifest["inputs"]["config"] if train else {}
    model, train_cfg = cfg.get("model", {}), cfg.get("train", {})
    trained = get_method(model.get("encoder", PLDMM.code))  # the registry, not a string
    method = "pldmm" if trained is PLDMM else trained.code
    length, beta = model.get("context_length"), model.get("beta")
    found = {s: policies[s, adapt_key] for s in ("ppo", "combo") if (s, adapt_key) in policies}
    variant = _variant(length, beta)
    seed = train_cfg.get("seed")
    collect_key = adapt.manifest["inputs"]["upstream"].get("collect") if adapt else None
    found |= {c: policies[c, collect_key, seed] for c in OMRL_CODES
              if (c, collect_key, seed) in policies}  # fmt: skip
    baselines = {}
    for stage, key in art.manifest["inputs"]["upstream"].items():
        base, _, code = stage.partition(":")
        if base == "adapt" and code and (got := _get(lake, "adapted", key)) is not None:
            baselines[code] = got
    return Run(art, setting, data, method, variant, length, beta, seed, train, adapt, found,
               baselines)  # fmt: skip


def _dynamic_index(setting: str, param: float) -> int | None:
    row = paper.table5(setting)
    if row is None:
        return None
    for i, p in enumerate(row.test_params, start=1):
        if math.isclose(p, param, rel_tol=1e-6, abs_tol=1e-9):
            return i
    return None


def _summaries(fields: dict) -> dict[str, dict]:
    """metric name -> summary dict, from one model's fields in a results row."""
    out = {}
    for name in ("prediction_error", "prediction_error_per_step"):
        if isinstance(fields.get(name), dict):
            out[name] = fields[name]
    if isinstance(fields.get("mpc_return"), dict):
        out["return"] = fields["mpc_return"]
    return out


def _paper_readings(run: Run) -> dict[str, dict[str, dict]]:
    """task id -> method -> summary of the reading set beside the paper (``pldmm metrics``'
    default, :data:`pldmm_offline.metrics.DEFAULT_READING`), from the evaluate artifact's
    stored per-step errors under random actions; empty for artifacts that store none."""
    if not any(n.startswith("errors/") for n in run.evaluate.manifest.get("files", {})):
        return {}
    try:
        entries = artifact_readings(run.evaluate)
    except (PipelineError, OSError, KeyError, ValueError):
        return {}
    out: dict[str, dict[str, dict]] = defaultdict(dict)
    for e in entries:
        if e["actions"] == "random":
            method = run.method if e["model"] == "pldmm" else e["model"]
            out[e["task_id"]][method] = e["readings"][DEFAULT_READING]
    return out


def gather(
    lake: Lake | LakeSet,
    keys: set[str] | None = None,
    found: list[Run] | None = None,
    skipped: list[str] | None = None,
) -> list[dict]:
    """Every number of every run (``found``, default :func:`runs`) in long form
    (:data:`COLUMNS`); a run whose rows are malformed is named in ``skipped`` and left out."""
    return readable(runs(lake, keys, skipped) if found is None else found, skipped)[1]


def readable(found: list[Run], skipped: list[str] | None) -> tuple[list[Run], list[dict]]:
    """The runs whose rows read, and those rows; the others are named in ``skipped``."""
    ok: list[Run] = []
    rows: list[dict] = []
    for run in found:
        try:
            rows += _rows_of(run)
        except MALFORMED as e:
            _skip(skipped, run.evaluate, e)
            continue
        ok.append(run)
    return ok, rows


def _rows_of(run: Run) -> list[dict]:
    rows: list[dict] = []
    policy_rows = {stage: _policy_rows(art) for stage, art in run.policies.items()}
    readings = _paper_readings(run)
    created = run.evaluate.manifest.get("created")
    # §5.3's episodes behind every error row
    errors = run.evaluate.manifest["inputs"].get("config", {}).get("prediction_repeats")
    for r in run.evaluate.metrics["results"]:
        base = {
            "setting": run.setting,
            "data": run.data,
            "variant": run.variant,
            "task_id": r["task_id"],
            "dynamic_index": _dynamic_index(run.setting, float(r["param"])),
            "param": float(r["param"]),
            "in_range": bool(r["in_range"]),
            "seed": run.seed,
            "key": run.evaluate.key,
            "created": created,
        }
        models = {run.method: r}
        if isinstance(r.get("oracle"), dict):
            models["oracle"] = r["oracle"]
        for code, fields in (r.get("baselines") or {}).items():
            models[code] = fields
        for method, fields in models.items():
            for metric, s in _summaries(fields).items():
                returns = fields.get("mpc_returns", []) if metric == "return" else None
                rows.append(_row(base, method, metric, s, returns, errors))
        if isinstance(r.get("ceiling_return"), dict):
            s, returns = r["ceiling_return"], r.get("ceiling_returns", [])
            rows.append(_row(base, "ceiling", "return", s, returns, errors))
        for method, s in readings.get(r["task_id"], {}).items():
            rows.append(_row(base, method, "prediction_error_reading", s, None, errors))
        for stage, by_task in policy_rows.items():
            row = by_task.get(r["task_id"], {})
            # PLDMM + PPO / COMBO are "pldmm_ppo" / "pldmm_combo"; a baseline is its own code
            method = stage if stage in OMRL_CODES else f"{run.method}_{stage}"
            # the offline meta-RL stages keep no per-episode returns: their eval_episodes
            episodes = _policy_episodes(run.policies[stage]) if stage in OMRL_CODES else None
            if isinstance(p := row.get(f"{stage}_return", row.get("policy_return")), dict):
                returns = row.get(f"{stage}_returns", [] if stage not in OMRL_CODES else None)
                rows.append(_row(base, method, "return", p, returns, episodes))
            if isinstance(z := row.get("zero_action_return"), dict):  # C6's floor
                rows.append(_row(base, f"{method}:zero_action", "return", z, None, episodes))
    return rows


def _policy_rows(art: Artifact) -> dict[str, dict]:
    """A policy artifact's results by test task (a list of rows, or ``{"results": [...]}``)."""
    doc = _json(art, "results.json") or []
    return {r["task_id"]: r for r in (doc["results"] if isinstance(doc, dict) else doc)}


def _policy_episodes(art: Artifact) -> int | None:
    """The true-env episodes behind an offline meta-RL stage's final return and floor (its
    ``eval_episodes`` per test task)."""
    cfg = art.manifest.get("inputs", {}).get("config", {})
    return cfg.get("eval_episodes")


def _row(base: dict, method: str, metric: str, summary: dict, returns, errors: int | None) -> dict:
    """One long-form row: ``returns`` (repeats, episodes) for a return, None for an error
    (then ``errors`` episodes stand behind it)."""
    return {
        **base,
        "method": method,
        "metric": metric,
        "mean": summary.get("mean"),
        "std": _spread(summary, returns),
        "episodes": errors if returns is None else _count(returns),
    }


def _spread(summary: dict, returns) -> float | None:
    """A run's own spread (module doc): the summary's std over repeats, or, where the returns
    (repeats, episodes) hold one repeat, the std over its episodes."""
    if (
        isinstance(returns, list)
        and len(returns) == 1
        and isinstance(returns[0], list)
        and len(returns[0]) > 1
        and all(_finite(x) for x in returns[0])
    ):
        return statistics.pstdev(returns[0])
    return summary.get("std")


def _count(returns) -> int | None:
    """How many episodes a (nested) list of returns holds; None if it is not one."""
    if isinstance(returns, (int, float)):
        return 1
    if not isinstance(returns, list):
        return None
    counts = [_count(x) for x in returns]
    return sum(c for c in counts if c is not None)


# ----- aggregation over seeds -------------------------------------------------------------
@dataclass(frozen=True)
class Value:
    mean: float
    std: float
    seeds: int
    keys: tuple[tuple[int | None, str], ...] = ()  # (seed, evaluate key) behind the value


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _weight(r: dict) -> tuple:
    """Which of a seed's values a cell takes (module doc): most episodes, then the newest."""
    return (r.get("episodes") or 0, r.get("created") or "", r.get("key") or "")


def aggregate(rows: list[dict]) -> dict[tuple, Value]:
    """(setting, data, method, variant, dynamic_index or task_id, metric) -> Value over seeds,
    one value per seed (:func:`_weight`)."""
    per_seed: dict[tuple, dict] = {}
    for r in rows:
        where = r["dynamic_index"] if r["dynamic_index"] is not None else r["task_id"]
        key = (r["setting"], r["data"], r["method"], r["variant"], where, r["metric"])
        held = per_seed.get((key, r["seed"]))
        if held is None or _weight(r) > _weight(held):
            per_seed[(key, r["seed"])] = r
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for (key, _), r in per_seed.items():
        groups[key].append(r)
    out = {}
    for key, rs in groups.items():
        used = [r for r in rs if _finite(r["mean"])]
        means = [r["mean"] for r in used]
        if not means:
            continue
        behind = tuple(sorted(((r["seed"], r["key"]) for r in used), key=str))
        if len(means) > 1:
            out[key] = Value(statistics.fmean(means), statistics.stdev(means), len(means), behind)
        else:
            std = used[0]["std"] if _finite(used[0]["std"]) else 0.0
            out[key] = Value(means[0], float(std), 1, behind)
    return out


# ----- the paper's tables -----------------------------------------------------------------
@dataclass(frozen=True)
class Cell:
    ours: Value | None
    paper_mean: float | None
    paper_std: float | None
    lower_is_better: bool | None  # None: no direction (Table 6's data): close or differs

    @property
    def verdict(self) -> str:
        """``better`` / ``within`` / ``worse`` than the paper, or ``not run``; for a cell
        without a direction, ``close`` (within 10 % of the paper's value) or ``differs``."""
        if self.ours is None:
            return "not run"
        if self.paper_mean is None:
            return "no paper value"
        diff = self.ours.mean - self.paper_mean
        if self.lower_is_better is None:
            return "close" if abs(diff) <= 0.1 * abs(self.paper_mean) else "differs"
        tol = self.paper_std or 0.0
        if abs(diff) <= max(tol, 1e-9 * max(1.0, abs(self.paper_mean))):
            return "within"
        better = diff < 0 if self.lower_is_better else diff > 0
        return "better" if better else "worse"


@dataclass(frozen=True)
class PaperTable:
    number: int
    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, tuple[Cell, ...]], ...]  # (row label, cells)

    @property
    def ran(self) -> bool:
        return any(c.ours is not None for _, cells in self.rows for c in cells)


def _paper_cells(table: str) -> dict[tuple, tuple[float, float]]:
    return {
        (r["setting"], r["data"], r["method"], int(r["dynamic_index"])): (
            paper.number(r["mean"]),
            paper.number(r["std"]),
        )
        for r in paper.rows(table)
    }


def _result_tables(agg: dict[tuple, Value]) -> list[PaperTable]:
    tables = []
    for table, metric, numbers, methods in (
        ("prediction_error", "prediction_error", ERROR_TABLES, PAPER_METHODS[:5]),
        ("average_reward", "return", REWARD_TABLES, PAPER_METHODS),
    ):
        published = _paper_cells(table)
        for setting, number in numbers.items():
            t5 = paper.table5(setting)
            assert t5 is not None, setting  # numbers come only for the paper's settings
            columns = tuple(f"Dynamic{i} ({p:g})" for i, p in enumerate(t5.test_params, 1))
            rows = []
            for data in paper.QUALITIES:
                for method in methods:
                    cells = []
                    for i in range(1, 6):
                        pm, ps = published.get((setting, data, method, i), (None, None))
                        ours = None
                        if metric == "prediction_error":  # the reading beside the paper first
                            ours = agg.get((setting, data, method, "", i, f"{metric}_reading"))
                        ours = ours or agg.get((setting, data, method, "", i, metric))
                        cells.append(Cell(ours, pm, ps, LOWER_IS_BETTER[metric]))
                    rows.append((f"{data} / {method}", tuple(cells)))
            what = "Prediction error" if metric != "return" else "Average reward"
            tables.append(PaperTable(number, f"{what}: {setting}", columns, tuple(rows)))
    return tables


def _mean_over(agg: dict[tuple, Value], match) -> Value | None:
    """The mean of every aggregated value whose key ``match`` accepts (Tables 3-4 average over
    data qualities and test tasks)."""
    vals = [v for k, v in agg.items() if match(k)]
    if not vals:
        return None
    means = [v.mean for v in vals]
    std = statistics.stdev(means) if len(means) > 1 else vals[0].std
    keys = tuple(sorted({k for v in vals for k in v.keys}, key=str))
    return Value(statistics.fmean(means), std, min(v.seeds for v in vals), keys)


def _first_metric(agg: dict[tuple, Value], metric: str, match) -> Value | None:
    """:func:`_mean_over` the keys ``match(key, metric)`` accepts; for the prediction error,
    the reading set beside the paper first (as in Tables 9-15), else the literal one."""
    names = [f"{metric}_reading", metric] if metric == "prediction_error" else [metric]
    for name in names:
        found = _mean_over(agg, lambda k, n=name: match(k, n))
        if found is not None:
            return found
    return None


def _table3(agg: dict[tuple, Value]) -> PaperTable:
    published = {(r["method"], int(r["context_length"]), r["environment"]): r
                 for r in paper.rows("ablation_encoder")}  # fmt: skip
    rows = []
    for env, setting in TABLE3_ENVS.items():
        for method, code in (("PLDMM", "pldmm"), ("PLDMM-MLP", "mlp")):
            cells = []
            for length in (5, 10, 20):
                variant = _variant(length, DEFAULT_BETA)
                p = published.get((method, length, env))
                for metric, col in (("prediction_error", "prediction_error"),
                                    ("return", "average_reward")):  # fmt: skip
                    ours = _first_metric(
                        agg,
                        metric,
                        lambda k, m, v=variant, s=setting, c=code: (
                            k[0] == s and k[2] == c and k[3] == v and k[5] == m
                        ),
                    )
                    pm = paper.number(p[col]) if p else None
                    cells.append(Cell(ours, pm, None, LOWER_IS_BETTER[metric]))
            rows.append((f"{env} / {method}", tuple(cells)))
    cols = tuple(f"L={n} {m}" for n in (5, 10, 20) for m in ("error", "reward"))
    return PaperTable(3, "Encoders and context lengths (means over data qualities)", cols,
                      tuple(rows))  # fmt: skip


def _table4(agg: dict[tuple, Value], in_range: dict[tuple, bool]) -> PaperTable:
    published = {(r["method"], r["range"]): r for r in paper.rows("ablation_task_inference")}
    rows = []
    for method, code in (("PLDMM", "pldmm"), ("One-hot", "onehot"), ("Supervised", "supervised")):
        cells = []
        for where in ("within", "outside"):
            p = published.get((method, where))
            for metric, col in (("prediction_error", "prediction_error"),
                                ("return", "average_reward")):  # fmt: skip
                ours = _first_metric(agg, metric, lambda k, m, w=where, c=code: (
                    k[0] == "halfcheetah_mass" and k[2] == c and k[3] == "" and k[5] == m
                    and in_range.get((k[0], k[4])) == (w == "within")))  # fmt: skip
                pm = paper.number(p[col]) if p else None
                cells.append(Cell(ours, pm, None, LOWER_IS_BETTER[metric]))
        rows.append((method, tuple(cells)))
    cols = ("within error", "within reward", "outside error", "outside reward")
    return PaperTable(4, "Task inference on HalfCheetah(mass) (means over data qualities)",
                      cols, tuple(rows))  # fmt: skip


def _table6(lake: Lake | LakeSet, datasets: set[str] | None) -> PaperTable:
    """Table 6: the behavior data's return per training task and trajectory length."""
    ours: dict[tuple[str, str], list[Value | None]] = {}
    for art in lake.list("datasets"):
        if datasets is not None and art.key not in datasets:
            continue
        info = _json(art, "tasks.json") or {}
        prov, tasks = info.get("provenance", {}), info.get("tasks", [])
        setting, data = prov.get("family"), prov.get("quality")
        if paper.table6(setting, data) is None:
            continue
        train = [t for t in tasks if t.get("split") == "train"]
        values: list[Value | None] = [Value(float(t["return_mean"]), 0.0, 1)
                                      for t in train[:5]]  # fmt: skip
        lengths = [t["transitions"] / t["episodes"] for t in train if t.get("episodes")]
        values += [Value(statistics.fmean(lengths), 0.0, 1) if lengths else None]
        ours[(setting, data)] = values
    rows = []
    for setting, data in sorted(ours):
        t6 = paper.table6(setting, data)
        assert t6 is not None, (setting, data)  # ours holds only cells the paper has
        published = [*t6.env_returns, t6.avg_traj_len]
        cells = tuple(Cell(v, p, None, None) for v, p in zip(ours[(setting, data)], published))
        rows.append((f"{setting} / {data}", cells))
    cols = ("env1", "env2", "env3", "env4", "env5", "avg length")
    return PaperTable(6, "Returns of the offline data (training tasks)", cols, tuple(rows))


def paper_tables(
    lake: Lake | LakeSet, rows: list[dict], datasets: set[str] | None = None
) -> list[PaperTable]:
    agg = aggregate(rows)
    in_range = {(r["setting"], r["dynamic_index"] if r["dynamic_index"] is not None
                 else r["task_id"]): r["in_range"] for r in rows}  # fmt: skip
    return [_table3(agg), _table4(agg, in_range), _table6(lake, datasets), *_result_tables(agg)]


def summary(tables: list[PaperTable]) -> dict[str, int]:
    """How many cells of the paper are reproduced within its ±, better, worse, not run."""
    counts = {"within": 0, "better": 0, "worse": 0, "not run": 0}
    for t in tables:
        for _, cells in t.rows:
            for c in cells:
                if c.paper_mean is None or c.lower_is_better is None:  # results only
                    continue
                counts[c.verdict] = counts.get(c.verdict, 0) + 1
    return counts


# ----- provenance -----------------------------------------------------------------------
def provenance_line(run: Run) -> str:
    """Where a run's numbers came from, in one line (the report's per-cell note): the evaluate
    artifact, its commit, command and machine, and the wall and CPU seconds of its evaluate
    and train stages (pldmm.engine.provenance)."""
    m = run.evaluate.manifest
    parts = [f"evals/{run.evaluate.key}", f"created {m.get('created', '?')}"]
    prov = m.get("provenance")
    if not isinstance(prov, dict):
        parts.append("no provenance recorded (made before the lake recorded it)")
    else:
        proj, mach = prov.get("project") or {}, prov.get("machine") or {}
        commit = proj.get("commit")
        code = f"commit {commit[:12]}" if isinstance(commit, str) else "no git commit"
        code += " with local changes" if proj.get("dirty") else ""
        code += f", source {str(proj.get('source_digest', ''))[:12]}"
        parts += [
            code,
            f"command: {prov.get('command', '?')}",
            f"pipeline {prov.get('pipeline', '?')}",
            f"{mach.get('cpus', '?')} CPUs ({mach.get('cpu', '?')}), torch "
            f"{mach.get('torch', '?')}, {mach.get('device_name', '?')}",
        ]
    for what, art in (("evaluate", run.evaluate), ("train", run.train)):
        t = (art.manifest.get("timing") or {}) if art is not None else {}
        if _finite(t.get("seconds")):
            cpu = t.get("cpu_seconds")
            parts.append(f"{what} {t['seconds']:.4g} s wall" +
                         (f", {cpu:.4g} CPU-s" if _finite(cpu) else "") +
                         (" (resumed)" if t.get("partial") else ""))  # fmt: skip
    return " · ".join(parts)
