"""`[tasks]` in a pipeline file: listed and generated task sets replace the family's split."""

import pytest

from pldmm.engine.cache import plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake
from pldmm_offline.families import get_family
from pldmm_offline.families.tasks import TaskSetError, check_task, evenly, sample


def test_listed_tasks_outside_table5_run_end_to_end_with_their_in_range(tmp_path, tiny_doc):
    # Table 5 trains on 5..15 and tests on 3, 7, 10, 13, 18; here: train 6..9, test elsewhere
    tiny_doc["tasks"] = {
        "train": [{"force": 6.0}, {"force": 9.0}],
        "test": [{"force": 4.0}, {"force": 8.0}, {"force": 16.0}],
    }
    spec = spec_from_dict(tiny_doc)
    result = run_pipeline(spec, Lake(tmp_path / "lake"), reporter=Reporter(False))
    rows = result.to_json()["results"]
    assert [r["params"] for r in rows] == [{"force": 4.0}, {"force": 8.0}, {"force": 16.0}]
    # in range means inside the hull of *these* training tasks (6..9), not Table 5's 5..15
    assert [r["in_range"] for r in rows] == [False, True, False]
    lake = Lake(tmp_path / "lake")
    k = plan(spec)["collect"]
    tasks = lake.get(k.kind, k.key).file("tasks.json").read_text()
    assert '"force": 6.0' in tasks and '"force": 5.0' not in tasks


def test_the_task_set_moves_collect_and_every_key_downstream(tiny_doc):
    base = plan(spec_from_dict(tiny_doc))
    tiny_doc["tasks"] = {"test": [{"force": 4.0}]}
    other = plan(spec_from_dict(tiny_doc))
    assert other["behavior"].key == base["behavior"].key  # the nominal policy is the same
    for stage in ("collect", "train", "adapt", "evaluate"):
        assert other[stage].key != base[stage].key


def test_generated_task_sets_give_the_same_keys_on_a_rerun(tiny_doc):
    tiny_doc["tasks"] = {
        "train": {"evenly": 100, "low": 2.0, "high": 20.0},
        "test": {"sample": 20, "seed": 3},
    }
    first, second = spec_from_dict(tiny_doc), spec_from_dict(tiny_doc)
    assert first.tasks == second.tasks
    assert {s: k.key for s, k in plan(first).items()} == {s: k.key for s, k in plan(second).items()}
    train = [t["force"] for t in first.tasks.train]
    assert len(train) == 100 and train[0] == 2.0 and train[-1] == 20.0
    assert train[1] - train[0] == pytest.approx(18.0 / 99)
    assert len(first.tasks.test) == 20
    tiny_doc["tasks"]["test"]["seed"] = 4  # another seed, another set, other keys
    assert plan(spec_from_dict(tiny_doc))["collect"].key != plan(first)["collect"].key


def test_evenly_spaces_every_parameter_of_a_two_parameter_family():
    fam = get_family("halfcheetah_mass")
    tasks = evenly(get_family("point_robot"), 3, {"goal_x": -1.0, "goal_y": 0.0}, {"goal_x": 1.0})
    assert [(t["goal_x"], t["goal_y"]) for t in tasks] == [(-1.0, 0.0), (0.0, 0.25), (1.0, 0.5)]
    assert evenly(fam, 1, 1.0, 2.0) == ({"mass": 1.5},)
    with pytest.raises(TaskSetError, match="give low as a table"):
        evenly(get_family("point_robot"), 3, -1.0, 1.0)


def test_sample_uses_the_family_distribution():
    fam = get_family("cheetah_vel")
    drawn = sample(fam, 50, seed=1)
    assert drawn == sample(fam, 50, seed=1)
    assert all(0.0 <= t["velocity"] <= 3.0 for t in drawn)
    # a family without its own sampler draws uniformly from its training range
    force = [t["force"] for t in sample(get_family("cartpole_force"), 50, seed=1)]
    assert min(force) >= 5.0 and max(force) <= 15.0 and len(set(force)) == 50


@pytest.mark.parametrize(
    ("tasks", "message"),
    [
        ({"test": [{"forse": 4.0}]}, "has no parameter 'forse'"),
        ({"test": [{"force": "strong"}]}, "is not a finite number"),
        ({"test": [{"force": float("nan")}]}, "is not a finite number"),
        ({"test": []}, "is empty"),
        ({"test": {"evenly": 0}}, "positive integer"),
        ({"test": {"evenly": 3, "sample": 3}}, "exactly one of"),
        ({"test": {"evenly": 3, "step": 1}}, "unknown keys"),
        ({"valid": []}, "unknown keys"),
        ({"test": 3.0}, "list of tasks"),
    ],
)
def test_bad_tasks_are_one_clear_line(tiny_doc, tasks, message):
    tiny_doc["tasks"] = tasks
    with pytest.raises(PipelineError, match=message):
        spec_from_dict(tiny_doc)


def test_a_value_the_family_refuses_is_named():
    fam = get_family("halfcheetah_mass")
    with pytest.raises(TaskSetError, match="refuses the task"):
        check_task(fam, {"mass": -1.0})


def test_tasks_and_an_imported_dataset_do_not_mix(tiny_doc):
    tiny_doc["pipeline"]["dataset"] = "0" * 24
    tiny_doc["tasks"] = {"test": [{"force": 4.0}]}
    with pytest.raises(PipelineError, match="brings its own tasks"):
        spec_from_dict(tiny_doc)
