"""Pipeline files (TOML) -> a resolved, typed :class:`PipelineSpec`.

This is the one place where TOML is read. A pipeline file has a ``[pipeline]`` table (name,
family, seed, device) and one optional table per stage; every key of a stage table must be a
field of that stage's config dataclass. Precedence: ``--set section.key=value`` options >
pipeline file > the preset named by ``[pipeline].preset`` (a setting's Table 7/8 settings,
:mod:`pldmm_offline.presets`) > dataclass defaults. ``[pipeline].seed`` is the seed of every
stage.
``[pipeline].dataset = "<key>"`` trains on a dataset already in the lake (one brought in with
``pldmm lake import``) instead of running ``behavior`` and ``collect``. A ``[tasks]`` table
(``train = [...]``, ``test = [...]``, or generated sets ``{evenly = n, low, high}`` /
``{sample = n, seed}``) replaces the family's train/test split
(:mod:`pldmm_offline.families.tasks`).

One concept, one module: the pipeline file's meaning, from TOML to the resolved spec (tables,
overrides, presets, ranges, the methods it names, the built-in files). It is the one place TOML
becomes configuration, which is why it is not split.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym

from pldmm.engine.errors import PipelineError
from pldmm.lake.limits import LimitError, check_depth, limit
from pldmm_offline.adaptation import AdaptConfig
from pldmm_offline.behavior import (
    ALGORITHMS,
    BehaviorConfig,
    check_hyperparams,
    default_algo,
    default_hyperparams,
)
from pldmm_offline.collection import QUALITIES, CollectConfig
from pldmm_offline.combo import COMBOConfig
from pldmm_offline.device import DeviceError, parse_device
from pldmm_offline.drift import DriftConfig, DriftError, drifter_for
from pldmm_offline.evaluation import EvaluateConfig
from pldmm_offline.families import TaskFamily, get_family
from pldmm_offline.families.tasks import TaskSet, TaskSetError, evenly, family_tasks, task_set
from pldmm_offline.methods.protocol import MethodConfig, OwnData, TaskInference, TaskSetting
from pldmm_offline.methods.registry import ORACLE, get_method
from pldmm_offline.model import MetaModelConfig
from pldmm_offline.omrl.registry import FOCALConfig, MACAWConfig, MerPOConfig
from pldmm_offline.planning import CEMConfig
from pldmm_offline.ppo import PPOConfig
from pldmm_offline.presets import setting_preset
from pldmm_offline.ranges import NONNEGATIVE, RangedConfig
from pldmm_offline.training import TrainConfig

SECTIONS: dict[str, type] = {
    "behavior": BehaviorConfig,
    "collect": CollectConfig,
    "model": MetaModelConfig,
    "train": TrainConfig,
    "adapt": AdaptConfig,
    "evaluate": EvaluateConfig,
}


@dataclass(frozen=True)
class OracleConfig(RangedConfig):
    """The oracle baseline (the floor of task inference): the pipeline's decoder, trained with
    the true task parameters as z (normalized) in place of the encoder's latent, under the same
    [model] and [train] settings; ``evaluate`` reports it next to PLDMM on the same episodes."""

    steps: Annotated[int, NONNEGATIVE] = 0  # training steps; 0: [train].steps
    mpc: bool = True  # also plan with the oracle (MPC doubles evaluate's cost)


@dataclass(frozen=True)
class BaselinesConfig(RangedConfig):
    """Methods reported next to PLDMM (the paper's §5.2 baselines, or PLDMM's own variants of
    §5.6): each registered code trains on the pipeline's data in its own stage
    (``train:CODE``, sharing collect and behavior), adapts to every test task
    (``adapt:CODE``), and ``evaluate`` runs it on the same episodes and random actions, with
    the same planner, as PLDMM; result rows gain ``baselines: {CODE: {...}}``."""

    methods: list[str] = dataclasses.field(default_factory=list)  # registered codes
    steps: Annotated[int, NONNEGATIVE] = 0  # training steps of each; 0: [train].steps
    batch_size: Annotated[int, NONNEGATIVE] = 0  # training batch of each; 0: [train].batch_size
    mpc: bool = True  # also plan with each (MPC multiplies evaluate's cost)

    def __post_init__(self) -> None:
        super().__post_init__()
        bad = [m for m in self.methods if not isinstance(m, str)]
        if bad:
            raise ValueError(f"methods must be method codes (strings), got {bad}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods are listed twice: {self.methods}")


OPTIONAL_SECTIONS: dict[str, type] = {
    "oracle": OracleConfig,
    "baselines": BaselinesConfig,
    "ppo": PPOConfig,
    "combo": COMBOConfig,
    "focal": FOCALConfig,
    "macaw": MACAWConfig,
    "merpo": MerPOConfig,
    "drift": DriftConfig,
}  # a stage runs when its table is given
PIPELINE_KEYS = {
    "name": str,
    "family": str,
    "seed": int,
    "device": str,
    "dataset": str,
    "tensorboard": str,  # a folder for the curves' TensorBoard event files; never in a key
    "preset": str,  # a setting's paper settings (pldmm_offline.presets) under the file's own
}


@dataclass(frozen=True)
class PipelineSpec:
    name: str
    family: str
    seed: int
    device: str
    dataset: str | None  # key of an imported datasets artifact: replaces behavior + collect
    behavior: BehaviorConfig
    collect: CollectConfig
    model: MetaModelConfig
    train: TrainConfig
    adapt: AdaptConfig
    evaluate: EvaluateConfig
    oracle: OracleConfig | None = None
    ppo: PPOConfig | None = None
    combo: COMBOConfig | None = None
    focal: FOCALConfig | None = None
    macaw: MACAWConfig | None = None
    merpo: MerPOConfig | None = None
    baselines: BaselinesConfig | None = None
    drift: DriftConfig | None = None
    tasks: TaskSet | None = None  # [tasks]; None: the family's own split
    tensorboard: str | None = None  # [pipeline] tensorboard: where `pldmm run` writes curves
    # each [baselines] method's resolved configuration, by code
    baseline_models: dict[str, Any] = dataclasses.field(default_factory=dict)

    def task_set(self, stage: str = "collect") -> TaskSet:
        """The tasks that collect stage ``stage`` gathers: the pipeline's (``collect``), or a
        [baselines] method's own training tasks (``collect:CODE``: evenly spaced over the
        pipeline's training range, no test tasks)."""
        own = self.tasks if self.tasks is not None else family_tasks(get_family(self.family))
        if stage == "collect":
            return own
        need = self._own_data(stage)
        low, high = ({p: r[i] for p, r in own.train_range.items()} for i in (0, 1))
        train = evenly(get_family(self.family), need.tasks, low, high)
        return TaskSet(train, (), dict(own.train_range))

    def collect_config(self, stage: str = "collect") -> CollectConfig:
        """The settings of collect stage ``stage``: [collect], with a method's own number of
        trajectories per task for ``collect:CODE``."""
        if stage == "collect":
            return self.collect
        need = self._own_data(stage)
        return dataclasses.replace(self.collect, train_trajectories=need.trajectories)

    def collect_stages(self) -> list[str]:
        """Every collect stage: the pipeline's, then one per method that needs its own data."""
        codes = [c for c in self.baseline_codes() if get_method(c).own_data is not None]
        return ["collect", *(f"collect:{c}" for c in codes)]

    def collect_of(self, stage: str) -> str:
        """The collect stage whose training split model stage ``stage`` trains on."""
        code = stage.partition(":")[2]
        own = f"collect:{code}"
        return own if code and own in self.collect_stages() else "collect"

    def _own_data(self, stage: str) -> OwnData:
        base, _, code = stage.partition(":")
        need = get_method(code).own_data if code in self.baseline_models else None
        if base != "collect" or need is None:
            raise PipelineError(f"stage {stage!r} collects nothing in this pipeline")
        return need

    def oracle_configs(self) -> tuple[MetaModelConfig, TrainConfig]:
        """The oracle's model and training settings: [model] and [train] with z the family's
        true parameter vector (latent_dim = number of parameters)."""
        if self.oracle is None:
            raise PipelineError("this pipeline has no [oracle] table")
        model = ORACLE.configure(self.model, task_setting(get_family(self.family), self.tasks))
        steps = self.oracle.steps or self.train.steps
        return model, dataclasses.replace(self.train, steps=steps)

    def model_stage(self, stage: str) -> ModelStage:
        """The method and settings of a stage that trains a model: ``train``, ``oracle``, or a
        baseline's ``train:CODE``."""
        if stage == "oracle":
            return ModelStage(ORACLE, *self.oracle_configs())
        if stage == "train":
            return ModelStage(get_method(self.model.encoder), self.model, self.train)
        base, _, code = stage.partition(":")
        if base == "train" and self.baselines is not None and code in self.baseline_models:
            steps = self.baselines.steps or self.train.steps
            batch = self.baselines.batch_size or self.train.batch_size
            train = dataclasses.replace(self.train, steps=steps, batch_size=batch)
            return ModelStage(get_method(code), self.baseline_models[code], train)
        raise PipelineError(f"stage {stage!r} trains no model in this pipeline")

    def baseline_codes(self) -> list[str]:
        """The codes of the methods reported next to PLDMM, in [baselines] order."""
        return list(self.baseline_models)

    def adapted_from(self, stage: str) -> str:
        """The model stage whose model the adapt stage ``stage`` (``adapt``, ``adapt:CODE``)
        adapts."""
        base, sep, code = stage.partition(":")
        if base == "adapt" and (not sep or code in self.baseline_models):
            return "train" + sep + code
        raise PipelineError(f"stage {stage!r} adapts no model in this pipeline")


