"""The meta-model: Eq. 2's terms, and learning a toy HiP-MDP whose parameter it must infer."""

import numpy as np
import torch

from pldmm_offline.data import EpisodeBuilder
from pldmm_offline.methods.ablations import ONEHOT, ORACLE, SUPERVISED
from pldmm_offline.methods.pldmm import PLDMM, PLDMM_MLP
from pldmm_offline.methods.protocol import TaskLabels
from pldmm_offline.model import Batch, MetaModel, MetaModelConfig, ensemble_std
from pldmm_offline.training import ContextSampler, TrainConfig, Trainer, build_model

SMALL = MetaModelConfig(
    latent_dim=4, decoder_width=64, encoder_width=32, encoder_ff_width=64, encoder_layers=1
)


def toy_data(thetas, episodes=20, steps=20, seed=0):
    """s' = 0.9 s + theta * a, 2-D state, 2-D action: theta is the hidden parameter."""
    rng = np.random.default_rng(seed)
    b = EpisodeBuilder()
    ep = 0
    for theta in thetas:
        for _ in range(episodes):
            s = rng.normal(size=2).astype(np.float32)
            for t in range(steps):
                a = rng.uniform(-1, 1, size=2).astype(np.float32)
                nxt = (0.9 * s + theta * a).astype(np.float32)
                b.add([ep], [t], [s], [a], [nxt], [0.0], [False], [t == steps - 1])
                s = nxt
            ep += 1
    return b.build(discrete=False).validate()


def batch(model_dims=(2, 2), b=3, n=4, L=5, t=6, identical=False):
    s, a = model_dims
    g = torch.Generator().manual_seed(0)
    ctx_shape = (b, 1 if identical else n, L)
    ctx = [torch.randn(*ctx_shape, d, generator=g) for d in (s, a, s)]
    if identical:
        ctx = [c.expand(b, n, L, c.shape[-1]) for c in ctx]
    ctx_reward = torch.randn(b, 1 if identical else n, L, generator=g).expand(b, n, L)
    return Batch(
        *ctx,
        ctx_reward,
        torch.randn(b, t, s, generator=g),
        torch.randn(b, t, a, generator=g),
        torch.randn(b, t, s, generator=g),
        torch.randn(b, t, generator=g),
    )


