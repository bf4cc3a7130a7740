"""What a pipeline's missing stages will cost, from what this lake has already measured.

Every committed artifact records its stage's wall and CPU seconds in its manifest (``timing``).
A stage's cost is modelled as ``work × seconds-per-work``, where *work* is a proxy that grows
linearly with the stage's budget (:func:`work_of`: environment steps for behavior and collect,
gradient steps × the method's multiply-accumulates per step for training (:func:`step_macs`:
its networks, batch, context length, contexts, ensemble size, future steps), model rows
planned for evaluate, …) and *seconds-per-work* is
learned from the lake per stage, and per method for training (:func:`rate_key`): the median
over committed artifacts of the same key and family, else of the same key, else
:data:`DEFAULT_RATES`, measured on the
reference machine (2 cores, CPU torch), in CPU seconds of one thread (a manifest's
``cpu_seconds``, else its wall ``seconds``; scaled to the planning machine by the speed probe
where the unit recorded one, :func:`seconds_here`). A ``partial`` timing (a stage resumed from its
scratch state, or fed by shelved units) is not a whole stage's and teaches no rate; artifacts
from before that flag existed carry none, so a resumed one among them can still mislead (the
CartPole paper run's train artifact holds 354 s for its last 20k of 2e5 steps). An estimate
is a forecast, not a promise: it is only as good as the artifacts it learned from, and says
which it used.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass

from pldmm.engine.cache import OMRL_CODES
from pldmm.engine.spec import ModelStage, PipelineSpec
from pldmm_offline.families import get_family
from pldmm_offline.model import weight_macs

# CPU seconds (one thread) per unit of work on the reference machine (2 cores, torch 2.13 CPU),
# used only while the lake holds no timed artifact of the stage. Each is derived from a
# measurement recorded in docs/results.md ("The cost of the paper in advance", where the
# command is named; `OMP_NUM_THREADS=1 pldmm bench ... --json`, CPU seconds of the process):
DEFAULT_RATES = {
    "behavior": 2.1e-3,  # SB3 per env step: DQN 120k steps in 253 s (bench behavior)
    "collect": 1.2e-4,  # per env step: 8193 collect steps/s (bench collect, HalfCheetah)
    # training, per multiply-accumulate of a step's forward pass (step_macs): PLDMM's steps
    # on CartPole(force) and HalfCheetah(mass) at Table 7's models, 1.9e-10 (0.0240 s a step
    # of 1.26e8 MACs) and 1.55e-10 (0.0429 s, 2.76e8; `bench methods`, session 10); the
    # oracle's on HalfCheetah, 2737 s for 2e5 steps of 6.6e7
    "train": 1.7e-10,
    "oracle": 2.1e-10,
    "adapt": 0.3,  # per test task
    # per member row × decoder depth × width² (evaluate_parts): CEM 0.76 CPU-s per action
    # (halfcheetah_mass, 150k member rows × 4 × 200²: 3.2e-11) and random shooting 0.77
    # (cartpole_force, 250k × 2 × 200²: 3.8e-11), `bench plan --setting S`
    "evaluate": 3.5e-11,
    "ppo": 5.5e-4,  # per PPO timestep in the model: 1823 steps per CPU-s (bench ppo, HalfCheetah)
    # per gradient step with its share of the rollouts: 8.1 updates per CPU-s and a 50k-state
    # rollout round every 1000 updates (~10 CPU-s; bench combo, HalfCheetah)
    "combo": 0.13,
    # per step × training task × batch row: 2.0 and 1.65 steps per CPU-s on Cheetah-Vel's 20
    # tasks × 256 rows (bench omrl --method focal|macaw)
    "focal": 9.8e-5,
    "macaw": 1.2e-4,
    # MerPO, per RAC step × training task × batch row, with its share of the model rollouts
    # (merpo_work prices its other parts in this unit): 7.9 CPU-s a step on Cheetah-Vel's 20
    # tasks × 256 rows on session 12's machine (`bench omrl --method merpo --steps 20`), which
    # ran FOCAL's and MACAW's steps 1.9-2.4× slower than session 8's, divided by 2.15. (It was
    # 1.0e-3 from `--steps 5`, whose first step holds a rollout round of 100,000 start states)
    "merpo": 7.2e-4,
    # the baselines, per MAC as "train": their CPU-s per step at batch 256 on CartPole(force)
    # over their step_macs there (CaDM: E networks × batch × its M = 10 future steps through
    # two 4 × 200 MLPs, 6.5e8 MACs Vanilla, 3.3e9 PE-TS; PerSim 7.9e6, elementwise-heavy),
    # from `pldmm bench methods pipelines/claims/cartpole_force.toml --set
    # 'baselines.methods=[...]'` (docs/benchmarks.md, "The methods' training steps side by
    # side"); HalfCheetah(mass)'s are within 15 % (PerSim's 45 % lower)
    "train:vanilla_cadm": 0.0855 / 6.49e8,
    "train:pets_cadm": 0.425 / 3.26e9,
    "train:persim": 0.0033 / 7.88e6,
    "train:persim_m": 0.0035 / 7.88e6,
}
_SPACES: dict[str, tuple[int, int, bool]] = {}
_STEP_MACS: dict[tuple[str, str, str, str], float] = {}


def _spaces(family: str) -> tuple[int, int, bool]:
    """(S, A, discrete) of a family's nominal env: A is the number of actions if discrete."""
    if family not in _SPACES:
        fam = get_family(family)
        env = fam.env(fam.nominal)
        space, obs_shape = env.action_space, env.observation_space.shape or (0,)
        discrete = hasattr(space, "n")
        action_dim = int(getattr(space, "n", 0)) if discrete else int((space.shape or (0,))[0])
        _SPACES[family] = (int(obs_shape[0]), action_dim, discrete)
        env.close()
    return _SPACES[family]


