"""A trained meta-model + K trajectories of a new system -> a personalized model (Algorithm 2),
with no environment; then MPC or PPO on it.

``personalize`` is what the method is for (§1, §4.2): a system whose dynamics differ from
every training task, known only through a few of its trajectories (a real robot's logs). The
trajectories come from outside the lake (:mod:`pldmm.lake.trajectories`), are checked against the
model (state size, action type and size), and give one fixed latent per trajectory. The result
is a self-contained ``adapted`` artifact: latents, first states, a copy of the meta-model and
the family's name, so ``pldmm lake export --format artifact`` can hand it on whole.

``plan`` runs the family's MPC (random shooting or CEM, §4.3) inside the personalized model
with the family's reward or a user's ``module:function``; ``ppo_on`` trains SB3 PPO in it.
Neither needs the true system; given a task of the family, ``plan`` also reports the MPC's
return in that task's simulator.
"""

from __future__ import annotations

import importlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pldmm.engine.cache import family_identity, stage_key
from pldmm.engine.cache import plan as plan_keys
from pldmm.engine.context import model_from_artifact, seed_for
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import load_spec, named_file
from pldmm.lake.errors import LakeError, MissingArtifactError
from pldmm.lake.store import Artifact, Lake
from pldmm.lake.tensors import load_pt
from pldmm.lake.trajectories import read_trajectories
from pldmm.sharing import content_digest
from pldmm.stages.common import planner_for
from pldmm.stages.policies import divergence
from pldmm_offline.adaptation import Personalized, PersonalizedEnv, PersonalizedModel
from pldmm_offline.data import DataError, Transitions
from pldmm_offline.drift import DriftError, OnlineController, TrackedModel, WindowLatents
from pldmm_offline.evaluation import EvaluateConfig, Summary, mpc_return
from pldmm_offline.families import TaskFamily, get_family
from pldmm_offline.families.base import RewardFn
from pldmm_offline.methods.protocol import TaskInference
from pldmm_offline.methods.registry import get_method
from pldmm_offline.ppo import PPOConfig, train_ppo_in_model


@dataclass
class PersonalizedArtifact:
    """A personalized model read back from the lake."""

    key: str
    family: TaskFamily
    model: Personalized  # the method's personalized model (PLDMM: K fixed latents)
    info: dict  # personalized.json: family, train key, sizes, source

    def env(self, reward_fn: RewardFn | None = None, max_episode_steps: int | None = None):
        """The personalized model as a gymnasium env (the real system's spaces)."""
        real = self.family.env(self.family.nominal)
        spaces = real.observation_space, real.action_space
        real.close()
        if reward_fn is None and self.model.learns_reward:
            reward_fn = self.model.reward_fn()
        return PersonalizedEnv(
            self.model, self.family, *spaces, max_episode_steps=max_episode_steps,
            reward_fn=reward_fn,
        )  # fmt: skip


def method_of(art: Artifact, code: str | None = None) -> TaskInference:
    """The task-inference method that trained the model in ``art``: ``code`` when the caller
    knows it (a ``train:CODE`` stage of [baselines]), else its ``[model] encoder``."""
    if code is None:
        config = art.manifest.get("inputs", {}).get("config", {}).get("model", {})
        saved = json.loads(art.file("model.json").read_text())["config"]
        code = config.get("encoder") or saved.get("encoder")
    try:
        return get_method(str(code))
    except KeyError as e:
        raise PipelineError(f"{art.kind}/{art.key}: {e.args[0]}") from None


def train_artifact(lake: Lake, model: str, overrides=()) -> tuple[Artifact, str]:
    """``(train artifact, family name)`` of ``model``: a pipeline file (or a built-in
    pipeline's name) or a model key."""
    if (path := named_file(model)) is not None:
        spec = load_spec(path, overrides)
        k = plan_keys(spec)["train"]
        try:
            return lake.get(k.kind, k.key), spec.family
        except MissingArtifactError:
            raise MissingArtifactError(
                f"the pipeline's model (models/{k.key}) is not in the lake; run "
                f"`pldmm train {model}` first"
            ) from None
    art = lake.find(model)
    if art.kind != "models":
        raise PipelineError(f"{art.kind}/{art.key} is not a trained model (models/...)")
    collect = art.manifest.get("inputs", {}).get("upstream", {}).get("collect")
    try:
        doc = json.loads(lake.get("datasets", collect).file("tasks.json").read_text())
        return art, doc["provenance"]["family"]
    except (MissingArtifactError, LakeError, OSError, KeyError, TypeError, ValueError):
        raise PipelineError(
            f"cannot tell the family of models/{art.key}: its dataset is not in the lake"
        ) from None


