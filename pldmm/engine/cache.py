"""Stage cache keys: sha256 of the canonical JSON of everything that changes an artifact.

A key hashes {stage, stage version, the resolved config fields the stage uses, upstream
artifact keys, the family's fingerprint (its tasks, ranges, spaces and the source of its
functions, :func:`~pldmm_offline.families.family_fingerprint`), the lake schema version,
versions of the libraries that change the output}. Every stage that computes with torch
runs on ``[pipeline] device`` and its key hashes the device's kind (``cpu``/``cuda``: float
results, and the random streams of the generators, differ between the two; the index of
``cuda:N`` does not change them): train and oracle always (they have since they honoured the
device), adapt, evaluate, ppo, combo and the offline meta-RL stages where it is not the CPU,
so the keys of CPU runs stayed what they were before those stages moved to the device.
Paths, worker counts and log settings are never part of it. Keys depend on *inputs*, not on
content, so every key of a pipeline is known before anything runs (:func:`plan`), and a stage
run alone can say exactly which upstream artifact it misses.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib.metadata import version

from pldmm.engine.spec import PipelineSpec
from pldmm.lake.store import SCHEMA_VERSION
from pldmm_offline.device import parse_device
from pldmm_offline.families import family_fingerprint, get_family
from pldmm_offline.omrl.registry import CODES as OMRL_METHOD_CODES

KEY_LENGTH = 24  # hex digits kept in folder names (96 bits)

# Bump a stage's version when its code changes what it writes.
STAGE_VERSIONS = {
    "behavior": 2,  # 2: SlimHumanoid never terminates (CaDM's env)
    "collect": 2,  # 2: as behavior
    # 2: fused Adam and foreach clipping; 3: oracle/onehot decode once (N = 1); 4: the supervised
    # encoder's Eq. 3 pretraining runs before, not inside, the decoder's steps
    "train": 4,
    "oracle": 1,
    "adapt": 3,  # 2: the oracle and onehot latents are one member; 3: refinement, diagnostic
    "evaluate": 7,  # 2: non-finite episodes counted; 3: PerSim's planners (warm start,
    # planning bonus, -inf for non-finite), per-repeat seeds, stored per-step errors, ceiling;
    # 4: rows carry the unrefined latents' results ([adapt] compare_unrefined); 5: the
    # latents' share of the decoder's first layer computed once (float rounding differs);
    # 6: every test task's episodes in one batch, rolled out in blocks of rows (float rounding);
    # 7: finished candidates dropped from the rollouts (float rounding of smaller batches), and
    # a member's predictions after its termination never count, even when not finite
    # 2: return summaries carry a non-finite count; 3: `repeats` PPO runs per task; 4: model
    # divergence truncates the episode (was: a terminal with reward 0) and is counted; 5: as
    # evaluate 5; 6: every run's evaluation episodes as one batch (stacked policies: a
    # one-row batch rounds differently in the last bit)
    "ppo": 6,
    # combo 2: as ppo; 3: one generator for all randomness, one member rolls out; 4: COMBO's
    # defaults (no truncation unless `truncate`, rollout batch 50k), zero-shot row at step 0;
    # 5: as evaluate 5; 6: the test tasks' runs in lockstep, each curve point and the final
    # evaluation one batch over the tasks (stacked actors: as ppo 6); 7: rows carry the
    # zero-action policy's return on the same episodes (C6's floor)
    "combo": 7,
    # MPC episodes whose true task changes mid-episode (pldmm_offline.drift); 2: recovery
    # steps count to the start of the recovered span (were its end)
    "drift": 2,
    # the offline meta-RL baselines (pldmm_offline/omrl)
    # each +1 when its rows gained the zero-action policy's return on the same episodes (C6)
    "focal": 3,  # FOCAL (Li et al., 2020); 2: the KL's gradient reaches log pi_b(a_pi)
    "macaw": 2,  # MACAW (Mitchell et al., 2021)
    "merpo": 2,  # MerPO (Lin et al., 2022)
    "personalize": 1,  # `pldmm personalize`: not a pipeline stage
    "personalized_ppo": 3,  # `pldmm ppo KEY`: PPO in a personalized model; 2, 3: as ppo 4, 5
}
OMRL_CODES = OMRL_METHOD_CODES  # pldmm_offline.omrl.registry.CODES: each a stage of that name
STANDALONE = ("personalize", "personalized_ppo")  # keyed like stages, run outside pipelines
STAGES = tuple(s for s in STAGE_VERSIONS if s not in STANDALONE)
KINDS = {
    "behavior": "policies",
    "collect": "datasets",
    "train": "models",
    "oracle": "models",
    "adapt": "adapted",
    "evaluate": "evals",
    "ppo": "policies",
    "combo": "policies",
    "drift": "evals",
    "focal": "policies",
    "macaw": "policies",
    "merpo": "policies",
    "personalize": "adapted",
    "personalized_ppo": "policies",
}
_LIBS = {
    "behavior": ("torch", "stable-baselines3", "gymnasium"),
    "collect": ("torch", "stable-baselines3", "gymnasium", "numpy"),
    "train": ("torch", "numpy"),
    "oracle": ("torch", "numpy"),
    "adapt": ("torch",),
    "evaluate": ("torch", "gymnasium", "numpy"),
    "ppo": ("torch", "stable-baselines3", "gymnasium", "numpy"),
    "combo": ("torch", "gymnasium", "numpy"),
    "drift": ("torch", "gymnasium", "numpy"),
    "focal": ("torch", "gymnasium", "numpy"),
    "macaw": ("torch", "gymnasium", "numpy"),
    "merpo": ("torch", "gymnasium", "numpy"),
    "personalize": ("torch", "numpy"),
    "personalized_ppo": ("torch", "stable-baselines3", "gymnasium", "numpy"),
}


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True)
class StageKey:
    stage: str
    key: str
    inputs: dict  # what the key hashes; recorded in the manifest

    @property
    def kind(self) -> str:
        return KINDS[self.stage]


def stage_key(stage: str, config: dict, upstream: dict[str, str], family: dict) -> StageKey:
    """The key of ``stage``; ``family`` is ``{"name", "fingerprint"}`` of the pipeline's family."""
    inputs = {
        "stage": stage,
        "stage_version": STAGE_VERSIONS[stage],
        "config": config,
        "upstream": upstream,
        "family": family,
        "schema_version": SCHEMA_VERSION,
        "libraries": {lib: version(lib) for lib in _LIBS[stage]},
    }
    digest = hashlib.sha256(canonical_json(inputs).encode()).hexdigest()[:KEY_LENGTH]
    return StageKey(stage, digest, inputs)