@dataclass(frozen=True)
class ModelStage:
    """What a model-training stage runs: a task-inference method and its settings."""

    method: TaskInference[Any, Any]
    model: MethodConfig
    train: TrainConfig


def task_setting(family: TaskFamily, tasks: TaskSet | None) -> TaskSetting:
    """The setting's shape as the task-inference methods see it."""
    n_train = len(tasks.train if tasks is not None else family.train_tasks)
    return TaskSetting(len(family.params), n_train, family.varies)


def own_setting(code: str, setting: TaskSetting) -> TaskSetting:
    """``setting`` as method ``code`` trains in it (its own number of training tasks)."""
    try:
        need = get_method(code).own_data
    except KeyError:
        return setting  # resolve_method reports the unknown code
    return setting if need is None else dataclasses.replace(setting, num_train_tasks=need.tasks)


def resolve_method(section: str, code: str, base: MetaModelConfig, setting: TaskSetting) -> Any:
    """Method ``code``'s configuration for the setting from the pipeline's [model] table."""
    try:
        method = get_method(code)
    except KeyError as e:
        raise PipelineError(f"[{section}]: {e.args[0]}") from None
    try:
        return method.configure(base, setting)
    except ValueError as e:
        raise PipelineError(f"[{section}] {e}") from None


def _coerce(where: str, value, annotation):
    """Check a TOML value against a dataclass field's type (ints are accepted for floats)."""
    origin = typing.get_origin(annotation)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:  # ``X | None``: TOML has no null, so a value given is an X
            return _coerce(where, value, args[0])
    if origin is typing.Literal:
        if value not in typing.get_args(annotation):
            raise PipelineError(f"{where}: {value!r} is not one of {typing.get_args(annotation)}")
        return value
    base = origin or annotation
    if base is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if base is int and isinstance(value, float) and value.is_integer():
        return int(value)  # 2e5 in TOML is a float
    if base in (int, float) and isinstance(value, bool):
        raise PipelineError(f"{where}: expected a number, got {value!r}")
    if not isinstance(value, base):
        raise PipelineError(f"{where}: expected {base.__name__}, got {value!r}")
    return value


