"""Every registered task-inference method, driven through the Protocol alone (one harness)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from pldmm_offline.methods.protocol import TaskLabels, TaskSetting
from pldmm_offline.methods.registry import get_method, methods
from pldmm_offline.model import MetaModelConfig
from pldmm_offline.training import TrainConfig, Trainer
from tests.test_model import toy_data

TINY_MODEL = MetaModelConfig(
    latent_dim=4, decoder_width=32, encoder_width=16, encoder_ff_width=32, encoder_layers=1
)
THETAS = [-1.0, -0.5, 0.5, 1.0]


@pytest.fixture(scope="module")
def toy():
    data = toy_data(THETAS, episodes=4, steps=12)
    _, lengths = data.episode_bounds()
    index = np.repeat(np.repeat(np.arange(len(THETAS)), 4), lengths)
    params = np.array(THETAS, np.float32)[index][:, None]
    return data, index, params


@pytest.mark.parametrize("code", sorted(methods()))
def test_each_method_trains_restores_adapts_and_steps_through_the_protocol(toy, code):
    data, index, params = toy
    method = get_method(code)
    setting = TaskSetting(num_params=1, num_train_tasks=len(THETAS))
    cfg = method.configure(TINY_MODEL, setting)
    labels = TaskLabels.keep(method.needs, index, params)
    assert (labels.index is not None) == (method.needs == "task_index")
    assert (labels.params is not None) == (method.needs == "task_params")
    model = method.build(data, 2, cfg, 0, labels)
    train = TrainConfig(steps=6, batch_size=32, checkpoint_every=100)
    trainer = Trainer(method, model, data, train, labels=labels)
    history = trainer.run(log_every=3)
    assert trainer.step == method.steps(train) >= train.steps
    assert all(np.isfinite(row["total"]) for row in history)
    # a saved model round-trips through the method's restore
    restored = method.restore(data.obs_dim, 2, data.discrete, cfg.to_dict())
    restored.load_state_dict(model.state_dict())
    restored.eval()
    test = toy_data([0.7], episodes=3, steps=12, seed=5)
    a = method.adapt(model.eval(), test, np.random.default_rng(1), np.array([0.7], np.float32))
    b = method.adapt(restored, test, np.random.default_rng(1), np.array([0.7], np.float32))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    pm = method.personalize(restored, a)
    k = pm.num_members
    # K members for PLDMM; a baseline may pair each trajectory with each of its networks
    assert k >= 1 and pm.initial_states.shape == (test.num_episodes, data.obs_dim)
    obs, act = torch.zeros(7, data.obs_dim), torch.zeros(7, 2)
    assert pm.step(obs, act).shape == (7, data.obs_dim)
    members = pm.members_step(obs[:, None].expand(-1, k, -1), act[:, None].expand(-1, k, -1))
    assert members.shape == (7, k, data.obs_dim) and torch.isfinite(members).all()


def test_one_hot_refuses_too_few_codes_and_the_oracle_sizes_z_to_the_parameters():
    setting = TaskSetting(num_params=3, num_train_tasks=5)
    with pytest.raises(ValueError, match="latent_dim >= 5"):
        get_method("onehot").configure(TINY_MODEL, setting)
    assert get_method("oracle").configure(TINY_MODEL, setting).latent_dim == 3
    with pytest.raises(KeyError, match="known: .*transformer"):
        get_method("no-such-method")


def test_no_code_outside_the_registry_compares_a_method_name():
    """One seam: pipelines and the method package ask the implementation (issue 12)."""
    root = Path(__file__).resolve().parents[1]
    pattern = re.compile(r"encoder\s*(==|!=|\bin\b)|\.encoder\s*(==|!=)")
    offenders = [
        f"{p.relative_to(root)}:{n}"
        for folder in ("pldmm_offline", "pipelines", "cli")
        for p in (root / folder).rglob("*.py")
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert offenders == []
