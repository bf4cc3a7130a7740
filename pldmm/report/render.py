"""Writes a report (:mod:`pldmm.report.gather`) as static files: one self-contained HTML page,
the same tables in Markdown, the figures as PNG and SVG, and every number as Parquet.

``DIR/index.html`` embeds its figures (base64 PNG) and needs no server, script or network;
``DIR/report.md`` holds the tables for a README or a pull request; ``DIR/figures/`` the
figures; ``DIR/results.parquet`` the long-form numbers (:data:`pldmm.report.gather.COLUMNS`).
Figures are drawn with matplotlib's Agg backend (headless) and t-SNE from scikit-learn.

One concept, one module: writing the report's files (the HTML page, Markdown, figures, Parquet)
from :mod:`pldmm.report.gather`'s table; every format renders the same tables, so they share
their helpers here.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import math
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pldmm.lake.store import Lake
from pldmm.lake.union import LakeSet
from pldmm.report import claims as cl
from pldmm.report import gather as rp
from pldmm.report import latents as lt
from pldmm_offline import paper

FIG_SIZE = (6.4, 4.0)  # inches; at DPI 100 a figure is 640 x 400 pixels
DPI = 100


@dataclass(frozen=True)
class Figure:
    name: str  # file stem under figures/
    title: str
    png: bytes


@dataclass(frozen=True)
class Report:
    out: Path
    tables: list[rp.PaperTable]
    claims: list[cl.ClaimResult]
    counts: dict[str, int]
    figures: list[Figure]
    rows: int
    seconds: float
    provenance: dict[str, str] = dataclasses.field(default_factory=dict)  # evaluate key -> line
    skipped: list[str] = dataclasses.field(default_factory=list)  # malformed artifacts left out
    probes: list[lt.ProbeRow] = dataclasses.field(default_factory=list)  # where latents sit


# ----- figures ----------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    # every label is text from a lake (a family's name, a task id): never parsed as mathtext,
    # so "$\\nosuchcommand{$" is drawn as written rather than failing the figure
    matplotlib.rcParams["text.parse_math"] = False
    import matplotlib.pyplot as plt

    return plt


def _save(fig, folder: Path, name: str, title: str) -> Figure:
    import io

    fig.tight_layout()
    fig.savefig(folder / f"{name}.svg")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    (folder / f"{name}.png").write_bytes(buf.getvalue())
    _plt().close(fig)
    return Figure(name, title, buf.getvalue())


def _slug(*parts) -> str:
    text = "-".join(str(p) for p in parts if p not in (None, ""))
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)


def error_vs_parameter(rows: list[dict], folder: Path) -> list[Figure]:
    """Fig. 2a: prediction error against the task parameter per method, training range
    shaded, test points marked; one figure per (setting, data)."""
    plt = _plt()
    groups: dict[tuple, dict[str, list[tuple[float, float, float]]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        if r["metric"] == "prediction_error" and rp._finite(r["mean"]):
            method = r["method"] + (f" [{r['variant']}]" if r["variant"] else "")
            groups[(r["setting"], r["data"])][method].append(
                (r["param"], r["mean"], r["std"] if rp._finite(r["std"]) else 0.0)
            )
    figures = []
    for (setting, data), methods in sorted(groups.items(), key=lambda kv: str(kv[0])):
        fig, ax = plt.subplots(figsize=FIG_SIZE)
        t5 = paper.table5(setting)
        if t5 is not None:
            ax.axvspan(*t5.train_range, color="#dddddd", label="training range")
        for method, pts in sorted(methods.items()):
            pts.sort()
            xs, ys, es = zip(*pts)
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=method)
        ax.set_xlabel(t5.param_name if t5 else "parameter")
        ax.set_ylabel("prediction error")
        ax.set_yscale("log" if min(y for p in methods.values() for _, y, _ in p) > 0 else "linear")
        ax.set_title(f"{setting} / {data}")
        ax.legend(fontsize=8)
        figures.append(_save(fig, folder, _slug("error", setting, data),
                             f"Prediction error vs parameter: {setting} / {data}"))  # fmt: skip
    return figures


def latent_tsne(sets: list[lt.LatentSet], folder: Path) -> list[Figure]:
    """Figs. 2b-c: t-SNE of the test tasks' fixed latents, coloured by the task parameter."""
    import numpy as np
    from sklearn.manifold import TSNE

    plt = _plt()
    figures = []
    for i, ls in enumerate(sets):
        z = np.asarray(ls.z)
        perplexity = float(max(2, min(30, (len(z) - 1) // 3)))
        emb = TSNE(2, perplexity=perplexity, init="pca", random_state=0).fit_transform(z)
        fig, ax = plt.subplots(figsize=FIG_SIZE)
        sc = ax.scatter(emb[:, 0], emb[:, 1], c=ls.params, cmap="viridis", s=30)
        fig.colorbar(sc, ax=ax, label="task parameter")
        ax.set_title(f"t-SNE of the test latents: {ls.run}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        figures.append(_save(fig, folder, _slug("tsne", i), f"Latents (t-SNE): {ls.run}"))
    return figures


def ablation_curves(rows: list[dict], folder: Path) -> list[Figure]:
    """Fig. 4c (β) and Table 3 (L) as curves: mean prediction error over test tasks per run,
    mean ± std across the runs (seeds, data qualities) at each value, where such runs exist."""
    plt = _plt()
    figures = []
    for axis, label in (("beta", "β (weight of L_meta, Eq. 2)"), ("L", "context length L")):
        by: dict[tuple[str, str], dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
        per_run: dict[tuple, list[float]] = defaultdict(list)
        for r in rows:
            if r["metric"] == "prediction_error" and rp._finite(r["mean"]):
                per_run[(r["setting"], r["method"], r["variant"], r["key"])].append(r["mean"])
        for (setting, method, variant, _), vals in per_run.items():
            parts = dict(p.split("=") for p in variant.split(",") if p)
            value = float(parts.get(axis, rp.DEFAULT_BETA if axis == "beta" else rp.DEFAULT_L))
            other = {k: v for k, v in parts.items() if k != axis}
            if other:
                continue
            by[(setting, method)][value].append(sum(vals) / len(vals))
        curves = {k: v for k, v in by.items() if len(v) >= 2}
        if not curves:
            continue
        fig, ax = plt.subplots(figsize=FIG_SIZE)
        for (setting, method), points in sorted(curves.items()):
            xs = sorted(points)
            means = [sum(points[x]) / len(points[x]) for x in xs]
            stds = [_std(points[x]) for x in xs]
            ax.plot(xs, means, marker="o", label=f"{setting} / {method}")
            ax.fill_between(xs, [m - s for m, s in zip(means, stds)],
                            [m + s for m, s in zip(means, stds)], alpha=0.2)  # fmt: skip
        ax.set_xlabel(label)
        ax.set_ylabel("prediction error (mean over test tasks)")
        ax.legend(fontsize=8)
        figures.append(_save(fig, folder, f"ablation-{axis}", f"Ablation over {label}"))
    return figures


def _std(xs: list[float]) -> float:
    if len(xs) < 2:
        return 0.0
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _curve(row: dict) -> list[tuple[float, float]]:
    """A results row's learning curve as (step, return) points: PPO's and COMBO's
    ``learning_curve`` rows, or the offline meta-RL baselines' ``curve`` of [step, mean, std]."""
    if isinstance(row.get("curve"), list):
        raw = [(c[0], c[1]) for c in row["curve"] if isinstance(c, list) and len(c) >= 2]
    else:
        curve = [c for c in row.get("learning_curve") or [] if isinstance(c, dict)]
        raw = [
            (c.get("gradient_steps", c.get("timesteps")), c.get("return", c.get("return_mean")))
            for c in curve
        ]
    return [(x, y) for x, y in raw if rp._finite(x) and rp._finite(y)]


def learning_curves(found: list[rp.Run], folder: Path) -> list[Figure]:
    """Figs. 3-4: the policies' return in the true test env against gradient steps (PPO,
    COMBO, FOCAL, MACAW, MerPO), one line per test task."""
    plt = _plt()
    figures = []
    for run in found:
        for stage, art in sorted(run.policies.items()):
            doc = rp._json(art, "results.json") or []
            results = (doc.get("results") or []) if isinstance(doc, dict) else doc  # omrl: wrapped
            fig, ax = plt.subplots(figsize=FIG_SIZE)
            drawn = 0
            for r in results if isinstance(results, list) else []:
                if not isinstance(r, dict):
                    continue
                if pts := _curve(r):
                    label = f"{r.get('task_id', '?')} ({r.get('params', '')})"
                    ax.plot(*zip(*pts), marker=".", label=label)
                    drawn += 1
            if not drawn:
                _plt().close(fig)
                continue
            ax.set_xlabel("gradient steps")
            ax.set_ylabel("return in the true env")
            ax.set_title(f"{stage.upper()}: {run.setting} / {run.data}", fontsize=9)
            ax.legend(fontsize=7)
            name = _slug("curve", stage, run.setting, run.data, run.evaluate.key[:8])
            figures.append(_save(fig, folder, name, f"{stage.upper()} learning curves: "
                                 f"{run.setting} / {run.data}"))  # fmt: skip
    return figures


def loss_curves(found: list[rp.Run], folder: Path) -> list[Figure]:
    """The training losses (L_pred, L_meta and the rest the trainer logs) of each model."""
    plt = _plt()
    figures, seen = [], set()
    for run in found:
        if run.train is None or run.train.key in seen:
            continue
        seen.add(run.train.key)
        history = rp._json(run.train, "history.json") or []
        steps = [h.get("step") for h in history]
        names = sorted({k for h in history for k in h if k != "step"})
        if not history or not names:
            continue
        fig, ax = plt.subplots(figsize=FIG_SIZE)
        for n in names:
            pts = [(s, h.get(n)) for s, h in zip(steps, history) if rp._finite(h.get(n))]
            if pts:
                ax.plot(*zip(*pts), label=n)
        ax.set_xlabel("gradient step")
        ax.set_ylabel("loss")
        ax.set_title(f"training: {run.setting} / {run.data} / {run.method}", fontsize=9)
        ax.legend(fontsize=7)
        name = _slug("loss", run.setting, run.data, run.method, run.train.key[:8])
        figures.append(_save(fig, folder, name, f"Training losses: {run.setting} / "
                             f"{run.data} / {run.method}"))  # fmt: skip
    return figures


# ----- tables -----------------------------------------------------------------------------
def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.4g}"


def _cell_text(c: rp.Cell) -> str:
    if c.ours is None:
        return f"not run ({_fmt(c.paper_mean)})" if c.paper_mean is not None else "not run"
    ours = f"{_fmt(c.ours.mean)} ± {_fmt(c.ours.std)}"
    seeds = f" [{c.ours.seeds}s]"
    if c.paper_mean is None:
        return ours + seeds
    paper_std = f" ± {_fmt(c.paper_std)}" if c.paper_std is not None else ""
    return f"{ours}{seeds} ({_fmt(c.paper_mean)}{paper_std})"


def _markdown(rep: Report) -> str:
    lines = ["# PLDMM reproduction report", "", _summary_line(rep), ""]
    lines += _claims_markdown(rep.claims, level=2)
    lines += _probes_markdown(rep.probes, level=2)
    for t in rep.tables:
        lines += ["", f"## Table {t.number}: {t.title}", ""]
        if not t.ran:
            lines += ["not run: no artifact in this lake feeds this table.", ""]
            continue
        lines += ["| | " + " | ".join(t.columns) + " |", "|---" * (len(t.columns) + 1) + "|"]
        for label, cells in t.rows:
            if any(c.ours is not None for c in cells):
                lines.append(f"| {label} | " + " | ".join(
                    f"{_cell_text(c)} {_mark(c)}".strip() for c in cells) + " |")  # fmt: skip
        lines.append("")
    lines += [
        "Cells: ours ± spread [seeds] (paper ± paper's spread); rows with no run of ours are "
        "left out of the Markdown tables (the HTML page shows them as not run).",
        "",
    ]
    if rep.provenance:
        lines += ["## Provenance", "", "Where every evaluate artifact behind a cell came from "
                  "(the HTML page shows the same per cell, as its hover title):", ""]  # fmt: skip
        lines += [f"* {line}" for _, line in sorted(rep.provenance.items())]
        lines.append("")
    return "\n".join(lines)


# ----- claims -----------------------------------------------------------------------------
def _interval(c: cl.Comparison) -> str:
    ci = c.interval
    return f"[{ci[0]:+.3g}, {ci[1]:+.3g}]" if ci else "–"


def _effect(c: cl.Comparison) -> str:
    return f"{c.mean:+.3g}" if c.mean is not None else "–"


def _side(c: cl.Comparison) -> str:
    return f"{'<' if c.below else '>'} {c.threshold:g}"


def _comparison_cells(c: cl.Comparison) -> list[str]:
    seeds = ", ".join(str(s) for s in c.seeds) or "–"
    out = [c.label, c.statistic, _side(c), str(c.n), seeds, _effect(c), _interval(c), c.verdict]
    a = c.accumulated
    out.append(f"{_effect(a)} {_interval(a)} n={a.n}: {a.verdict}" if a else "")
    return out


COMPARISON_COLUMNS = (
    "comparison",
    "statistic per seed",
    "claimed",
    "n",
    "seeds",
    "effect",
    "95 % interval",
    "verdict",
    "accumulated error",
)


def _md(text: str) -> str:
    """Text from a lake inside a Markdown table cell: its pipes and line breaks escaped."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _claims_markdown(claims: list[cl.ClaimResult], level: int) -> list[str]:
    h = "#" * level
    lines = [f"{h} Claims", ""]
    if not claims:
        return [*lines, "No claim has a comparison in this lake.", ""]
    lines += [
        "Decided by the rule of docs/claims-protocol.md: per comparison the paired effect per "
        "seed, its mean and 95 % t interval over the seeds; *holds* when the interval lies "
        "wholly on the claimed side, *fails* when wholly on the other, else *inconclusive* "
        "(always below 2 seeds). A claim holds when all its comparisons hold and fails when "
        "any fails. Errors: §5.3's default reading decides, the accumulated error is beside it.",
        "",
        "| claim | setting / data | the claim | verdict | comparisons |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        counts: dict[str, int] = defaultdict(int)
        for x in c.comparisons:
            counts[x.verdict] += 1
        tally = ", ".join(f"{n} {v}" for v, n in sorted(counts.items()))
        cells = [c.code, c.setting, c.text, f"**{c.verdict}**", tally]
        lines.append("| " + " | ".join(_md(x) for x in cells) + " |")
    for c in claims:
        lines += ["", f"{h}# {_md(c.code)}, {_md(c.setting)}: {c.verdict}", "", _md(c.text), ""]
        if c.floor:  # C6 with no method above the zero-action policy: why, with the numbers
            lines += [f"*floor*: {_md(c.floor)}.", ""]
        lines += [
            "| " + " | ".join(COMPARISON_COLUMNS) + " |",
            "|---" * len(COMPARISON_COLUMNS) + "|",
        ]
        lines += [
            "| " + " | ".join(_md(v) for v in _comparison_cells(x)) + " |" for x in c.comparisons
        ]
    return [*lines, ""]


def claims_markdown(
    claims: list[cl.ClaimResult],
    progress: str | None = None,
    probes: Sequence[lt.ProbeRow] = (),
) -> str:
    """``DIR/claims.md``: the claims and the latent probe beside them, deterministic (no
    times), for docs/claims.md; ``progress``, a line on how much of the named runs the lake
    holds, under the heading."""
    head = [
        "# The paper's claims, decided",
        "",
        "Generated by `pldmm report pipelines/sweeps/claims.toml --lake results --out DIR "
        "--format md` (this is `DIR/claims.md`) from the protocol's runs in the published "
        "results lake `results/`; the protocol and its rule are docs/claims-protocol.md. Do "
        "not edit by hand: a test regenerates it.",
        "",
        *([progress, ""] if progress else []),
    ]
    return "\n".join(head + _claims_markdown(claims, level=2) + _probes_markdown(probes, 2))


PROBE_TEXT = (
    "A diagnostic beside C3 and C7, not a claim (`pldmm/report/latents.py`): for each method "
    "whose adapt stage fixes latents, each test task's *reading*, the parameter its latents sit "
    "at along the main axis of the in-range test tasks' latents, fitted to their parameters by "
    "least squares; mean [lowest, highest] over the seeds. In range the fit holds by "
    "construction (R², its lowest over the seeds); out of range, latents that extrapolate read "
    "near the task's own parameter and latents that stay inside what training showed read "
    "near the training range's edge."
)


def _probe_tables(rows: Sequence[lt.ProbeRow]) -> list[tuple[str, list[str], list[list[str]]]]:
    """The probe's tables, one per (setting, data): title, header and rows of cells."""
    tables = []
    for where in dict.fromkeys(r.where for r in rows):
        group = [r for r in rows if r.where == where]
        first = group[0]
        tasks = sorted(first.params, key=lambda t: first.params[t])
        head = ["method", "seeds", "in-range R²"]
        head += [f"{first.params[t]:g}" + ("" if t in first.in_range else " (out)") for t in tasks]
        body = [
            [
                cl.NAMES.get(r.method, r.method) + (f" ({r.variant})" if r.variant else ""),
                f"{len(r.seeds)} ({', '.join(map(str, r.seeds))})",
                f"{r.r2:.3f}",
                *(_reading(r.readings.get(t)) for t in tasks),
            ]
            for r in group
        ]
        tables.append((f"{where[0]} / {where[1]}", head, body))
    return tables


def _probes_markdown(rows: Sequence[lt.ProbeRow], level: int) -> list[str]:
    if not rows:
        return []
    h = "#" * level
    lines = ["", f"{h} Where the latents place the test tasks", "", PROBE_TEXT]
    for title, head, body in _probe_tables(rows):
        lines += ["", f"{h}# {title}", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return [*lines, ""]


def _probes_html(rows: Sequence[lt.ProbeRow]) -> list[str]:
    if not rows:
        return []
    e = html.escape
    parts = ["<h2>Where the latents place the test tasks</h2>", f"<p>{e(PROBE_TEXT)}</p>"]
    for title, head, body in _probe_tables(rows):
        parts.append(f"<h3>{e(title)}</h3><table class='claims'><tr>")
        parts.append("".join(f"<th>{e(c)}</th>" for c in head) + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in cells) + "</tr>" for cells in body]
        parts.append("</table>")
    return parts


def _reading(value: tuple[float, float, float] | None) -> str:
    if value is None:
        return "–"
    mean, low, high = value
    return f"{mean:.3g} [{low:.3g}, {high:.3g}]"


def _claims_html(claims: list[cl.ClaimResult]) -> list[str]:
    e = html.escape
    parts = ["<h2>Claims</h2>"]
    if not claims:
        return [*parts, "<p>No claim has a comparison in this lake.</p>"]
    parts.append(
        "<p>Decided by the rule of docs/claims-protocol.md (the Markdown report "
        "states it): the 95 % t interval of the paired effect over seeds.</p>"
    )
    parts.append(
        "<table class='claims'><tr><th>claim</th><th>setting / data</th><th></th>"
        "<th>verdict</th></tr>"
    )
    for c in claims:
        parts.append(
            f"<tr><td>{e(c.code)}</td><td>{e(c.setting)}</td><td>{e(c.text)}</td>"
            f"<td class='{e(c.verdict.replace(' ', ''))}'>{e(c.verdict)}</td></tr>"
        )
    parts.append("</table>")
    for c in claims:
        parts.append(f"<h3>{e(c.code)}, {e(c.setting)}: {e(c.verdict)}</h3>")
        if c.floor:
            parts.append(f"<p class='floor'><em>floor</em>: {e(c.floor)}.</p>")
        parts.append(
            "<table class='claims'><tr>"
            + "".join(f"<th>{e(h)}</th>" for h in COMPARISON_COLUMNS)
            + "</tr>"
        )
        for x in c.comparisons:
            parts.append(
                "<tr>" + "".join(f"<td>{e(v)}</td>" for v in _comparison_cells(x)) + "</tr>"
            )
        parts.append("</table>")
    return parts


def _title(rep: Report, c: rp.Cell) -> str:
    """A cell's provenance: one line per seed behind it (the page's hover title)."""
    if c.ours is None:
        return ""
    lines = [f"seed {seed}: {rep.provenance.get(key, 'evals/' + key)}" for seed, key in c.ours.keys]
    return "\n".join(lines)


def _mark(c: rp.Cell) -> str:
    return {"better": "▲", "worse": "▼", "within": "≈", "close": "≈", "differs": "≠"}.get(
        c.verdict, ""
    )


def _summary_line(rep: Report) -> str:
    n = rep.counts
    return (
        f"{n['within']} cells within the paper's ±, {n['better']} better, {n['worse']} worse, "
        f"{n['not run']} not run; {rep.rows} numbers from the lake; built in {rep.seconds:.1f} s."
    )


CSS = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; }
h1 { margin-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 6px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
table.claims td, table.claims th { text-align: left; }
td.better { background: #d7f5d7; } td.within { background: #e8f0ff; }
td.worse { background: #fbdcdc; } td.notrun { color: #999; }
td.close { background: #e8f0ff; } td.differs { background: #fde9c8; }
td.holds { background: #d7f5d7; } td.fails { background: #fbdcdc; }
td.inconclusive { background: #f3f3d8; }
td.floor { background: #e4e4e4; }
figure { display: inline-block; margin: 0.5em; } figcaption { font-size: 12px; }
.summary { font-size: 15px; padding: 0.5em; background: #f5f5f5; }
"""


def _html(rep: Report) -> str:
    e = html.escape
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             "<title>PLDMM reproduction report</title>", f"<style>{CSS}</style></head><body>",
             "<h1>PLDMM reproduction report</h1>",
             f"<p class='summary'>{e(_summary_line(rep))}</p>"]  # fmt: skip
    parts += _claims_html(rep.claims)
    parts += _probes_html(rep.probes)
    for t in rep.tables:
        parts.append(f"<h2>Table {t.number}: {e(t.title)}</h2>")
        if not t.ran:
            parts.append("<p class='notrun'>not run: no artifact in this lake feeds this "
                         "table.</p>")  # fmt: skip
            continue
        parts.append("<table><tr><th></th>" + "".join(f"<th>{e(c)}</th>" for c in t.columns)
                     + "</tr>")  # fmt: skip
        for label, cells in t.rows:
            tds = "".join(
                f"<td class='{c.verdict.replace(' ', '')}' title='{e(_title(rep, c))}'>"
                f"{e(_cell_text(c))}</td>"
                for c in cells
            )
            parts.append(f"<tr><td>{e(label)}</td>{tds}</tr>")
        parts.append("</table>")
    if rep.figures:
        parts.append("<h2>Figures</h2>")
    for f in rep.figures:
        data = base64.b64encode(f.png).decode()
        parts.append(f"<figure><img alt='{e(f.title)}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{e(f.title)}</figcaption></figure>")  # fmt: skip
    parts.append(
        "<p>Cells: ours ± spread [seeds] (paper ± paper's spread). Green: better than the "
        "paper; blue: within its ± (Table 6: within 10 %); red: worse; orange: Table 6's data "
        "differ by more than 10 %.</p></body></html>"
    )
    return "\n".join(parts)


def _parquet(rows: list[dict], path: Path) -> None:
    types = {"dynamic_index": pa.int64(), "param": pa.float64(), "in_range": pa.bool_(),
             "mean": pa.float64(), "std": pa.float64(), "seed": pa.int64(),
             "episodes": pa.int64()}  # fmt: skip
    schema = pa.schema([(c, types.get(c, pa.string())) for c in rp.COLUMNS])
    cols = {c: [r.get(c) for r in rows] for c in rp.COLUMNS}
    for c in ("mean", "std"):
        cols[c] = [x if rp._finite(x) else None for x in cols[c]]
    pq.write_table(pa.table(cols, schema=schema), path)


# ----- the whole report -------------------------------------------------------------------
def build(
    lake: Lake | LakeSet,
    out: Path,
    keys: set[str] | None = None,
    datasets: set[str] | None = None,
    formats: tuple[str, ...] = ("html", "md"),
    progress: str | None = None,
) -> Report:
    """Read the lake (only the evaluate artifacts in ``keys`` if given) and write the report
    (``progress``: a line for claims.md on how much of the named runs the lake holds)."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    figures_dir = out / "figures"
    figures_dir.mkdir(exist_ok=True)
    skipped: list[str] = []  # malformed artifacts, one line each (the report goes on)
    found, rows = rp.readable(rp.runs(lake, keys, skipped), skipped)
    latents = lt.latent_sets(lake, found)
    tables = rp.paper_tables(lake, rows, datasets)
    figures = [
        *error_vs_parameter(rows, figures_dir),
        *latent_tsne(latents, figures_dir),
        *ablation_curves(rows, figures_dir),
        *learning_curves(found, figures_dir),
        *loss_curves(found, figures_dir),
    ]
    _parquet(rows, out / "results.parquet")
    decided = cl.decide(rows, found, latents)
    probes = lt.probe_rows(latents + lt.baseline_latent_sets(found))
    prov = {run.evaluate.key: rp.provenance_line(run) for run in found}
    rep = Report(
        out, tables, decided, rp.summary(tables), figures, len(rows), 0.0, prov, skipped, probes
    )
    rep = Report(**{**rep.__dict__, "seconds": time.perf_counter() - t0})
    if "md" in formats:
        (out / "report.md").write_text(_markdown(rep))
        (out / "claims.md").write_text(claims_markdown(decided, progress, probes))
    if "html" in formats:
        (out / "index.html").write_text(_html(rep))
    return rep
