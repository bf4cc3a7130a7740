r"""CaDM (Lee et al., 2020, "Context-aware Dynamics Model for Generalization in Model-Based RL"),
the Vanilla and PE-TS variants the PLDMM paper compares with (§5.2).

A context encoder g reads the H most recent transitions (state changes and actions) of the
episode and outputs a context c; a forward model f(s, a, c) predicts the next state's change and
a backward model b(s', a, c) the previous state's, both from the same c. The backward loss
exists only to make c carry the dynamics (the CaDM paper's point): it back-propagates into g,
and b is never used for planning. Each training sample is one time t of an episode: its context from
t-H..t-1 (zero-padded before the episode's start, as CaDM's sampler does) and the M transitions
t..t+M-1 that follow, all predicted from that one context (CaDM's "future length").

Vanilla CaDM: one network, a Gaussian of fixed variance, i.e. a deterministic model fitted by
MSE. PE-TS CaDM: 5 networks, each with its own encoder, trained on its own bootstrap resample
(drawn with replacement once, CaDM's ``bootstrap_idx``), each a Gaussian with learned, soft-
bounded variance (PETS); planning propagates 20 particles, particle p on network p mod 5 for the
whole horizon (PETS' TS-∞), each drawing its next state from its network's Gaussian.

Test time: where to read the context (a choice the PLDMM paper leaves open, made here).

* **MPC (§5.4)** — CaDM's own protocol: c comes from the H most recent real transitions of the
  episode being played, recomputed after every real step (:meth:`CaDMPersonalized.observe`).
  Before the episode has H transitions of its own, the window is filled with the last
  transitions of one of the K test trajectories (episode e reads trajectory e mod K), which the
  method is given anyway; CaDM itself starts from zeros, which would hide the task from the
  first H actions.
* **Prediction error (§5.3)** — open-loop: the model is rolled out on its own predictions and
  sees no real transition of the episode, so there is no recent history to read. The context
  comes from the test trajectories: the last H transitions of each of the K gives K contexts,
  and the personalized model has networks × K members, whose mean predictions are averaged
  (as PLDMM's K members are). Reading the real env's transitions here would give CaDM
  information no other method gets in this protocol.

Departures and choices: inputs and targets are normalized with training statistics (CaDM's
``normalize_flag``); discrete actions are one-hot; the context encoder's last layer gets the
last of CaDM's three encoder weight decays (CaDM lists one per hidden layer); training runs a
fixed number of Adam steps on uniformly drawn samples instead of CaDM's epochs over a growing
online buffer (the data are offline here).

One concept, one module: one baseline (its model, sampler, losses, personalized model and its
place in the task-inference seam), as each method of :mod:`pldmm_offline.methods` is one
module.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike
from torch import nn

from ..data import Transitions
from ..device import device_of, generator_on, seeded
from ..ensemble import (
    EnsembleMLP,
    EnsemblePersonalized,
    Features,
    config_from_dict,
    members_from_network,
    to_networks,
)
from ..model import weight_macs
from ..presets import baseline_model
from ..ranges import COUNT, NONNEGATIVE, RangedConfig
from .protocol import OwnData, TaskInfo, TaskLabels, TaskSetting

if TYPE_CHECKING:
    from ..model import MetaModelConfig
    from ..training import TrainConfig


@dataclass(frozen=True)
class CaDMConfig(RangedConfig):
    r"""CaDM's architecture and loss (defaults: ``run_cadm_pets.py`` of younggyoseo/CaDM and the
    PLDMM paper's §5.2; the Vanilla and PE-TS presets live in :mod:`pldmm_offline.presets`).

    With c_t = g(Δs_{t-H:t-1}, a_{t-H:t-1}) and the mask m_{t+k} of steps inside the episode,

    .. math::

        \mathcal{L} = \sum_{e=1}^{E} \frac{1}{\sum_k m_{t+k}} \sum_{k=0}^{M-1} m_{t+k}
            \Big[ \ell_f\big(\Delta_{t+k};\, f_e(s_{t+k}, a_{t+k}, c^e_t)\big)
            + \beta\, \big\lVert b_e(s_{t+k+1}, a_{t+k}, c^e_t) + \Delta_{t+k} \big\rVert^2 \Big]
            + \sum_l \lambda_l \lVert W_l \rVert^2,

    where Δ_t = s_{t+1} − s_t (normalized), e runs over the E networks (each on its bootstrap
    sample), ℓ_f is the squared error for Vanilla (``probabilistic = False``) and the Gaussian
    NLL ½(Δ − μ)²/σ² + log σ plus PETS' log-std bound penalty 0.01 Σ(log σ_max − log σ_min) for
    PE-TS.
    """

    probabilistic: bool = False  # Vanilla: fixed variance (MSE); PE-TS: learned variance
    networks: Annotated[int, COUNT] = 1  # ensemble size E (PE-TS: 5 bootstrap models, §5.2)
    particles: Annotated[int, COUNT] = 1  # trajectory-sampling particles in MPC (PE-TS: 20, §5.2)
    hidden_width: Annotated[int, COUNT] = 200  # §5.2: 4 hidden layers of 200 units, Swish
    hidden_depth: Annotated[int, COUNT] = 4
    context_hidden: tuple[int, ...] = (256, 128, 64)  # CaDM: context_hidden_sizes, ReLU
    context_dim: Annotated[int, COUNT] = 10  # CaDM: context_out_dim
    history_length: Annotated[int, COUNT] = 10  # H, CaDM: history_length
    future_length: Annotated[int, COUNT] = 10  # M, CaDM: future_length
    back_coeff: Annotated[float, NONNEGATIVE] = 0.5  # beta, CaDM: back_coeff
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)  # CaDM, per layer
    context_weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5)  # CaDM, per layer

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.particles % self.networks:
            raise ValueError(
                f"particles must be a multiple of networks, got {self.particles} and "
                f"{self.networks}"
            )
        if len(self.weight_decays) != self.hidden_depth + 1:
            raise ValueError(f"weight_decays needs {self.hidden_depth + 1} entries, one a layer")


class CaDMBatch(NamedTuple):
    """E networks × B samples, each a history of H steps and M future steps of one episode.

    Actions are raw: int64 without the A axis for discrete spaces.
    """

    hist_obs: torch.Tensor  # (E, B, H, S)
    hist_action: torch.Tensor  # (E, B, H[, A])
    hist_next_obs: torch.Tensor  # (E, B, H, S)
    hist_mask: torch.Tensor  # (E, B, H) bool: inside the episode (else zero-padded)
    obs: torch.Tensor  # (E, B, M, S)
    action: torch.Tensor  # (E, B, M[, A])
    next_obs: torch.Tensor  # (E, B, M, S)
    mask: torch.Tensor  # (E, B, M) bool: inside the episode


class CaDMLosses(NamedTuple):
    total: torch.Tensor  # minimized: forward + back_coeff * backward + bounds + l2
    forward: torch.Tensor  # ℓ_f of the forward model (MSE, or Gaussian NLL for PE-TS)
    backward: torch.Tensor  # MSE of the backward model (it trains the encoder too)
    l2: torch.Tensor  # the per-layer weight decay


class CaDM(nn.Module):
    """Context encoder g, forward model f and backward model b, E networks of each."""

    def __init__(self, obs_dim: int, action_dim: int, discrete: bool, cfg: CaDMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.features = Features(obs_dim, action_dim, discrete)
        e, s, a, z = cfg.networks, obs_dim, action_dim, cfg.context_dim
        hidden = (cfg.hidden_width,) * cfg.hidden_depth
        self.encoder = EnsembleMLP(e, cfg.history_length * (s + a), cfg.context_hidden, z, F.relu)
        out = 2 * s if cfg.probabilistic else s
        self.forward_model = EnsembleMLP(e, z + s + a, hidden, out)
        self.backward_model = EnsembleMLP(e, z + s + a, hidden, s)
        # PETS' soft bounds on the log std (PE-TS only)
        self.max_log_std = nn.Parameter(torch.full((e, 1, s), 0.5))
        self.min_log_std = nn.Parameter(torch.full((e, 1, s), -10.0))

    @property
    def obs_dim(self) -> int:
        return self.features.obs_dim

    # ----- the three networks ------------------------------------------------------------
    def context(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Histories (E, B, H, ·) with mask (E, B, H) -> contexts c (E, B, Z), one per network.

        A history point is (normalized Δs, action features); points outside the episode are 0.
        """
        f = self.features
        points = torch.cat([f.delta_norm(next_obs - obs), f.action(action)], dim=-1)
        points = points * mask[..., None]
        c: torch.Tensor = self.encoder(points.flatten(-2))
        return c

    def _inputs(self, c: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([c, self.features.obs_norm(obs), self.features.action(action)], dim=-1)

    def forward_dist(
        self, c: torch.Tensor, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """f: (E, R, ·) inputs -> normalized mean and log std of Δs, each (E, R, S).

        Vanilla's log std is a constant 0 (the fixed variance)."""
        out = self.forward_model(self._inputs(c, obs, action))
        if not self.cfg.probabilistic:
            return out, torch.zeros_like(out)
        mean, log_std = out.chunk(2, dim=-1)
        log_std = self.max_log_std - F.softplus(self.max_log_std - log_std)
        log_std = self.min_log_std + F.softplus(log_std - self.min_log_std)
        return mean, log_std

    # ----- the loss ----------------------------------------------------------------------
    def loss(self, batch: CaDMBatch) -> CaDMLosses:
        """The loss of :class:`CaDMConfig` and its parts, each summed over networks."""
        cfg = self.cfg
        c = self.context(batch.hist_obs, batch.hist_action, batch.hist_next_obs, batch.hist_mask)
        e, b, m = batch.mask.shape
        c = c[:, :, None].expand(e, b, m, c.shape[-1]).reshape(e, b * m, -1)  # (E, B·M, Z)

        def flat(x: torch.Tensor) -> torch.Tensor:
            return x.reshape(e, b * m, *x.shape[3:])

        obs, action, next_obs = flat(batch.obs), flat(batch.action), flat(batch.next_obs)
        mask = flat(batch.mask).float()  # (E, B·M)
        per_net = mask.sum(dim=1).clamp_min(1.0)  # (E,)
        delta = self.features.delta_norm(next_obs - obs)  # (E, B·M, S)
        # forward prediction, f(s, a, c) -> Δs
        mean, log_std = self.forward_dist(c, obs, action)
        if cfg.probabilistic:
            per_step = (0.5 * ((delta - mean) * torch.exp(-log_std)) ** 2 + log_std).mean(-1)
            bound = 0.01 * (self.max_log_std.sum() - self.min_log_std.sum())
        else:
            per_step = ((delta - mean) ** 2).mean(-1)
            bound = torch.zeros((), device=delta.device)
        l_forward = ((per_step * mask).sum(dim=1) / per_net).sum()
        # backward prediction, b(s', a, c) -> s - s' (= -Δs): its gradient also trains g
        back = self.backward_model(self._inputs(c, next_obs, action))
        back_step = ((back + delta) ** 2).mean(-1)
        l_backward = ((back_step * mask).sum(dim=1) / per_net).sum()
        # per-layer weight decay (CaDM's weight_decays / context_weight_decays)
        ctx_decays = list(cfg.context_weight_decays)
        ctx_decays += [ctx_decays[-1]] * (len(self.encoder.layers) - len(ctx_decays))
        l2 = sum(
            (
                lam * w
                for net, decays in (
                    (self.forward_model, cfg.weight_decays),
                    (self.backward_model, cfg.weight_decays),
                    (self.encoder, ctx_decays),
                )
                for lam, w in zip(decays, net.squared_weights())
            ),
            torch.zeros((), device=delta.device),
        )
        total = l_forward + cfg.back_coeff * l_backward + bound + l2
        return CaDMLosses(total, l_forward, l_backward, l2)


class CaDMSampler:
    """Draws :class:`CaDMBatch` es by vectorized indexing; each network keeps its bootstrap
    resample of the sample times (drawn with replacement once; all times when E = 1, as
    CaDM does for a single deterministic network)."""

    def __init__(
        self,
        data: Transitions,
        cfg: CaDMConfig,
        batch_size: int,
        rng: np.random.Generator,
        device: str = "cpu",
    ) -> None:
        starts, lengths = data.episode_bounds()
        self.start = np.repeat(starts, lengths)  # (T,) first row of each row's episode
        self.end = np.repeat(starts + lengths, lengths)  # (T,) one past its last row
        self.cols = {
            k: torch.as_tensor(getattr(data, k), device=device)
            for k in ("obs", "action", "next_obs")
        }
        self.device = device
        n, e = len(data), cfg.networks
        self.boot = np.arange(n)[None] if e == 1 else rng.integers(0, n, size=(e, n))
        self.h, self.m, self.b = cfg.history_length, cfg.future_length, batch_size

    def sample(self, rng: np.random.Generator) -> CaDMBatch:
        e = self.boot.shape[0]
        t = np.take_along_axis(self.boot, rng.integers(0, self.boot.shape[1], (e, self.b)), 1)
        hist = t[..., None] + np.arange(-self.h, 0)  # (E, B, H)
        hist_ok = hist >= self.start[t][..., None]
        fut = t[..., None] + np.arange(self.m)  # (E, B, M)
        fut_ok = fut < self.end[t][..., None]
        h_rows = torch.as_tensor(np.where(hist_ok, hist, t[..., None]), device=self.device)
        f_rows = torch.as_tensor(np.where(fut_ok, fut, t[..., None]), device=self.device)
        c = self.cols
        return CaDMBatch(
            c["obs"][h_rows],
            c["action"][h_rows],
            c["next_obs"][h_rows],
            torch.as_tensor(hist_ok, device=self.device),
            c["obs"][f_rows],
            c["action"][f_rows],
            c["next_obs"][f_rows],
            torch.as_tensor(fut_ok, device=self.device),
        )


def build_cadm(data: Transitions, action_dim: int, cfg: CaDMConfig, seed: int) -> CaDM:
    """A fresh :class:`CaDM` initialized from ``seed``, normalizers fitted on ``data``."""
    with seeded(seed):
        model = CaDM(data.obs_dim, action_dim, data.discrete, cfg)
    model.features.fit(data)
    return model


# ----- test time ---------------------------------------------------------------------------
def last_windows(
    data: Transitions, length: int, device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """The last ``length`` transitions of each of the K trajectories of ``data``:
    ``obs``, ``action``, ``next_obs`` (K, H, ·) and ``mask`` (K, H), False where a trajectory
    is shorter than H (those points are zero for the encoder, as before an episode's start);
    on ``device``."""
    starts, lengths = data.episode_bounds()
    ends = starts + lengths
    rows = ends[:, None] + np.arange(-length, 0)  # (K, H)
    ok = rows >= starts[:, None]
    rows_t = torch.as_tensor(np.where(ok, rows, ends[:, None] - 1), device=device)
    keys = ("obs", "action", "next_obs")
    out = {k: torch.as_tensor(getattr(data, k), device=device)[rows_t] for k in keys}
    return {**out, "mask": torch.as_tensor(ok, device=device)}


WINDOW_KEYS = ("obs", "action", "next_obs", "mask")


class CaDMPersonalized(EnsemblePersonalized):
    """CaDM for one test task, behind the planners' batched member API
    (:class:`~pldmm_offline.ensemble.EnsemblePersonalized`), in two modes.

    * **Fixed contexts** (§5.3, and until :meth:`begin`): networks × K members, member m on
      network m mod E with the context of test trajectory m div E; mean predictions.
    * **Online** (§5.4, after :meth:`begin`): one context per running episode, recomputed by
      :meth:`observe` from its H most recent real transitions (CaDM's test-time protocol;
      the window starts as test trajectory e mod K's last H transitions); ``particles``
      members, member m on network m mod E, each drawing from its Gaussian for PE-TS (TS-∞).
      The planners' rows are grouped episode-major (see
      :func:`~pldmm_offline.planning.rollout_returns`), which is how a row finds its episode.

    Args:
        model: the trained :class:`CaDM` (eval mode).
        windows: the K test trajectories' last H transitions (:func:`last_windows`).
        initial_states: (K, S) first states of the test trajectories.
        generator: source of the particles' draws.
    """

    def __init__(
        self,
        model: CaDM,
        windows: dict[str, torch.Tensor],
        initial_states: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        self.model, self.windows, self.initial_states = model.eval(), windows, initial_states
        self.generator = generator
        e = model.cfg.networks
        with torch.no_grad():
            c = self._encode(windows)  # (E, K, Z)
        k = c.shape[1]
        self.fixed = c.permute(1, 0, 2).reshape(1, k * e, -1)  # member m: (m // E, m % E)
        self.online: dict[str, torch.Tensor] | None = None  # episode windows (Ep, H, ·)
        self.online_z = torch.zeros(0, device=c.device)  # (Ep, particles, Z)
        self.active = np.zeros(0, bool)

    def _encode(self, windows: dict[str, torch.Tensor]) -> torch.Tensor:
        """Windows (G, H, ·) -> per-network contexts (E, G, Z)."""
        e = self.model.cfg.networks
        return self.model.context(
            *(windows[k][None].expand(e, *windows[k].shape) for k in WINDOW_KEYS)
        )

    def _particles(self, windows: dict[str, torch.Tensor]) -> torch.Tensor:
        """Windows (G, H, ·) -> (G, particles, Z): particle m takes network m mod E's."""
        c = self._encode(windows)
        return c.permute(1, 0, 2).repeat(1, self.model.cfg.particles // c.shape[0], 1)

    @property
    def z(self) -> torch.Tensor:
        """(G, M, Z) member contexts: one set for all rows (G = 1), or one per running episode."""
        if self.online is None:
            return self.fixed
        running = torch.as_tensor(np.flatnonzero(self.active), device=self.online_z.device)
        return self.online_z[running]

    @property
    def num_members(self) -> int:
        return int(self.z.shape[1])

    @property
    def mean_members(self) -> int:
        return int(self.fixed.shape[1])

    @property
    def splittable(self) -> bool:
        """Online, rows find their episode by position and particles draw: stepped whole
        (:func:`~pldmm_offline.planning.rollout_returns` does not split it into blocks)."""
        return self.online is None

    # ----- online context (the OnlineAdaptive protocol of pldmm_offline.evaluation) -------
    @torch.no_grad()
    def begin(self, episodes: int) -> None:
        """Start ``episodes`` real episodes: windows from the test trajectories, all running."""
        device = self.windows["obs"].device
        pick = torch.arange(episodes, device=device) % self.windows["obs"].shape[0]
        self.online = {k: self.windows[k][pick].clone() for k in WINDOW_KEYS}
        self.online_z = self._particles(self.online)
        self.active = np.ones(episodes, bool)

    @torch.no_grad()
    def observe(
        self,
        index: ArrayLike,
        obs: ArrayLike,
        action: ArrayLike,
        next_obs: ArrayLike,
        done: ArrayLike,
    ) -> None:
        """Real transitions of episodes ``index`` (n,): obs, action, next_obs (n, ·), done (n,).

        Each window drops its oldest transition for the new one; the contexts are recomputed.
        """
        if self.online is None:
            raise RuntimeError("call begin() before observe()")
        device = self.online["obs"].device  # the real transitions move there once per step
        idx = torch.as_tensor(np.asarray(index), dtype=torch.int64, device=device)
        new = {"obs": obs, "action": action, "next_obs": next_obs, "mask": np.ones(len(idx), bool)}
        for k in WINDOW_KEYS:
            w = self.online[k]
            x = torch.as_tensor(np.asarray(new[k]), device=device).to(w.dtype)
            w[idx] = torch.cat([w[idx, 1:], x[:, None]], dim=1)
        self.online_z[idx] = self._particles({k: self.online[k][idx] for k in WINDOW_KEYS})
        self.active[np.asarray(index)[np.asarray(done, bool)]] = False

    def end(self) -> None:
        """Back to the fixed contexts of the test trajectories."""
        self.online = None

    # ----- prediction --------------------------------------------------------------------
    def members_distribution(
        self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized mean and log std of each member's Δs, (…, M, S) each; ``z`` defaults to
        the planning members' contexts (:attr:`z`)."""
        z = self.z if z is None else z
        lead, m = obs.shape[:-2], obs.shape[-2]
        rows = int(np.prod(lead)) if lead else 1
        g, e = z.shape[0], self.model.cfg.networks
        z = z[:, None].expand(g, rows // g, m, z.shape[-1]).reshape(*lead, m, -1)
        discrete = self.model.features.discrete
        mean, log_std = self.model.forward_dist(
            to_networks(z, e), to_networks(obs, e), to_networks(action, e, discrete)
        )
        return members_from_network(mean, lead, m), members_from_network(log_std, lead, m)

    def _predict(self, obs: torch.Tensor, action: torch.Tensor, sample: bool) -> torch.Tensor:
        # the §5.3 mean always reads the test trajectories' contexts; planning reads self.z
        mean, log_std = self.members_distribution(obs, action, None if sample else self.fixed)
        delta = mean
        if sample and self.online is not None and self.model.cfg.probabilistic:
            noise = torch.randn(  # a particle's draw
                mean.shape, generator=self.generator, device=self.generator.device
            )
            delta = mean + torch.exp(log_std) * noise
        return obs + self.model.features.delta_norm.inverse(delta)


# ----- the task-inference seam (pldmm_offline.methods.protocol) ------------------------------
@dataclass(frozen=True)
class CaDMMethod:
    """Vanilla or PE-TS CaDM as a :class:`~pldmm_offline.methods.protocol.TaskInference` method: no
    task labels (the context is inferred from transitions), CaDM's own samples and loss, the
    K test trajectories' windows as what adaptation fixes (the context itself is read at
    test time, see the module docstring)."""

    code: str
    title: str
    preset: CaDMConfig
    needs: TaskInfo = "none"
    own_data: OwnData | None = None  # the pipeline's training split
    reads_context: bool = True  # its personalized model re-reads the last H transitions

    def configure(self, base: MetaModelConfig, setting: TaskSetting) -> CaDMConfig:
        if setting.varies != "transition":
            raise ValueError(f"{self.title} models transitions; this family varies the reward")
        return self.preset

    def build(
        self, data: Transitions, action_dim: int, cfg: CaDMConfig, seed: int, labels: TaskLabels
    ) -> CaDM:
        return build_cadm(data, action_dim, cfg, seed)

    def restore(
        self, obs_dim: int, action_dim: int, discrete: bool, config: dict[str, Any]
    ) -> CaDM:
        return CaDM(obs_dim, action_dim, discrete, config_from_dict(CaDMConfig, config))

    def batches(
        self,
        model: CaDM,
        data: Transitions,
        labels: TaskLabels | None,
        cfg: TrainConfig,
        device: str,
    ) -> Callable[[np.random.Generator], CaDMBatch]:
        rng = np.random.default_rng([cfg.seed, 1])  # the bootstrap resamples
        return CaDMSampler(data, model.cfg, cfg.batch_size, rng, device).sample

    def steps(self, cfg: TrainConfig) -> int:
        return cfg.steps

    def step_macs(self, model: CaDM, cfg: TrainConfig) -> float:
        """Each of the E networks: a context per sample, then its M future steps through the
        forward and the backward model."""
        m = model.cfg.future_length
        models = weight_macs(model.forward_model) + weight_macs(model.backward_model)
        return float(cfg.batch_size * (m * models + weight_macs(model.encoder)))

    def loss(self, model: CaDM, batch: CaDMBatch, step: int, cfg: TrainConfig) -> CaDMLosses:
        return model.loss(batch)

    def adapt(
        self,
        model: CaDM,
        test_data: Transitions,
        rng: np.random.Generator,
        task_params: np.ndarray,
    ) -> dict[str, torch.Tensor]:
        device = device_of(model)
        windows = last_windows(test_data, model.cfg.history_length, device)
        starts, _ = test_data.episode_bounds()
        return {
            **{f"window_{k}": v for k, v in windows.items()},
            "initial_states": torch.as_tensor(test_data.obs[starts], device=device),
            # the particles' draws
            "seed": torch.tensor(int(rng.integers(2**31)), device=device),
        }

    def personalize(self, model: CaDM, adapted: dict[str, torch.Tensor]) -> CaDMPersonalized:
        windows = {k: adapted[f"window_{k}"] for k in WINDOW_KEYS}
        generator = generator_on(device_of(model), int(adapted["seed"]))
        return CaDMPersonalized(model, windows, adapted["initial_states"], generator)


# codes as in the paper's published tables (average_reward.csv of pldmm_offline/paper/)
VANILLA_CADM = CaDMMethod(
    "vanilla_cadm", "Vanilla CaDM", CaDMConfig(**baseline_model("vanilla_cadm"))
)
PETS_CADM = CaDMMethod("pets_cadm", "PE-TS CaDM", CaDMConfig(**baseline_model("pets_cadm")))