def check_against_model(cols: dict[str, np.ndarray], info: dict, where: str) -> None:
    """The trajectories' state size and action type/size must be the model's."""
    obs_dim = cols["obs"].shape[1]
    if obs_dim != info["obs_dim"]:
        raise DataError(f"{where}: states have {obs_dim} dimensions, the model {info['obs_dim']}")
    action = cols["action"]
    if info["discrete"]:
        if action.ndim != 1:
            raise DataError(f"{where}: the model takes discrete actions, got {action.shape[1]}-D")
        if action.min() < 0 or action.max() >= info["action_dim"]:
            raise DataError(
                f"{where}: discrete actions must lie in 0..{info['action_dim'] - 1}, got "
                f"{int(action.min())}..{int(action.max())}"
            )
    elif action.ndim != 2 or action.shape[1] != info["action_dim"]:
        got = "discrete" if action.ndim == 1 else f"{action.shape[1]}-D"
        raise DataError(
            f"{where}: the model takes {info['action_dim']}-D continuous actions, got {got}"
        )


def personalize(
    lake: Lake,
    model: str,
    source: str,
    *,
    minari_root: Path | None = None,
    seed: int = 0,
    overrides=(),
) -> tuple[str, bool]:
    """Algorithm 2 on the trajectories in ``source`` -> ``(artifact key, cached)``.

    The key hashes the model's key, the data's content and the seed (which draws the context
    positions), so the same inputs give the same artifact."""
    art, family_name = train_artifact(lake, model, overrides)
    info = json.loads(art.file("model.json").read_text())
    cols = read_trajectories(source, minari_root)
    where = Path(source).name or source
    check_against_model(cols, info, where)
    try:
        data = Transitions(**cols).validate()
    except DataError as e:
        raise DataError(f"{where}: {e}") from None
    config = {"family": family_name, "seed": seed, "data": content_digest(cols)}
    k = stage_key("personalize", config, {"train": art.key}, family_identity(family_name))
    if lake.exists(k.kind, k.key):
        return k.key, True
    method = method_of(art)
    if method.needs == "task_params":
        raise PipelineError(
            f"models/{art.key} is {method.title}: it adapts from the true parameters, which "
            "trajectories alone do not give"
        )
    meta = model_from_artifact(art, method)
    family = get_family(family_name)
    unknown = np.full(len(family.params), np.nan, np.float32)  # personalize never knows them
    adapted = method.adapt(meta, data, np.random.default_rng(seed_for(seed, 0)), unknown)
    pm = method.personalize(meta, adapted)
    up = {f"models/{art.key}": art.digest}
    with lake.lease(k.kind, k.key), lake.commit(k.kind, k.key, k.inputs, upstream=up) as w:
        torch.save(adapted, w.file("latents.pt"))
        for name in ("model.pt", "model.json"):
            shutil.copy2(art.file(name), w.file(name))
        doc = {
            "family": family_name,
            "train": art.key,
            "method": method.code,
            **{f: info[f] for f in ("obs_dim", "action_dim", "discrete")},
            "source": where,
            "episodes": data.num_episodes,
            "transitions": len(data),
        }
        w.file("personalized.json").write_text(json.dumps(doc, indent=2))
        w.row_counts["transitions"] = len(data)
        w.metrics = {"members": pm.num_members, "episodes": data.num_episodes}
    return k.key, False


def load_personalized_artifact(lake: Lake, key: str) -> PersonalizedArtifact:
    """A ``pldmm personalize`` artifact (a unique key prefix is enough)."""
    art = lake.find(key)
    if art.kind != "adapted" or not art.file("personalized.json").is_file():
        raise PipelineError(f"{art.kind}/{art.key} is not a personalized model (pldmm personalize)")
    info = json.loads(art.file("personalized.json").read_text())
    method = get_method(info["method"])
    adapted = load_pt(art.file("latents.pt"))
    pm = method.personalize(model_from_artifact(art, method), adapted)
    return PersonalizedArtifact(art.key, get_family(info["family"]), pm, info)


def load_reward(name: str) -> RewardFn:
    """``module:function`` -> the batched reward ``fn(obs, action, next_obs) -> (B,)``."""
    module, _, attr = name.partition(":")
    if not module or not attr:
        raise PipelineError(f"bad reward {name!r}: expected module:function")
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise PipelineError(f"cannot load the reward {name!r}: {e}") from None
    if not callable(fn):
        raise PipelineError(f"the reward {name!r} is not callable")
    return fn


def _reward(p: PersonalizedArtifact, reward_fn: RewardFn | None) -> RewardFn | None:
    """The user's reward, else the family's known one (None: the model's learned reward)."""
    if reward_fn is not None:
        return reward_fn
    return None if p.model.learns_reward else p.family.reward_fn


def mpc_policy(
    p: PersonalizedArtifact,
    cfg: EvaluateConfig,
    reward_fn=None,
    seed: int = 0,
    online: WindowLatents | None = None,
):
    """The MPC on the personalized model, a fresh planner for one batch of episodes:
    ``act(obs (E, S) tensor, episodes (E,)) -> actions``. With ``online``, an
    :class:`~pldmm_offline.drift.OnlineController` (callable the same way) that re-infers the
    latents from the transitions its consecutive calls reveal."""
    if online is not None:
        reward = _reward(p, reward_fn)
        return OnlineController(
            tracked(p, online), lambda m: planner_for(cfg, p.family, m, reward, seed)
        )
    model = p.model.for_planning(cfg.planning_precision)
    return planner_for(cfg, p.family, model, _reward(p, reward_fn), seed).act