def _continuous(family: str) -> bool:
    """Whether a family plans with CEM (its iterations multiply the planning cost)."""
    return not _spaces(family)[2]


def step_macs(run: ModelStage, family: str) -> float:
    """The method's multiply-accumulates per training step (``TaskInference.step_macs``) on an
    empty model of the run's configuration for the family's spaces; for a plug-in method
    without that hook, every weight of its model once per batch row."""
    config = run.model.to_dict()
    train = dataclasses.replace(run.train, seed=0, steps=1)  # seeds share one count
    key = (run.method.code, family, repr(sorted(config.items())), repr(train))
    if key not in _STEP_MACS:
        obs_dim, action_dim, discrete = _spaces(family)
        model = run.method.restore(obs_dim, action_dim, discrete, config)
        cost = getattr(run.method, "step_macs", None)
        macs = cost(model, run.train) if cost is not None else None
        _STEP_MACS[key] = float(run.train.batch_size * weight_macs(model) if macs is None else macs)
    return _STEP_MACS[key]


def _tasks(spec: PipelineSpec) -> tuple[int, int]:
    """Training and test tasks: the pipeline's [tasks] table, else the family's split."""
    if spec.tasks is not None:
        return len(spec.tasks.train), len(spec.tasks.test)
    fam = get_family(spec.family)
    return len(fam.train_tasks), len(fam.test_tasks)


