"""The paper's baselines (§5.2): CaDM (Vanilla, PE-TS) and PerSim learn a toy HiP-MDP, and the
parts that make each method what it is behave as their papers say."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm_offline.data import Transitions
from pldmm_offline.evaluation import OnlineAdaptive, episode_returns
from pldmm_offline.families import get_family
from pldmm_offline.methods.cadm import (
    CaDMConfig,
    CaDMMethod,
    CaDMPersonalized,
    CaDMSampler,
    build_cadm,
    last_windows,
)
from pldmm_offline.methods.persim import PerSimConfig, PerSimMethod, adapt_persim
from pldmm_offline.methods.protocol import TaskLabels
from pldmm_offline.training import TrainConfig, Trainer
from tests.test_model import toy_data

THETAS = [-1.0, -0.5, 0.5, 1.0]  # s' = 0.9 s + theta * a
SMALL_CADM = dict(
    hidden_width=64,
    hidden_depth=2,
    weight_decays=(0.0, 0.0, 0.0),
    context_hidden=(64, 32),
    context_weight_decays=(0.0,),
    history_length=5,
    future_length=4,
)
VANILLA = CaDMConfig(**SMALL_CADM)
PETS = CaDMConfig(**SMALL_CADM, probabilistic=True, networks=5, particles=20)


def train(method, cfg, data, labels, steps):
    """The pipeline's trainer, driving the method through the task-inference Protocol."""
    model = method.build(data, 2, cfg, 0, labels)
    run = TrainConfig(steps=steps, batch_size=64, lr=3e-3, checkpoint_every=10_000)
    Trainer(method, model, data, run, labels=labels).run()
    return model.eval()


def one_step_error(pm, data: Transitions) -> float:
    obs, act = torch.as_tensor(data.obs), torch.as_tensor(data.action)
    return float(((pm.step(obs, act) - torch.as_tensor(data.next_obs)) ** 2).mean())


@pytest.fixture(scope="module")
def toy():
    train_data = toy_data(THETAS, episodes=10, steps=20)
    tests = {th: toy_data([th], episodes=2, steps=20, seed=10 + i) for i, th in enumerate(THETAS)}
    return train_data, tests


def cadm_personalized(model, data, seed=0):
    starts, _ = data.episode_bounds()
    windows = last_windows(data, model.cfg.history_length)
    gen = torch.Generator().manual_seed(seed)
    return CaDMPersonalized(model, windows, torch.as_tensor(data.obs[starts]), gen)


@pytest.fixture(scope="module")
def trained_cadm(toy):
    data, _ = toy
    out = {}
    for name, cfg in (("vanilla", VANILLA), ("pets", PETS)):
        method = CaDMMethod(name, name, cfg)
        out[name] = train(method, cfg, data, TaskLabels(), 400)
    return out


@pytest.mark.parametrize("name", ["vanilla", "pets"])
def test_cadm_learns_the_toy_hip_mdp_from_the_right_context(toy, trained_cadm, name):
    _, tests = toy
    model = trained_cadm[name]
    right = [one_step_error(cadm_personalized(model, tests[th]), tests[th]) for th in THETAS]
    wrong = [
        one_step_error(cadm_personalized(model, tests[-th]), tests[th]) for th in THETAS
    ]  # the context of the mirrored task
    assert max(right) < 0.1 * min(wrong), (right, wrong)


def test_cadm_backward_loss_has_a_gradient_into_its_encoder(toy):
    data, _ = toy
    model = build_cadm(data, 2, VANILLA, seed=0)
    batch = CaDMSampler(data, VANILLA, 16, np.random.default_rng(0)).sample(
        np.random.default_rng(1)
    )
    model.loss(batch).backward.backward()
    grads = [p.grad for p in model.encoder.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in model.forward_model.parameters())  # only b and g


