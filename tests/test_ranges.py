"""Every numeric field of every config table is range-checked when the pipeline is read
(pipeline file and ``--set`` alike): one line on stderr, exit 2, nothing in the lake."""

import dataclasses
import typing

import pytest
from test_cli import write_pipeline
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import OPTIONAL_SECTIONS, SECTIONS, spec_from_dict
from pldmm_offline.ranges import ranges_of

runner = CliRunner()


@pytest.mark.parametrize("section", [*SECTIONS, *OPTIONAL_SECTIONS])
def test_every_numeric_field_declares_its_range(section):
    cls = {**SECTIONS, **OPTIONAL_SECTIONS}[section]
    hints = typing.get_type_hints(cls)
    numeric = [f.name for f in dataclasses.fields(cls) if hints[f.name] in (int, float)]
    assert numeric, section
    missing = sorted(set(numeric) - set(ranges_of(cls)))
    assert not missing, f"[{section}] fields without a declared range: {missing}"


BAD = [
    ("train.steps=-5", "steps must be >= 1"),
    ("train.steps=0", "steps must be >= 1"),
    ("train.checkpoint_every=0", "checkpoint_every must be >= 1"),
    ("train.grad_clip=-1.0", "grad_clip must be > 0"),
    ("train.lr=nan", "lr must be > 0, got nan"),
    ("train.lr=inf", "lr must be > 0, got inf"),
    ("train.lr=0", "lr must be > 0"),
    ("train.supervised_pretrain_fraction=1.5", "supervised_pretrain_fraction must be >= 0"),
    ("train.batch_size=12", "must be a multiple of transitions_per_trajectory"),
    ("model.beta=-0.4", "beta must be >= 0"),
    ("model.latent_dim=0", "latent_dim must be >= 1"),
    ("model.encoder_heads=3", "must be a multiple of encoder_heads"),
    ("collect.train_trajectories=0", "train_trajectories must be >= 1"),
    ("behavior.timesteps=-1", "timesteps must be >= 1"),
    ("evaluate.smoothing=2.0", "smoothing must be >= 0 and <= 1"),
    ("evaluate.candidates=-1", "candidates must be >= 0"),  # 0: the planner's default
    ("adapt.seed=-3", "seed must be >= 0"),
    ("oracle.steps=-1", "steps must be >= 0"),
    ("ppo.gamma=1.5", "gamma must be >= 0 and <= 1"),
    ("ppo.learning_rate=-3e-4", "learning_rate must be > 0"),
    ("combo.real_ratio=2.0", "real_ratio must be >= 0 and <= 1"),
    ("combo.checkpoint_every=0", "checkpoint_every must be >= 1"),
    ("combo.max_disagreement=nan", "max_disagreement must be > 0"),
    ("pipeline.seed=-1", "seed must be >= 0"),
    ("pipeline.device=toaster", "is not a torch device"),
    ("behavior.hyperparams={learning_rate=-1.0}", "hyperparams.learning_rate must be > 0"),
    ("behavior.hyperparams={gamma=nan}", "hyperparams.gamma must be >= 0 and <= 1"),
    ("behavior.hyperparams={not_an_sb3_option=1}", "SB3 DQN refuses them"),
    ("behavior.hyperparams={policy_kwargs={net_arch=7}}", "SB3 DQN refuses them"),
]


@pytest.mark.parametrize("override, message", BAD, ids=[b[0] for b in BAD])
def test_out_of_range_values_are_refused_when_read(tiny_doc, override, message):
    with pytest.raises(PipelineError, match=None) as e:
        spec_from_dict(tiny_doc, [override])
    assert message in str(e.value) and "\n" not in str(e.value)


def test_cem_elites_must_fit_in_the_candidates(tiny_doc):
    tiny_doc["pipeline"]["family"] = "point_robot"
    with pytest.raises(PipelineError, match="elites <= candidates"):
        spec_from_dict(tiny_doc, ["evaluate.elites=9"])  # candidates = 8
    spec_from_dict(tiny_doc, ["evaluate.elites=8"])
    tiny_doc["pipeline"]["family"] = "cartpole_force"  # random shooting has no elites
    spec_from_dict(tiny_doc, ["evaluate.elites=9"])


def test_random_data_does_not_check_an_unused_behavior(tiny_doc):
    tiny_doc["collect"]["quality"] = "random"
    spec_from_dict(tiny_doc, ["behavior.hyperparams={not_an_sb3_option=1}"])


def test_default_configs_pass(tiny_doc):
    spec_from_dict(tiny_doc)
    spec_from_dict({"pipeline": {"family": "halfcheetah_mass"}, "ppo": {}, "combo": {}})


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.lr=nan", "lr must be > 0, got nan"),
        ("train.steps=-5", "steps must be >= 1"),
        ("behavior.hyperparams={buffer_size=0}", "buffer_size must be >= 1"),
    ],
)
def test_cli_refuses_a_bad_set_before_any_work(tmp_path, tiny_doc, override, message):
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    lake = tmp_path / "lake"
    r = runner.invoke(app, ["run", pipe, "--lake", str(lake), "-q", "--set", override])
    assert r.exit_code == 2, r.output
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not lake.exists()  # nothing written: no behavior or collect ran first


def test_a_range_inside_an_optional_field_is_found():
    """``Annotated[int, COUNT] | None`` keeps its range, as ``Annotated[int | None, COUNT]``."""
    from dataclasses import dataclass
    from typing import Annotated

    from pldmm_offline.ranges import COUNT, RangedConfig

    @dataclass(frozen=True)
    class Optional(RangedConfig):
        outside: Annotated[int, COUNT] | None = None
        inside: Annotated[int | None, COUNT] = None

    assert set(ranges_of(Optional)) == {"outside", "inside"}
    with pytest.raises(ValueError, match="outside must be >= 1"):
        Optional(outside=0)
    with pytest.raises(ValueError, match="inside must be >= 1"):
        Optional(inside=0)