def family_identity(name: str) -> dict:
    """``{"name", "fingerprint"}`` of a registered family, the ``family`` of :func:`stage_key`."""
    return {"name": name, "fingerprint": family_fingerprint(get_family(name))}


def plan(spec: PipelineSpec) -> dict[str, StageKey]:
    """The key of every stage of ``spec``, upstream first (no ``behavior`` when the pipeline
    trains on an imported dataset, or on random data)."""
    fam = {"family": spec.family}
    ident = family_identity(spec.family)
    kind = parse_device(spec.device).type
    device = {"device": kind}  # train and oracle: always in the key
    placed = {} if kind == "cpu" else device  # the later stages: where it is not the CPU

    def key(stage: str, config: dict, upstream: dict[str, str]) -> StageKey:
        return stage_key(stage, config, upstream, ident)

    keys: dict[str, StageKey] = {}

    def collect_key(stage: str) -> StageKey:
        """The pipeline's collect, or a [baselines] method's own (``collect:CODE``)."""
        cfg = spec.collect_config(stage).to_dict()
        # a [tasks] table (or a method's own tasks) changes what collect gathers
        own = spec.tasks is not None or stage != "collect"
        tasks = {"tasks": spec.task_set(stage).to_dict()} if own else {}
        if spec.collect.mode == "replay":  # a policy per task, trained inside collect (B.2.2)
            return key("collect", {**fam, **tasks, **cfg, "behavior": spec.behavior.to_dict()}, {})
        if spec.collect.quality == "random":  # ε = 1: no action comes from a behavior policy
            return key("collect", {**fam, **tasks, **cfg}, {})
        return key("collect", {**fam, **tasks, **cfg}, {"behavior": keys["behavior"].key})

    if spec.dataset is not None:  # an imported dataset stands in for behavior + collect
        keys["collect"] = StageKey("collect", spec.dataset, {"stage": "import", "upstream": {}})
    else:
        if spec.collect.mode != "replay" and spec.collect.quality != "random":
            keys["behavior"] = key("behavior", {**fam, **spec.behavior.to_dict()}, {})
        for stage in spec.collect_stages():
            keys[stage] = collect_key(stage)

    def train_key(stage: str) -> StageKey:
        """One key for every method's train stage: a [baselines] method shares its model with
        a pipeline that trains the same method as its own."""
        run, data = spec.model_stage(stage), spec.collect_of(stage)
        config = {"model": run.model.to_dict(), "train": run.train.to_dict(), **device}
        return key("train", config, {data: keys[data].key})

    keys["train"] = train_key("train")
    if spec.oracle is not None:  # the same decoder fed the true parameters (the floor)
        model, train = spec.oracle_configs()
        keys["oracle"] = key(
            "oracle",
            {"model": model.to_dict(), "train": train.to_dict(), **device},
            {"collect": keys["collect"].key},
        )
    # compare_unrefined changes what evaluate runs, not the latents: it keys evaluate only
    adapt = spec.adapt.to_dict()
    compare_unrefined = adapt.pop("compare_unrefined")
    codes = spec.baseline_codes()  # [baselines]: a train and an adapt stage per method
    for code in codes:
        keys[f"train:{code}"] = train_key(f"train:{code}")
    for suffix in ["", *(f":{c}" for c in codes)]:
        trained = keys["train" + suffix].key
        keys["adapt" + suffix] = key(
            "adapt",
            {**adapt, **placed},
            {"train" + suffix: trained, "collect": keys["collect"].key},
        )
    upstream = {"adapt": keys["adapt"].key}
    config = {**fam, **spec.evaluate.to_dict(), "compare_unrefined": compare_unrefined, **placed}
    if spec.oracle is not None:  # evaluate reports the oracle next to PLDMM
        upstream["oracle"] = keys["oracle"].key
        config["oracle"] = spec.oracle.to_dict()
    if spec.baselines is not None:  # and each [baselines] method
        upstream |= {f"adapt:{c}": keys[f"adapt:{c}"].key for c in codes}
        config["baselines"] = spec.baselines.to_dict()
    if spec.evaluate.behavior_errors:  # §5.3 also with the behavior policy's actions
        upstream["behavior"] = keys["behavior"].key
    keys["evaluate"] = key("evaluate", config, upstream)
    # ppo and combo evaluate in the true env with [evaluate]'s episode horizon
    if spec.ppo is not None:
        config = {**fam, **spec.ppo.to_dict(), "evaluate": spec.evaluate.to_dict(), **placed}
        keys["ppo"] = key("ppo", config, {"adapt": keys["adapt"].key})
    if spec.combo is not None:
        config = {**fam, **spec.combo.to_dict(), "evaluate": spec.evaluate.to_dict(), **placed}
        keys["combo"] = key("combo", config, {"adapt": keys["adapt"].key})
    if spec.drift is not None:  # episodes that drift: PLDMM fixed and online, the oracle, CaDM
        config = {**fam, **spec.drift.to_dict(), "evaluate": spec.evaluate.to_dict(), **placed}
        upstream = {"adapt": keys["adapt"].key}
        if spec.oracle is not None:
            config["oracle"] = spec.oracle.to_dict()
            upstream |= {"oracle": keys["oracle"].key, "collect": keys["collect"].key}
        if spec.baselines is not None:
            upstream |= {f"adapt:{c}": keys[f"adapt:{c}"].key for c in codes}
        keys["drift"] = key("drift", config, upstream)
    for code in OMRL_CODES:  # the offline meta-RL baselines: the data, no model
        if getattr(spec, code) is not None:
            config = {
                **fam,
                **getattr(spec, code).to_dict(),
                "evaluate": spec.evaluate.to_dict(),
                **placed,
            }
            keys[code] = key(code, config, {"collect": keys["collect"].key})
    return keys
