"""A family defined in a user's own package, found through the `pldmm.families` entry points,
runs a pipeline without any change to our code."""

import sys
import textwrap

from lake.store import Lake
from pipelines.progress import Reporter
from pipelines.runner import run_pipeline
from pipelines.spec import spec_from_dict
from pldmm_offline.families import get_family, load_plugin_families

PLUGIN = """
import torch
from pldmm_offline.families import TaskFamily, register_family
from pldmm_offline.families.cartpole import (
    cartpole_reward, cartpole_termination, make_cartpole,
)


def make_env(gravity_force=10.0):
    return make_cartpole(force=gravity_force, max_episode_steps=50)


register_family(
    TaskFamily(
        name="user_cartpole",
        params=("gravity_force",),
        train_tasks=({"gravity_force": 6.0}, {"gravity_force": 12.0}),
        test_tasks=({"gravity_force": 9.0},),
        train_range={"gravity_force": (6.0, 12.0)},
        make_env=make_env,
        reward_fn=cartpole_reward,
        termination_fn=cartpole_termination,
        max_episode_steps=50,
        nominal={"gravity_force": 10.0},
    )
)
"""


def test_user_family_from_an_entry_point(tmp_path, tiny_doc, monkeypatch):
    (tmp_path / "my_families_demo.py").write_text(PLUGIN)
    dist = tmp_path / "my_families_demo-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-families-demo\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent("""\
            [pldmm.families]
            demo = my_families_demo
            """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "demo" in load_plugin_families()
    family = get_family("user_cartpole")
    assert family.test_tasks[0]["gravity_force"] == 9.0
    tiny_doc["pipeline"]["family"] = "user_cartpole"
    result = run_pipeline(
        spec_from_dict(tiny_doc), Lake(tmp_path / "lake"), reporter=Reporter(False)
    )
    assert [r["param"] for r in result.results] == [9.0]
    sys.modules.pop("my_families_demo", None)
