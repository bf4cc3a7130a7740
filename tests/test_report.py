"""pldmm report: tables beside the paper's, figures, the long-form Parquet, a real browser."""

from __future__ import annotations

import copy
import os
import shutil
import subprocess

import duckdb
import matplotlib.image as mpimg
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm.report.gather import COLUMNS, Cell, Value, gather, paper_tables
from pldmm.report.render import DPI, FIG_SIZE
from pldmm_offline import paper

runner = CliRunner()


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    """The tiny pipeline, with the oracle, run into a lake and reported."""
    from conftest import TINY

    doc = copy.deepcopy(TINY)
    doc["oracle"] = {"mpc": False}
    root = tmp_path_factory.mktemp("rep")
    lake = Lake(root / "lake")
    run_pipeline(spec_from_dict(doc), lake, reporter=Reporter(enabled=False))
    out = root / "out"
    res = runner.invoke(app, ["report", "--lake", str(root / "lake"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return lake, out


def test_the_paper_data_match_the_papers_text():
    cells = {(r["setting"], r["data"], r["method"], r["dynamic_index"]): (r["mean"], r["std"])
             for r in paper.rows("prediction_error")}  # fmt: skip
    # Table 10 (CartPole(force)), Pure-e-20, OURS, Dynamic1 and Dynamic5: "0.787(± 0.245)",
    # "0.718(± 0.041)"; Table 9 (MountainCar), Pure, Persim, Dynamic1: "1.318(± 0.142)"
    assert cells[("cartpole_force", "eps20", "pldmm", "1")] == ("0.787", "0.245")
    assert cells[("cartpole_force", "eps20", "pldmm", "5")] == ("0.718", "0.041")
    assert cells[("mountaincar_gravity", "pure", "persim", "1")] == ("1.318", "0.142")


def test_cells_are_judged_against_the_papers_spread():
    assert Cell(Value(0.8, 0.1, 1), 0.787, 0.245, True).verdict == "within"
    assert Cell(Value(0.1, 0.1, 1), 0.787, 0.245, True).verdict == "better"
    assert Cell(Value(2.0, 0.1, 1), 0.787, 0.245, True).verdict == "worse"
    assert Cell(Value(150.0, 1, 1), 200.0, 0.0, False).verdict == "worse"
    assert Cell(Value(200.0, 0, 1), 200.0, 0.0, False).verdict == "within"
    assert Cell(None, 200.0, 0.0, False).verdict == "not run"


def test_tables_carry_the_paper_and_mark_what_did_not_run(report_dir):
    lake, out = report_dir
    rows = gather(lake)
    tables = {t.number: t for t in paper_tables(lake, rows)}
    assert {3, 4, 6, *range(9, 23)} <= set(tables)
    t10 = tables[10]  # CartPole(force) prediction error: the tiny pipeline's data is eps20
    eps20 = dict(t10.rows)["eps20 / pldmm"]
    assert all(c.ours is not None and c.paper_mean is not None for c in eps20)
    assert eps20[0].paper_mean == pytest.approx(0.787)
    assert all(c.verdict == "not run" for c in dict(t10.rows)["pure / persim"])
    # the cell holds the reading set beside the paper (pldmm metrics' default), not the literal
    reading = {r["dynamic_index"]: r["mean"] for r in rows
               if r["method"] == "pldmm" and r["metric"] == "prediction_error_reading"}  # fmt: skip
    assert sorted(reading) == [1, 2, 3, 4, 5]
    assert [c.ours.mean for c in eps20] == pytest.approx([reading[i] for i in range(1, 6)])
    assert not tables[9].ran  # no MountainCar run in this lake
    md = (out / "report.md").read_text()
    assert "## Table 10: Prediction error: cartpole_force" in md
    assert "(0.787 ± 0.245)" in md  # the paper's value beside ours
    assert "## Table 9: Prediction error: mountaincar_gravity\n\nnot run" in md
    page = (out / "index.html").read_text()
    assert page.count("<table>") >= 4 and "not run" in page


def test_figures_are_real_images_of_the_expected_size(report_dir):
    _, out = report_dir
    pngs = sorted((out / "figures").glob("*.png"))
    kinds = {p.name.split("-")[0] for p in pngs}
    assert {"error", "tsne", "loss"} <= kinds
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[:2] == (FIG_SIZE[1] * DPI, FIG_SIZE[0] * DPI)
        assert img[..., :3].std() > 0.05  # drawn, not blank
        assert (out / "figures" / f"{p.stem}.svg").stat().st_size > 1000


def test_results_parquet_round_trips(report_dir):
    lake, out = report_dir
    table = pq.read_table(out / "results.parquet")
    assert tuple(table.column_names) == COLUMNS
    assert table.num_rows == len(gather(lake))
    methods = set(table.column("method").to_pylist())
    assert {"pldmm", "oracle"} <= methods
    path = str(out / "results.parquet")
    ((n, mean),) = duckdb.sql(
        f"select count(*), avg(mean) from '{path}' where metric = 'prediction_error'"
    ).fetchall()
    rows = [r for r in gather(lake) if r["metric"] == "prediction_error"]
    assert n == len(rows)
    assert mean == pytest.approx(np.mean([r["mean"] for r in rows]))


def test_report_of_named_pipelines_only_and_bad_input(report_dir, tmp_path):
    lake, _ = report_dir
    res = runner.invoke(app, ["report", "--lake", str(lake.root), "--out", str(tmp_path / "o"),
                              "--format", "pdf"])  # fmt: skip
    assert res.exit_code == 2 and "--format 'pdf'" in res.stderr
    res = runner.invoke(app, ["report", "--lake", str(tmp_path / "nolake"), "--out",
                              str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing: `make test` installs Debian's chromium package")
        pytest.skip("no chromium on PATH (make test installs Debian's chromium package)")
    return found


def test_the_page_renders_in_a_real_browser(report_dir, tmp_path):
    _, out = report_dir
    chromium = _chromium()
    url = (out / "index.html").resolve().as_uri()
    flags = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             "--enable-logging=stderr", "--v=0"]  # fmt: skip
    shot = tmp_path / "page.png"
    res = subprocess.run([*flags, "--window-size=1200,1500", f"--screenshot={shot}", url],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    img = mpimg.imread(shot)
    assert img.shape[:2] == (1500, 1200)
    ink = (img[..., :3].mean(-1) < 0.9).mean()
    assert ink > 0.02, "the page rendered (nearly) blank"
    console = [line for line in res.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
    assert console == [], console
    dom = subprocess.run([*flags, "--dump-dom", url], capture_output=True, text=True,
                         timeout=120).stdout  # fmt: skip
    assert "<title>PLDMM reproduction report</title>" in dom
    assert "Table 10: Prediction error: cartpole_force" in dom and "<td" in dom


def test_a_cell_takes_one_value_per_seed_the_run_with_the_most_episodes(report_dir, tmp_path):
    from conftest import TINY

    from pldmm.engine.cache import plan
    from pldmm.report.gather import aggregate
    from pldmm.stages import make_context, run_stage

    lake, _ = report_dir
    shutil.copytree(lake.root, tmp_path / "lake")  # the module's lake stays as it is
    grown_lake = Lake(tmp_path / "lake")
    doc = copy.deepcopy(TINY)
    doc["oracle"] = {"mpc": False}
    doc["evaluate"]["mpc_repeats"] += 1  # the same run grown by a repeat: a second artifact
    grown = spec_from_dict(doc)
    run_stage(make_context(grown_lake, grown, Reporter(enabled=False)), "evaluate")
    k = plan(grown)["evaluate"]
    results = grown_lake.get(k.kind, k.key).metrics["results"]
    rows = gather(grown_lake)
    assert len({r["key"] for r in rows}) == 2  # both artifacts are in the long form
    cells = aggregate(rows)
    for i, r in enumerate(results, start=1):
        v = cells[("cartpole_force", "eps20", "pldmm", "", i, "return")]
        assert v.seeds == 1  # the same seed twice is one seed, not two
        assert v.mean == pytest.approx(r["mpc_return"]["mean"])  # the grown run's
    (n,) = {r["episodes"] for r in rows if r["key"] == k.key and r["metric"] == "return"}
    assert n == doc["evaluate"]["mpc_repeats"] * doc["evaluate"]["mpc_episodes"]


def test_a_run_of_one_repeat_reports_the_spread_of_its_episodes_not_zero(report_dir, tmp_path):
    from conftest import TINY

    from pldmm.engine.cache import plan
    from pldmm.stages import make_context, run_stage

    lake, _ = report_dir
    shutil.copytree(lake.root, tmp_path / "lake")
    one = Lake(tmp_path / "lake")
    doc = copy.deepcopy(TINY)
    doc["oracle"] = {"mpc": False}
    doc["evaluate"]["mpc_repeats"] = 1
    spec = spec_from_dict(doc)
    run_stage(make_context(one, spec, Reporter(enabled=False)), "evaluate")
    k = plan(spec)["evaluate"]
    results = {r["task_id"]: r for r in one.get(k.kind, k.key).metrics["results"]}
    rows = [r for r in gather(one) if r["key"] == k.key and r["metric"] == "return"]
    assert rows
    for r in rows:
        (episodes,) = results[r["task_id"]]["mpc_returns"]  # one repeat of 2 episodes
        assert results[r["task_id"]]["mpc_return"]["std"] == 0  # one repeat's mean: no spread
        assert r["std"] == pytest.approx(np.std(episodes))  # the report: its episodes' spread
    assert any(r["std"] > 0 for r in rows)  # and the episodes did differ


def test_a_malformed_artifact_is_skipped_with_one_line_and_text_is_never_mathtext(
    report_dir, tmp_path
):
    import json

    lake, _ = report_dir
    copy_root = tmp_path / "lake"
    shutil.copytree(lake.root, copy_root)
    ev = Lake(copy_root).list("evals")[0]
    manifest = json.loads((ev.path / "_manifest.json").read_text())
    manifest["inputs"]["config"]["family"] = "$\\nosuchcommand{$"  # a formula to matplotlib
    (ev.path / "_manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "out"
    res = runner.invoke(app, ["report", "--lake", str(copy_root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "index.html").is_file() and list((out / "figures").glob("*.png"))
    del manifest["metrics"]["results"][0]["param"]  # a results row without its parameter
    (ev.path / "_manifest.json").write_text(json.dumps(manifest))
    res = runner.invoke(app, ["report", "--lake", str(copy_root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.stderr.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: skipped evals/{ev.key}: malformed (KeyError: 'param')"]


def test_the_latent_probe_reads_extrapolating_and_clipped_latents_apart():
    """The probe of pldmm/report/latents.py: latents that move on with the parameter read
    near each task's own parameter out of range; latents clipped to the training range read
    near its edge; with fewer than two in-range parameters there is no probe."""
    from pldmm.report.latents import LatentSet, probe_rows

    rng = np.random.default_rng(0)
    params = {"a": 3.0, "b": 7.0, "c": 10.0, "d": 13.0, "e": 18.0}
    inside = frozenset({"b", "c", "d"})
    direction = rng.normal(size=6)

    def latents(f, seed):
        labels = [t for t in params for _ in range(4)]
        z = [(f(params[t]) * direction + 0.01 * rng.normal(size=6)).tolist() for t in labels]
        where = ("family", "eps20")
        ps = [params[t] for t in labels]
        return LatentSet(f"s{seed}", z, labels, ps, "m", where, "", seed, inside)

    linear = latents(lambda p: p, 0).probe()
    clipped = latents(lambda p: min(max(p, 5.0), 15.0), 0).probe()
    assert linear is not None and clipped is not None and linear.r2 > 0.99
    assert linear.reading["a"] == pytest.approx(3.0, abs=0.2)
    assert linear.reading["e"] == pytest.approx(18.0, abs=0.2)
    assert clipped.reading["a"] == pytest.approx(5.0, abs=0.2)
    assert clipped.reading["e"] == pytest.approx(15.0, abs=0.2)
    one = LatentSet("x", [[0.0], [1.0]], ["b", "e"], [7.0, 18.0], in_range=frozenset({"b"}))
    assert one.probe() is None
    (row,) = probe_rows([latents(lambda p: p, 0), latents(lambda p: p, 1)])
    assert row.seeds == (0, 1) and row.readings["e"][1] <= row.readings["e"][0]