def test_pets_members_are_bootstrapped_and_differ(toy, trained_cadm):
    data, tests = toy
    sampler = CaDMSampler(data, PETS, 16, np.random.default_rng(0))
    boot = sampler.boot  # (E, T): each network's resample, drawn with replacement
    assert boot.shape == (5, len(data))
    assert len({tuple(row) for row in boot}) == 5
    assert all(len(np.unique(row)) < len(data) for row in boot)  # repeats: with replacement
    pm = cadm_personalized(trained_cadm["pets"], tests[0.5])
    obs = torch.as_tensor(tests[0.5].obs[:8])
    act = torch.as_tensor(tests[0.5].action[:8])
    m = pm.num_members  # networks x K trajectories, member m on network m % 5
    with torch.no_grad():
        means, _ = pm.members_distribution(
            obs[:, None].expand(-1, m, -1), act[:, None].expand(-1, m, -1)
        )
    nets = means[:, :5]  # trajectory 0's context on the five networks
    spread = (nets - nets.mean(dim=1, keepdim=True)).abs().amax()
    assert float(spread) > 1e-4  # the networks are different models


def test_trajectory_sampling_propagates_particles(toy, trained_cadm):
    _, tests = toy
    pm = cadm_personalized(trained_cadm["pets"], tests[0.5])
    pm.begin(episodes=2)
    assert pm.num_members == 20
    s = torch.as_tensor(tests[0.5].obs[:2])[:, None].expand(2, 20, 2)  # one state per episode
    a = torch.ones(2, 20, 2)
    x = s
    for _ in range(5):  # particles start equal and drift apart under their own draws
        x = pm.members_step(x, a)
    spread = x.std(dim=1)
    assert float(spread.min()) > 0
    # TS-inf: particle p stays on network p % 5 (one context per episode and network)
    mean, log_std = pm.members_distribution(s, a)
    torch.testing.assert_close(mean[:, 0], mean[:, 5])
    torch.testing.assert_close(log_std[:, 0], log_std[:, 15])
    assert not torch.allclose(mean[:, 0], mean[:, 1])
    pm.end()
    assert pm.num_members == 5 * 2  # back to networks x K fixed contexts


def test_cadm_online_context_reads_the_episode_own_transitions(toy, trained_cadm):
    _, tests = toy
    model = trained_cadm["vanilla"]
    pm = cadm_personalized(model, tests[-1.0])  # windows start from the wrong task
    pm.begin(episodes=1)
    wrong = pm.z.clone()
    ep = tests[1.0]  # real transitions of theta = 1
    h = model.cfg.history_length
    for t in range(h):
        pm.observe(
            np.array([0]),
            ep.obs[t : t + 1],
            ep.action[t : t + 1],
            ep.next_obs[t : t + 1],
            np.array([False]),
        )
    own = cadm_personalized(model, ep.take(np.arange(h))).fixed[:, :1]  # its H transitions
    torch.testing.assert_close(pm.z, own)
    assert not torch.allclose(pm.z, wrong)
    pm.observe(np.array([0]), ep.obs[:1], ep.action[:1], ep.next_obs[:1], np.array([True]))
    assert pm.z.shape[0] == 0  # the finished episode no longer plans


@pytest.fixture(scope="module")
def trained_persim(toy):
    data, _ = toy
    cfg = PerSimConfig(rank=3, state_hidden=(64,), action_hidden=(32,), agents=len(THETAS))
    agents = np.repeat(np.arange(len(THETAS)), 200)  # each task an agent (PerSim-M's regime)
    method = PerSimMethod("persim", "PerSim", cfg)
    return train(method, cfg, data, TaskLabels(index=agents), 800)


def test_persim_learns_the_toy_hip_mdp_from_the_right_trajectories(toy, trained_persim):
    _, tests = toy
    right = [one_step_error(adapt_persim(trained_persim, tests[th]), tests[th]) for th in THETAS]
    wrong = [one_step_error(adapt_persim(trained_persim, tests[-th]), tests[th]) for th in THETAS]
    assert max(right) < 0.1 * min(wrong), (right, wrong)


def test_persim_factors_of_agents_with_different_dynamics_differ(toy, trained_persim):
    _, tests = toy
    u = trained_persim.agent_factors.detach()  # (E, agents, R)
    between = (u[:, 0] - u[:, 3]).norm(dim=-1)  # theta = -1 vs theta = 1
    assert float(between.min()) > 0.1 * float(u.norm(dim=-1).mean())
    # folded-in test trajectories: two of one task agree, two tasks do not
    a, b = trained_persim.fold_in(tests[-1.0]), trained_persim.fold_in(tests[1.0])
    same = (a[:, 0] - a[:, 1]).norm(dim=-1)
    other = (a[:, 0] - b[:, 0]).norm(dim=-1)
    assert float(same.mean()) < 0.2 * float(other.mean())  # (a rank > 1 leaves some slack)


