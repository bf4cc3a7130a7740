"""The paper's presets: one home (Tables 7/8 per setting), chosen explicitly, file wins."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from pldmm.bench import method as bench
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import load_spec, spec_from_dict
from pldmm_offline import paper
from pldmm_offline.families import get_family
from pldmm_offline.methods.registry import methods
from pldmm_offline.presets import (
    BASELINE_PRESETS,
    SETTING_COLUMNS,
    baseline_preset,
    setting_preset,
)

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def test_every_paper_setting_has_a_preset_of_a_registered_family():
    assert set(paper.SETTINGS) <= set(SETTING_COLUMNS)
    for setting in SETTING_COLUMNS:
        get_family(setting)  # a registered family
        assert set(setting_preset(setting).values) == {"model", "train", "collect", "evaluate"}


@pytest.mark.parametrize(
    "setting, latent, depth, table",
    [  # as printed in Tables 7 and 8
        ("mountaincar_gravity", 20, 2, 7),
        ("cartpole_length", 20, 2, 7),
        ("halfcheetah_damping", 64, 4, 7),
        ("slimhumanoid_mass", 64, 4, 7),
        ("point_robot", 20, 2, 8),
        ("ant_dir", 20, 2, 8),
        ("cheetah_vel", 64, 4, 8),
        ("hopper_param", 64, 4, 8),
    ],
)
def test_presets_hold_the_papers_columns(setting, latent, depth, table):
    p = setting_preset(setting)
    assert p.values["model"]["latent_dim"] == latent and p.values["model"]["decoder_depth"] == depth
    assert p.values["train"] == {"batch_size": 256, "steps": 200_000, "lr": 3e-4}
    assert p.values["model"]["beta"] == 0.4 and p.values["collect"]["test_trajectories"] == 5
    assert f"Table {table}" in p.source
    planner = {"candidates": 1000, "horizon": 50} if table == 7 and depth == 2 else None
    if planner is not None:  # MountainCar and CartPole: PerSim's random shooting
        assert p.values["evaluate"] == planner
    else:  # PerSim's CEM
        assert p.values["evaluate"]["candidates"] == 200 and p.values["evaluate"]["elites"] == 50


def test_precedence_set_over_file_over_preset_over_defaults(tmp_path):
    doc = {
        "pipeline": {"family": "halfcheetah_mass", "preset": "halfcheetah_mass"},
        "model": {"latent_dim": 8},
    }
    spec = spec_from_dict(doc, ["train.steps=50"])
    assert spec.model.latent_dim == 8  # the file
    assert spec.model.decoder_depth == 4  # the preset (the default is CartPole's 2)
    assert spec.train.steps == 50 and spec.train.batch_size == 256  # --set, then the preset
    no_preset = spec_from_dict({"pipeline": {"family": "halfcheetah_mass"}})
    assert no_preset.model.decoder_depth == 2  # no preset is applied by a name's prefix
    with pytest.raises(PipelineError, match="no paper preset 'halfcheetah'"):
        spec_from_dict({"pipeline": {"family": "halfcheetah_mass", "preset": "halfcheetah"}})


@pytest.mark.parametrize("setting", sorted(SETTING_COLUMNS))
def test_paper_pipeline_files_name_their_preset_and_repeat_none_of_it(setting):
    path = PIPELINES / f"{setting}.toml"
    doc = tomllib.loads(path.read_text())
    assert doc["pipeline"]["preset"] == setting
    preset = setting_preset(setting).values
    repeated = [
        f"[{s}].{k}"
        for s, vals in preset.items()
        for k, v in vals.items()
        if doc.get(s, {}).get(k) == v
    ]
    assert repeated == []
    spec = load_spec(path)
    for k, v in preset["model"].items():
        assert getattr(spec.model, k) == doc.get("model", {}).get(k, v)


def test_each_registered_baseline_has_a_preset_with_a_source():
    baselines = {c for c in methods()} - {"transformer", "mlp", "onehot", "supervised", "oracle"}
    assert baselines <= set(BASELINE_PRESETS)
    assert all(baseline_preset(c).source for c in BASELINE_PRESETS)


def test_bench_has_no_preset_of_its_own():
    assert not hasattr(bench, "PAPER_MODELS") and not hasattr(bench, "paper_model")
