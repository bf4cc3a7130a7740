"""COMBO with a personalized model: the conservative penalty, the divergence guard, and a
checkpoint round trip (a resumed run equals an uninterrupted one), one member, divergence."""

import numpy as np
import pytest
import torch

from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.combo import COMBO, COMBOConfig, train_combo, train_combos
from pldmm_offline.numerics import NonFiniteError
from pldmm_offline.offpolicy import Batch


class Drift:
    """s' = s + 0.1 a (+ z); ``nan=True`` makes every prediction NaN."""

    def __init__(self, nan=False):
        self.nan = nan

    def next_obs(self, z, obs, action):
        out = obs + 0.1 * action + z[..., :1]
        return out * float("nan") if self.nan else out


def zero_reward(obs, action, nxt):
    return torch.zeros(nxt.shape[0])


def never(obs, action, nxt):
    return torch.zeros(nxt.shape[0], dtype=torch.bool)


def real_data(n=512, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 1, generator=g) * 2 - 1
    action = 0.5 + 0.05 * torch.randn(n, 1, generator=g)  # the data only ever pushes right
    return Batch(obs, action, torch.zeros(n), obs + 0.1 * action, torch.zeros(n))


def make(nan=False, **kw):
    pm = PersonalizedModel(Drift(nan), torch.zeros(3, 1), torch.zeros(3, 1))
    cfg = COMBOConfig(
        **{
            "steps": 300,
            "batch_size": 64,
            "hidden": 32,
            "layers": 2,
            "rollout_batch": 128,
            "rollout_every": 50,
            "beta": 5.0,
            **kw,
        }
    )
    return COMBO(pm, real_data(), zero_reward, never, np.array([-1.0]), np.array([1.0]), cfg)


def test_penalty_lowers_q_on_out_of_distribution_actions():
    combo = make()
    train_combo(combo)
    obs = torch.linspace(-0.8, 0.8, 17)[:, None]
    with torch.no_grad():
        q_data = torch.min(*combo.critic(obs, torch.full_like(obs, 0.5)))
        q_ood = torch.min(*combo.critic(obs, torch.full_like(obs, -0.9)))
    assert (q_data > q_ood).float().mean() > 0.9, q_data - q_ood


def test_diverging_model_outputs_never_reach_the_critics():
    combo = make(nan=True, steps=60)
    assert combo.rollout() == 0 and combo.dropped > 0
    train_combo(combo)
    assert combo.model_data.size == 0
    for p in list(combo.critic.parameters()) + list(combo.actor.parameters()):
        assert torch.isfinite(p).all()


def _assert_same_run(a: COMBO, b: COMBO) -> None:
    """Bit-identical weights, optimizer moments, generator and model-rollout buffer."""
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["step"] == sb["step"] and sa["meta"] == sb["meta"]
    assert torch.equal(sa["generator"], sb["generator"])
    for part in ("actor", "critic", "target", "model_data"):
        assert sa[part].keys() == sb[part].keys()
        for k in sa[part]:
            x, y = sa[part][k], sb[part][k]
            assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y, (part, k)
    assert torch.equal(sa["log_alpha"], sb["log_alpha"])
    for opt in ("actor_opt", "critic_opt", "alpha_opt"):
        for i, st in sa[opt]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, sb[opt]["state"][i][k]), (opt, i, k)


def test_a_resumed_run_equals_the_uninterrupted_one(tmp_path):
    """Kill after 45 of 100 steps (mid rollout period), resume from the checkpoint on disk in
    a fresh object, finish: exactly the run that was never interrupted."""
    whole = make(steps=100, rollout_every=30)
    train_combo(whole)
    first = make(steps=45, rollout_every=30)
    train_combo(first)
    assert first.model_data.size > 0  # the buffer matters for the steps after the resume
    torch.save(first.state_dict(), tmp_path / "combo.pt")
    torch.manual_seed(12345)  # whatever the global RNG does in between must not matter
    resumed = make(steps=100, rollout_every=30)
    resumed.load_state_dict(torch.load(tmp_path / "combo.pt", weights_only=True))
    train_combo(resumed)
    _assert_same_run(resumed, whole)