def test_l_meta_is_zero_for_identical_contexts_and_has_finite_gradients():
    model = MetaModel(2, 2, False, SMALL)
    losses = PLDMM.loss(model, batch(identical=True), 0, TrainConfig())
    assert float(losses.meta.detach()) == 0.0
    losses.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_l_meta_gradient_reaches_the_encoder():
    model = MetaModel(2, 2, False, SMALL)
    losses = PLDMM.loss(model, batch(), 0, TrainConfig())
    assert float(losses.meta.detach()) > 0
    losses.meta.backward()
    grads = [p.grad for p in model.encoder.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_ensemble_std_matches_torch_std_away_from_zero():
    x = torch.randn(5, 7, 3)
    torch.testing.assert_close(ensemble_std(x, dim=1), x.std(dim=1, unbiased=False))


def test_context_rows_are_consecutive_within_one_episode():
    data = toy_data([0.5], episodes=3, steps=7)
    sampler = ContextSampler(data, context_length=5)
    rows = sampler.context_rows(np.array([0, 2, 1]), n=4, rng=np.random.default_rng(0))
    assert rows.shape == (3, 4, 5)
    for e, r in zip([0, 2, 1], rows):
        assert set(data.episode[r.ravel()]) == {e}
        assert (np.diff(r, axis=-1) == 1).all()


def test_learns_a_toy_hip_mdp_and_infers_its_parameter():
    thetas = [-1.0, -0.5, 0.5, 1.0]
    data = toy_data(thetas)
    model = build_model(data, 2, SMALL, seed=0)
    Trainer(PLDMM, model, data, TrainConfig(steps=600, batch_size=128, lr=1e-3)).run()
    test = toy_data(thetas, episodes=2, seed=1)
    starts, lengths = test.episode_bounds()
    obs, act, nxt = (torch.as_tensor(getattr(test, k)) for k in ("obs", "action", "next_obs"))
    with torch.no_grad():

        def error(target_task, context_task):
            e_ctx, e_tgt = 2 * context_task, 2 * target_task
            rows = starts[e_ctx] + np.arange(5)
            z = model.encode(obs[rows], act[rows], nxt[rows])
            r = np.arange(starts[e_tgt + 1], starts[e_tgt + 1] + lengths[e_tgt + 1])
            pred = model.next_obs(z.expand(len(r), -1), obs[r], act[r])
            return float(((pred - nxt[r]) ** 2).mean())

        right = np.mean([error(i, i) for i in range(4)])
        wrong = np.mean([error(i, 3 - i) for i in range(4)])  # opposite-sign theta
    assert right < 0.25 * wrong, (right, wrong)


def test_split_decoder_equals_the_concatenated_decoder():
    model = MetaModel(3, 2, False, SMALL)
    z, sa = torch.randn(4, 1, 5, SMALL.latent_dim), torch.randn(4, 6, 1, 5)
    full = model.decoder(torch.cat([z.expand(4, 6, 5, -1), sa.expand(4, 6, 5, -1)], dim=-1))
    split = model.decoder.forward_split(z, sa)
    for a, b in zip(full, split):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_each_task_inference_switch_trains_and_the_oracle_beats_a_wrong_parameter():
    import dataclasses

    thetas = [-1.0, -0.5, 0.5, 1.0]
    data = toy_data(thetas, episodes=10)
    _, lengths = data.episode_bounds()
    task = np.repeat(np.repeat(np.array(thetas, np.float32), 10), lengths)[:, None]
    mlp_cfg = dataclasses.replace(SMALL, encoder="mlp")
    mlp_model = PLDMM_MLP.build(data, 2, mlp_cfg, 0, TaskLabels())
    train = TrainConfig(steps=20, batch_size=64)
    losses = Trainer(PLDMM_MLP, mlp_model, data, train).run(log_every=10)
    assert np.isfinite(losses[-1]["total"])
    oracle_cfg = dataclasses.replace(SMALL, encoder="oracle", latent_dim=1)
    labels = TaskLabels(params=task)
    oracle = ORACLE.build(data, 2, oracle_cfg, 0, labels)
    train = TrainConfig(steps=400, batch_size=128, lr=1e-3)
    Trainer(ORACLE, oracle, data, train, labels=labels).run()
    obs, act, nxt = (torch.as_tensor(getattr(data, k)) for k in ("obs", "action", "next_obs"))
    with torch.no_grad():
        true_z = oracle.oracle_latent(torch.as_tensor(task))
        wrong_z = oracle.oracle_latent(torch.as_tensor(-task))  # the opposite parameter
        right = float(((oracle.next_obs(true_z, obs, act) - nxt) ** 2).mean())
        wrong = float(((oracle.next_obs(wrong_z, obs, act) - nxt) ** 2).mean())
    assert right < 0.25 * wrong, (right, wrong)


def test_onehot_adapts_to_the_closest_training_code_and_supervised_pretrains_on_eq3():
    import dataclasses

    thetas = [-1.0, 1.0]
    data = toy_data(thetas, episodes=10)
    _, lengths = data.episode_bounds()
    index = np.repeat(np.repeat(np.arange(2), 10), lengths)
    labels = TaskLabels(index=index)
    onehot = ONEHOT.build(data, 2, dataclasses.replace(SMALL, encoder="onehot"), 0, labels)
    train = TrainConfig(steps=300, batch_size=128, lr=1e-3)
    Trainer(ONEHOT, onehot, data, train, labels=labels).run()
    test = toy_data([1.0], episodes=2, seed=3)
    adapted = ONEHOT.adapt(onehot, test, np.random.default_rng(0), np.array([1.0]))
    torch.testing.assert_close(adapted["z"][0], onehot.onehot_latent(torch.tensor(1)))
    assert ONEHOT.personalize(onehot, adapted).num_members == 1
    sup_cfg = dataclasses.replace(SMALL, encoder="supervised")
    sup = SUPERVISED.build(data, 2, sup_cfg, 0, labels)
    trainer = Trainer(SUPERVISED, sup, data, TrainConfig(steps=40, batch_size=64), labels=labels)
    history = trainer.run(log_every=10)
    assert trainer.total_steps == 60 and trainer.step == 60  # Eq. 3, then all 40 of Eq. 2
    assert history[0]["pred"] == 0.0 and history[-1]["pred"] != 0.0  # Eq. 3 first, then Eq. 2
    assert sum(row["pred"] != 0.0 for row in history) == 4  # the decoder's 40 steps, logged by 10
    before = [p.clone() for p in sup.encoder.parameters()]
    trainer.cfg = dataclasses.replace(trainer.cfg, steps=45)
    trainer.run()
    assert all(torch.equal(a, b) for a, b in zip(before, sup.encoder.parameters()))  # frozen


def test_reward_varying_model_infers_the_task_reward_from_contexts():
    """§5.1.2: contexts carry r; the decoder predicts r from (z, s, a); s' is shared."""
    import dataclasses

    rng = np.random.default_rng(0)
    b, ep, goals = EpisodeBuilder(), 0, [-1.0, 1.0]  # r = g s': one point identifies g
    for g in goals:
        for _ in range(20):
            s = rng.uniform(-1, 1, size=1).astype(np.float32)
            for t in range(15):
                a = rng.uniform(-1, 1, size=1).astype(np.float32)
                nxt = np.clip(s + 0.5 * a, -1, 1).astype(np.float32)  # episodes roam [-1, 1]
                b.add([ep], [t], [s], [a], [nxt], [g * float(nxt[0])], [False], [t == 14])
                s = nxt
            ep += 1
    data = b.build(discrete=False).validate()
    cfg = dataclasses.replace(SMALL, varies="reward")
    model = build_model(data, 1, cfg)
    assert model.decoder.net[-1].out_features == 2  # mean and log std of r
    Trainer(PLDMM, model, data, TrainConfig(steps=1000, batch_size=128, lr=1e-3)).run()
    starts, lengths = data.episode_bounds()
    cols = {k: torch.as_tensor(getattr(data, k)) for k in ("obs", "action", "next_obs", "reward")}
    with torch.no_grad():

        def error(target_ep, context_ep):
            rows = starts[context_ep] + np.arange(5)
            z = model.encode(*(cols[k][rows] for k in ("obs", "action", "next_obs", "reward")))
            r = np.arange(starts[target_ep], starts[target_ep] + lengths[target_ep])
            pred = model.reward(z.expand(len(r), -1), cols["obs"][r], cols["action"][r])
            return float(((pred - cols["reward"][r]) ** 2).mean())

        right = np.mean([error(0, 1), error(25, 26)])
        wrong = np.mean([error(0, 25), error(25, 0)])
        shared = model.next_obs(None, cols["obs"][:50], cols["action"][:50])
    assert right < 0.25 * wrong, (right, wrong)
    assert float((shared - cols["next_obs"][:50]).abs().mean()) < 0.05  # the shared s' model


def test_oracle_decodes_once_and_its_loss_equals_the_n_context_loss():
    """The oracle's z is the same for all N contexts, so Eq. 2 over N identical predictions
    (L_meta = 0, the NLL a mean of equal terms) equals the one-context loss it computes."""
    import dataclasses

    from pldmm_offline.model import gaussian_nll

    cfg = dataclasses.replace(SMALL, encoder="oracle", latent_dim=1)
    model = MetaModel(2, 2, False, cfg)
    b = batch(n=4)
    b = b._replace(task=torch.tensor([[0.3], [-1.0], [2.0]]))
    got = ORACLE.loss(model, b, 0, TrainConfig())
    z = model.oracle_latent(b.task)[:, None, None].expand(-1, b.obs.shape[1], 4, -1)
    sa = torch.cat([model.obs_norm(b.obs), model.action_features(b.action)], dim=-1)
    mean, log_std = model.decoder(torch.cat([z, sa[:, :, None].expand(-1, -1, 4, -1)], -1))
    target = model.delta_norm(b.next_obs - b.obs)[:, :, None]
    want = gaussian_nll(mean, log_std, target) + model.decoder.bound_penalty()
    torch.testing.assert_close(got.pred, want, rtol=1e-5, atol=1e-6)
    assert float(got.meta.detach()) == 0.0


def test_a_run_resumed_from_any_checkpoint_ends_as_the_uninterrupted_one():
    """Trainer.run's ``checkpoint_s``: between the steps of ``checkpoint_every``, a checkpoint
    once the seconds have passed; the open log row is saved with it, so training resumed from
    any of them, between logged steps too, ends with the uninterrupted run's weights and
    history, row for row."""
    import io

    data = toy_data([-1.0, 1.0], episodes=6)
    cfg = TrainConfig(steps=20, batch_size=32, checkpoint_every=1000)

    def trainer():
        return Trainer(PLDMM, build_model(data, 2, SMALL, seed=0), data, cfg)

    saved: dict[int, bytes] = {}

    def keep(t):
        buf = io.BytesIO()
        torch.save(t.state_dict(), buf)
        saved[t.step] = buf.getvalue()

    whole = trainer()
    history = whole.run(on_checkpoint=keep, log_every=5, checkpoint_s=0.0)
    assert sorted(saved) == list(range(1, 21))  # 0 s: after every step
    assert [row["step"] for row in history] == [5, 10, 15, 20]
    untimed: dict[int, bytes] = {}
    trainer().run(on_checkpoint=lambda t: untimed.setdefault(t.step, b""), log_every=5)
    assert sorted(untimed) == [20]  # checkpoint_every alone: only the end
    for step in (13, 15):  # inside a log row (its first 3 steps' losses saved), at its end
        resumed = trainer()
        resumed.load_state_dict(torch.load(io.BytesIO(saved[step]), weights_only=True))
        assert resumed.run(log_every=5) == history, step
        for name, w in whole.model.state_dict().items():
            torch.testing.assert_close(resumed.model.state_dict()[name], w, rtol=0, atol=0)
