"""A family defined in a user's own package, found through the `pldmm.families` entry points,
runs a pipeline without any change to our code."""

import dataclasses
import re
import sys
import textwrap

import pytest

from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm_offline.families import FamilyError, PluginError, get_family, load_plugin_families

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


# ----- families that fail early and clearly -------------------------------------------------


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"train_tasks": ({"force": 5.0, "mass": 1.0},)}, "train_tasks[0] has keys"),
        ({"test_tasks": ()}, "test_tasks is empty"),
        ({"nominal": {}}, "nominal must give every parameter"),
        ({"train_range": {"force": (5.0, 15.0), "mass": (1, 2)}}, "train_range must give"),
        ({"train_range": {"force": (15.0, 5.0)}}, "low 15.0 above high 5.0"),
        ({"reward_fn": None}, "reward_fn must be callable"),
        ({"varies": "reward"}, "needs a callable task_reward_fn"),
        ({"max_episode_steps": 0}, "max_episode_steps must be >= 1"),
    ],
)
def test_a_bad_family_fails_where_it_is_defined(change, message):
    good = get_family("cartpole_force")
    with pytest.raises(
        FamilyError, match=rf"family 'cartpole_force' is badly defined: .*{re.escape(message)}"
    ):
        dataclasses.replace(good, **change)


BROKEN_IMPORT = "import a_module_that_does_not_exist_anywhere\n"
BAD_FAMILY = PLUGIN.replace(
    'train_tasks=({"gravity_force": 6.0}, {"gravity_force": 12.0})',
    'train_tasks=({"gravity": 6.0},)',
).replace('name="user_cartpole"', 'name="user_cartpole_bad"')


def install_plugin(tmp_path, monkeypatch, module, source):
    (tmp_path / f"{module}.py").write_text(source)
    dist = tmp_path / f"{module}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[pldmm.families]\n{module} = {module}\n")
    monkeypatch.syspath_prepend(str(tmp_path))


def test_a_plugin_that_fails_to_import_is_skipped_in_one_line(tmp_path, monkeypatch, capsys):
    install_plugin(tmp_path, monkeypatch, "broken_plugin_demo", BROKEN_IMPORT)
    lines = []
    assert "broken_plugin_demo" not in load_plugin_families(on_skip=lines.append)
    assert len(lines) == 1 and "'broken_plugin_demo'" in lines[0] and "skipped" in lines[0]
    assert "ModuleNotFoundError" in lines[0]
    from pldmm.cli.app import main

    monkeypatch.setattr(sys, "argv", ["pldmm", "families", "--json"])
    with pytest.raises(SystemExit) as done:
        main()
    assert done.value.code in (0, None)
    out = capsys.readouterr()
    assert "cartpole_force" in out.out  # the built-in families still work
    assert out.err.count("skipped") == 1


def test_a_plugin_with_a_bad_family_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    install_plugin(tmp_path, monkeypatch, "bad_family_demo", BAD_FAMILY)
    with pytest.raises(PluginError, match="plug-in 'bad_family_demo'.*user_cartpole_bad"):
        load_plugin_families()
    sys.modules.pop("bad_family_demo", None)
    from pldmm.cli.app import main

    monkeypatch.setattr(sys, "argv", ["pldmm", "families"])
    with pytest.raises(SystemExit) as done:
        main()
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad_family_demo" in err[0] and "train_tasks[0] has keys" in err[0]
    sys.modules.pop("bad_family_demo", None)


def test_the_two_parameter_worked_example_of_docs_families_runs(tmp_path, monkeypatch):
    from pathlib import Path

    import gymnasium as gym

    text = (Path(__file__).resolve().parents[1] / "docs" / "families.md").read_text()
    section = text[text.index("## Defining your own family") : text.index("### Making")]
    module, check = re.findall(r"```python\n(.*?)```", section, re.S)[:2]
    package = tmp_path / "my_families"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "pendulum.py").write_text(module)
    monkeypatch.syspath_prepend(str(tmp_path))
    exec(compile(check, "docs/families.md", "exec"), {})  # reward and termination agree
    fam = get_family("pendulum_gravity_mass")
    assert fam.params == ("g", "m") and not fam.in_range({"g": 11.0, "m": 1.6})
    env = gym.make("my_families.pendulum:my_families/PendulumGravityMass-v0", g=9.0, m=1.1)
    assert env.unwrapped.m == 1.1 and env.unwrapped.g == 9.0
    spec = spec_from_dict(
        {
            "pipeline": {"family": "pendulum_gravity_mass"},
            "tasks": {"test": {"evenly": 3, "low": {"g": 6.0, "m": 0.5}, "high": {"g": 14.0}}},
        }
    )
    assert [(t["g"], t["m"]) for t in spec.tasks.test] == [(6.0, 0.5), (10.0, 0.75), (14.0, 1.0)]
    with pytest.raises(Exception, match="refuses the task"):
        spec_from_dict(
            {"pipeline": {"family": "pendulum_gravity_mass"}, "tasks": {"test": [{"m": 0.0}]}}
        )
    sys.modules.pop("my_families.pendulum", None)
    sys.modules.pop("my_families", None)
