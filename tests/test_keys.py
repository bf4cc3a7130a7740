"""Stage keys cover everything that changes a result: the family's definition (tasks, ranges,
horizon, spaces, the source of its reward) and the device, for built-in and plug-in families."""

import dataclasses
import importlib
import json
import subprocess
import sys
import textwrap

import pytest

from pldmm.engine.cache import OMRL_CODES, plan
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm_offline.families import get_family, register_family

COMPUTED = ("collect", "train", "adapt", "evaluate")  # random data: no behavior stage

PLUGIN = """
import torch
from pldmm_offline.families import TaskFamily, register_family
from pldmm_offline.families.cartpole import cartpole_termination, make_cartpole


def make_env(push=10.0):
    return make_cartpole(force=push, max_episode_steps=HORIZON)


def reward(obs, action, next_obs):
    return REWARD_SCALE * torch.ones(next_obs.shape[:-1], dtype=next_obs.dtype)


HORIZON = 40
REWARD_SCALE = 1.0

register_family(
    TaskFamily(
        name="keys_cartpole",
        params=("push",),
        train_tasks=({"push": 6.0}, {"push": 12.0}),
        test_tasks=({"push": 9.0},),
        train_range={"push": (6.0, 12.0)},
        make_env=make_env,
        reward_fn=reward,
        termination_fn=cartpole_termination,
        max_episode_steps=HORIZON,
        nominal={"push": 10.0},
    ),
    replace=True,
)
"""


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """Define the plug-in family from source in a module of its own; ``plugin(**edits)``
    rewrites that source (``old=new`` text replacements) and re-imports it, as a user who
    edits their family file and reruns would."""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    path = tmp_path / "keys_family_demo.py"

    def load(*edits: tuple[str, str]):
        text = PLUGIN
        for old, new in edits:
            assert old in text
            text = text.replace(old, new)
        path.write_text(text)
        sys.modules.pop("keys_family_demo", None)
        importlib.invalidate_caches()
        importlib.import_module("keys_family_demo")
        return get_family("keys_cartpole")

    yield load
    sys.modules.pop("keys_family_demo", None)


def _doc(tiny_doc, family):
    tiny_doc["pipeline"]["family"] = family
    tiny_doc["collect"]["quality"] = "random"
    tiny_doc["evaluate"] |= {"mpc_episodes": 1, "mpc_repeats": 1, "prediction_repeats": 1}
    return tiny_doc


def _keys(doc):
    return {s: k.key for s, k in plan(spec_from_dict(doc)).items()}


@pytest.mark.parametrize(
    "edit",
    [
        ("REWARD_SCALE * torch.ones", "REWARD_SCALE * 2 * torch.ones"),  # the reward's source
        ('test_tasks=({"push": 9.0},)', 'test_tasks=({"push": 9.5},)'),
        ('train_range={"push": (6.0, 12.0)}', 'train_range={"push": (6.0, 13.0)}'),
        ('train_tasks=({"push": 6.0}, ', 'train_tasks=({"push": 7.0}, '),
        ('nominal={"push": 10.0}', 'nominal={"push": 11.0}'),
        ("HORIZON = 40", "HORIZON = 39"),
    ],
    ids=["reward", "test_tasks", "train_range", "train_tasks", "nominal", "horizon"],
)
def test_editing_a_plugin_family_moves_every_key(plugin, tiny_doc, edit):
    plugin()
    doc = _doc(tiny_doc, "keys_cartpole")
    before = _keys(doc)
    plugin(edit)
    after = _keys(doc)
    for stage in COMPUTED:
        assert after[stage] != before[stage], stage


def test_an_unchanged_family_keeps_its_keys(plugin, tiny_doc):
    plugin()
    doc = _doc(tiny_doc, "keys_cartpole")
    before = _keys(doc)
    plugin()  # re-imported from the same source: a new family object
    assert _keys(doc) == before


