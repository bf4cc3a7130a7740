"""The PLDMM meta-model: context encoder E_d, Gaussian decoder D_d and reward model f_mu (§4.1).

Design choices the paper leaves open, stated once here:

* **Inputs are normalized** with statistics of the training data (stored in the model), and
  discrete actions are one-hot encoded.
* **The decoder predicts the state change** ``s' - s`` (normalized), the usual parameterization
  of model-based RL (PETS, CaDM); :meth:`MetaModel.next_obs` maps it back to raw states.
* **A context point** is ``(s, a, s' - s)`` in normalized units; the encoder is a set function
  (no positional encoding, paper §4.1), so the order of the L points does not matter.
* **Log standard deviations** are soft-bounded as in PETS so that the NLL cannot run away.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .ranges import COUNT, NONNEGATIVE, RangedConfig


@dataclass(frozen=True)
class MetaModelConfig(RangedConfig):
    """Architecture and loss weights; defaults are the paper's CartPole column of Table 7."""

    latent_dim: Annotated[int, COUNT] = 20  # size of Z; Table 7 (64 for HalfCheetah/SlimHumanoid)
    context_length: Annotated[int, COUNT] = 5  # L, points per context; Table 7
    num_contexts: Annotated[int, COUNT] = 5  # N, contexts per trajectory in training; Table 7
    beta: Annotated[float, NONNEGATIVE] = 0.4  # weight of L_meta in Eq. 2; Table 7
    decoder_width: Annotated[int, COUNT] = 200  # Table 7
    decoder_depth: Annotated[int, COUNT] = 2  # hidden layers of decoder and reward model; Table 7
    encoder_width: Annotated[int, COUNT] = 64  # transformer d_model; Table 7
    encoder_heads: Annotated[int, COUNT] = 1  # Table 7
    encoder_layers: Annotated[int, COUNT] = 2  # not given in the paper
    # transformer feed-forward width; not given in the paper
    encoder_ff_width: Annotated[int, COUNT] = 128
    # task inference (§5.6): the code of a registered method of
    # :mod:`pldmm_offline.methods`: transformer (PLDMM), mlp (PLDMM-MLP of Table 3), onehot
    # and supervised (Table 4), oracle (the true task parameters as z)
    encoder: str = "transformer"
    mlp_encoder_width: Annotated[int, COUNT] = 200  # Table 3
    # what the latent explains (§5.1.2): "transition" (z-conditioned s', shared reward model)
    # or "reward" (context points carry r, the decoder predicts r from (z, s, a), a shared
    # model predicts s'); pipelines set it from the family
    varies: Literal["transition", "reward"] = "transition"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder_width % self.encoder_heads:
            raise ValueError(
                f"encoder_width ({self.encoder_width}) must be a multiple of encoder_heads "
                f"({self.encoder_heads})"
            )


def weight_macs(module: nn.Module) -> int:
    """Multiply-accumulates of one input row through every weight matrix of ``module``
    (biases and norms left out; an ensemble's (E, in, out) weights count E × in × out, each
    member seeing the row): the unit of the methods' training-step cost
    (:meth:`~pldmm_offline.methods.protocol.TaskInference.step_macs`)."""
    return sum(
        p.numel() for name, p in module.named_parameters() if p.ndim >= 2 and "bias" not in name
    )


def context_macs(encoder: nn.Module, cfg: MetaModelConfig) -> int:
    """Multiply-accumulates of encoding one context of L points: the encoder's own count
    (``macs_per_context()``) where it has one, else every weight applied to each of the L
    points (a per-point encoder, as the transformer's linear maps are)."""
    own = getattr(encoder, "macs_per_context", None)
    return int(own()) if callable(own) else cfg.context_length * weight_macs(encoder)


