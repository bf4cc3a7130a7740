"""Sweeps: expansion, the local and Ray executors, killed workers and drivers, bad files."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.executors import LocalExecutor
from pldmm.engine.progress import Reporter
from pldmm.engine.runner import run_pipeline
from pldmm.engine.scheduler import run_sweep
from pldmm.engine.spec import spec_from_dict
from pldmm.engine.sweep import load_sweep, sweep_results, units_of
from pldmm.lake.remote import open_lake

runner = CliRunner()
PLDMM = [sys.executable, "-c", "from pldmm.cli.app import main; main()"]


def write_sweep(folder: Path, base: dict, axes: str = "", extra: str = "", name: str = "t") -> Path:
    """A sweep over the tiny pipeline ``base`` (written beside it as base.toml)."""
    lines = []
    for section, table in base.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    (folder / "base.toml").write_text("\n".join(lines) + "\n")
    path = folder / f"{name}.toml"
    path.write_text(f'[sweep]\nname = "{name}"\nbase = "base.toml"\n{extra}\n{axes}\n')
    return path


GRID = '[axes]\nsetting = ["cartpole_force", "cartpole_length"]\nseed = [0, 1]\n'


def test_expansion_shares_data_across_repeats(tmp_path, tiny_doc):
    sweep = load_sweep(write_sweep(tmp_path, tiny_doc, GRID))
    assert [c.name for c in sweep.cells] == [
        "setting=cartpole_force,seed=0",
        "setting=cartpole_force,seed=1",
        "setting=cartpole_length,seed=0",
        "setting=cartpole_length,seed=1",
    ]
    keys = [c.keys for c in sweep.cells]
    # a repeat reseeds the model side only: one behavior and one collect serve both seeds
    assert keys[0]["collect"].key == keys[1]["collect"].key
    assert keys[0]["behavior"].key == keys[1]["behavior"].key
    assert keys[0]["train"].key != keys[1]["train"].key
    assert keys[0]["collect"].key != keys[2]["collect"].key
    assert sweep.cells[1].spec.train.seed == 1 and sweep.cells[1].spec.collect.seed == 0
    assert len(units_of(sweep)) == 2 * 2 + 4 * 3  # behavior, collect per setting; the rest per cell


def test_local_jobs_equal_cells_one_by_one(tmp_path, tiny_doc):
    # a methods axis too: [baselines] adds train:CODE / adapt:CODE units to a cell
    grid = '[axes]\nseed = [0, 1]\n"baselines.methods" = [[], ["mlp"]]\n'
    sweep = load_sweep(write_sweep(tmp_path, tiny_doc, grid))
    assert any("train:mlp" in c.keys for c in sweep.cells)
    lake = open_lake(tmp_path / "swept")
    ex = LocalExecutor(jobs=2)
    try:
        state = run_sweep(sweep, lake, str(tmp_path / "swept"), ex)
    finally:
        ex.close()
    assert set(state.status.values()) == {"done"}
    swept = {r["cell"]: r for r in sweep_results(sweep, lake)}
    alone = open_lake(tmp_path / "alone")
    # the same torch thread count as the workers: float reductions depend on it
    threads = torch.get_num_threads()
    torch.set_num_threads(ex.threads)
    try:
        for cell in sweep.cells:
            spec = spec_from_dict(copy.deepcopy(cell.doc))
            one = run_pipeline(spec, alone, reporter=Reporter(False))
            assert {s: o.key for s, o in one.stages.items()} == swept[cell.name]["keys"]
            assert one.results == swept[cell.name]["results"]
    finally:
        torch.set_num_threads(threads)
    assert lake.verify() == []


def test_ray_on_s3_gives_the_same_keys(tmp_path, tiny_doc, s3_uri):
    ray = pytest.importorskip("ray", reason="Ray is a dev dependency: make venv installs it")
    uri = s3_uri[0].replace("/team?", "/sweep?")
    path = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0, 1]\n")
    env = {**os.environ, "PLDMM_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    assert not ray.is_initialized()
    res = subprocess.run(
        [
            *PLDMM,
            "sweep",
            "run",
            str(path),
            "--lake",
            uri,
            "--executor",
            "ray",
            "--jobs",
            "2",
            "--json",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(res.stdout)
    sweep = load_sweep(path)
    expected = {c.name: {s: k.key for s, k in c.keys.items()} for c in sweep.cells}
    assert {c["cell"]: c["keys"] for c in doc["cells"]} == expected
    assert all(c["state"] == "done" and c["results"] for c in doc["cells"])


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, exited but not reaped yet, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for(predicate, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("condition not reached")
        time.sleep(0.05)


def _long_train(tmp_path: Path, tiny_doc: dict) -> Path:
    # one cell whose train stage runs long enough (a few seconds) to be killed inside
    return write_sweep(
        tmp_path,
        tiny_doc,
        "[axes]\nseed = [0]\n",
        extra="[base]\ntrain = {steps = 200, batch_size = 32, checkpoint_every = 10}\n",
    )


def test_killed_worker_is_retried_and_the_lake_stays_clean(tmp_path, tiny_doc):
    path, lake_dir = _long_train(tmp_path, tiny_doc), tmp_path / "lake"
    sweep = load_sweep(path)
    train = sweep.cells[0].keys["train"]
    proc = subprocess.Popen(
        [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # kill the worker once the train unit has written its first checkpoint
        work = lake_dir / "_work" / "models" / train.key
        _wait_for(lambda: work.is_dir() and any(work.iterdir()))
        victims = [
            c for c in _children(proc.pid) if "spawn" in Path(f"/proc/{c}/cmdline").read_text()
        ]
        assert victims, "no worker process found"
        for v in victims:
            os.kill(v, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-2000:]
    assert "retry" in stderr
    doc = json.loads(stdout)
    assert doc["cells"][0]["state"] == "done"
    lake = open_lake(lake_dir)
    assert lake.verify() == []
    assert lake.exists("models", train.key)


def test_a_worker_killed_beside_a_busy_one_leaves_the_pool_to_recover(tmp_path, tiny_doc):
    """Two workers, each training a cell; one is killed. The process pool then terminates
    the other (SIGTERM) and joins it: that worker, in a unit, stops it at its next step
    (checkpointed) and ends, so the pool is replaced, both units are retried, resume and the
    sweep finishes (a worker that only requested a stop and went on waiting for work would
    hang the pool's join, and the driver with it)."""
    path = write_sweep(
        tmp_path,
        tiny_doc,
        "[axes]\nseed = [0, 1]\n",
        extra="[base]\ntrain = {steps = 2000, batch_size = 32, checkpoint_every = 10}\n",
    )
    lake_dir = tmp_path / "lake"
    sweep = load_sweep(path)
    trains = [c.keys["train"] for c in sweep.cells]
    proc = subprocess.Popen(
        [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--jobs", "2", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        works = [lake_dir / "_work" / "models" / t.key for t in trains]
        _wait_for(lambda: all(w.is_dir() and any(w.glob("checkpoint*.pt")) for w in works))
        workers = [
            c for c in _children(proc.pid) if "spawn" in Path(f"/proc/{c}/cmdline").read_text()
        ]
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-2000:]
    assert stderr.count("retry") == 2, stderr[-2000:]
    assert {c["state"] for c in json.loads(stdout)["cells"]} == {"done"}
    lake = open_lake(lake_dir)
    assert all(lake.exists(t.kind, t.key) for t in trains) and lake.verify() == []
    assert not any(_alive(w) for w in workers)


def test_killed_driver_rerun_does_only_the_missing_work(tmp_path, tiny_doc):
    path, lake_dir = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n"), tmp_path / "lake"
    sweep = load_sweep(path)
    keys = sweep.cells[0].keys
    proc = subprocess.Popen(
        [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    lake = open_lake(lake_dir)
    try:
        _wait_for(lambda: lake.exists("datasets", keys["collect"].key))
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers
        proc.wait()
    committed = {s for s, k in keys.items() if lake.exists(k.kind, k.key)}
    assert {"behavior", "collect"} <= committed and "evaluate" not in committed
    res = runner.invoke(app, ["sweep", "run", str(path), "--lake", str(lake_dir), "--json", "-q"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["units"]["cached"] == len(committed)
    assert doc["units"]["done"] == len(keys) - len(committed)
    status = runner.invoke(app, ["sweep", "status", str(path), "--lake", str(lake_dir), "--json"])
    assert json.loads(status.stdout)["counts"]["done"] == 1


def _long_training(tmp_path, tiny_doc) -> Path:
    """A one-cell sweep whose training runs for minutes, checkpointing every 10 steps."""
    return write_sweep(
        tmp_path,
        tiny_doc,
        "[axes]\nseed = [0]\n",
        extra="[base]\ntrain = {steps = 100000, batch_size = 32, checkpoint_every = 10}\n",
    )


def test_a_driver_killed_alone_takes_its_workers_with_it_and_status_says_so(tmp_path, tiny_doc):
    """SIGKILL on the driver process only (not its group): its worker stops within seconds
    instead of training on, unseen, for the rest of its unit (it holds no lease after), and
    `sweep status` no longer reports the cell running (the record has no live driver)."""
    path = _long_training(tmp_path, tiny_doc)
    lake_dir = tmp_path / "lake"
    train = load_sweep(path).cells[0].keys["train"]
    proc = subprocess.Popen(
        [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    status = ["sweep", "status", str(path), "--lake", str(lake_dir), "--json"]
    try:
        work = lake_dir / "_work" / "models" / train.key
        _wait_for(lambda: work.is_dir() and any(work.iterdir()))  # training, checkpointed
        workers = [
            c for c in _children(proc.pid) if "spawn" in Path(f"/proc/{c}/cmdline").read_text()
        ]
        assert workers, "no worker process found"
        doc = json.loads(runner.invoke(app, status).stdout)
        assert doc["counts"]["running"] == 1 and doc["last_run"]["alive"] is True
    finally:
        proc.kill()  # the driver alone
        proc.wait()
    _wait_for(lambda: not any(_alive(w) for w in workers), timeout=30)
    lake = open_lake(lake_dir)  # (a zombie's other threads may still hold its files a moment)
    _wait_for(lambda: not lake.leases.is_held("models", train.key), timeout=30)
    assert not lake.exists("models", train.key)
    doc = json.loads(runner.invoke(app, status).stdout)
    assert doc["counts"] == {"done": 0, "running": 0, "stopped": 0, "failed": 0, "pending": 1}
    assert doc["last_run"]["alive"] is False
    assert "no live driver" in doc["cells"][0]["reason"]


def test_a_second_driver_of_one_sweep_on_one_lake_says_so(tmp_path, tiny_doc):
    """Two drivers of one sweep on one lake share its units (each made once, by its lease); the
    second says so on stderr, naming the first, before it starts."""
    path = _long_training(tmp_path, tiny_doc)
    lake_dir = tmp_path / "lake"
    train = load_sweep(path).cells[0].keys["train"]
    run = [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--quiet"]
    first = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    err = tmp_path / "second.err"
    second = None
    try:
        work = lake_dir / "_work" / "models" / train.key
        _wait_for(lambda: work.is_dir() and any(work.iterdir()))  # the first is training
        with err.open("w") as sink:
            second = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=sink)
        _wait_for(lambda: "warning: another driver" in err.read_text())
        assert f"pid {first.pid} on " in err.read_text()
    finally:
        for proc in (second, first):
            if proc is not None:
                proc.kill()
                proc.wait()
    lake = open_lake(lake_dir)
    _wait_for(lambda: not lake.leases.is_held("models", train.key), timeout=30)


def test_plan_and_status_before_running(tmp_path, tiny_doc):
    path = write_sweep(tmp_path, tiny_doc, GRID)
    res = runner.invoke(app, ["sweep", "plan", str(path), "--lake", str(tmp_path / "l"), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["units"] == {
        "total": 16,
        "cached": 0,
        "not_needed": 0,
        "published": 0,
        "missing": 16,
    }
    assert doc["estimated_cpu_seconds"] > 0
    assert all(e["rate_from"] == "default" for c in doc["cells"] for e in c["stages"].values())
    res = runner.invoke(
        app, ["sweep", "status", str(path), "--lake", str(tmp_path / "l"), "--json"]
    )
    assert json.loads(res.stdout)["counts"] == {
        "done": 0,
        "running": 0,
        "stopped": 0,
        "failed": 0,
        "pending": 4,
    }


@pytest.mark.parametrize(
    ("axes", "message"),
    [
        ("[axes]\nwhatever = [1, 2]\n", "unknown axis 'whatever'"),
        ("[axes]\nseed = []\n", "non-empty list"),
        ("", "has no cells"),
        ('[axes]\n"train.nonsense" = [1]\n', "unknown keys ['nonsense']"),
        ('[axes]\nsetting = ["no_such_family"]\n', "no_such_family"),
    ],
)
def test_bad_sweep_files_are_one_line_and_exit_2(tmp_path, tiny_doc, axes, message):
    path = write_sweep(tmp_path, tiny_doc, axes)
    lake_dir = tmp_path / "l"
    res = runner.invoke(app, ["sweep", "run", str(path), "--lake", str(lake_dir)])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not lake_dir.exists() or not any((lake_dir).glob("*/*/_manifest.json"))


def test_the_shipped_sweep_files_expand():
    folder = Path(__file__).resolve().parents[1] / "pipelines" / "sweeps"
    files = sorted(folder.glob("*.toml"))
    assert any(f.stem == "smoke" for f in files)
    for f in files:
        assert load_sweep(f).cells, f


def test_bench_sweep_reports_wall_time_and_the_plan_estimate(tmp_path, tiny_doc):
    path = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n")
    res = runner.invoke(app, ["bench", "sweep", str(path), "--jobs", "1", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    (run,) = doc["runs"]
    assert run["jobs"] == 1 and run["units"] == 5 and run["wall_s"] > 0
    assert run["estimate_cpu_s"] > 0 and run["speedup_vs_first"] == 1.0


def test_a_setting_axis_moves_the_preset_with_the_family(tmp_path, tiny_doc):
    tiny_doc["pipeline"]["preset"] = "cartpole_force"
    sweep = load_sweep(write_sweep(tmp_path, tiny_doc, '[axes]\nsetting = ["cartpole_length"]\n'))
    (cell,) = sweep.cells
    assert cell.doc["pipeline"]["preset"] == "cartpole_length"
    assert cell.spec.family == "cartpole_length"


def test_a_sweep_file_nested_too_deeply_is_one_line(tmp_path):
    from typer.testing import CliRunner

    from pldmm.cli.app import app

    deep = tmp_path / "deep.toml"
    deep.write_text('[sweep]\nname = "deep"\n[axes]\nseed = ' + "[" * 5000 + "]" * 5000 + "\n")
    res = CliRunner().invoke(app, ["sweep", "plan", str(deep)])
    assert res.exit_code == 2
    assert "nested too deeply" in res.output and len(res.output.strip().splitlines()) == 1


def test_workers_take_no_more_threads_than_the_driver_is_given(monkeypatch):
    from pldmm.engine.executors import threads_per_worker

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert threads_per_worker(1, cores=8) == 8 and threads_per_worker(3, cores=8) == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # a background run beside other work
    assert threads_per_worker(1, cores=8) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "16")  # never more than the cores allow
    assert threads_per_worker(2, cores=8) == 4


def test_a_unit_whose_products_are_all_in_the_lake_is_not_remade(tmp_path, tiny_doc):
    """A lake restored from a published one may lack a model whose adapt and evaluate are
    there (its weights left out by the size rule): the sweep counts it as not needed and
    makes nothing; once something made from it is missing again, it is remade."""
    path, lake_dir = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0]\n"), tmp_path / "lake"
    cmd = ["sweep", "run", str(path), "--lake", str(lake_dir), "--json", "-q"]
    assert runner.invoke(app, cmd).exit_code == 0
    keys, lake = load_sweep(path).cells[0].keys, open_lake(lake_dir)
    train = keys["train"]
    shutil.rmtree(lake.path(train.kind, train.key))
    plan_cmd = ["sweep", "plan", str(path), "--lake", str(lake_dir), "--json"]
    plan = json.loads(runner.invoke(app, plan_cmd).stdout)
    assert plan["units"]["not_needed"] == 1 and plan["units"]["missing"] == 0
    assert plan["cells"][0]["stages"]["train"].get("not_needed") is True
    assert plan["estimated_cpu_seconds"] == 0
    doc = json.loads(runner.invoke(app, cmd).stdout)
    assert doc["units"]["not_needed"] == 1 and doc["units"]["done"] == 0
    assert not lake.exists(train.kind, train.key)
    status = runner.invoke(app, ["sweep", "status", str(path), "--lake", str(lake_dir), "--json"])
    assert json.loads(status.stdout)["counts"]["done"] == 1
    # without the evaluate (a product: always needed) the adapt and the model it reads are
    # needed again, and remade as they were
    for stage in ("adapt", "evaluate"):
        k = keys[stage]
        shutil.rmtree(lake.path(k.kind, k.key))
    doc = json.loads(runner.invoke(app, cmd).stdout)
    assert doc["units"]["done"] == 3 and doc["units"]["not_needed"] == 0
    assert all(lake.exists(k.kind, k.key) for k in keys.values())


def test_unit_status_remakes_the_whole_upstream_of_what_is_to_be_made():
    """A stage may read any artifact upstream of its inputs (evaluate reads the model through
    adapt's), so a unit to be made keeps everything above it needed, cached or not."""
    from pldmm.engine.sweep import NOT_NEEDED, PUBLISHED, Unit, unit_status

    def chain(*names):  # a -> b -> c ...: each reads the one before
        return {
            n: Unit("s", n, "models", 0, (names[i - 1],) if i else ()) for i, n in enumerate(names)
        }

    units = chain("data", "model", "adapt", "evaluate")
    # the evaluate is missing: the model it reads through the cached adapt is remade
    got = unit_status(units, cached={"adapt"})
    assert got == {"evaluate": "pending", "adapt": "cached", "model": "pending", "data": "pending"}
    # the evaluate is in the lake: nothing above it is needed
    got = unit_status(units, cached={"evaluate", "adapt"})
    assert got["model"] == got["data"] == NOT_NEEDED
    # the evaluate is held by a published lake: published, and nothing is made
    got = unit_status(units, cached=set(), held={"evaluate"})
    assert got == {
        "evaluate": PUBLISHED,
        "adapt": NOT_NEEDED,
        "model": NOT_NEEDED,
        "data": NOT_NEEDED,
    }


def test_a_unit_another_writer_holds_is_left_to_it_and_taken_up_when_its_lease_frees(
    tmp_path, tiny_doc
):
    """Another writer (this test, standing for a second driver or batch job) holds the lease of
    cell 0's training: the driver trains cell 1 instead of queueing on that lease, finishes
    cell 1, then waits. Once the lease is free with nothing committed (the writer died), the
    driver makes cell 0 itself. So N drivers of one lake share a sweep's units."""
    path = write_sweep(tmp_path, tiny_doc, "[axes]\nseed = [0, 1]\n")
    lake_dir = tmp_path / "lake"
    sweep = load_sweep(path)
    held, other = (c.keys["train"] for c in sweep.cells)
    other_eval = sweep.cells[1].keys["evaluate"]
    lake = open_lake(lake_dir)
    log = tmp_path / "driver.err"
    run = [*PLDMM, "sweep", "run", str(path), "--lake", str(lake_dir), "--jobs", "1"]
    proc = None
    try:
        with lake.leases.hold(held.kind, held.key), log.open("w") as sink:
            proc = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=sink)
            _wait_for(lambda: lake.exists(other_eval.kind, other_eval.key))  # cell 1, whole
            time.sleep(1.0)  # the driver looks again, and leaves the held unit alone
            assert not lake.exists(held.kind, held.key)
            assert not (lake_dir / "_work" / held.kind / held.key).exists()
            assert proc.poll() is None  # waiting for the unit another writer holds
        assert proc.wait(timeout=300) == 0, log.read_text()[-2000:]
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    cell0, cell1 = (c.name for c in sweep.cells)
    assert text.index(f"train started ({cell1}") < text.index(f"train started ({cell0}"), text
    assert all(lake.exists(u.kind, key) for key, u in units_of(sweep).items())
    assert other.key != held.key and lake.verify() == []
