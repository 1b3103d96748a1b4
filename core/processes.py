"""Work in spawned worker processes that fails, instead of waiting forever, when a worker
dies. multiprocessing's `Pool` waits for the result of the item it gave a worker that the
kernel's OOM killer (SIGKILL) or a crash ended, and starts a new worker again and again when
its initializer fails (both seen: PV's stage hung until it was killed); `concurrent.futures`'
process pool breaks instead, which is turned here into one error saying what is left."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool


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
            for future in as_completed(pending):
                pending.discard(future)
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
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
