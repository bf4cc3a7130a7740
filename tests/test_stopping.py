"""Stopping on request (pldmm.engine.stopping): a batch job's SIGTERM or a --stop-after
deadline stops a run at its next checkpoint, exit 75, and the same command resumes it."""

import json
import signal
import subprocess
import time

import pytest
import torch
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine import stopping
from pldmm.engine.cache import plan
from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import load_spec
from pldmm.engine.sweep import load_sweep
from pldmm.lake.remote import open_lake
from pldmm_offline.methods.pldmm import PLDMM
from pldmm_offline.training import TrainConfig, Trainer, build_model
from tests.test_model import SMALL, toy_data
from tests.test_sweep import PLDMM as PLDMM_CLI
from tests.test_sweep import _long_training, _wait_for, write_sweep

runner = CliRunner()


@pytest.mark.parametrize(
    ("text", "seconds"), [("2h30m", 9000), ("90m", 5400), ("45s", 45), ("1.5h", 5400), ("60", 60)]
)
def test_durations(text, seconds):
    assert stopping.parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["soon", "2x", "-5", "inf", "1h junk"])
def test_a_bad_duration_is_named(text):
    with pytest.raises(PipelineError, match="--stop-after"):
        stopping.parse_duration(text)


def _trainer(seed=0):
    data = toy_data([-1.0, 1.0], episodes=6, steps=12)
    model = build_model(data, 2, SMALL, seed=seed)
    return Trainer(PLDMM, model, data, TrainConfig(steps=30, batch_size=32, checkpoint_every=100))


def test_a_training_stopped_on_request_checkpoints_and_resumes_to_the_uninterrupted_run():
    """stop() says True after 11 steps: the run saves a checkpoint there (not due by
    checkpoint_every) and returns; a fresh trainer resumed from it ends with the uninterrupted
    run's weights and history, bit for bit."""
    whole = _trainer()
    whole.run(log_every=5)
    saved: list[dict] = []
    first = _trainer()
    history = first.run(
        on_checkpoint=lambda t: saved.append(t.state_dict()),
        log_every=5,
        stop=lambda: first.step >= 11,
    )
    assert first.step == 11 < first.total_steps
    assert [s["step"] for s in saved] == [11]
    assert [r["step"] for r in history] == [5, 10]
    resumed = _trainer()
    resumed.load_state_dict(saved[-1])
    resumed.run(log_every=5)
    assert resumed.history == whole.history
    for k, v in whole.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k


def test_a_deadline_stops_pldmm_run_at_the_training_and_the_rerun_resumes(tmp_path, tiny_doc):
    """The data first, then `pldmm run --stop-after 0s`: no stage starts (exit 75, one line,
    nothing new in the lake). A deadline inside the training: it stops at a checkpoint and
    the rerun resumes from that step."""
    write_sweep(tmp_path, tiny_doc)  # base.toml: the tiny pipeline
    base, lake_dir = str(tmp_path / "base.toml"), str(tmp_path / "lake")
    res = runner.invoke(app, ["run", base, "--lake", lake_dir, "--until", "collect", "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", base, "--lake", lake_dir, "--stop-after", "0s", "-q"])
    assert res.exit_code == stopping.STOPPED_EXIT, res.output
    assert res.stderr.strip().splitlines() == [
        "stopped: [train]: stopped before it started (--stop-after 0s); run the same command "
        "again to resume"
    ]
    k = plan(load_spec(base))["train"]
    assert not open_lake(lake_dir).exists(k.kind, k.key)
    assert not (tmp_path / "lake" / "_work" / k.kind / k.key).exists()  # it never started
    # a deadline that passes inside the training: the train stage's own stop point
    over = ["--set", "train.steps=100000", "--set", "train.checkpoint_every=100000"]
    res = runner.invoke(app, ["train", base, "--lake", lake_dir, *over, "--stop-after", "3s"])
    assert res.exit_code == stopping.STOPPED_EXIT, res.output
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("stopped: train: stopped at step ") and "of 100000" in line
    step = int(line.split("at step ")[1].split()[0])
    assert 0 < step < 100000
    res = runner.invoke(app, ["train", base, "--lake", lake_dir, *over, "--stop-after", "1s"])
    assert res.exit_code == stopping.STOPPED_EXIT
    assert f"resuming from checkpoint at step {step}" in res.stderr
    assert stopping.requested() is None  # the command put things back


def _sigterm_once_training(tmp_path, sweep, work, extra=(), after_s=0.0, wait_s=120.0):
    """``sweep run`` of ``sweep`` on ``tmp_path/lake`` in its own process, SIGTERM to the
    driver alone ``after_s`` after its training wrote its first checkpoint into ``work``:
    (exit code, the driver's stderr)."""
    err = tmp_path / "driver.err"
    cmd = [*PLDMM_CLI, "sweep", "run", str(sweep), "--lake", str(tmp_path / "lake"), "--quiet"]
    with err.open("w") as sink:
        proc = subprocess.Popen([*cmd, *extra], stdout=subprocess.DEVNULL, stderr=sink)
        try:
            _wait_for(lambda: work.is_dir() and any(work.glob("checkpoint*.pt")), timeout=wait_s)
            time.sleep(after_s)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return rc, err.read_text()