def _build(section: str, cls: type, table: dict, seed: int):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise PipelineError(
            f"[{section}] has unknown keys {unknown} (known: {', '.join(sorted(names))})"
        )
    values = {k: _coerce(f"[{section}].{k}", v, hints[k]) for k, v in table.items()}
    if "seed" in names:
        values.setdefault("seed", seed)
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        raise PipelineError(f"[{section}]: {e}") from None


def _has_box_actions(family_name: str) -> bool:
    family = get_family(family_name)
    env = family.env(family.nominal)
    box = isinstance(env.action_space, gym.spaces.Box)
    env.close()
    return box


def section_config(section: str, overrides: typing.Sequence[str] = (), seed: int = 0):
    """One stage table's config from ``section.key=value`` overrides and the defaults (for
    commands that run outside a pipeline file, e.g. ``pldmm plan``)."""
    cls = {**SECTIONS, **OPTIONAL_SECTIONS}[section]
    table = {}
    for text in overrides:
        where, key, value = parse_override(text)
        if where != section:
            raise PipelineError(f"--set {text!r}: this command takes only [{section}] settings")
        table[key] = value
    return _build(section, cls, table, seed)


def resolve_behavior(cfg: BehaviorConfig, family_name: str) -> BehaviorConfig:
    """Fill in ``algo = "auto"`` and the default hyperparameters of (algo, family)."""
    family = get_family(family_name)
    env = family.env(family.nominal)
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    env.close()
    algo = default_algo(discrete) if cfg.algo == "auto" else cfg.algo
    if algo not in ALGORITHMS:
        raise PipelineError(f"[behavior].algo {algo!r} is not one of auto, {', '.join(ALGORITHMS)}")
    if algo == "dqn" and not discrete:
        raise PipelineError(f"[behavior].algo dqn needs discrete actions; {family_name} has a box")
    hyper = {**default_hyperparams(algo, family_name), **cfg.hyperparams}
    return dataclasses.replace(cfg, algo=algo, hyperparams=hyper)


