"""glibc's malloc, tuned for trustloc's allocations: a few MB freed and allocated again
for every image (SIFT's pyramid, a query's similarity blocks). Where the C library is not
glibc (no `mallopt`), nothing changes.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
from collections.abc import Iterator

# glibc's mallopt parameters
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8
# While images are worked on one after another, blocks under MMAP_THRESHOLD come from the
# heap and up to TRIM_THRESHOLD of freed memory stays at its top for the next image. glibc's
# own thresholds follow the largest block freed and give the heap's top back at twice that:
# a frame localized in the main thread (the live localizer) faulted ~17,000 pages in again
# each time, 60–70 ms of kernel time a frame, and the serial matching ~4,000 a query, 11 ms
# (demo building, 40 frames, 100 queries); with these, 700–2,000 and 240. After such a loop
# (`held`), the free memory is given back and the thresholds are those glibc's own reach at
# most for blocks (32 MB) with a top kept small (8 MB), so that the code after it (the index
# build, the journal's merge) holds no more than before: the serial `localize` of the demo's
# 200 queries peaked at 515 MB against 522 before (with 16 / 64 MB kept after it too: 547).
MMAP_THRESHOLD, TRIM_THRESHOLD = 16 << 20, 64 << 20
AFTER_MMAP_THRESHOLD, AFTER_TRIM_THRESHOLD = 32 << 20, 8 << 20
_HELD = [0]  # loops inside `held` now: only the outermost one's end sets the after-values


@functools.cache  # called for every batch a worker process runs
def _libc():
    try:
        libc = ctypes.CDLL(None)
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def hold_freed_memory() -> None:
    """Fix glibc's thresholds at MMAP_THRESHOLD and TRIM_THRESHOLD for this process (which
    also ends their adapting to the blocks freed). Idempotent."""
    libc = _libc()
    if libc is not None:
        libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)


@contextlib.contextmanager
def held() -> Iterator[None]:
    """`hold_freed_memory` for a stage's loop over its images, and on leaving the heap's
    free memory given back to the system (what the loop held is not kept for the code after
    it, whose peak it would raise)."""
    hold_freed_memory()
    _HELD[0] += 1
    try:
        yield
    finally:
        _HELD[0] -= 1
        libc = _libc()
        if libc is not None and not _HELD[0]:
            libc.malloc_trim(0)
            libc.mallopt(M_MMAP_THRESHOLD, AFTER_MMAP_THRESHOLD)
            libc.mallopt(M_TRIM_THRESHOLD, AFTER_TRIM_THRESHOLD)


def _environment_arena_max() -> int | None:
    value = os.environ.get("MALLOC_ARENA_MAX", "")
    return int(value) if value.isdigit() and int(value) > 0 else None


@contextlib.contextmanager
def one_heap() -> Iterator[None]:
    """Threads started inside allocate from the process's main heap, and what they freed is
    given back to the system on leaving. glibc gives each thread a heap of its own that only
    it reuses, which the process then keeps: the demo building's indexing in two threads
    peaked 140 MB above one thread's that way, and no higher than one thread's with this."""
    libc = _libc()
    if libc is None:
        yield
        return
    libc.mallopt(M_ARENA_MAX, 1)
    try:
        yield
    finally:
        # as before: the environment's limit, or glibc's default on 64 bits
        libc.mallopt(M_ARENA_MAX, _environment_arena_max() or 8 * (os.cpu_count() or 1))
        libc.malloc_trim(0)
