"""Where a sweep's units of work run: the :class:`Executor` protocol, worker processes on this
machine (:class:`LocalExecutor`) and a Ray cluster (:class:`RayExecutor`); each worker runs
:func:`run_unit` with its torch threads capped (:func:`threads_per_worker`)."""

from __future__ import annotations

import copy
import os
import time
import typing
from dataclasses import dataclass

from pldmm.engine.errors import PipelineError
from pldmm.engine.spec import (
    spec_from_dict,
)


@dataclass(frozen=True)
class UnitTask:
    """What a worker needs to run one unit: plain data, picklable for processes and Ray."""

    doc: dict
    stage: str
    key: str
    lake: str
    threads: int
    command: str = ""  # the driver's command line, for each artifact's provenance
    deadline: float | None = None  # the driver's stop deadline (epoch s), pldmm.engine.stopping
    deadline_text: str = ""


def run_unit(task: UnitTask) -> dict:
    """Run one stage of one cell in this process (a worker); return its outcome.

    Imports the heavy modules here, so that the driver stays light and a worker pays them once.
    """
    import torch

    from pldmm.engine import stopping
    from pldmm.engine.progress import Reporter
    from pldmm.engine.provenance import set_command
    from pldmm.lake.remote import open_lake
    from pldmm.stages import make_context, run_stage

    torch.set_num_threads(task.threads)
    set_command(task.command or None)
    spec = spec_from_dict(copy.deepcopy(task.doc))
    ctx = make_context(open_lake(task.lake), spec, Reporter(enabled=False))
    if ctx.keys[task.stage].key != task.key:  # the driver and the worker must agree
        raise PipelineError(
            f"{task.stage}: the worker computes key {ctx.keys[task.stage].key}, the driver "
            f"{task.key} (different code or library versions on the worker?)"
        )
    t0 = time.perf_counter()
    stopping.set_deadline(task.deadline, task.deadline_text)  # a signal's request is kept
    o = run_stage(ctx, task.stage)
    return {"stage": o.stage, "key": o.key, "cached": o.cached, "seconds": time.perf_counter() - t0}


class Executor(typing.Protocol):
    """Runs :class:`UnitTask`s somewhere; the scheduler never waits on more than it submitted.

    ``submit`` returns a handle; ``wait`` blocks until a submitted handle is done or
    :data:`WAIT_POLL_S` pass, and returns ``(handle, outcome dict | exception)`` pairs for the
    finished ones (none after a poll: the driver then looks at its stop request); ``stop``
    asks the units of ``handles`` to stop at their next stop point
    (:mod:`pldmm.engine.stopping`), each then finishing with a :class:`Stopped` outcome.
    """

    slots: int
    threads: int

    def submit(self, task: UnitTask) -> object: ...

    def wait(self, handles: list) -> list[tuple[object, dict | BaseException]]: ...

    def stop(self, handles: list) -> None: ...

    def retryable(self, error: BaseException) -> bool: ...

    def close(self) -> None: ...


