"""The Python API: docs/api.md's examples run as written; the personalized env passes the
checkers of gymnasium and SB3 (inside the examples) and keeps the cache of the CLI."""

import re
import shutil
from pathlib import Path

import gymnasium as gym
import pandas as pd
import pytest

import pldmm
from pldmm.engine.errors import PipelineError

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"```python\n(.*?)```", re.S)


def test_docs_api_examples_run(tmp_path, monkeypatch):
    blocks = BLOCK.findall((ROOT / "docs" / "api.md").read_text())
    assert len(blocks) >= 5
    (tmp_path / "pipelines").mkdir()
    shutil.copy(ROOT / "pipelines" / "cartpole_force_api_demo.toml", tmp_path / "pipelines")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"docs/api.md block {i + 1}", "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"docs/api.md block {i + 1} fails: {e!r}") from e
    table = namespace["table"]
    assert isinstance(table, pd.DataFrame)
    assert table["force"].tolist() == [6.0, 20.0]
    assert table["in_range"].tolist() == [True, False]  # the training hull is 4..16
    assert isinstance(namespace["env"], gym.Env)
    assert namespace["other"].key != namespace["outcome"].key
    # the CLI sees the same artifacts: every stage of the pipeline is cached
    again = pldmm.run("pipelines/cartpole_force_api_demo.toml", namespace["lake"])
    assert all(o.cached for o in again.stages.values())


def test_a_missing_task_is_one_clear_error(tmp_path, monkeypatch):
    (tmp_path / "pipelines").mkdir()
    shutil.copy(ROOT / "pipelines" / "cartpole_force_api_demo.toml", tmp_path / "pipelines")
    monkeypatch.chdir(tmp_path)
    lake = pldmm.open_lake("lake")
    pldmm.run("pipelines/cartpole_force_api_demo.toml", lake, overrides=["evaluate.mpc_episodes=0"])
    with pytest.raises(PipelineError, match="no test task"):
        pldmm.personalized_env(lake, "pipelines/cartpole_force_api_demo.toml", task={"force": 7.0})
    with pytest.raises(PipelineError, match="name the test task"):
        pldmm.personalized_env(lake, "pipelines/cartpole_force_api_demo.toml")