def test_a_stop_request_saves_every_unfinished_combo_and_resumes_to_the_whole_run():
    """train_combos' ``stop`` says True after 45 rounds (no checkpoint due): both COMBOs are
    saved there and the call returns; resumed, each is the run that was never stopped."""
    wholes = [make(steps=100, rollout_every=30, seed=s) for s in (0, 1)]
    train_combos(wholes)
    firsts = [make(steps=100, rollout_every=30, seed=s) for s in (0, 1)]
    saved: dict[int, dict] = {}
    train_combos(
        firsts,
        on_checkpoint=lambda j, c: saved.__setitem__(j, c.state_dict()),
        stop=lambda: firsts[0].step >= 45,
    )
    assert [c.step for c in firsts] == [45, 45] and sorted(saved) == [0, 1]
    for j, whole in enumerate(wholes):
        resumed = make(steps=100, rollout_every=30, seed=j)
        resumed.load_state_dict(saved[j])
        train_combo(resumed)
        _assert_same_run(resumed, whole)


def test_combo_leaves_the_global_rng_alone():
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    train_combo(make(steps=20))
    assert torch.equal(torch.rand(3), expected)


def test_a_single_member_model_still_rolls_out():
    """The oracle and the one-hot baseline adapt to one member: no disagreement to measure,
    the rollouts must not all be dropped as NaN disagreement."""
    pm = PersonalizedModel(Drift(), torch.zeros(1, 1), torch.zeros(1, 1))
    cfg = COMBOConfig(steps=20, batch_size=32, hidden=16, layers=2, rollout_batch=64)
    combo = COMBO(pm, real_data(), zero_reward, never, np.array([-1.0]), np.array([1.0]), cfg)
    assert combo.rollout() > 0
    train_combo(combo)
    assert combo.model_data.size > 0


def test_a_diverging_critic_stops_with_the_step():
    combo = make(steps=50, critic_lr=1e30)
    with pytest.raises(NonFiniteError, match=r"COMBO stopped at step \d+: non-finite"):
        train_combo(combo)
    assert combo.step < 50


class Runaway:
    """Finite but far off the data's support: s' = s + 10 (+ z)."""

    def next_obs(self, z, obs, action):
        return obs + 10.0 + z[..., :1]


def test_rollouts_run_their_full_length_unless_truncate_is_asked_for():
    """COMBO (Yu et al., 2021) keeps every finite model transition; the MOPO-style support
    truncation is the named option ``truncate``."""
    pm = PersonalizedModel(Runaway(), torch.zeros(3, 1), torch.zeros(3, 1))
    kw = {"steps": 1, "batch_size": 32, "hidden": 16, "layers": 2, "rollout_batch": 64}
    args = (real_data(), zero_reward, never, np.array([-1.0]), np.array([1.0]))
    combo = COMBO(pm, *args, COMBOConfig(**kw))
    assert combo.rollout() == 64 * combo.cfg.rollout_length and combo.dropped == 0
    truncated = COMBO(pm, *args, COMBOConfig(**kw, truncate=True))
    assert truncated.rollout() == 0 and truncated.dropped == 64


def test_the_learning_curve_starts_with_the_zero_shot_return():
    combo = make(steps=20, eval_every=10)
    seen = []

    def evaluate(c):
        seen.append(c.step)
        return float(c.step)

    curve = train_combo(combo, evaluate)
    assert [r["gradient_steps"] for r in curve] == [0, 10, 20] == seen


def test_a_resumed_run_keeps_the_curve_points_before_its_checkpoint(tmp_path):
    def evaluate(c):  # a deterministic reading of the actor's weights
        return float(sum(p.sum() for p in c.actor.parameters()))

    whole = make(steps=40, eval_every=10, checkpoint_every=20)
    curve = train_combo(whole, evaluate)
    saved = {}
    first = make(steps=40, eval_every=10, checkpoint_every=20)

    class Killed(Exception):
        pass

    def save(c):
        saved["state"] = c.state_dict()
        if c.step == 20:
            raise Killed

    with pytest.raises(Killed):
        train_combo(first, evaluate, on_checkpoint=save)
    torch.save(saved["state"], tmp_path / "combo.pt")
    resumed = make(steps=40, eval_every=10, checkpoint_every=20)
    resumed.load_state_dict(torch.load(tmp_path / "combo.pt", weights_only=True))
    assert [r["gradient_steps"] for r in resumed.curve] == [0, 10, 20]
    assert train_combo(resumed, evaluate) == curve
    assert [r["gradient_steps"] for r in curve] == [0, 10, 20, 30, 40]