def test_edited_reward_misses_the_cache_end_to_end(plugin, tiny_doc, tmp_path):
    """A user edits their family's reward and reruns: no stage may report cached."""
    lake = Lake(tmp_path / "lake")
    plugin()
    doc = _doc(tiny_doc, "keys_cartpole")
    first = run_pipeline(spec_from_dict(doc), lake, reporter=Reporter(False))
    assert not any(o.cached for o in first.stages.values())
    again = run_pipeline(spec_from_dict(doc), lake, reporter=Reporter(False))
    assert all(o.cached for o in again.stages.values())
    plugin(("REWARD_SCALE = 1.0", "REWARD_SCALE = 3.0"))
    edited = run_pipeline(spec_from_dict(doc), lake, reporter=Reporter(False))
    assert not any(o.cached for o in edited.stages.values())


@pytest.mark.filterwarnings("ignore:.*Overriding environment")
def test_builtin_family_edits_move_the_keys(tiny_doc):
    base = _keys(tiny_doc)
    original = get_family("cartpole_force")
    try:
        tests = (*original.test_tasks[:-1], {"force": 19.0})
        register_family(dataclasses.replace(original, test_tasks=tests), replace=True)
        moved = _keys(tiny_doc)
        register_family(dataclasses.replace(original, max_episode_steps=199), replace=True)
        horizon = _keys(tiny_doc)
        register_family(dataclasses.replace(original, version="user-1"), replace=True)
        declared = _keys(tiny_doc)
    finally:
        register_family(original, replace=True)
    assert _keys(tiny_doc) == base
    for keys in (moved, horizon, declared):
        for stage in ("behavior", "collect", "train", "adapt", "evaluate"):
            assert keys[stage] != base[stage], stage


def test_device_is_part_of_the_keys_of_the_stages_it_moves(tiny_doc):
    tiny_doc |= {"oracle": {}, "ppo": {}, "combo": {}} | {code: {} for code in OMRL_CODES}
    tiny_doc["pipeline"]["family"] = "point_robot"  # continuous actions: combo, focal, macaw
    tiny_doc["evaluate"]["elites"] = 4
    cpu = _keys(tiny_doc)
    tiny_doc["pipeline"]["device"] = "cuda"
    cuda = _keys(tiny_doc)  # keys are known before anything runs, on any machine
    assert cuda["behavior"] == cpu["behavior"] and cuda["collect"] == cpu["collect"]
    for stage in ("train", "oracle", "adapt", "evaluate", "ppo", "combo", *OMRL_CODES):
        assert cuda[stage] != cpu[stage], stage
    tiny_doc["pipeline"]["device"] = "cuda:1"  # the index does not change a result
    assert _keys(tiny_doc) == cuda
    # a CPU run's keys of the stages that moved to the device later carry no device
    tiny_doc["pipeline"]["device"] = "cpu"
    inputs = plan(spec_from_dict(tiny_doc))
    assert "device" not in inputs["adapt"].inputs["config"]
    assert inputs["train"].inputs["config"]["device"] == "cpu"


def test_keys_are_the_same_in_a_fresh_process(tiny_doc):
    """The fingerprint hashes nothing process-specific (addresses, hash seeds)."""
    code = textwrap.dedent(f"""
        import json
        from pldmm.engine.cache import plan
        from pldmm.engine.spec import spec_from_dict
        doc = json.loads({json.dumps(json.dumps(tiny_doc))})
        print(json.dumps({{s: k.key for s, k in plan(spec_from_dict(doc)).items()}}))
    """)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert json.loads(out.strip().splitlines()[-1]) == _keys(tiny_doc)


def test_where_tensorboard_writes_is_no_part_of_a_key(tiny_doc):
    """A log setting: ``[pipeline] tensorboard`` moves no key (DESIGN.md's rule for paths)."""
    logged = {**tiny_doc, "pipeline": {**tiny_doc["pipeline"], "tensorboard": "tb"}}
    assert spec_from_dict(logged).tensorboard == "tb"
    assert _keys(logged) == _keys(tiny_doc)
