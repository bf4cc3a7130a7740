"""Stopping a long run at its next checkpoint, on request: the signal a batch scheduler sends
before it kills a job (SIGTERM; SIGUSR1, which SLURM's ``--signal`` can send early), or a
deadline (``pldmm run`` / ``pldmm sweep run --stop-after``).

A request is honoured at *stop points*, where a stage can save what it has done:

* every step of a model's training (``train``, ``oracle``, the baselines' ``train:<method>``),
  which saves its checkpoint there (:meth:`~pldmm_offline.training.Trainer.run`);
* every meta-training step of the offline meta-RL policies (FOCAL, MACAW, MerPO), which save
  theirs where they are resumable;
* every lockstep round of COMBO's test tasks (:func:`~pldmm_offline.combo.train_combos`);
* every unit of work a stage shelves (a PPO run, an evaluate unit), before it starts;
* every stage of ``pldmm run`` and every unit of a sweep, before it starts.

The stage then raises :class:`Stopped`: nothing is committed for its key, its checkpoint and
finished units stay in the lake's scratch space, and the same command run again resumes from
them (a training resumed from its checkpoint gives the uninterrupted run's weights, draw for
draw). Between stop points a stage runs on; the other stages (data collection, adaptation)
take minutes. A second signal ends the process at once, as a kill would: what the last
checkpoint saved is what resumes.

The process exits with :data:`STOPPED_EXIT` (75, ``EX_TEMPFAIL`` of sysexits: try again
later), which a batch script can requeue on; the method layer knows nothing of this module
(its loops take a ``stop`` callable).
"""

from __future__ import annotations

import contextlib
import math
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator

from pldmm.engine.errors import PipelineError

STOPPED_EXIT = 75  # EX_TEMPFAIL: the work is fine and resumes; run the command again
SIGNALS = ("SIGTERM", "SIGUSR1")  # SIGINT (Ctrl-C) keeps Python's KeyboardInterrupt


class Stopped(Exception):
    """A stage (or a run) stopped on request at a stop point; rerunning resumes it."""


class _Request:
    """This process's request: a reason once asked, and a deadline (wall clock, epoch s)."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self.deadline: float | None = None
        self.deadline_text = ""
        self.signals = 0  # received so far


_request = _Request()


def request(reason: str) -> None:
    """Ask the running work to stop at its next stop point (the first reason is kept)."""
    if _request.reason is None:
        _request.reason = reason


def set_deadline(at: float | None, text: str = "") -> None:
    """Stop at the first stop point at or after ``at`` (seconds since the epoch: one clock for
    a driver and its workers), ``text`` naming it in the messages; ``None`` clears it."""
    _request.deadline, _request.deadline_text = at, text


def deadline() -> float | None:
    return _request.deadline


def deadline_text() -> str:
    return _request.deadline_text


def reset() -> None:
    """No request and no deadline (each command starts and ends so)."""
    _request.reason, _request.deadline, _request.deadline_text = None, None, ""
    _request.signals = 0


def requested() -> str | None:
    """Why the work should stop now, or ``None``."""
    if _request.reason is None and _request.deadline is not None:
        if time.time() >= _request.deadline:
            _request.reason = _request.deadline_text or "the deadline passed"
    return _request.reason


def stop_now() -> bool:
    """:func:`requested` as the ``stop`` callable of the method layer's loops."""
    return requested() is not None


def check(where: str) -> None:
    """Raise :class:`Stopped` at this stop point if a stop was requested."""
    if (why := requested()) is not None:
        raise Stopped(f"{where}: stopped before it started ({why})")


_DURATION = re.compile(r"(\d+(?:\.\d+)?)\s*(h|m|s)")


def parse_duration(text: str) -> float:
    """``"2h30m"``, ``"90m"``, ``"45s"``, ``"1.5h"`` or plain seconds -> seconds; a
    :class:`~pldmm.engine.errors.PipelineError` names what it cannot read."""
    s = text.strip().lower()
    try:
        seconds = float(s)
    except ValueError:
        parts = _DURATION.findall(s)
        if not parts or _DURATION.sub("", s).strip():
            raise PipelineError(
                f"--stop-after {text!r}: not a duration (e.g. 2h30m, 90m, 45s, 3600)"
            ) from None
        seconds = sum(float(n) * {"h": 3600, "m": 60, "s": 1}[u] for n, u in parts)
    if not math.isfinite(seconds) or seconds < 0:
        raise PipelineError(f"--stop-after {text!r}: a duration is finite and not negative")
    return seconds


def signalled() -> bool:
    """Whether a signal asked for the stop (a sweep driver passes those on to its workers;
    a deadline its workers keep themselves)."""
    return _request.signals > 0


def _command_handler(signum: int, _frame: object) -> None:
    """A command's (a driver's): the first signal requests a stop, the second ends it."""
    _request.signals += 1
    if _request.signals > 1:
        signal.signal(signum, signal.SIG_DFL)  # the second signal: as a kill would
        signal.raise_signal(signum)
    request(signal.Signals(signum).name)


def _worker_handler(signum: int, _frame: object) -> None:
    """A local sweep worker's: any number of signals is one request (the scheduler's copy and
    its driver's may both come). A worker never ends itself on a signal: it ends with its
    driver (:func:`pldmm.engine.executors._exit_with`), or with its pool's queues. A pool one
    of whose workers died terminates the others (SIGTERM) and joins them: a busy one stops
    its unit at the next stop point, and each then finds its queue closed and ends
    (``tests/test_sweep.py``, a worker killed beside a busy one)."""
    _request.signals += 1
    request(signal.Signals(signum).name)


def _install(handler: Callable[[int, object], None]) -> dict[int, object]:
    """``handler`` for :data:`SIGNALS`, in the main thread only (elsewhere Python refuses
    handlers); the previous handlers."""
    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for name in SIGNALS:
            if (sig := getattr(signal, name, None)) is not None:
                previous[sig] = signal.signal(sig, handler)
    return previous


def install_in_worker() -> None:
    """SIGTERM and SIGUSR1 stop a local sweep worker's unit at its next stop point, for the
    process's life (:func:`_worker_handler`)."""
    _install(_worker_handler)


@contextlib.contextmanager
def on_request(stop_after: str | None = None) -> Iterator[None]:
    """Within the block (a command), SIGTERM and SIGUSR1 request a stop, a second one ends
    the process at once, and ``stop_after`` (a duration) sets the deadline; the previous
    handlers are put back after it. Outside the main thread (the Python API run in a thread)
    only the deadline applies."""
    reset()
    if stop_after is not None:
        set_deadline(time.time() + parse_duration(stop_after), f"--stop-after {stop_after}")
    previous = _install(_command_handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        reset()