def threads_per_worker(jobs: int, cores: int | None = None) -> int:
    """Torch threads per worker so that ``jobs`` × threads ≤ cores (at least 1), and no more
    than the driver's ``OMP_NUM_THREADS`` where it is set (``OMP_NUM_THREADS=1 pldmm sweep
    run ...``: a background run that leaves the other cores to other work)."""
    cores = cores or os.cpu_count() or 1
    threads = max(1, cores // max(1, jobs))
    try:
        cap = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        cap = 0
    return min(threads, cap) if cap > 0 else threads


PARENT_POLL_S = 1.0  # how often a local worker checks that its driver is alive
WAIT_POLL_S = 1.0  # how often a waiting driver looks at its stop request


def _init_worker(threads: int, parent: int) -> None:
    from pldmm.engine import stopping

    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    stopping.install_in_worker()  # SIGTERM in a unit: stop it at its next stop point
    _exit_with(parent)


def _exit_with(parent: int) -> None:
    """End this worker process as soon as the driver ``parent`` that spawned it is gone.

    A driver killed outright (SIGKILL, a batch job's kill of one process) cannot shut its
    pool down, and a spawned worker would go on with its unit for hours, holding the key's
    lease, unseen by ``sweep status`` and beside the next driver. So a thread watches the
    parent (its pid no longer this process's parent: reparented) and exits at once, as a
    kill would: the unit's stage resumes from its checkpoint or units on the next run, and
    the OS drops its leases (flocks). Polling rather than Linux's parent-death signal, so it
    holds on every platform the pool runs on."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="pldmm-driver-watch", daemon=True).start()


class LocalExecutor:
    """``jobs`` worker processes on this machine (spawned, so no state leaks from the driver)."""

    def __init__(self, jobs: int = 1) -> None:
        import concurrent.futures as cf
        import multiprocessing as mp

        if jobs < 1:
            raise PipelineError(f"--jobs must be >= 1, got {jobs}")
        self.slots, self.threads = jobs, threads_per_worker(jobs)
        self._cf, self._mp = cf, mp
        self._pool = self._new_pool()

    def _new_pool(self):
        return self._cf.ProcessPoolExecutor(
            self.slots,
            mp_context=self._mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.threads, os.getpid()),
        )

    def submit(self, task: UnitTask):
        return self._pool.submit(run_unit, task)

    def wait(self, handles: list):
        from concurrent.futures.process import BrokenProcessPool

        done, _ = self._cf.wait(handles, WAIT_POLL_S, return_when=self._cf.FIRST_COMPLETED)
        out = []
        for f in done:
            try:
                out.append((f, f.result()))
            except BaseException as e:  # noqa: BLE001  (a worker's failure is data here)
                out.append((f, e))
        if any(isinstance(e, BrokenProcessPool) for _, e in out):
            # a worker died (killed, out of memory): every unit in flight is lost with the
            # pool; a fresh pool reruns them and each stage resumes from its own state
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
        return out

    def retryable(self, error: BaseException) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        return isinstance(error, BrokenProcessPool)

    def stop(self, handles: list) -> None:
        """SIGTERM to every worker process: each stops its unit at the next stop point. (The
        pool's processes are its private ``_processes``; a worker that has just exited is
        skipped.)"""
        import signal

        for process in list(getattr(self._pool, "_processes", {}).values()):
            try:
                os.kill(process.pid, signal.SIGTERM)
            except (ProcessLookupError, AttributeError, TypeError):
                pass

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)


class RayExecutor:
    """Ray tasks on an existing cluster (``address``) or on a local one started here.

    A unit is a Ray task with ``num_cpus = threads``; a worker that dies (killed, node lost) is
    retried by Ray (``max_retries``); an exception raised by the stage is not retried (it would
    fail again) and is reported as the unit's failure. Workers must see the lake: a local
    folder only on one machine, object storage (``s3://…``) on a cluster.
    """

    def __init__(
        self, address: str | None = None, jobs: int | None = None, max_retries: int = 3
    ) -> None:
        try:
            import ray
        except ImportError:
            raise PipelineError(
                "--executor ray needs Ray: pip install 'pldmm-offline[ray]'"
            ) from None
        self._ray = ray
        if not ray.is_initialized():
            kwargs: dict = {"include_dashboard": False, "log_to_driver": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = jobs or os.cpu_count() or 1
            # the worker processes import this project the way the driver does
            kwargs["runtime_env"] = {"env_vars": _worker_env()}
            ray.init(**kwargs)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = jobs or cpus
        self.threads = threads_per_worker(self.slots, cpus)
        self._remote = ray.remote(run_unit).options(
            num_cpus=self.threads, max_retries=max_retries, retry_exceptions=False
        )
        self._started_here = not address

    def submit(self, task: UnitTask):
        return self._remote.remote(task)

    def retryable(self, error: BaseException) -> bool:
        return False  # Ray has already retried a lost worker max_retries times

    def wait(self, handles: list):
        from pldmm.engine.stopping import Stopped

        ready, _ = self._ray.wait(handles, num_returns=1, timeout=WAIT_POLL_S)
        out: list[tuple[object, dict | BaseException]] = []
        for ref in ready:
            try:
                out.append((ref, self._ray.get(ref)))
            except self._ray.exceptions.TaskCancelledError:  # stop(): it resumes from its state
                out.append((ref, Stopped("cancelled on request; resumes from its last save")))
            except BaseException as e:  # noqa: BLE001
                cause = getattr(e, "cause", None)
                out.append((ref, cause if isinstance(cause, BaseException) else e))
        return out

    def stop(self, handles: list) -> None:
        """Cancels the tasks (Ray interrupts them; no stop point is waited for): each unit
        resumes from what it last saved, its periodic checkpoint or finished units. A deadline
        (``--stop-after``) is kept by the workers themselves, at their stop points."""
        for ref in handles:
            self._ray.cancel(ref)

    def close(self) -> None:
        if self._started_here:
            self._ray.shutdown()


def _worker_env() -> dict[str, str]:
    env = {"OMP_NUM_THREADS": "1"}
    for name in (
        "PYTHONPATH",
        "PLDMM_CACHE",
        "AWS_ACCESS_KEY_ID",
        "AWS_SECRET_ACCESS_KEY",
        "AWS_DEFAULT_REGION",
        "AWS_EC2_METADATA_DISABLED",
    ):
        if name in os.environ:
            env[name] = os.environ[name]
    return env


MAX_ATTEMPTS = 3  # runs of one unit whose worker died before the sweep gives up on it


def make_executor(name: str, jobs: int | None, address: str | None) -> Executor:
    if name == "local":
        return LocalExecutor(jobs or 1)
    if name == "ray":
        return RayExecutor(address, jobs)
    raise PipelineError(f"unknown executor {name!r} (known: local, ray)")