def work_of(stage: str, spec: PipelineSpec) -> float:
    """A budget proxy that a stage's run time is roughly proportional to."""
    fam = get_family(spec.family)
    n_train, n_test = _tasks(spec)
    base = _base(stage)  # train:CODE, adapt:CODE, collect:CODE of [baselines]
    if stage == "behavior":
        return float(spec.behavior.timesteps)
    if base == "collect":
        c = spec.collect
        steps = float(n_train * c.train_trajectories + n_test * c.test_trajectories) * (
            fam.max_episode_steps
        )
        if c.mode == "replay":  # a policy trained per task first, at the behavior stage's cost
            ppo = (n_train + n_test) * spec.behavior.timesteps
            steps += ppo * DEFAULT_RATES["behavior"] / DEFAULT_RATES["collect"]
        return steps
    if base in ("train", "oracle"):
        run = spec.model_stage(stage)
        steps = run.method.steps(run.train)  # the supervised encoder's Eq. 3 steps included
        return steps * step_macs(run, spec.family)
    if base == "adapt":
        return float(n_test)
    if stage == "evaluate":
        return sum(evaluate_parts(spec).values())
    if stage == "ppo" and spec.ppo is not None:
        return float(n_test * spec.ppo.repeats * spec.ppo.timesteps)
    if stage == "combo" and spec.combo is not None:
        return float(n_test * spec.combo.steps) * _policy_size("combo", spec.combo)
    if stage == "merpo" and spec.merpo is not None:
        return merpo_work(spec.merpo, n_train, n_test)
    if stage in OMRL_CODES and getattr(spec, stage) is not None:
        cfg = getattr(spec, stage)  # a step draws a batch from every training task
        return float(cfg.steps * n_train * cfg.batch_size) * _policy_size(stage, cfg)
    return 0.0


# the policy networks' width² × depth at which the rates of combo, focal, macaw and merpo were
# measured (their defaults: 256 wide, 3 layers), and per stage the share of a step's cost at
# that size that does not scale with it (sampling, the optimizer, Python, MerPO's model
# rollouts): fitted between the defaults and the claims protocol's 64 × 2, measured side by
# side on Point-Robot's shapes (session 12; docs/benchmarks.md, "The policy stages at two
# sizes")
POLICY_SIZE = 256 * 256 * 3
FIXED_SHARES = {"combo": 0.062, "focal": 0.040, "macaw": 0.21, "merpo": 0.057}


def _policy_size(stage: str, cfg) -> float:
    """A policy stage's cost per step relative to its default networks': its fixed share plus
    the rest scaled by width² × depth. The defaults give 1 (their rates unchanged)."""
    share = FIXED_SHARES[stage]
    return share + (1 - share) * cfg.hidden * cfg.hidden * cfg.layers / POLICY_SIZE


# MerPO's meta-model step in its rate's unit (one training task's batch row through a RAC step,
# with its share of the rollouts, at the default networks), at the model's defaults (5 members,
# 200 × 3, 256 rows per task and member) on 20 training tasks: about 1.1 CPU-s a model step
# (the pretraining of `bench omrl --setting point_robot --method merpo` at 20 and 60 steps)
# over 7.3 CPU-s a RAC step of 20 × 256 rows, on one machine in one session (session 12)
MERPO_MODEL_STEP = 775.0
_MERPO_MODEL = 20 * 256 * 5 * 200 * 200 * 3


def merpo_work(cfg, n_train: int, n_test: int) -> float:
    """MerPO's run in its rate's unit: the RAC steps of meta-training (``steps``, each on every
    training task), the test-time RAC of every curve point (``adapt_steps`` on each test task,
    at step 0, every ``eval_every`` steps and the end), both scaled by the policy networks'
    size, and the meta-model's pretraining (``model_steps``), scaled by the model's size and not
    by the policy's. Left out, a few per cent at the claims protocol's sizes: behaviour cloning
    (a fiftieth of a model step) and the latents' inference."""
    points = 1 + cfg.steps // cfg.eval_every + bool(cfg.steps % cfg.eval_every)
    rac_rows = cfg.batch_size * (cfg.steps * n_train + points * n_test * cfg.adapt_steps)
    model = n_train * cfg.model_batch * cfg.members * cfg.model_hidden**2 * cfg.model_layers
    return rac_rows * _policy_size("merpo", cfg) + cfg.model_steps * MERPO_MODEL_STEP * (
        model / _MERPO_MODEL
    )


