"""Shared fixtures: a tiny CartPole(force) pipeline whose stages take seconds."""

from __future__ import annotations

import contextlib
import copy
import shutil

import pyarrow.fs as pafs
import pytest
from moto.server import ThreadedMotoServer

from pldmm.engine.progress import Bar, Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.spec import spec_from_dict
from pldmm.lake.store import Lake

TINY = {
    "pipeline": {"name": "tiny", "family": "cartpole_force", "seed": 0},
    "behavior": {"timesteps": 300, "eval_episodes": 2},
    "collect": {"quality": "eps20", "train_trajectories": 4, "test_trajectories": 2},
    "model": {
        "latent_dim": 4,
        "decoder_width": 32,
        "encoder_width": 16,
        "encoder_ff_width": 32,
        "encoder_layers": 1,
    },
    "train": {"steps": 20, "batch_size": 32, "checkpoint_every": 10},
    "evaluate": {
        "prediction_repeats": 3,
        "mpc_episodes": 2,
        "mpc_repeats": 2,
        "candidates": 8,
        "horizon": 3,
    },
}

TINY_COMBO = {  # a [combo] table whose stage takes seconds (continuous families)
    "steps": 20,
    "batch_size": 32,
    "hidden": 16,
    "layers": 2,
    "rollout_batch": 16,
    "rollout_every": 10,
    "eval_every": 10,
    "eval_episodes": 1,
}


@pytest.fixture
def tiny_doc() -> dict:
    return copy.deepcopy(TINY)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The tiny pipeline run once into a session-wide lake: (lake, spec, result)."""
    lake = Lake(tmp_path_factory.mktemp("lake") / "lake")
    spec = spec_from_dict(copy.deepcopy(TINY))
    result = run_pipeline(spec, lake, reporter=Reporter(enabled=False))
    return lake, spec, result


class StopAfter(Reporter):
    """Stops a stage after ``after`` units of its progress bar (tasks), like a killed batch job."""

    def __init__(self, after):
        super().__init__(enabled=False)
        self.after = after

    @contextlib.contextmanager
    def bar(self, description, total):
        reporter = self

        class _Bar(Bar):
            done = 0

            def advance(self, n=1):
                self.done += n
                if reporter.after is not None and self.done >= reporter.after:
                    raise KeyboardInterrupt

        yield _Bar()


class TrainBar:
    def __init__(self, reporter):
        self.reporter = reporter

    def advance(self, n=1):
        pass

    def update(self, completed):
        r = self.reporter
        if r.first_update is None:
            r.first_update = completed
        if r.at is not None and completed > r.at:
            raise KeyboardInterrupt  # like a batch job killed mid-training


class InterruptTraining(Reporter):
    """A reporter whose training bar records where training started and can stop it."""

    def __init__(self, at):
        super().__init__(enabled=False)
        self.at, self.first_update = at, None

    @contextlib.contextmanager
    def bar(self, description, total):
        yield TrainBar(self) if description.startswith("train") else Bar()


@pytest.fixture(scope="module")
def s3_uri():
    """A real S3 server (moto) on loopback: (lake URI of s3://lakes/team, its filesystem)."""
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    mp = pytest.MonkeyPatch()
    for k, v in {
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_EC2_METADATA_DISABLED": "true",
    }.items():
        mp.setenv(k, v)
    fs = pafs.S3FileSystem(
        endpoint_override=f"{host}:{port}",
        scheme="http",
        region="us-east-1",
        allow_bucket_creation=True,
    )
    fs.create_dir("lakes")
    yield f"s3://lakes/team?endpoint_override={host}:{port}&scheme=http&region=us-east-1", fs
    mp.undo()
    server.stop()


@pytest.fixture
def lake_copy(tiny_run, tmp_path):
    """A copy of the tiny run's lake that a test may damage: (lake, result)."""
    lake, _, result = tiny_run
    shutil.copytree(lake.root, tmp_path / "lake")
    return Lake(tmp_path / "lake"), result