def online_source(p: PersonalizedArtifact, online: dict | None) -> WindowLatents | None:
    """``online`` settings as the online task inference of personalized model ``p``."""
    if online is None:
        return None
    unknown = sorted(set(online) - {"window", "every", "prior"})
    if unknown:
        raise PipelineError(f"online: unknown settings {unknown} (window, every, prior)")
    length = getattr(getattr(getattr(p.model, "model", None), "cfg", None), "context_length", 1)
    try:
        return WindowLatents(
            int(online.get("window") or length),
            int(online.get("every", 1)),
            float(online.get("prior", 0.0)),
        )
    except (DriftError, TypeError, ValueError) as e:
        raise PipelineError(str(e)) from None


def tracked(p: PersonalizedArtifact, online: WindowLatents) -> TrackedModel:
    """``p``'s model with online task inference; only a meta-model's latents can follow."""
    # a plug-in written before the attribute existed is treated as the meta-model methods are
    reads = getattr(get_method(p.info["method"]), "reads_context", True)
    if not isinstance(p.model, PersonalizedModel) or not reads:  # no context to re-read
        raise PipelineError(
            f"online task inference needs a meta-model with a context encoder; {p.key} is a "
            f"{p.info.get('method', 'other')} model"
        )
    if p.model.learns_reward:  # a context would need the rewards, which no transition brings
        raise PipelineError(
            f"online task inference reads transitions without rewards; {p.key}'s latent explains "
            "the reward (a reward-varying family), so it cannot follow online"
        )
    length = p.model.model.cfg.context_length
    if online.window < length:
        raise PipelineError(f"online window {online.window} is shorter than the encoder's "
                            f"context length L = {length}")  # fmt: skip
    return TrackedModel(p.model, online)


def plan(
    p: PersonalizedArtifact,
    cfg: EvaluateConfig,
    reward_fn: RewardFn | None = None,
    task: dict | None = None,
    seed: int = 0,
    online: WindowLatents | None = None,
) -> dict:
    """MPC returns inside the personalized model (``cfg.mpc_episodes`` episodes from the
    trajectories' first states) and, for a ``task`` of the family, in its simulator (with
    ``online``, re-inferring the latents from those episodes' own transitions)."""
    env = p.env(reward_fn, cfg.max_episode_steps or None)
    returns = []
    for e in range(max(cfg.mpc_episodes, 1)):
        act = mpc_policy(p, cfg, reward_fn, seed_for(seed, 1, e))  # no plan carried between
        obs, _ = env.reset(seed=seed_for(seed, 2, e))
        total, done = 0.0, False
        while not done:
            a = act(torch.as_tensor(obs)[None])[0].numpy()
            obs, r, terminated, truncated, _ = env.step(a)
            total, done = total + r, terminated or truncated
        returns.append(total)
    out = {"key": p.key, "model_return": Summary.of(np.array(returns)).to_dict()}
    if task is not None:
        model = tracked(p, online) if online is not None else None
        act = (
            planner_for(cfg, p.family, model, _reward(p, reward_fn), seed_for(seed, 1)).act
            if model is not None
            else mpc_policy(p, cfg, reward_fn, seed_for(seed, 1))
        )
        ret, _ = mpc_return(
            p.family,
            task,
            act,
            max(cfg.mpc_episodes, 1),
            max(cfg.mpc_repeats, 1),
            seed_for(seed, 3),
            cfg.max_episode_steps or None,
            online=model,
        )
        out |= {"task": task, "env_return": ret.to_dict()}
        if model is not None and online is not None:
            out["online"] = {"window": online.window, "every": online.every,
                             "prior": online.prior, "updates": model.updates}  # fmt: skip
    return out


def ppo_on(
    lake: Lake, p: PersonalizedArtifact, cfg: PPOConfig, reward_fn=None, reward_name: str = ""
) -> tuple[str, dict]:
    """SB3 PPO trained inside the personalized model -> ``(policies key, metrics)``."""
    config = {"ppo": cfg.to_dict(), "reward": reward_name or "family"}
    k = stage_key(
        "personalized_ppo", config, {"personalize": p.key}, family_identity(p.family.name)
    )
    if lake.exists(k.kind, k.key):
        return k.key, lake.get(k.kind, k.key).metrics
    agent, curve = train_ppo_in_model(
        p.model, p.family, p.family.nominal, cfg, reward_fn=_reward(p, reward_fn)
    )
    up = {f"adapted/{p.key}": lake.get("adapted", p.key).digest}
    with lake.lease(k.kind, k.key), lake.commit(k.kind, k.key, k.inputs, upstream=up) as w:
        torch.save(agent.policy.state_dict(), w.file("ppo.pt"))
        w.file("learning_curve.json").write_text(json.dumps(curve))
        last = next(
            (r["model_return"] for r in reversed(curve) if r["model_return"] is not None), None
        )
        w.metrics = {
            "model_return": last,
            "timesteps": cfg.timesteps,
            "model_divergence": divergence([curve]),
        }
    return k.key, lake.get(k.kind, k.key).metrics