def evaluate_parts(spec: PipelineSpec) -> dict[str, float]:
    """``evaluate``'s work by what it evaluates, in model rows (one member's prediction for
    one row) times the decoder's depth × width² (a row's matmul FLOPs, up to a constant):
    §5.3's open-loop rollouts of every model it scores (``prediction_error``) and §5.4's
    planning of each model that plans: PLDMM (``mpc``, K members), the oracle
    (``mpc:oracle``, one member), each ``[baselines]`` method (``mpc:CODE``, counted at K
    members and PLDMM's decoder: their networks vary) and the ceiling (``ceiling``, the true
    dynamics: counted as one member, an upper bound, since it runs no network). A planned
    action costs candidates × horizon (× iterations for CEM) rows per member, every episode
    running to its limit."""
    fam = get_family(spec.family)
    _, n_test = _tasks(spec)
    e, k = spec.evaluate, spec.collect.test_trajectories
    horizon = e.max_episode_steps or fam.max_episode_steps
    codes = spec.baseline_codes() if spec.baselines is not None else []
    oracle = spec.oracle is not None
    scored = k * (1 + len(codes)) + oracle  # members rolled out open-loop per step
    size = spec.model.decoder_depth * spec.model.decoder_width**2
    parts = {"prediction_error": float(n_test * e.prediction_repeats * horizon * scored * size)}
    if e.mpc_episodes:
        cem = _continuous(spec.family)  # CEM's iterations; random shooting has none
        candidates = e.candidates or (200 if cem else 1000)  # 0: the planner's default
        lookahead = e.horizon or (30 if cem else 50)
        per_action = candidates * lookahead * (max(1, e.iterations) if cem else 1)
        per_member = float(n_test * e.mpc_episodes * e.mpc_repeats * horizon * per_action * size)
        parts["mpc"] = per_member * k
        if spec.oracle is not None and spec.oracle.mpc:
            parts["mpc:oracle"] = per_member
        if spec.baselines is not None and spec.baselines.mpc:
            parts |= {f"mpc:{code}": per_member * k for code in codes}
        if e.ceiling:
            parts["ceiling"] = per_member
    return parts


METHODS = {  # the stage (or evaluate's part) -> the method whose cost it is
    "behavior": "data",
    "collect": "data",
    "train": "PLDMM train",
    "adapt": "PLDMM train",
    "oracle": "oracle",
    "mpc:oracle": "oracle",
    "prediction_error": "§5.3",
    "mpc": "MPC (§5.4)",
    "ceiling": "MPC (§5.4)",
    "ppo": "PPO",
    "combo": "COMBO",
    "focal": "FOCAL/MACAW",
    "macaw": "FOCAL/MACAW",
    "merpo": "MerPO",
}


def method_of(part: str) -> str:
    """The method column of a stage or an evaluate part: ``train:CODE``, ``adapt:CODE`` and
    ``mpc:CODE`` of a [baselines] method are "baselines", ``collect:CODE`` is "data"."""
    if part in METHODS:
        return METHODS[part]
    base = _base(part)
    return "data" if base == "collect" else "baselines"


def cost_by_method(plan: dict, group_out: tuple[str, ...] = ("seed",)) -> list[dict]:
    """A ``sweep plan`` document's missing CPU seconds summed per method, for each group of
    cells that differ only in the axes ``group_out`` (the seeds: one paper-budget run is
    every seed of a setting and data quality). A unit shared by several cells is counted once
    (behavior and collect serve all seeds); evaluate is split over its parts in proportion
    to their work (:func:`evaluate_parts`, ``parts`` of the plan's evaluate entries)."""
    groups: dict[str, dict] = {}
    seen: set[str] = set()
    for cell in plan["cells"]:
        values = {k: v for k, v in cell["values"].items() if k not in group_out}
        name = ",".join(f"{k}={v}" for k, v in values.items()) or plan["sweep"]
        row = groups.setdefault(name, {"group": name, "values": values, "cpu_s": {}})
        for stage, entry in cell["stages"].items():
            if "estimate_s" not in entry or entry["key"] in seen:
                continue
            seen.add(entry["key"])
            shares = entry.get("parts") or {stage: 1.0}
            total = sum(shares.values()) or 1.0
            for part, work in shares.items():
                method = method_of(part)
                row["cpu_s"][method] = (
                    row["cpu_s"].get(method, 0.0) + entry["estimate_s"] * work / total
                )
    return list(groups.values())


