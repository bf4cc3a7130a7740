"""The paper's settings in one home: Tables 7/8 per setting, and each baseline's hyperparameters.

A preset is a partial pipeline document (``{section: {field: value}}``) with its source.
Pipeline files pick one explicitly with ``[pipeline] preset = "<setting>"`` and override only
what differs (precedence: ``--set`` > pipeline file > preset > the config dataclasses'
defaults, which are the CartPole column); ``pldmm bench`` builds its models from the same
presets.

* :func:`setting_preset` — PLDMM's training-phase hyperparameters of Table 7 (the
  model-generalization settings) or Table 8 (the offline meta-RL settings), read from the
  paper's transcribed table (:mod:`pldmm_offline.paper`, ``hyperparams.csv``). Which column of
  which table a setting uses is the explicit map :data:`SETTING_COLUMNS`, never a name prefix.
* :func:`baseline_preset` — a baseline's hyperparameters from its own paper or code
  (:data:`BASELINE_PRESETS`), as overrides of its config dataclass's fields.

Choices the paper leaves open, made here: Table 7/8's "number of test context sequence M" is
the number K of test trajectories per test task (one context from each, Algorithm 2), i.e.
``[collect] test_trajectories``; the decoder's activation (Swish) is fixed in the code, so its
row is checked rather than set.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from . import paper
from .planning import CEMConfig, RandomShootingConfig

Document = dict[str, dict[str, Any]]  # {section: {field: value}}, as a pipeline file


@dataclass(frozen=True)
class Preset:
    """Partial pipeline settings and where they come from."""

    values: Document
    source: str
    notes: Mapping[str, str] = field(default_factory=dict)  # field -> why, where it is a choice


# setting -> (table, column) of the paper's hyperparameter tables
SETTING_COLUMNS: dict[str, tuple[int, str]] = {
    "mountaincar_gravity": (7, "MountainCar"),
    "cartpole_force": (7, "CartPole"),
    "cartpole_length": (7, "CartPole"),
    "halfcheetah_mass": (7, "HalfCheetah"),
    "halfcheetah_damping": (7, "HalfCheetah"),
    "slimhumanoid_mass": (7, "SlimHumanoid"),
    "slimhumanoid_damping": (7, "SlimHumanoid"),
    "point_robot": (8, "Point-Robot"),
    "ant_dir": (8, "Ant-Dir"),
    "cheetah_vel": (8, "Half-Cheetah-Vel"),
    "walker_param": (8, "Walker-Param"),
    "hopper_param": (8, "Hopper-Param"),
}

# Table 7/8 row label -> (section, field, type) of the pipeline document
_ROWS: dict[str, tuple[str, str, type]] = {
    "β": ("model", "beta", float),
    "length of context sequence L": ("model", "context_length", int),
    "number of context sequence N": ("model", "num_contexts", int),
    "number of test context sequence M": ("collect", "test_trajectories", int),
    "Latent space dim": ("model", "latent_dim", int),
    "batch size": ("train", "batch_size", int),
    "Training steps": ("train", "steps", int),
    "decoder network width": ("model", "decoder_width", int),
    "decoder network depth": ("model", "decoder_depth", int),
    "encoder network width": ("model", "encoder_width", int),
    "encoder attention head": ("model", "encoder_heads", int),
    "Learning rate": ("train", "lr", float),
}
_FIXED = {"decoder activation function": "Swish"}  # what model.mlp builds


@cache
def _setting_values(table: int, column: str) -> Document:
    doc: Document = {}
    seen = set()
    for r in paper.rows("hyperparams"):
        if int(r["table"]) != table or r["environment"] != column:
            continue
        label, value = r["configuration"], r["value"]
        seen.add(label)
        if label in _FIXED:
            if value != _FIXED[label]:
                raise ValueError(f"Table {table} {column}: {label} {value!r} is not implemented")
            continue
        section, name, kind = _ROWS[label]
        doc.setdefault(section, {})[name] = kind(float(value)) if kind is int else float(value)
    missing = set(_ROWS) - seen
    if missing:
        raise ValueError(f"Table {table} has no {sorted(missing)} for {column}")
    return doc


# The paper plans "with the MPC of PerSim" (§5.4): PerSim's planner settings per action space
# (run.py and mpc/mpc.py of AbdullahO/PerSim), as [evaluate] fields
_RS, _CEM = RandomShootingConfig(), CEMConfig()  # PerSim's settings live in planning.py, once
PLANNER_PRESETS: dict[str, Preset] = {
    "random_shooting": Preset(
        {"evaluate": {"candidates": _RS.candidates, "horizon": _RS.horizon}},
        f"PerSim's discrete MPC for MountainCar and CartPole: {_RS.candidates} candidates, "
        f"horizon {_RS.horizon}, the previous best plan carried over",
    ),
    "cem": Preset(
        {
            "evaluate": {
                k: getattr(_CEM, k)
                for k in ("candidates", "horizon", "elites", "iterations", "init_std", "smoothing")
            }
        },
        f"PerSim's CEM for HalfCheetah: {_CEM.candidates} candidates, horizon {_CEM.horizon}, "
        f"{_CEM.elites} elites, {_CEM.iterations} iterations, sigma0 {_CEM.init_std}, "
        "warm-started from the previous solution",
        {"evaluate.init_std": "sigma0 in units of the box's half-width (PerSim: 0.5 on [-1, 1])"},
    ),
}
# setting -> its planner (random shooting for discrete actions, CEM for boxes; §4.3)
SETTING_PLANNERS: dict[str, str] = {
    s: "random_shooting"
    if s in ("mountaincar_gravity", "cartpole_force", "cartpole_length")
    else "cem"
    for s in SETTING_COLUMNS
}


def setting_preset(setting: str) -> Preset:
    """PLDMM's Table 7 or Table 8 settings for ``setting`` (a code of :data:`SETTING_COLUMNS`),
    with the planner settings of PerSim's MPC (:data:`PLANNER_PRESETS`)."""
    if setting not in SETTING_COLUMNS:
        raise KeyError(f"no paper preset {setting!r} (presets: {', '.join(SETTING_COLUMNS)})")
    table, column = SETTING_COLUMNS[setting]
    planner = PLANNER_PRESETS[SETTING_PLANNERS[setting]]
    values = {s: dict(v) for s, v in _setting_values(table, column).items()}
    values |= {s: dict(v) for s, v in planner.values.items()}
    notes = {"collect.test_trajectories": "Table's M: one test context per test trajectory"}
    source = f"PLDMM paper, Table {table}, column {column}; {planner.source}"
    return Preset(values, source, {**notes, **planner.notes})


