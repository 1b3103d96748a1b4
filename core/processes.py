"""Work in spawned worker processes that fails, instead of waiting forever, when a worker
dies. multiprocessing's `Pool` waits for the result of the item it gave a worker that the
kernel's OOM killer (SIGKILL) or a crash ended, and starts a new worker again and again when
its initializer fails (both seen: PV's stage hung until it was killed); `concurrent.futures`'
process pool breaks instead, which is turned here into one error saying what is left.

The pool does not break by itself in one case (CPython 3.11, reproduced): a worker that dies
while it sends its result leaves part of a message in the results pipe, and the pool's
manager thread waits for the rest of it for ever (it looks at the pipe before the workers'
deaths). Here a dead worker whose pool has not broken within `DEAD_WORKER_GRACE_S` makes
this process close its own end for writing of that pipe: the workers being dead, nobody can
write to it any more, so the manager's read ends, and the pool breaks as for any death."""

from __future__ import annotations

import logging
import multiprocessing
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

logger = logging.getLogger("core")

POLL_S = 1.0  # how often the workers are looked at while no result comes
DEAD_WORKER_GRACE_S = 3.0  # a dead worker's pool breaks by itself well within this


class WorkerDied(RuntimeError):
    """A worker process ended without its result (killed, or crashed)."""


def unordered_in_processes(work: Callable, items: Iterable, jobs: int,
                           initializer: Callable | None = None, initargs: tuple = (),
                           what: str = "the work", hint: str = "") -> Iterator:
    """`work(item)` of every item, computed in `jobs` spawned processes (each first runs
    `initializer(*initargs)`) and yielded as each finishes. A worker that dies raises
    `WorkerDied` ("`what`: …, `hint`"); on any error or interrupt here the workers are
    terminated, not waited for (a terminated worker's SIGTERM makes glog, in pycolmap, print
    a stack trace; workers that finished end by themselves, quietly)."""
    pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=initializer, initargs=initargs)
    finished = False
    try:
        # each future let go of once its result is yielded: holding them all held every
        # result until the end (PV's renders: 0.4 GB more at the demo's peak)
        pending = {pool.submit(work, item) for item in items}
        total, done = len(pending), 0
        try:
            for future in _as_completed(pool, pending):
                result = future.result()
                done += 1
                del future
                yield result
        except BrokenProcessPool:
            raise WorkerDied(
                f"{what}: a worker process ended abruptly (killed, e.g. for lack of memory, "
                f"or crashed; its error, if it had one, is above) with {total - done} of "
                f"{total} items unfinished" + (f"; {hint}" if hint else "")) from None
        finished = True
    finally:
        if not finished:
            for process in _workers(pool):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


def _as_completed(pool: ProcessPoolExecutor, pending: set) -> Iterator:
    """The futures of `pending` as they finish, each taken out of the set first; a worker
    found dead while the pool has not broken is dealt with by `_end_partial_result`."""
    dead_since = None
    while pending:
        finished, _ = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
        pending -= finished
        while finished:  # one at a time: none held once handed on
            future = finished.pop()
            yield future
            del future
        if not any(process.exitcode is not None for process in _workers(pool)):
            dead_since = None
        elif dead_since is None:
            dead_since = time.monotonic()
        elif time.monotonic() - dead_since > DEAD_WORKER_GRACE_S:
            _end_partial_result(pool)
            dead_since = None


def _workers(pool: ProcessPoolExecutor) -> list:
    return list((getattr(pool, "_processes", None) or {}).values())


def _end_partial_result(pool: ProcessPoolExecutor) -> None:
    """Unblock the pool's manager thread stuck reading a dead worker's half-sent result: the
    living workers terminated (none may write any more), this process's own writing end
    of the results pipe closed, so that the read ends and the pool breaks."""
    logger.debug("a worker died and its pool did not break: closing the results pipe")
    for process in _workers(pool):
        process.terminate()
    queue = getattr(pool, "_result_queue", None)
    writer = getattr(queue, "_writer", None)
    if writer is not None:
        writer.close()
