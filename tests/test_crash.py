"""Crash consistency: ``pldmm run`` SIGKILLed at random moments (a subprocess, nothing mocked).

After every kill the lake verifies clean and lists nothing half-written; the rerun after it
completes; the final results equal those of a run that was never killed (resumed units and
checkpoints reproduce the uninterrupted run)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from test_cli import write_pipeline
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.lake.store import KINDS, MANIFEST

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
KILLS = 6


def _pldmm(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "pldmm.cli.app", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _check_lake(lake: Path) -> None:
    if not lake.exists():  # killed before it made the lake (under load, while importing):
        return  # nothing was written, which is consistent; the rerun makes it
    r = runner.invoke(app, ["lake", "verify", "--lake", str(lake)])
    assert r.exit_code == 0, r.output
    for kind in KINDS:  # every folder named by a key is a complete artifact
        for p in (lake / kind).glob("*") if (lake / kind).is_dir() else []:
            if not p.name.startswith("."):
                assert (p / MANIFEST).is_file(), f"{p} is half-written"
    listed = json.loads(runner.invoke(app, ["lake", "ls", "--lake", str(lake), "--json"]).stdout)
    for row in listed:
        assert (lake / row["kind"] / row["key"] / MANIFEST).is_file()


def test_kills_at_random_moments_leave_a_consistent_lake(tmp_path, tiny_doc):
    tiny_doc["train"].update(steps=40, checkpoint_every=5)
    tiny_doc["evaluate"].update(prediction_repeats=1, mpc_episodes=1, mpc_repeats=1)
    pipe = write_pipeline(tmp_path / "tiny.toml", tiny_doc)
    t0 = time.monotonic()
    ref = _pldmm("run", pipe, "--lake", str(tmp_path / "reference"), "--json", "-q")
    out, err = ref.communicate(timeout=600)
    duration = time.monotonic() - t0
    assert ref.returncode == 0, err
    expected = json.loads(out)["results"]

    lake = tmp_path / "lake"
    rng = np.random.default_rng(0)
    forces = [[], [], ["--force", "train"], [], ["--force", "collect"], ["--force", "adapt"]]
    killed = 0
    for i in range(KILLS):
        run = _pldmm("run", pipe, "--lake", str(lake), "-q", *forces[i % len(forces)])
        delay = rng.uniform(0.2, 1.0) * duration
        try:
            run.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            run.send_signal(signal.SIGKILL)
            run.wait()
            killed += 1
        _check_lake(lake)
        rerun = _pldmm("run", pipe, "--lake", str(lake), "-q", "--json")
        out, err = rerun.communicate(timeout=600)
        assert rerun.returncode == 0, err  # every rerun completes
        assert json.loads(out)["results"] == expected
        _check_lake(lake)
    assert killed >= KILLS // 2, f"only {killed} of {KILLS} runs were still going when killed"
    print(f"crash test: {killed} kills survived of {KILLS} attempted ({duration:.1f} s a run)")