def check_behavior(cfg: BehaviorConfig, family_name: str) -> None:
    """Build the SB3 agent of a resolved ``cfg`` on the family's nominal env (no training), so
    hyperparameters SB3 refuses fail when the pipeline is read, not after earlier stages ran."""
    try:
        _check_agent(family_name, cfg.algo, json.dumps(cfg.hyperparams, sort_keys=True))
    except ValueError as e:
        raise PipelineError(f"[behavior].{e}") from None


@functools.lru_cache(maxsize=64)
def _check_agent(family_name: str, algo: str, hyperparams: str) -> None:
    family = get_family(family_name)
    env = family.env(family.nominal)
    try:
        check_hyperparams(env, BehaviorConfig(algo=algo, hyperparams=json.loads(hyperparams)))
    finally:
        env.close()


_NUMBER = re.compile(r"[0-9_.eE+-]+")  # the characters of a TOML decimal number


def parse_toml(text: str, where: str) -> dict:
    """A TOML document, or one :class:`PipelineError` line: malformed, nested deeper than
    ``DOCUMENT_DEPTH`` (checked without recursion; a document too deep for the parser itself
    is refused too), or holding an integer too long for Python to convert
    (:mod:`pldmm.lake.limits`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise PipelineError(f"malformed {where}: {e}") from None
    except RecursionError:
        raise PipelineError(
            f"{where} is nested too deeply to parse (the cap is {limit('DOCUMENT_DEPTH')} levels)"
        ) from None
    except ValueError as e:  # tomllib's int(): "Exceeds the limit (4300 digits) ..."
        raise PipelineError(f"malformed {where}: {e}") from None
    try:
        check_depth(doc, where)
    except LimitError as e:
        raise PipelineError(str(e)) from None
    return doc


def parse_override(text: str) -> tuple[str, str, object]:
    """``section.key=value`` -> (section, key, TOML-parsed value; a bare word is a string).

    A number longer than ``NUMBER_CHARS`` characters and a value nested deeper than
    ``DOCUMENT_DEPTH`` are refused (:mod:`pldmm.lake.limits`)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise PipelineError(f"bad --set {text!r}: expected section.key=value")
    lhs, raw = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    shown = text if len(text) <= 60 else text[:57] + "..."
    cap = limit("NUMBER_CHARS")
    for number in _NUMBER.findall(raw):  # the value, or one inside a list or table
        if len(number) > cap and any(c.isdigit() for c in number):
            raise PipelineError(
                f"bad --set {shown!r}: a number of {len(number):,} characters (the cap is {cap}; "
                "raise it with PLDMM_LIMIT_NUMBER_CHARS)"
            )
    try:
        value = parse_toml(f"v = {raw}", f"--set {shown!r}")["v"]
    except PipelineError as e:
        if "malformed" not in str(e):
            raise
        value = raw
    return section, key, value


def builtin_folder() -> Path:
    """The built-in pipeline files: the installed package's data folder ``pldmm/pipelines/``,
    else ``pipelines/`` of the source checkout around the package (an editable install)."""
    import pldmm

    here = Path(pldmm.__file__).resolve().parent
    for folder in (here / "pipelines", here.parent / "pipelines"):
        if (folder / "quickstart.toml").is_file():
            return folder
    raise PipelineError("the built-in pipeline files are missing from this installation")


