"""Test-time refinement of the latents (issue 18): a toy HiP-MDP out of its training range, the
refine_steps = 0 identity with Algorithm 2, and the paired evaluation with and without it."""

import numpy as np
import pytest
import torch
from test_model import SMALL, toy_data

from pldmm.engine.context import seed_for
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import spec_from_dict
from pldmm.stages import load_model, load_split, make_context, run_stage
from pldmm_offline.adaptation import AdaptConfig
from pldmm_offline.methods.pldmm import PLDMM
from pldmm_offline.refine import (
    MemberTransitions,
    fit_probe,
    member_nll,
    one_step_error,
    refine,
    refine_adapted,
    split_trajectories,
)
from pldmm_offline.training import TrainConfig, Trainer, build_model

TRAIN_THETAS = [0.4, 0.6, 0.8, 1.0]


@pytest.fixture(scope="module")
def toy_model():
    """The meta-model of s' = 0.9 s + theta a, trained on theta in [0.4, 1.0]."""
    data = toy_data(TRAIN_THETAS, episodes=10)
    model = build_model(data, 2, SMALL, seed=0)
    Trainer(PLDMM, model, data, TrainConfig(steps=600, batch_size=128, lr=1e-3)).run()
    return model


def algorithm_2(model, data, seed):
    return PLDMM.adapt(model, data, np.random.default_rng(seed), np.zeros(1))["z"]


def test_split_keeps_each_trajectory_in_order_first_part_then_rest():
    data = toy_data([0.5], episodes=3, steps=7)
    first, rest = split_trajectories(data, 0.25)
    assert len(first) + len(rest) == len(data)
    for e in range(3):
        assert first.step[first.episode == e].tolist() == [0, 1, 2, 3, 4]
        assert rest.step[rest.episode == e].tolist() == [5, 6]


