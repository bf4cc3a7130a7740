"""The paper's numbers as package data (``pldmm_offline/paper``) and data beside Table 6."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.transitions import read_task
from pldmm.report.table6 import beside_table6
from pldmm_offline import paper
from pldmm_offline.families import get_family

runner = CliRunner()


def test_cells_match_the_papers_text():
    # Table 6 (B.1.5) prints "HalfCheetah(damping) Pure 1055.32 5281.04 6302.44 4792.63
    # 3257.40 1000"
    row = paper.table6("halfcheetah_damping", "pure")
    assert row.env_returns == (1055.32, 5281.04, 6302.44, 4792.63, 3257.40)
    assert row.avg_traj_len == 1000
    raw = next(
        r
        for r in paper.rows("dataset_rewards")
        if r["environment"] == "halfcheetah_damping" and r["data"] == "pure"
    )
    assert raw["env5"] == "3257.40"  # kept as printed
    # "Random 1467.5 1566.49 2360.4 2734.82 1650.06 1000" under SlimHumanoid(mass)
    assert paper.table6("slimhumanoid_mass", "random").env_returns[0] == 1467.5
    # "CartPole(force) Pure-ε-20 199 148 89 49 20 102.0"
    assert paper.table6("cartpole_force", "eps20") == paper.Table6Row(
        "cartpole_force", "eps20", (199.0, 148.0, 89.0, 49.0, 20.0), 102.0
    )
    # Table 9: MountainCar, Pure, Persim, "1.318(± 0.142)" at Dynamic1
    pe = paper.rows("prediction_error")
    cell = next(
        r
        for r in pe
        if (r["setting"], r["data"], r["method"], r["dynamic_index"])
        == ("mountaincar_gravity", "pure", "persim", "1")
    )
    assert (cell["mean"], cell["std"]) == ("1.318", "0.142")
    # Table 2 = Table 21: SlimHumanoid(mass), Pure, OURS "272.5(±31.3)" at Dynamic1 (0.6)
    reward = next(
        r
        for r in paper.rows("average_reward")
        if (r["setting"], r["data"], r["method"], r["dynamic_index"])
        == ("slimhumanoid_mass", "pure", "pldmm", "1")
    )
    assert (reward["param"], reward["mean"], reward["std"]) == ("0.6", "272.5", "31.3")
    # Table 7: β = 0.4 for SlimHumanoid; Table 3: PLDMM (L = 5) on HalfCheetah, 1.87 / 949.5
    hp = {
        (r["table"], r["configuration"], r["environment"]): r["value"]
        for r in paper.rows("hyperparams")
    }
    assert hp[("7", "β", "SlimHumanoid")] == "0.4"
    enc = paper.rows("ablation_encoder")
    expected = {"method": "PLDMM", "context_length": "5", "environment": "HalfCheetah"}
    expected |= {"prediction_error": "1.87", "average_reward": "949.5"}
    assert expected in [dict(r) for r in enc]


def test_table_sizes_are_the_transcriptions():
    sizes = {
        "prediction_error": 700,  # 7 settings x 4 data x 5 methods x 5 tasks
        "average_reward": 840,  # ... x 6 methods
        "dataset_rewards": 28,
        "env_params": 7,
        "hyperparams": 117,
        "ablation_encoder": 24,
        "ablation_task_inference": 6,
    }
    assert set(sizes) == set(paper.TABLES)
    for table, n in sizes.items():
        assert len(paper.rows(table)) == n, table
    with pytest.raises(KeyError, match="no paper table"):
        paper.rows("table_99")
    assert paper.table6("point_robot", "pure") is None and paper.table5("walker_param") is None


@pytest.mark.parametrize("setting", paper.SETTINGS)
def test_our_splits_are_table5s(setting):
    """The families carry Table 5 themselves; the paper's data file must agree with them."""
    fam, row = get_family(setting), paper.table5(setting)
    (p,) = fam.params
    assert tuple(t[p] for t in fam.train_tasks) == row.train_params
    assert tuple(t[p] for t in fam.test_tasks) == row.test_params
    assert fam.train_range[p] == row.train_range


def test_lake_show_puts_a_dataset_beside_table6(tiny_run):
    lake, spec, result = tiny_run  # cartpole_force, eps20: a row of Table 6
    key = result.stages["collect"].key
    r = runner.invoke(app, ["lake", "show", key, "--lake", str(lake.root), "--json"])
    assert r.exit_code == 0, r.output
    t6 = json.loads(r.stdout)["table6"]
    assert (t6["setting"], t6["quality"]) == ("cartpole_force", "eps20")
    assert t6["paper"] == {"env_returns": [199.0, 148.0, 89.0, 49.0, 20.0], "avg_traj_len": 102.0}
    assert [t["paper_env"] for t in t6["tasks"]] == [1, 2, 3, 4, 5]
    assert [t["paper_return"] for t in t6["tasks"]] == [199.0, 148.0, 89.0, 49.0, 20.0]
    art = lake.find(key)
    lengths_all, returns_all = [], []
    for t in t6["tasks"]:  # ours, recomputed from the stored transitions
        cols, _ = read_task(art.path, t["task_id"])
        _, inverse, lengths = np.unique(cols["episode"], return_inverse=True, return_counts=True)
        returns = np.bincount(inverse, cols["reward"])
        assert t["return_mean"] == pytest.approx(returns.mean())
        assert t["length_mean"] == pytest.approx(lengths.mean())
        lengths_all += list(lengths)
        returns_all += list(returns)
    assert t6["length_mean"] == pytest.approx(np.mean(lengths_all))
    assert t6["paper_avg_traj_len"] == 102.0


def test_beside_table6_says_why_when_the_paper_has_no_row():
    doc = {"provenance": {"family": "cheetah_vel", "quality": "replay"}, "tasks": []}
    out = beside_table6(doc)
    assert out["paper"] is None and "no row for 'cheetah_vel'" in out["why"]
    moved = {  # a [tasks] table moved the first training task off Table 5's values
        "provenance": {"family": "cartpole_force", "quality": "pure"},
        "tasks": [
            {"task_id": "train-00", "split": "train", "params": {"force": 6.0}, "episodes": 2,
             "transitions": 300, "return_mean": 150.0},
            {"task_id": "train-01", "split": "train", "params": {"force": 7.5}, "episodes": 2,
             "transitions": 400, "return_mean": 200.0},
        ],
    }  # fmt: skip
    out = beside_table6(moved)
    assert [t["paper_env"] for t in out["tasks"]] == [None, 2]
    assert [t["paper_return"] for t in out["tasks"]] == [None, 200.0]
    assert out["length_mean"] == 175.0 and out["paper_avg_traj_len"] == 188.0