def find_file(target: str | os.PathLike[str], what: str = "pipeline") -> Path:
    """``target`` as given when it names a file, else the built-in file of that name:
    ``quickstart`` (or ``quickstart.toml``) for a pipeline, ``claims`` for a sweep
    (``sweeps/``). A missing file is one line that lists the built-in names."""
    path = Path(target)
    if path.exists() or any(sep in str(target) for sep in ("/", "\\")):
        return path  # a path as given (``./x.toml`` included), never a built-in name
    folder = builtin_folder() / ("sweeps" if what == "sweep" else "")
    name = path.name if path.suffix == ".toml" else f"{path.name}.toml"
    if (folder / name).is_file():
        return folder / name
    names = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
    raise PipelineError(f"{what} file {str(path)!r} not found (built-in {what}s: {names})")


def named_file(target: str | os.PathLike[str]) -> Path | None:
    """The pipeline or sweep file that ``target`` names (a path, or a built-in pipeline's or
    sweep's name: :func:`find_file`), or None where it names no file (an artifact key)."""
    path = Path(target)
    if path.exists() or str(target).endswith(".toml") or any(s in str(target) for s in "/\\"):
        return path
    for what in ("pipeline", "sweep"):
        try:
            return find_file(target, what)
        except PipelineError:
            continue
    return None


def load_spec(path: str | os.PathLike[str], overrides: typing.Sequence[str] = ()) -> PipelineSpec:
    """Read and check a pipeline file (a path, or a built-in pipeline's name such as
    ``quickstart``: :func:`find_file`); raise :class:`PipelineError` with one clear line."""
    path = find_file(path)
    doc = read_toml_file(path, "pipeline file")
    return spec_from_dict(doc, overrides, default_name=path.stem)