def test_refinement_out_of_range_lowers_the_held_out_nll_and_moves_the_probe(toy_model):
    model, theta = toy_model, 0.1  # the test parameter lies below the training range
    train = [
        (np.array([t]), toy_data([t], episodes=10, seed=5 + i)) for i, t in enumerate(TRAIN_THETAS)
    ]
    probe = fit_probe(lambda d, s, p: algorithm_2(model, d, s), train, contexts=4, seed=0)
    assert probe.r2 > 0.8  # the encoder's latent encodes theta
    held_in, held_out = split_trajectories(toy_data([theta], episodes=3, seed=1), 0.5)
    z_encoder = algorithm_2(model, held_in, 0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.zero_grad(set_to_none=True)  # the trainer's last gradients
    z = refine(model, z_encoder, held_in, AdaptConfig(refine_steps=300))
    for k, v in model.state_dict().items():  # decoder and normalizers frozen
        assert torch.equal(v, before[k]), k
    assert all(p.grad is None for p in model.parameters())
    scored = MemberTransitions.of(held_out, 3)
    with torch.no_grad():
        nll = [float(member_nll(model, zz, scored).mean()) for zz in (z_encoder, z)]
    assert nll[1] < nll[0] - 1.0, nll
    errors = [one_step_error(model, zz, held_out) for zz in (z_encoder, z)]
    assert errors[1] < errors[0], errors
    readings = [probe.read(zz) for zz in (z_encoder, z)]
    assert abs(readings[1] - theta) < abs(readings[0] - theta), readings


def test_refine_steps_zero_is_algorithm_2(toy_model):
    data = toy_data([0.7], episodes=3, seed=2)
    adapted = PLDMM.adapt(toy_model, data, np.random.default_rng(3), np.zeros(1))
    refined = refine_adapted(toy_model, adapted, data, AdaptConfig(refine_steps=0))
    assert torch.equal(refined["z"], adapted["z"]) and torch.equal(
        refined["z_encoder"], adapted["z"]
    )


def test_adapt_stage_stores_algorithm_2s_latents_when_refine_steps_is_zero(tiny_run):
    lake, spec, _ = tiny_run
    ctx = make_context(lake, spec, Reporter(enabled=False))
    art = ctx.upstream("adapt")
    latents = torch.load(art.file("latents.pt"), weights_only=True)
    _, model = load_model(ctx)
    for i, (task, data) in enumerate(load_split(ctx, "test")):
        z = algorithm_2(model, data, seed_for(spec.adapt.seed, i))
        stored = latents[task["task_id"]]
        assert torch.equal(stored["z"], z) and torch.equal(stored["z_encoder"], z)
    diag = art.metrics["task_inference"]
    assert set(diag["tasks"]) == set(latents)
    row = diag["tasks"]["test-00"]
    assert row["refined"] == row["unrefined"]  # nothing refined: the same latents, same numbers
    assert diag["summary"]["out_of_range"]["tasks"] == 2  # forces 3 and 18


def test_paired_evaluation_uses_the_same_episodes_with_and_without_refinement(tiny_run, tiny_doc):
    lake, _, _ = tiny_run
    # no refinement: the two evaluations see the same latents, so equal rows prove equal episodes
    tiny_doc["adapt"] = {"compare_unrefined": True}
    ctx = make_context(lake, spec_from_dict(tiny_doc), Reporter(enabled=False))
    run_stage(ctx, "evaluate")
    rows = ctx.upstream("evaluate").metrics["results"]
    for row in rows:
        assert {k: row[k] for k in row["unrefined"]} == row["unrefined"]
    # with refinement the latents move and both evaluations are reported
    tiny_doc["adapt"] |= {"refine_steps": 20}
    ctx = make_context(lake, spec_from_dict(tiny_doc), Reporter(enabled=False))
    for stage in ("adapt", "evaluate"):
        run_stage(ctx, stage)
    latents = torch.load(ctx.upstream("adapt").file("latents.pt"), weights_only=True)
    assert not torch.equal(latents["test-00"]["z"], latents["test-00"]["z_encoder"])
    refined = ctx.upstream("evaluate").metrics["results"]
    assert [r["unrefined"] for r in refined] == [r["unrefined"] for r in rows]
    assert any(r["prediction_error"] != r["unrefined"]["prediction_error"] for r in refined)


def test_compare_unrefined_keys_evaluate_only(tiny_doc):
    from pldmm.engine.cache import plan

    base = plan(spec_from_dict(tiny_doc))
    tiny_doc["adapt"] = {"compare_unrefined": True}
    paired = plan(spec_from_dict(tiny_doc))
    assert paired["adapt"].key == base["adapt"].key
    assert paired["evaluate"].key != base["evaluate"].key


@pytest.mark.parametrize("bad", [{"refine_holdout": 1.0}, {"refine_steps": -1}, {"refine_lr": 0.0}])
def test_bad_refinement_settings_are_refused(tiny_doc, bad):
    tiny_doc["adapt"] = bad
    with pytest.raises(PipelineError, match="adapt"):
        spec_from_dict(tiny_doc)


def test_reward_varying_refinement_scores_the_reward_model_likelihood():
    """With a reward-varying model the decoder predicts r, so the NLL that refinement lowers is
    that of the rewards: it moves with r and not with s'."""
    from dataclasses import replace

    from pldmm_offline.model import MetaModel

    data = toy_data([0.5], episodes=2, steps=6)
    data.reward[:] = np.linspace(-1, 1, len(data)).astype(np.float32)
    model = MetaModel(2, 2, False, replace(SMALL, varies="reward")).eval()
    z = torch.randn(2, SMALL.latent_dim, generator=torch.Generator().manual_seed(0))
    batch = MemberTransitions.of(data, 2)
    with torch.no_grad():
        base = member_nll(model, z, batch)
        moved_state = member_nll(model, z, batch._replace(next_obs=batch.next_obs + 1.0))
        moved_reward = member_nll(model, z, batch._replace(reward=batch.reward + 1.0))
    assert torch.equal(base, moved_state)
    assert not torch.allclose(base, moved_reward)
    refined = refine(model, z, data, AdaptConfig(refine_steps=30))
    with torch.no_grad():
        assert float(member_nll(model, refined, batch).sum()) < float(base.sum())
