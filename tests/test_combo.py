"""COMBO with a personalized model: the conservative penalty, the divergence guard, and a
checkpoint round trip."""

import numpy as np
import torch

from pldmm_offline.adaptation import PersonalizedModel
from pldmm_offline.combo import COMBO, Batch, COMBOConfig, train_combo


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


def test_checkpoint_round_trip_reproduces_the_policy():
    combo = make(steps=40)
    train_combo(combo)
    state = combo.state_dict()
    fresh = make(steps=40, seed=1)
    fresh.load_state_dict(state)
    obs = torch.linspace(-1, 1, 9)[:, None]
    torch.testing.assert_close(fresh.act(obs), combo.act(obs))
    assert fresh.step == combo.step == 40