def read_toml_file(path: Path, what: str) -> dict:
    """A pipeline, sweep or base file (``what`` names it in errors), read by the one TOML
    reader (:func:`parse_toml`, its caps included); one :class:`PipelineError` line if not."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise PipelineError(f"{what} {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise PipelineError(f"cannot read {what} {str(path)!r}: {e}") from None
    return parse_toml(text, f"{what} {str(path)!r}")


def spec_from_dict(
    doc: dict, overrides: typing.Sequence[str] = (), default_name: str = "pipeline"
) -> PipelineSpec:
    try:
        check_depth(doc, "the pipeline")
    except LimitError as e:
        raise PipelineError(str(e)) from None
    doc = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    for text in overrides:
        section, key, value = parse_override(text)
        doc.setdefault(section, {})[key] = value
    unknown = sorted(set(doc) - set(SECTIONS) - set(OPTIONAL_SECTIONS) - {"pipeline", "tasks"})
    if unknown:
        known = ", ".join([*SECTIONS, *OPTIONAL_SECTIONS])
        raise PipelineError(f"unknown sections {unknown} (known: pipeline, tasks, {known})")
    for section, table in doc.items():
        if not isinstance(table, dict):
            raise PipelineError(f"{section!r} must be a table ([{section}])")
    head = doc.get("pipeline", {})
    bad = sorted(set(head) - set(PIPELINE_KEYS))
    if bad:
        raise PipelineError(f"[pipeline] has unknown keys {bad} (known: {sorted(PIPELINE_KEYS)})")
    head = {k: _coerce(f"[pipeline].{k}", v, PIPELINE_KEYS[k]) for k, v in head.items()}
    if "preset" in head:  # the paper's settings of one setting, beneath the file's tables
        try:
            preset = setting_preset(head["preset"])
        except KeyError as e:
            raise PipelineError(f"[pipeline].preset: {e.args[0]}") from None
        for section, values in preset.values.items():
            doc[section] = {**values, **doc.get(section, {})}
    if "family" not in head:
        raise PipelineError('[pipeline] must name a family, e.g. family = "cartpole_force"')
    get_family(head["family"])  # raises UnknownFamilyError
    seed = head.get("seed", 0)
    if seed < 0:
        raise PipelineError(f"[pipeline].seed must be >= 0, got {seed}")
    try:  # the kind only: whether this machine has it is checked when a stage runs
        parse_device(head.get("device", "cpu"))
    except DeviceError as e:
        raise PipelineError(f"[pipeline].device {e}") from None
    configs = {s: _build(s, cls, doc.get(s, {}), seed) for s, cls in SECTIONS.items()}
    configs.update(
        {s: _build(s, cls, doc[s], seed) for s, cls in OPTIONAL_SECTIONS.items() if s in doc}
    )
    configs["behavior"] = resolve_behavior(configs["behavior"], head["family"])
    family = get_family(head["family"])
    tasks = None
    if "tasks" in doc:
        if "dataset" in head:
            raise PipelineError(
                "[tasks] cannot be combined with [pipeline].dataset: an imported dataset "
                "brings its own tasks"
            )
        try:
            tasks = task_set(family, doc["tasks"], seed)
        except TaskSetError as e:
            raise PipelineError(str(e)) from None
    # the latent explains what the family's parameters move (§5.1.2)
    configs["model"] = dataclasses.replace(configs["model"], varies=family.varies)
    # the method named by [model] encoder resolves its settings (the oracle's z is the
    # parameter vector; one-hot needs a code per training task)
    setting = task_setting(family, tasks)
    base = configs["model"]
    configs["model"] = resolve_method("model", base.encoder, base, setting)
    baselines = configs.get("baselines")
    if baselines is not None:  # each method resolves its own settings from [model]
        own = base.encoder  # the pipeline's own method
        if own in baselines.methods:
            raise PipelineError(
                f"[baselines] lists {own!r}, the pipeline's own method ([model] encoder)"
            )
        if "dataset" in head and any(get_method(c).own_data for c in baselines.methods):
            raise PipelineError(
                "[baselines] lists a method that collects its own training data; an imported "
                "dataset ([pipeline].dataset) has no env to collect it in"
            )
        configs["baseline_models"] = {
            code: resolve_method("baselines", code, base, own_setting(code, setting))
            for code in baselines.methods
        }
    if (drift := configs.get("drift")) is not None:  # a family that cannot drift: one line
        try:
            drifter_for(family)
        except DriftError as e:
            raise PipelineError(f"[drift]: {e}") from None
        unknown = sorted(set(drift.to) - set(family.params))
        if unknown:
            raise PipelineError(
                f"[drift].to names {unknown[0]!r}, not a parameter of {family.name!r} "
                f"(its parameters: {', '.join(family.params)})"
            )
        length = configs["model"].context_length
        if drift.window and drift.window < length:
            raise PipelineError(
                f"[drift].window {drift.window} is shorter than the encoder's context length "
                f"L = {length} ([model] context_length)"
            )
        if family.varies == "reward":
            raise PipelineError(
                "[drift]: online task inference reads transitions without rewards, and "
                f"{family.name!r} varies its reward"
            )
    if configs["collect"].quality not in QUALITIES:
        raise PipelineError(
            f"[collect].quality {configs['collect'].quality!r} is not one of {sorted(QUALITIES)}"
        )
    collect = configs["collect"]
    if "dataset" not in head and (collect.mode == "replay" or collect.quality != "random"):
        check_behavior(configs["behavior"], head["family"])  # the behavior policy is trained
    ev = configs["evaluate"]
    candidates = ev.candidates or CEMConfig().candidates  # 0: the planner's default
    if _has_box_actions(head["family"]) and ev.mpc_episodes and ev.elites > candidates:
        raise PipelineError(
            f"[evaluate]: CEM needs elites <= candidates, got {ev.elites} > {candidates}"
        )
    no_behavior = (
        "dataset" in head
        or configs["collect"].quality == "random"
        or configs["collect"].mode == "replay"
    )
    if configs["evaluate"].ceiling and family.true_step is None:
        raise PipelineError(
            f"[evaluate].ceiling needs the family's true dynamics; {family.name} exposes no "
            "true_step"
        )
    if configs["evaluate"].behavior_errors and no_behavior:
        raise PipelineError(
            "[evaluate].behavior_errors needs a behavior policy: this pipeline trains on "
            "random, replay or imported data"
        )
    return PipelineSpec(
        name=head.get("name", default_name),
        family=head["family"],
        seed=seed,
        device=head.get("device", "cpu"),
        dataset=head.get("dataset"),
        tasks=tasks,
        tensorboard=head.get("tensorboard"),
        **configs,
    )
