"""The scheduler of a sweep: its missing units run on an executor as their inputs are made, a
failure blocks what reads it, a stop request (pldmm.engine.stopping) ends it at the units' stop
points (the sweep file's cells and units are :mod:`pldmm.engine.sweep`'s)."""

from __future__ import annotations

import time
from collections.abc import Callable

from pldmm.engine.executors import MAX_ATTEMPTS, Executor, UnitTask
from pldmm.engine.sweep import Sweep, SweepState, Unit, unit_status, units_of

ELSEWHERE_POLL_S = 2.0  # how often a driver with nothing of its own to run looks again


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".strip()


def run_sweep(
    sweep: Sweep,
    lake,
    lake_uri: str,
    executor: Executor,
    on_event: Callable[[str, Unit, SweepState], None] | None = None,
    published=None,
) -> SweepState:
    """Run every missing unit of ``sweep`` on ``executor``; return the final state.

    Units whose artifact is committed count as ``cached``; those that nothing left to make
    reads count as ``not needed``, or ``published`` when the published lake ``published``
    holds them (:func:`unit_status`); a failed unit marks everything downstream of it
    ``blocked`` and the rest of the sweep goes on. A ready unit whose lease another writer
    holds (a second driver of the lake, another batch job) is left to it: this driver takes the
    next ready unit instead, and counts the other's ``cached`` once it is committed (so N
    drivers of one sweep on one lake share its work rather than queue on one unit's lease; a
    unit whose writer died, its lease free again, is taken up here). Once a stop is requested
    (:mod:`pldmm.engine.stopping`: a signal or the deadline, here or in a worker) no unit
    starts; the running ones are asked to stop (a signal is passed on; a deadline the workers
    keep) and end ``stopped``, their saved state kept for the next run.
    """
    from pldmm.engine import stopping
    from pldmm.engine.provenance import current_command

    command = current_command()
    units = units_of(sweep)
    state = SweepState(units)
    cached = {key for key, u in units.items() if lake.exists(u.kind, key)}
    held = {key for key, u in units.items() if published and published.exists(u.kind, key)}
    for key, s in unit_status(units, cached, held).items():
        if s != "pending":
            state.status[key] = s
    for key, u in units.items():
        if u.imported and key not in state.status:
            state.status[key] = "failed"
            state.reasons[key] = f"imported dataset {key} is not in the lake"
    running: dict[object, str] = {}
    attempts: dict[str, int] = {}

    def ready(u: Unit) -> bool:  # (a unit that runs has no "not needed" upstream)
        return all(state.status.get(d) in ("done", "cached") for d in u.deps)

    def block_downstream() -> None:
        changed = True
        while changed:
            changed = False
            for key, u in units.items():
                if key in state.status:
                    continue
                if any(state.status.get(d) in ("failed", "blocked") for d in u.deps):
                    state.status[key] = "blocked"
                    bad = next(d for d in u.deps if state.status.get(d) in ("failed", "blocked"))
                    state.reasons[key] = state.reasons.get(bad, f"upstream {bad} failed")
                    changed = True

    block_downstream()
    passed_on = False  # a signal's request, passed on to the running units
    while True:
        halted = stopping.requested() is not None
        if halted and stopping.signalled() and not passed_on:
            executor.stop(list(running))
            passed_on = True
        elsewhere = False  # a ready unit another writer holds the lease of
        for key, u in units.items():  # submit what is ready, up to the executor's slots
            if len(running) >= executor.slots or halted:
                break
            if key in state.status or not ready(u):
                continue
            if lake.exists(u.kind, key):  # another driver of the lake made it meanwhile
                state.status[key] = "cached"
                if on_event:
                    on_event("cached", u, state)
                continue
            if lake.leases.is_held(u.kind, key):  # another driver makes it now: take another
                elsewhere = True
                continue
            task = UnitTask(
                sweep.cells[u.cell].doc,
                u.stage,
                key,
                lake_uri,
                executor.threads,
                command,
                stopping.deadline(),
                stopping.deadline_text(),
            )
            running[executor.submit(task)] = key
            state.status[key] = "running"
            if on_event:
                on_event("start", u, state)
        if not running:
            if elsewhere and not halted:  # only units another driver makes: wait for them
                time.sleep(ELSEWHERE_POLL_S)
                continue
            break
        for handle, outcome in executor.wait(list(running)):
            key = running.pop(handle)
            lost = isinstance(outcome, BaseException) and executor.retryable(outcome)
            if lost and stopping.requested() is not None:  # its worker ended on the request
                outcome = stopping.Stopped(
                    f"{units[key].stage}: its worker ended on the stop request; it resumes "
                    "from its last save"
                )
            elif lost:
                attempts[key] = attempts.get(key, 1) + 1
                if attempts[key] <= MAX_ATTEMPTS:
                    del state.status[key]  # submitted again by the next round
                    if on_event:
                        on_event("retry", units[key], state)
                    continue
            if isinstance(outcome, stopping.Stopped):  # saved what it did; the next run resumes
                state.status[key] = "stopped"
                state.reasons[key] = str(outcome)
                if stopping.requested() is None:  # the driver's own deadline names it first
                    stopping.request(f"unit {units[key].stage} stopped")  # a worker's signal
            elif isinstance(outcome, BaseException):
                state.status[key] = "failed"
                state.reasons[key] = f"{units[key].stage}: {one_line(outcome)}"
            else:
                state.status[key] = "cached" if outcome["cached"] else "done"
                state.seconds[key] = outcome["seconds"]
            if on_event:
                on_event(state.status[key], units[key], state)
        block_downstream()
    return state