def _base(stage: str) -> str:
    return stage.partition(":")[0]


def rate_key(stage: str, spec: PipelineSpec) -> str:
    """What a rate is learned and looked up for: a model stage's method (``train:CODE``,
    ``[model] encoder`` for ``train``: their seconds per MAC differ up to 4×, PerSim's small
    matrices and elementwise products the slowest, `pldmm bench methods`), else the stage's
    base (``adapt:CODE`` costs as ``adapt``)."""
    base = _base(stage)
    if base == "train":
        return f"train:{spec.model_stage(stage).method.code}"
    return base


@dataclass(frozen=True)
class Estimate:
    stage: str
    seconds: float
    source: str  # "lake:<family>" | "lake" | "default": where the rate came from


def recorded_seconds(manifest: dict) -> float | None:
    """What a committed unit's manifest says it took: its CPU seconds where it has them (a
    loaded machine stretches wall time), else its wall seconds; None where it says nothing
    usable (a manifest is untrusted input)."""
    timing = manifest.get("timing")
    if not isinstance(timing, dict):
        return None
    seconds = timing.get("cpu_seconds") or timing.get("seconds")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
        return None
    return float(seconds) if math.isfinite(seconds) and seconds >= 0 else None


def seconds_here(seconds: float, timing: dict, probe: float | None) -> float:
    """A unit's recorded ``seconds`` as this machine would take them: scaled by ``probe``
    (this machine's :func:`~pldmm.engine.provenance.speed_probe` now) over the probe its stage
    recorded (``timing["probe_cpu_s"]``); unscaled where either is missing or not a positive
    finite number (a manifest is untrusted input; units from before the probe existed, and
    stages too short to take it, carry none)."""
    then = timing.get("probe_cpu_s")
    usable = [p for p in (probe, then) if isinstance(p, (int, float)) and not isinstance(p, bool)]
    if len(usable) < 2 or not all(math.isfinite(p) and p > 0 for p in usable):
        return seconds
    return seconds * float(usable[0]) / float(usable[1])


