"""The claims rule (pipelines/claims.py) and the claims protocol (pipelines/sweeps/claims.toml)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.sweep import load_sweep
from pldmm.lake.store import Lake
from pldmm.report.claims import Comparison, decide, interval, verdict
from pldmm.report.render import build

runner = CliRunner()
REPO = Path(__file__).resolve().parent.parent


# ----- the rule -----------------------------------------------------------------------------
def test_the_rule_gives_holds_fails_and_inconclusive_on_seed_sets_built_for_each():
    assert verdict([-0.30, -0.25, -0.35], 0.0, below=True) == "holds"
    assert verdict([0.30, 0.25, 0.35], 0.0, below=True) == "fails"
    assert verdict([-0.5, 0.4, -0.1], 0.0, below=True) == "inconclusive"
    assert verdict([0.30, 0.25, 0.35], 0.0, below=False) == "holds"
    assert verdict([-0.3, -0.28, -0.32], -0.1, below=False) == "fails"  # C5's margin
    assert verdict([-0.05, 0.0, 0.02], -0.1, below=False) == "holds"
    # one run is never enough, however large the effect
    assert verdict([-5.0], 0.0, below=True) == "inconclusive"
    assert verdict([], 0.0, below=True) == "not run"


def test_the_interval_is_students_t_over_the_seeds():
    lo, hi = interval([1.0, 2.0, 3.0])
    # mean 2, sd 1, n 3: t(0.975, 2) = 4.303
    assert lo == pytest.approx(2 - 4.3027 / 3**0.5, abs=1e-3)
    assert hi == pytest.approx(2 + 4.3027 / 3**0.5, abs=1e-3)
    assert interval([1.0]) is None


def _rows(method: str, errors: dict[int, list[float]], variant: str = "") -> list[dict]:
    """Long-form rows (pldmm.report.gather.COLUMNS) of one method: per seed, five test tasks'
    errors; tasks 1 and 5 out of range (as CartPole(force)'s forces 3 and 18)."""
    out = []
    for seed, errs in errors.items():
        for i, e in enumerate(errs, start=1):
            for metric in ("prediction_error_reading", "prediction_error"):
                out.append({
                    "setting": "cartpole_force", "data": "eps20", "method": method,
                    "variant": variant, "task_id": f"test-{i:02d}", "dynamic_index": i,
                    "param": float(i), "in_range": i not in (1, 5), "metric": metric,
                    "mean": e, "std": 0.0, "seed": seed, "key": f"k{seed}{method}",
                    "episodes": 200, "created": "2026-01-01T00:00:00Z",
                })  # fmt: skip
    return out


def _claim(results, code):
    return next(c for c in results if c.code == code)


def test_claims_are_decided_from_paired_seeds_by_the_rule():
    better = {s: [0.1 * (1 + 0.1 * s)] * 5 for s in range(3)}
    worse = {s: [1.0 * (1 + 0.05 * s)] * 5 for s in range(3)}
    rows = _rows("pldmm", better) + _rows("vanilla_cadm", worse)
    c1 = _claim(decide(rows), "C1")
    errors = [c for c in c1.comparisons if "Vanilla" in c.label]
    assert {c.verdict for c in errors} == {"holds"}
    assert all(c.n == 3 and c.mean < 0 for c in errors)
    assert errors[0].accumulated is not None and errors[0].accumulated.verdict == "holds"
    # the baselines never run stay "not run", so C1 as a whole is not yet decided
    assert c1.verdict == "inconclusive"
    # PLDMM worse than supervised out of range in every seed: C2 fails
    rows = _rows("pldmm", worse) + _rows("supervised", better) + _rows("onehot", worse)
    c2 = _claim(decide(rows), "C2")
    assert [c.verdict for c in c2.comparisons] == ["fails", "inconclusive"]
    assert c2.verdict == "fails"


def test_a_seed_missing_a_task_of_the_group_is_left_out():
    pl = _rows("pldmm", {0: [0.1] * 5, 1: [0.1] * 5, 2: [0.1] * 5})
    other = _rows("mlp", {0: [1.0] * 5, 1: [1.0] * 5, 2: [1.0] * 5})
    other = [r for r in other if not (r["seed"] == 2 and r["dynamic_index"] == 5)]
    c3 = _claim(decide(pl + other), "C3")
    out = next(c for c in c3.comparisons if c.label.endswith("out of range") and "MLP" in c.label)
    inr = next(c for c in c3.comparisons if c.label.endswith(", in range") and "MLP" in c.label)
    assert out.seeds == (0, 1) and inr.seeds == (0, 1, 2)


def test_a_claim_holds_only_when_every_comparison_holds():
    yes = Comparison("a", "s", (0, 1, 2), (-1.0, -1.1, -0.9), 0.0, True)
    unsure = Comparison("b", "s", (0, 1, 2), (-1.0, 1.1, -0.9), 0.0, True)
    from pldmm.report.claims import ClaimResult

    assert ClaimResult("C", "x", "t", (yes, yes)).verdict == "holds"
    assert ClaimResult("C", "x", "t", (yes, unsure)).verdict == "inconclusive"
    assert ClaimResult("C", "x", "t", ()).verdict == "not run"


# ----- the protocol -------------------------------------------------------------------------
def _protocol_cells() -> set[tuple[str, str, int]]:
    """(setting, the other axis values, seed) of every cell the protocol document lists."""
    text = (REPO / "docs" / "claims-protocol.md").read_text()
    section = text.split("## The cells", 1)[1].split("\n## ", 1)[0]
    out = set()
    for line in section.splitlines():
        m = re.match(r"\| (\d+) \| [^|]* \| (\w+) \| (.*) \| (\d+)–(\d+) \| (\d+) \|$", line)
        if not m:
            continue
        setting, values, lo, hi, count = m[2], m[3].replace("\\|", "\x00"), m[4], m[5], m[6]
        axes = [] if values.strip() == "—" else values.split("; ")
        combos: list[list[str]] = [[]]
        for axis in axes:
            name, alts = axis.split("=", 1)
            combos = [c + [f"{name}={v}"] for c in combos for v in alts.split("\x00")]
        cells = {(setting, ",".join(c), s) for c in combos for s in range(int(lo), int(hi) + 1)}
        assert len(cells) == int(count), line
        out |= cells
    return out


def test_claims_toml_expands_to_the_cells_the_protocol_lists():
    sweep = load_sweep(REPO / "pipelines" / "sweeps" / "claims.toml")
    found = set()
    for c in sweep.cells:
        values = dict(c.values)
        setting, seed = values.pop("setting"), values.pop("seed")
        rest = ",".join(
            f"{k}={v if isinstance(v, str) else _toml_value(v)}" for k, v in values.items()
        )
        found.add((setting, rest, seed))
    assert found == _protocol_cells()
    assert len(sweep.cells) == 48


def _toml_value(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return json.dumps(v)


def test_every_method_of_the_protocol_trains_at_the_same_steps_and_batch():
    sweep = load_sweep(REPO / "pipelines" / "sweeps" / "claims.toml")
    for c in sweep.cells:
        b = c.spec.baselines
        if b is not None:
            assert b.steps == 0 and b.batch_size == 0, c.name  # [train]'s, for every method


def test_the_smoke_protocol_runs_publishes_and_is_decided_from_the_published_lake(tmp_path):
    sweep = REPO / "pipelines" / "sweeps" / "claims_smoke.toml"
    work, results = tmp_path / "work", tmp_path / "results"
    res = runner.invoke(app, ["sweep", "run", str(sweep), "--lake", str(work), "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["lake", "publish", str(sweep), "--lake", str(work), "--to",
                              str(results)])  # fmt: skip
    assert res.exit_code == 0, res.output
    shutil.rmtree(work)
    res = runner.invoke(app, ["report", str(sweep), "--lake", str(results), "--out",
                              str(tmp_path / "r"), "--format", "md"])  # fmt: skip
    assert res.exit_code == 0, res.output
    text = (tmp_path / "r" / "claims.md").read_text()
    for code in ("C1", "C2", "C3", "C4", "C5", "C7", "C8"):
        row = next(line for line in text.splitlines() if line.startswith(f"| {code} |"))
        assert re.search(r"\*\*(holds|fails|inconclusive)\*\*", row), row
    # C6 from the offline meta-RL stages' artifacts alone: a verdict, or the floor with its why
    row = next(line for line in text.splitlines() if line.startswith("| C6 |"))
    assert re.search(r"\*\*(holds|fails|inconclusive|floor)\*\*", row), row
    assert "| 2 | 0, 1 |" in text  # two seeds behind the comparisons
    # the latent probe beside the claims: PLDMM's and its MLP encoder's test latents
    probe = text[text.index("## Where the latents place the test tasks") :]
    assert re.search(r"^\| PLDMM \| 2 \(0, 1\) \| ", probe, re.M), probe
    assert re.search(r"^\| PLDMM-MLP \| 2 \(0, 1\) \| ", probe, re.M), probe
    cells = len(load_sweep(sweep).cells)
    assert f"Progress: {cells} of {cells} cells complete" in text  # the whole smoke protocol
    from pldmm.engine.estimate import recorded_seconds

    kinds = [d for d in results.iterdir() if d.is_dir() and not d.name.startswith("_")]
    manifests = [json.loads(m.read_text()) for d in kinds for m in d.glob("*/_manifest.json")]
    hours = sum(recorded_seconds(m) or 0.0 for m in manifests) / 3600
    resumed = sum(bool(m["timing"].get("partial")) for m in manifests)
    assert f"units, {hours:.1f} CPU hours by their manifests, {resumed} of them resumed" in text


def test_recorded_seconds_reads_only_what_a_manifest_can_honestly_say():
    from pldmm.engine.estimate import recorded_seconds

    assert recorded_seconds({"timing": {"cpu_seconds": 12.5, "seconds": 30}}) == 12.5
    assert recorded_seconds({"timing": {"seconds": 30}}) == 30.0  # wall time where no CPU time
    bad = [{}, {"timing": "x"}, {"timing": {"cpu_seconds": True}}, {"timing": {"seconds": -1}}]
    bad += [{"timing": {"cpu_seconds": float(x)}} for x in ("nan", "inf")]
    bad += [{"timing": {"seconds": "12"}}]
    for manifest in bad:
        assert recorded_seconds(manifest) is None, manifest


def test_docs_claims_md_is_what_the_report_regenerates_from_results(tmp_path):
    results = REPO / "results"
    if not results.is_dir():
        pytest.skip("no results/ in this checkout")
    committed = (REPO / "docs" / "claims.md").read_text()
    from pldmm.cli.report_cmds import _keys, _progress

    protocol = [REPO / "pipelines" / "sweeps" / "claims.toml"]
    evals, datasets = _keys(protocol)  # the protocol's
    lake = Lake(results, create=False)
    build(lake, tmp_path, evals, datasets, formats=("md",), progress=_progress(protocol, lake))
    assert (tmp_path / "claims.md").read_text() == committed, (
        "docs/claims.md is out of date: pldmm report pipelines/sweeps/claims.toml --lake "
        "results --out R --format md, then copy R/claims.md to docs/claims.md"
    )


def _c6_rows(values: dict[tuple[str, int], tuple[float, float, float]]) -> list[dict]:
    """Report rows of one Point-Robot task: per (method, seed) its return and its zero-action
    floor's mean and spread."""
    rows = []
    for (method, seed), (mean, floor, spread) in values.items():
        for m, mu, sd in ((method, mean, 0.0), (method + ":zero_action", floor, spread)):
            rows.append({
                "setting": "point_robot", "data": "eps20", "method": m, "variant": "",
                "task_id": "test-00", "dynamic_index": None, "param": 0.0, "in_range": True,
                "metric": "return", "mean": mu, "std": sd, "seed": seed, "key": "k",
                "episodes": 5, "created": "",
            })  # fmt: skip
    return rows


def test_c6_counts_a_method_only_where_it_beats_doing_nothing():
    from pldmm.report.claims import decide

    # COMBO beats its floor (-10 ± 1) on every seed; FOCAL does not (-9.5 against -10 ± 1), so
    # FOCAL counts as its floor: the gated difference is COMBO's return minus FOCAL's floor
    rows = _c6_rows({
        ("pldmm_combo", 0): (-5.0, -10.0, 1.0), ("pldmm_combo", 1): (-6.0, -10.0, 1.0),
        ("pldmm_combo", 2): (-5.5, -10.0, 1.0),
        ("focal", 0): (-9.5, -10.0, 1.0), ("focal", 1): (-9.6, -10.0, 1.0),
        ("focal", 2): (-9.7, -10.0, 1.0),
    })  # fmt: skip
    (c6,) = [c for c in decide(rows) if c.code == "C6"]
    (comparison,) = c6.comparisons
    assert comparison.seeds == (0, 1, 2)
    assert comparison.effects == pytest.approx((5.0, 4.0, 4.5))
    assert c6.verdict == "holds" and not c6.floor


def test_c6_is_floor_when_no_method_beats_doing_nothing():
    from pldmm.report.claims import decide
    from pldmm.report.render import claims_markdown

    rows = _c6_rows({
        ("pldmm_combo", 0): (-9.0, -10.0, 2.0), ("pldmm_combo", 1): (-9.5, -10.0, 2.0),
        ("macaw", 0): (-12.0, -10.0, 2.0), ("macaw", 1): (-11.0, -10.0, 2.0),
    })  # fmt: skip
    (c6,) = [c for c in decide(rows) if c.code == "C6"]
    assert c6.verdict == "floor"
    assert "PLDMM + COMBO on test-00 (seed 0)" in c6.floor and "-9 against" in c6.floor
    assert "*floor*: no method beats the zero-action policy" in claims_markdown([c6])