def test_persim_members_pair_trajectories_with_simulators(toy, trained_persim):
    _, tests = toy
    pm = adapt_persim(trained_persim, tests[0.5])
    assert pm.num_members == 5 * 2  # simulators x K trajectories
    obs = torch.zeros(3, pm.num_members, 2)
    act = torch.ones(3, pm.num_members, 2)
    out = pm.members_step(obs, act)
    assert out.shape == (3, pm.num_members, 2) and torch.isfinite(out).all()


class Recorder:
    """An OnlineAdaptive model that records what episode_returns tells it."""

    def __init__(self) -> None:
        self.calls: list = []

    def begin(self, episodes):
        self.calls.append(("begin", episodes))

    def observe(self, index, obs, action, next_obs, done):
        self.calls.append(("observe", index.copy(), obs.copy(), next_obs.copy(), done.copy()))

    def end(self):
        self.calls.append(("end",))


def test_episode_returns_tells_an_online_model_every_real_transition():
    family = get_family("cartpole_force")
    rec = Recorder()
    assert isinstance(rec, OnlineAdaptive)
    returns = episode_returns(
        family,
        family.nominal,
        lambda obs, episodes: torch.zeros(len(obs), dtype=torch.int64),
        3,
        0,
        max_episode_steps=30,
        online=rec,
    )
    assert rec.calls[0] == ("begin", 3) and rec.calls[-1] == ("end",)
    steps = rec.calls[1:-1]
    seen = np.zeros(3)
    last = {}
    finished: set = set()
    for _, index, obs, next_obs, done in steps:
        assert not finished & set(index)  # an episode that ended is not stepped again
        for j, i in enumerate(index):
            if i in last:  # an episode's transitions chain
                np.testing.assert_array_equal(obs[j], last[i])
            last[i] = next_obs[j]
            seen[i] += 1
        finished |= set(index[done])
    assert finished == {0, 1, 2}
    np.testing.assert_array_equal(seen, returns)  # CartPole: reward 1 per real step


def test_baselines_quick_runs_end_to_end_through_the_cli(tmp_path):
    """pipelines/baselines_quick.toml with every budget cut: all four baselines report finite
    numbers on all five test dynamics, on the episodes PLDMM is evaluated on."""
    cut = [
        "behavior.timesteps=300",
        "collect.train_trajectories=3",
        "collect.test_trajectories=2",
        "train.steps=10",
        "baselines.steps=10",
        "evaluate.prediction_repeats=2",
        "evaluate.mpc_episodes=1",
        "evaluate.mpc_repeats=1",
        "evaluate.candidates=4",
        "evaluate.horizon=2",
        "evaluate.max_episode_steps=10",
    ]
    lake = tmp_path / "lake"
    pipe = Path(__file__).resolve().parents[1] / "pipelines" / "baselines_quick.toml"
    args = ["run", str(pipe), "--lake", str(lake), "--json", "-q"]
    result = CliRunner().invoke(app, args + [a for s in cut for a in ("--set", s)])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    codes = {"vanilla_cadm", "pets_cadm", "persim", "persim_m"}
    assert {f"train:{c}" for c in codes} | {"collect:persim"} <= set(doc["stages"])
    assert len(doc["results"]) == 5
    for row in doc["results"]:
        assert set(row["baselines"]) == codes
        for b in row["baselines"].values():
            for field in ("prediction_error", "prediction_error_per_step", "mpc_return"):
                assert math.isfinite(b[field]["mean"]), (row["param"], field)
    # PerSim's own data: 100 tasks evenly over the training range, one trajectory each
    key = doc["stages"]["collect:persim"]["key"]
    tasks = json.loads((lake / "datasets" / key / "tasks.json").read_text())["tasks"]
    forces = [t["params"]["force"] for t in tasks]
    assert len(tasks) == 100 and all(t["episodes"] == 1 for t in tasks)
    np.testing.assert_allclose(forces, np.linspace(5.0, 15.0, 100))