# code -> the baseline's hyperparameters, as overrides of its config dataclass's defaults
# (the dataclass docstrings cite the defaults' source file)
BASELINE_PRESETS: dict[str, Preset] = {
    "vanilla_cadm": Preset(
        {},
        "Lee et al. 2020 (CaDM), run_cadm_pets.py of younggyoseo/CaDM; PLDMM paper §5.2: a "
        "Gaussian dynamics model with fixed variance",
    ),
    "pets_cadm": Preset(
        {"model": {"probabilistic": True, "networks": 5, "particles": 20}},
        "PLDMM paper §5.2 (PE-TS: 5 bootstrap members, 20 particles, trajectory sampling); "
        "CaDM's run_cadm_pets.py",
    ),
    "persim": Preset(
        {},
        "Agarwal et al. 2021 (PerSim), run.py and README of AbdullahO/PerSim; PLDMM paper §5.2: "
        "100 tasks at equal intervals of the training range, one trajectory each",
    ),
    "persim_m": Preset(
        {},
        "Agarwal et al. 2021 (PerSim), as persim; PLDMM paper §5.2: the 5 training tasks x "
        "100 trajectories",
    ),
    "focal": Preset(
        {},
        "Li et al. 2020 (FOCAL), default experiment config of FOCAL-ICLR/FOCAL-ICLR: latent "
        "size 20, 256 units per layer (FOCALConfig's defaults); its point-robot config: "
        "discount 0.9, 65 x 1000 gradient steps; ant-dir: discount 0.99, 105 x 2000",
        {
            "focal.dml_power": "our choice (n = 1): not read from FOCAL's code",
            "focal.alpha": "our choice: a fixed weight, no dual descent",
        },
    ),
    "macaw": Preset(
        {},
        "Mitchell et al. 2021 (MACAW), as MACAWConfig's defaults: AWR temperature 1 and "
        "weights clipped at 20 (AWR's), one inner step; eric-mitchell/macaw not read here",
        {
            "macaw.inner_lr": "our choice: fixed (MACAW learns its inner learning rates); "
            "the Point-Robot files set 0.1 (at 1e-3 one inner step left the policy unchanged)",
            "macaw.temperature": "AWR's 1 by default; the Point-Robot files set 0.05 (its rewards "
            "differ by ~0.1 between actions, so at T = 1 the weights are flat: cloning)",
            "macaw.advantage_weight": "our choice (lambda = 0.01)",
        },
    ),
    "merpo": Preset(
        {},
        "Lin et al. 2022 (MerPO, ICLR), implemented from the paper's description (no official "
        "code is known): MerPOConfig's defaults; COMBO's (Yu et al. 2021) settings for RAC's "
        "conservative policy evaluation (beta 0.5, h = 5, f = 0.5, 3 x 256 networks, learning "
        "rates 1e-4 actor / 3e-4 critic); the PLDMM paper's 5 x 3 x 200 model ensemble",
        {
            "merpo.omega": "our choice (0.5): the weight between the two regularizers",
            "merpo.reg_weight": "our choice (lambda = 1)",
            "merpo.inner_steps": "our choice: 10 RAC steps per meta-policy step",
            "merpo.latent_dim": "our choice (8)",
            "merpo.adapt_steps": "our choice: 2000 RAC steps on a test task",
        },
    ),
}


def baseline_preset(code: str) -> Preset:
    """Baseline ``code``'s hyperparameters with their source."""
    if code not in BASELINE_PRESETS:
        raise KeyError(f"no baseline preset {code!r} (presets: {', '.join(BASELINE_PRESETS)})")
    return BASELINE_PRESETS[code]


def baseline_model(code: str) -> dict[str, Any]:
    """Baseline ``code``'s model hyperparameters (its preset's ``model`` table): what its
    config dataclass is built from."""
    return dict(baseline_preset(code).values.get("model", {}))