def test_sigterm_stops_a_sweep_worker_at_a_checkpoint_and_the_record_says_stopped(
    tmp_path, tiny_doc
):
    """SIGTERM to the driver alone: it passes the signal to its worker, whose training saves
    a checkpoint at its next step and stops; the driver exits 75 with one line, its record
    says the cell stopped, the lease is free and the step is the checkpoint's."""
    path = _long_training(tmp_path, tiny_doc)
    lake_dir = tmp_path / "lake"
    train = load_sweep(path).cells[0].keys["train"]
    work = lake_dir / "_work" / "models" / train.key
    rc, err = _sigterm_once_training(tmp_path, path, work, after_s=0.5)
    assert rc == stopping.STOPPED_EXIT, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("stopped (SIGTERM): 1 units stopped at their checkpoints"), last
    lake = open_lake(lake_dir)
    assert not lake.exists("models", train.key)
    assert not lake.leases.is_held("models", train.key)
    record = lake.read_record("sweep-t")
    assert record is not None, list((lake_dir / "_records").glob("*"))
    assert [c["state"] for c in record["cells"]] == ["stopped"]
    assert record["units"]["stopped"] == 1
    assert "train: stopped at step" in record["cells"][0]["reason"]
    index = json.loads((work / "checkpoint.json").read_text())
    assert (work / index["file"]).stat().st_size == index["bytes"]  # whole, for the next run
    status = runner.invoke(app, ["sweep", "status", str(path), "--lake", str(lake_dir), "--json"])
    doc = json.loads(status.stdout)
    assert doc["counts"]["stopped"] == 1 and doc["last_run"]["alive"] is False
    assert "its checkpoint resumes it" in doc["cells"][0]["reason"]


def test_a_sweep_deadline_reaches_its_workers_and_the_rerun_resumes(tmp_path, tiny_doc):
    """`sweep run --stop-after 25s`: the driver hands its deadline to the unit, whose training
    stops itself there (no signal); exit 75, the record says stopped, and the rerun resumes
    the training from its checkpoint."""
    path = _long_training(tmp_path, tiny_doc)
    lake_dir = str(tmp_path / "lake")
    run = ["sweep", "run", str(path), "--lake", lake_dir]
    res = runner.invoke(app, [*run, "--stop-after", "25s"])
    assert res.exit_code == stopping.STOPPED_EXIT, res.output
    assert (
        res.stderr.strip()
        .splitlines()[-1]
        .startswith(
            "stopped (--stop-after 25s): 1 units stopped at their checkpoints, 1 cells not finished"
        )
    )
    record = open_lake(lake_dir).read_record("sweep-t")
    assert record is not None and record["units"]["stopped"] == 1
    reason = record["cells"][0]["reason"]
    assert "(--stop-after 25s); its checkpoint resumes it" in reason
    step = int(reason.split("at step ")[1].split()[0])
    res = runner.invoke(app, [*run, "--stop-after", "2s"])
    assert res.exit_code == stopping.STOPPED_EXIT, res.output
    reason = open_lake(lake_dir).read_record("sweep-t")["cells"][0]["reason"]
    assert int(reason.split("at step ")[1].split()[0]) > step  # it went on from there


def test_sigterm_to_a_ray_driver_cancels_its_units_and_exits_75(tmp_path, tiny_doc):
    """On Ray a signal cancels the running tasks (Ray interrupts them; each resumes from its
    last periodic save): the driver still ends with exit 75 and a record that says stopped."""
    pytest.importorskip("ray", reason="Ray is a dev dependency: make venv installs it")
    path = _long_training(tmp_path, tiny_doc)
    train = load_sweep(path).cells[0].keys["train"]
    work = tmp_path / "lake" / "_work" / "models" / train.key
    rc, err = _sigterm_once_training(
        tmp_path, path, work, ["--executor", "ray", "--jobs", "1"], wait_s=300
    )
    assert rc == stopping.STOPPED_EXIT, err[-2000:]
    assert "stopped (SIGTERM): 1 units stopped" in err
    record = open_lake(tmp_path / "lake").read_record("sweep-t")
    assert [c["state"] for c in record["cells"]] == ["stopped"]
    assert "cancelled on request" in record["cells"][0]["reason"]


def test_evaluate_stops_before_its_first_missing_unit(tmp_path, tiny_doc):
    """A stage command with a deadline already passed: evaluate stops at its first unit of
    work that is not on its shelf (exit 75, nothing committed); without one it runs."""
    write_sweep(tmp_path, tiny_doc)
    base, lake_dir = str(tmp_path / "base.toml"), str(tmp_path / "lake")
    res = runner.invoke(app, ["run", base, "--lake", lake_dir, "--until", "adapt", "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["evaluate", base, "--lake", lake_dir, "--stop-after", "0", "-q"])
    assert res.exit_code == stopping.STOPPED_EXIT, res.output
    assert "stopped: evaluate: " in res.stderr and "stopped before it started" in res.stderr
    k = plan(load_spec(base))["evaluate"]
    assert not open_lake(lake_dir).exists(k.kind, k.key)
    res = runner.invoke(app, ["evaluate", base, "--lake", lake_dir, "-q"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["cached"] is False