class RateBook:
    """Seconds per unit of work, learned from the timings in a lake's manifests."""

    def __init__(
        self,
        samples: list[tuple[str, str, float]],
        spent: tuple[float, int, int] = (0.0, 0, 0),
        whole: list[tuple[str, str, float, float]] | None = None,
    ) -> None:
        # (rate_key, family, seconds per work)
        self.samples = samples
        # what the committed units took: (CPU seconds, units timed, of them resumed ones, whose
        # time is only the part after their resume)
        self.spent = spent
        # the whole units the samples came from, in their order: (rate_key, family, seconds,
        # work), for the backtest
        self.whole = whole or []
        self.probe: float | None = None  # the speed probe the seconds were scaled to, if any

    @classmethod
    def from_lake(
        cls,
        lake,
        units: dict[str, tuple[str, str, PipelineSpec]],
        published=None,
        probe: float | None = None,
    ) -> RateBook:
        """Rates from the committed artifacts of ``units`` (key -> (stage, kind, spec)) that
        carry a timing (artifacts of other pipelines have no spec to size their work by).

        ``published``: a published lake read for the units the working lake lacks, so that a
        restored lake still counts the time of artifacts whose payload was not published
        (``--lean``, the size rule): their manifests travel even where their files do not.
        ``probe``: this machine's speed probe; each unit's seconds are scaled to this machine
        by it (:func:`seconds_here`) before they teach a rate (the spent time stays as
        recorded)."""
        samples, whole, spent, timed, resumed = [], [], 0.0, 0, 0
        for key, (stage, kind, spec) in units.items():
            source = lake if lake.exists(kind, key) else published
            if source is None or not source.exists(kind, key):
                continue
            manifest = source.get(kind, key).manifest
            timing = manifest.get("timing") or {}
            seconds = recorded_seconds(manifest)
            if seconds is not None:
                spent, timed = spent + seconds, timed + 1
                resumed += bool(timing.get("partial"))
            if timing.get("partial"):  # resumed, or fed by shelved units: not the whole work
                continue
            work = work_of(stage, spec)
            if seconds and work > 0:
                here = seconds_here(seconds, timing, probe)
                samples.append((rate_key(stage, spec), spec.family, here / work))
                whole.append((rate_key(stage, spec), spec.family, here, work))
        book = cls(samples, (spent, timed, resumed), whole)
        book.probe = probe
        return book

    def backtest(self) -> list[dict]:
        """How well the plan forecasts what it learned from: each whole unit priced by the
        rates of all the others (leave one out) against what it took, per rate key and family
        (``predicted_s`` and ``recorded_s`` summed over its units; ``ratio_range``: the lowest
        and highest of a unit's recorded / predicted, since sums over units of equal work agree
        by symmetry whatever the spread; ``defaults``: how many of them had no other unit to
        learn from, the first of their kind, priced by :data:`DEFAULT_RATES` or the fallbacks
        of :meth:`rate`)."""
        groups: dict[tuple[str, str], dict] = {}
        for i, (key, family, seconds, work) in enumerate(self.whole):
            others = RateBook(self.samples[:i] + self.samples[i + 1 :])
            rate, source = others.rate(key, family)
            g = groups.setdefault(
                (key, family),
                {"rate_key": key, "family": family, "units": 0, "defaults": 0},
            )
            g["units"] += 1
            g["defaults"] += source == "default"
            g["predicted_s"] = g.get("predicted_s", 0.0) + rate * work
            g["recorded_s"] = g.get("recorded_s", 0.0) + seconds
            g.setdefault("ratios", []).append(seconds / (rate * work) if rate > 0 else math.inf)
        return [
            {
                **{k: v for k, v in g.items() if k != "ratios"},
                "predicted_s": round(g["predicted_s"], 1),
                "recorded_s": round(g["recorded_s"], 1),
                "ratio_range": [round(min(g["ratios"]), 3), round(max(g["ratios"]), 3)],
            }
            for _, g in sorted(groups.items())
        ]

    def rate(self, key: str, family: str) -> tuple[float, str]:
        """Seconds per work of ``key`` (:func:`rate_key`): the median of the lake's samples of
        it in ``family``, else in any family, else its default. A model stage's method with no
        rate of its own (PLDMM's ablations, a plug-in) then takes the median of every such
        method's samples (PLDMM's runs dominate them)."""
        found = self._median({key}, family)
        if found is None and key in DEFAULT_RATES:
            return DEFAULT_RATES[key], "default"
        if found is None and _base(key) == "train":
            alike = {s for s, _, _ in self.samples if _base(s) == "train"} - set(DEFAULT_RATES)
            found = self._median(alike, family)
        return found or (DEFAULT_RATES.get(_base(key), 0.0), "default")

    def learned(self) -> list[dict]:
        """What the lake taught, per rate key and family: how many whole units, and the
        median, lowest and highest seconds per work among them (a wide spread says the work
        proxy misses something the stage's cost depends on)."""
        groups: dict[tuple[str, str], list[float]] = {}
        for key, family, rate in self.samples:
            groups.setdefault((key, family), []).append(rate)
        return [
            {
                "rate_key": key,
                "family": family,
                "units": len(rates),
                "median": statistics.median(rates),
                "min": min(rates),
                "max": max(rates),
            }
            for (key, family), rates in sorted(groups.items())
        ]

    def _median(self, keys: set[str], family: str) -> tuple[float, str] | None:
        same = [r for s, f, r in self.samples if s in keys and f == family]
        if same:
            return statistics.median(same), f"lake:{family}"
        any_family = [r for s, _, r in self.samples if s in keys]
        return (statistics.median(any_family), "lake") if any_family else None

    def estimate(self, stage: str, spec: PipelineSpec) -> Estimate:
        rate, source = self.rate(rate_key(stage, spec), spec.family)
        return Estimate(stage, rate * work_of(stage, spec), source)