class Normalizer(nn.Module):
    """Per-dimension affine normalization whose statistics travel in the state dict."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: np.ndarray) -> None:
        t = torch.as_tensor(x, dtype=torch.float32, device=self.mean.device)
        self.mean.copy_(t.mean(0))
        self.std.copy_(t.std(0).clamp_min(1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def mlp(in_dim: int, width: int, depth: int, out_dim: int) -> nn.Sequential:
    """``depth`` hidden layers of ``width`` units with Swish (SiLU) activations (Table 7)."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, width), nn.SiLU()]
        d = width
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class GaussianMLP(nn.Module):
    """An MLP that outputs the mean and a soft-bounded log std of a diagonal Gaussian."""

    def __init__(self, in_dim: int, out_dim: int, width: int, depth: int) -> None:
        super().__init__()
        self.net = mlp(in_dim, width, depth, 2 * out_dim)
        self.max_log_std = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_log_std = nn.Parameter(torch.full((out_dim,), -10.0))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.net(x))

    def forward_split(
        self, x_a: torch.Tensor, x_b: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(cat([x_a, x_b], -1))`` for inputs that only meet by broadcasting.

        The first layer is linear, so ``W [x_a; x_b] = W_a x_a + W_b x_b``: each part is
        multiplied at its own (smaller) batch shape and the sum broadcasts. In training, x_a is
        the latent of each (trajectory, context), (B, 1, N, Z), and x_b the (s, a) of each
        target, (B, T, 1, S + A); the concatenated (B, T, N, ·) input is never built.
        """
        return self.forward_shared(self.first_share(x_a), x_b)

    def first_share(self, x_a: torch.Tensor) -> torch.Tensor:
        """``W_a x_a``: the first layer's share of the leading inputs ``x_a`` (no bias)."""
        first = self.net[0]
        assert isinstance(first, nn.Linear)
        return F.linear(x_a, first.weight[:, : x_a.shape[-1]])

    def forward_shared(
        self, share: torch.Tensor, x_b: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(cat([x_a, x_b], -1))`` given ``share = first_share(x_a)`` (broadcasting)."""
        first = self.net[0]
        assert isinstance(first, nn.Linear)
        d = first.in_features - x_b.shape[-1]
        h = share + F.linear(x_b, first.weight[:, d:], first.bias)
        return self.head(self.net[1:](h))

    def head(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = out.chunk(2, dim=-1)
        log_std = self.max_log_std - F.softplus(self.max_log_std - log_std)
        log_std = self.min_log_std + F.softplus(log_std - self.min_log_std)
        return mean, log_std

    def bound_penalty(self) -> torch.Tensor:
        """PETS' regularizer that keeps the learned log-std bounds tight."""
        return 0.01 * (self.max_log_std.sum() - self.min_log_std.sum())


def gaussian_nll(mean: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of ``target`` under N(mean, exp(log_std)^2), less 0.5 log 2π."""
    return (0.5 * ((target - mean) * torch.exp(-log_std)) ** 2 + log_std).mean()


def ensemble_std(means: torch.Tensor, dim: int) -> torch.Tensor:
    """Standard deviation across ``dim`` that is exactly 0 (with zero gradient) for equal members.

    ``torch.std`` has a NaN gradient where all members agree; we take the square root only
    where the variance is positive.
    """
    var = means.var(dim=dim, unbiased=False)
    positive = var > 0
    return torch.where(positive, var.clamp_min(1e-12).sqrt(), torch.zeros_like(var))


class ContextEncoder(nn.Module):
    """E_d: a set of L context points -> latent Z (§4.1).

    Linear embedding, ``layers`` transformer encoder layers *without positional encoding*, mean
    pooling over the L points, and a linear map to Z.
    """

    def __init__(self, point_dim: int, cfg: MetaModelConfig) -> None:
        super().__init__()
        self.embed = nn.Linear(point_dim, cfg.encoder_width)
        layer = nn.TransformerEncoderLayer(
            d_model=cfg.encoder_width,
            nhead=cfg.encoder_heads,
            dim_feedforward=cfg.encoder_ff_width,
            dropout=0.0,
            batch_first=True,
        )
        self.transformer = nn.TransformerEncoder(
            layer, num_layers=cfg.encoder_layers, enable_nested_tensor=False
        )
        self.to_latent = nn.Linear(cfg.encoder_width, cfg.latent_dim)
        self._shape = (cfg.context_length, cfg.encoder_width, cfg.encoder_layers)

    def macs_per_context(self) -> int:
        """Every weight on each of the L points, and each layer's attention: L² scores and L²
        weighted sums of width W (the part that grows as L², 8 % of the whole at L = 20)."""
        length, width, layers = self._shape
        return length * weight_macs(self) + layers * 2 * length * length * width

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., L, P) -> z (..., Z)."""
        lead = points.shape[:-2]
        h = self.embed(points.reshape(-1, *points.shape[-2:]))  # (B, L, W)
        h = self.transformer(h).mean(dim=1)  # (B, W): pooled, order-invariant
        z: torch.Tensor = self.to_latent(h)
        return z.reshape(*lead, -1)


class MLPContextEncoder(nn.Module):
    """PLDMM-MLP (Table 3): the L points flattened, 2 hidden Swish layers, linear to Z."""

    def __init__(self, point_dim: int, cfg: MetaModelConfig) -> None:
        super().__init__()
        self.net = mlp(point_dim * cfg.context_length, cfg.mlp_encoder_width, 2, cfg.latent_dim)

    def macs_per_context(self) -> int:
        """One row: the flattened context."""
        return weight_macs(self)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., L, P) -> z (..., Z)."""
        z: torch.Tensor = self.net(points.flatten(-2))
        return z


class Batch(NamedTuple):
    """One training batch in the trajectory-major layout of Algorithm 1.

    B trajectories, each with N contexts of L points and T target transitions that share them.
    Actions are raw: (…,) int64 for discrete spaces, (…, A) float32 for continuous ones.
    """

    ctx_obs: torch.Tensor  # (B, N, L, S)
    ctx_action: torch.Tensor  # (B, N, L) or (B, N, L, A)
    ctx_next_obs: torch.Tensor  # (B, N, L, S)
    ctx_reward: torch.Tensor  # (B, N, L): read by the encoder only when the reward varies
    obs: torch.Tensor  # (B, T, S)
    action: torch.Tensor  # (B, T) or (B, T, A)
    next_obs: torch.Tensor  # (B, T, S)
    reward: torch.Tensor  # (B, T)
    task: torch.Tensor | None = None  # (B, P) true task parameters, for the oracle only
    task_index: torch.Tensor | None = None  # (B,) training-task index: onehot and supervised


class Losses(NamedTuple):
    total: torch.Tensor  # L_pred + beta * L_meta + shared NLL (disjoint parameters)
    pred: torch.Tensor  # L_pred: Gaussian NLL of the decoder's target (s' delta, or r)
    meta: torch.Tensor  # L_meta: std of the N predicted means (Eq. 2)
    shared: torch.Tensor  # Gaussian NLL of the task-independent model (r, or s')


class MetaModel(nn.Module):
    """Encoder, decoder and the shared (task-independent) model, with input normalizers.

    ``cfg.varies == "transition"`` (§4.1): decoder (z, s, a) -> s', ``reward_model`` (s, a) -> r.
    ``cfg.varies == "reward"`` (§5.1.2): decoder (z, s, a) -> r, ``dynamics_model`` (s, a) -> s'.

    Args:
        obs_dim: S.
        action_dim: A for continuous actions, the number of actions for discrete ones.
        discrete: whether actions are integer indices (one-hot encoded inside).
        cfg: architecture.
        encoder: builds E_d from (point size, cfg); PLDMM's transformer by default. The
            methods of :mod:`pldmm_offline.methods` pass their own (PLDMM-MLP's MLP). Methods
            whose z does not come from contexts (oracle, one-hot) keep an unused transformer so
            that every checkpoint shares one layout.
    """

    num_codes: torch.Tensor  # one-hot baseline: the number of training codes

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete: bool,
        cfg: MetaModelConfig,
        encoder: Callable[[int, MetaModelConfig], nn.Module] | None = None,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.discrete, self.cfg = obs_dim, action_dim, discrete, cfg
        self.obs_norm = Normalizer(obs_dim)
        self.delta_norm = Normalizer(obs_dim)
        self.action_norm = Normalizer(action_dim)
        self.reward_norm = Normalizer(1)
        self.reward_varies = cfg.varies == "reward"
        point_dim = 2 * obs_dim + action_dim + int(self.reward_varies)
        self.encoder: nn.Module = (encoder or ContextEncoder)(point_dim, cfg)
        self.task_norm = Normalizer(cfg.latent_dim)  # oracle: the task parameters' statistics
        self.register_buffer("num_codes", torch.zeros((), dtype=torch.long))  # onehot: #tasks
        in_dim = cfg.latent_dim + obs_dim + action_dim
        w, d = cfg.decoder_width, cfg.decoder_depth
        if self.reward_varies:
            self.decoder = GaussianMLP(in_dim, 1, w, d)
            self.dynamics_model = GaussianMLP(obs_dim + action_dim, obs_dim, w, d)
        else:
            self.decoder = GaussianMLP(in_dim, obs_dim, w, d)
            self.reward_model = GaussianMLP(obs_dim + action_dim, 1, w, d)

    # ----- normalization -------------------------------------------------------------------
    def fit_normalizers(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, reward: np.ndarray
    ) -> None:
        """Fit the input/target statistics on training columns (numpy arrays)."""
        self.obs_norm.fit(obs)
        self.delta_norm.fit(next_obs - obs)
        if not self.discrete:
            self.action_norm.fit(action)
        self.reward_norm.fit(np.asarray(reward, np.float32)[:, None])

    def action_features(self, action: torch.Tensor) -> torch.Tensor:
        """Raw actions -> model features: one-hot (discrete) or normalized (continuous)."""
        if self.discrete:
            return F.one_hot(action.long(), self.action_dim).to(torch.float32)
        out: torch.Tensor = self.action_norm(action)
        return out

    def context_points(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        reward: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(…, S), (…[, A]), (…, S)[, (…,)] -> context points (…, 2S + A [+ 1]).

        The reward joins the point when it varies with the task (§5.1.2).
        """
        parts = [self.obs_norm(obs), self.action_features(action), self.delta_norm(next_obs - obs)]
        if self.reward_varies:
            if reward is None:
                raise ValueError("a reward-varying model needs the rewards of its contexts")
            parts.append(self.reward_norm(reward[..., None]))
        return torch.cat(parts, dim=-1)

    # ----- the three modules ---------------------------------------------------------------
    def oracle_latent(self, task: torch.Tensor) -> torch.Tensor:
        """The oracle's z: normalized true task parameters, (…, P)."""
        z: torch.Tensor = self.task_norm(task)
        return z

    def encode(
        self,
        ctx_obs: torch.Tensor,
        ctx_action: torch.Tensor,
        ctx_next_obs: torch.Tensor,
        ctx_reward: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Contexts (…, L, ·) -> z (…, Z)."""
        z: torch.Tensor = self.encoder(
            self.context_points(ctx_obs, ctx_action, ctx_next_obs, ctx_reward)
        )
        return z

    def decode(
        self, z: torch.Tensor, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """D_d(z, s, a): normalized mean and log std of its target (the state change (…, S), or
        the reward (…, 1) when the reward varies), in fp32.

        The decoder runs in its own dtype (bf16 in a planning copy, see
        :meth:`PersonalizedModel.for_planning`); inputs and outputs stay fp32.
        """
        x = torch.cat([z, self.obs_norm(obs), self.action_features(action)], dim=-1)
        mean, log_std = self.decoder(x.to(self.decoder_dtype))
        return mean.float(), log_std.float()

    def latent_share(self, z: torch.Tensor) -> torch.Tensor:
        """The latents' share of the decoder's first layer, W_z z (…, width), in the decoder's
        dtype: constant per member while a planner rolls the members out (issue 17: about 9 %
        of the planner's FLOPs at HalfCheetah's Table 7 model), so it is computed once."""
        return self.decoder.first_share(z.to(self.decoder_dtype))

    def next_obs_shared(
        self, share: torch.Tensor, obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`next_obs` of a transition-varying model from ``latent_share(z)``."""
        x = torch.cat([self.obs_norm(obs), self.action_features(action)], dim=-1)
        mean, _ = self.decoder.forward_shared(share, x.to(self.decoder_dtype))
        delta: torch.Tensor = self.delta_norm.inverse(mean.float())
        return obs + delta

    @property
    def decoder_dtype(self) -> torch.dtype:
        """The dtype the decoder runs in (bf16 in a planning copy)."""
        first = self.decoder.net[0]
        assert isinstance(first, nn.Linear)
        return first.weight.dtype

    def next_obs(
        self, z: torch.Tensor | None, obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Mean prediction of s' in raw units, (…, S) (z is unused when the reward varies)."""
        if self.reward_varies:
            x = torch.cat([self.obs_norm(obs), self.action_features(action)], dim=-1)
            mean, _ = self.dynamics_model(x)
        else:
            assert z is not None, "a transition-varying model needs z"
            mean, _ = self.decode(z, obs, action)
        delta: torch.Tensor = self.delta_norm.inverse(mean)
        return obs + delta

    def reward(
        self, z: torch.Tensor | None, obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Mean predicted reward in raw units, (…,): D_d(z, s, a) when the reward varies, else
        the shared reward model f_mu(s, a) (§4.1, last paragraph)."""
        if self.reward_varies:
            assert z is not None, "a reward-varying model needs z for the reward"
            mean, _ = self.decode(z, obs, action)
        else:
            x = torch.cat([self.obs_norm(obs), self.action_features(action)], dim=-1)
            mean, _ = self.reward_model(x)
        reward: torch.Tensor = self.reward_norm.inverse(mean)
        return reward[..., 0]

    # ----- Eq. 2 ---------------------------------------------------------------------------
    def onehot_latent(self, index: torch.Tensor) -> torch.Tensor:
        """The one-hot z of training-task indices, (…, Z)."""
        return F.one_hot(index.long(), self.cfg.latent_dim).to(torch.float32)

    def contrastive_loss(self, batch: Batch, eps: float = 1e-2) -> torch.Tensor:
        """Eq. 3 over every pair of contexts in the batch (FOCAL-style distance metric loss):
        squared distance for pairs of one task, inverse squared distance for pairs of two."""
        if batch.task_index is None:
            raise ValueError("the supervised encoder needs task labels in the batch")
        ctx = (batch.ctx_obs, batch.ctx_action, batch.ctx_next_obs, batch.ctx_reward)
        z = self.encode(*ctx).flatten(0, 1)
        labels = batch.task_index.repeat_interleave(batch.ctx_obs.shape[1])  # (B·N,)
        d2 = torch.cdist(z, z).pow(2)
        same = (labels[:, None] == labels[None, :]).float()
        off = 1.0 - torch.eye(len(z), device=z.device)
        pair = same * d2 + (1 - same) / (d2 + eps)
        return (pair * off).sum() / off.sum()

    def loss(self, batch: Batch, z: torch.Tensor) -> Losses:
        """Loss = L_pred + beta * L_meta (Eq. 2), plus the reward model's NLL (Alg. 1, l. 22).

        ``z`` (B, N, Z) is the latent of each trajectory's N contexts, from the task-inference
        method (:mod:`pldmm_offline.methods`): the encoder's for PLDMM; one per task (N = 1)
        for the oracle and the one-hot code, whose N contexts would all give the same z.
        """
        # every target transition of a trajectory is predicted once per context: (B, T, N, ·)
        sa = torch.cat([self.obs_norm(batch.obs), self.action_features(batch.action)], dim=-1)
        mean, log_std = self.decoder.forward_split(z[:, None], sa[:, :, None])
        delta = self.delta_norm(batch.next_obs - batch.obs)  # (B, T, S)
        reward = self.reward_norm(batch.reward[..., None])  # (B, T, 1)
        # the decoder's target: s' (§4.1), or r when the reward varies (§5.1.2)
        target, shared_target = (reward, delta) if self.reward_varies else (delta, reward)
        l_pred = gaussian_nll(mean, log_std, target[:, :, None]) + self.decoder.bound_penalty()
        l_meta = ensemble_std(mean, dim=2).mean()  # std over the N contexts
        # the task-independent model on (s, a), a separate network (§4.1, last paragraph)
        shared = self.dynamics_model if self.reward_varies else self.reward_model
        s_mean, s_log_std = shared(sa)
        l_shared = gaussian_nll(s_mean, s_log_std, shared_target) + shared.bound_penalty()
        total = l_pred + self.cfg.beta * l_meta + l_shared
        return Losses(total, l_pred, l_meta, l_shared)
