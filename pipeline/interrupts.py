"""SIGINT and SIGTERM during a command: raised in the main thread as KeyboardInterrupt and
`Terminated`, so the command answers with one line and exit 130 or 143 (`pipeline.cli`), and
never lost or mangled on the way. Every cache is an atomic shard, so the rerun resumes.

Python runs a signal's handler in the main thread between two bytecodes, wherever that thread
is. Two places cannot take the exception: a finalizer (`__del__`, a weakref callback, which
h5py's object registry runs all the time), where Python prints it and drops it, so the run
went on to its end; and h5py's Python callbacks under HDF5's C code (its attribute
iteration), where it came out as a SystemError and a traceback. A signal that finds the main
thread there is sent to it again a moment later, until it arrives where it can be raised.
"""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Iterator

HANDLED = (signal.SIGINT, signal.SIGTERM)
RESEND_AFTER_S = 0.01


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt is for SIGINT."""


def exception_of(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated()


def signum_of(exc: BaseException) -> int | None:
    if isinstance(exc, KeyboardInterrupt):
        return signal.SIGINT
    return signal.SIGTERM if isinstance(exc, Terminated) else None


# the name of the thread that sends a signal again; it only waits on its queue, holding no
# lock a forked child could need (`pipeline.synthetic.generate.can_fork`)
RESEND_THREAD = "resend-signal"


class _Answering:
    """One command's signals: those received, and a thread that sends one again to the main
    thread (a thread started beforehand: starting one inside a handler could wait forever on
    a lock of `threading` that the interrupted main thread holds)."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self.running = True
        self._main = threading.main_thread().ident
        self._to_resend: queue.SimpleQueue = queue.SimpleQueue()  # put() is reentrant
        self._thread = threading.Thread(target=self._resend, name=RESEND_THREAD, daemon=True)
        self._thread.start()

    def resend(self, signum: int) -> None:
        self._to_resend.put(signum)

    def _resend(self) -> None:
        while (signum := self._to_resend.get()) is not None:
            time.sleep(RESEND_AFTER_S)
            if self.running:
                signal.pthread_kill(self._main, signum)

    def stop(self) -> None:
        """After this no signal is sent again; one already sent is handled (and ignored)
        while this waits for the thread."""
        self.running = False
        self._to_resend.put(None)
        self._thread.join()


_ANSWERING: _Answering | None = None  # the command running in this process


def _on_signal(signum: int, frame) -> None:
    answering = _ANSWERING
    if answering is None or not answering.running:
        return
    answering.received.append(signum)
    if _inside_h5py(frame):
        answering.resend(signum)
        return
    raise exception_of(signum)


def _inside_h5py(frame) -> bool:
    h5py = sys.modules.get("h5py")
    if h5py is None:
        return False
    root = os.path.dirname(h5py.__file__) + os.sep
    while frame is not None:
        if frame.f_code.co_filename.startswith(root):
            return True
        frame = frame.f_back
    return False


def _on_unraisable(hook, previous) -> None:
    """A signal's exception raised inside a finalizer: sent again, and nothing printed."""
    signum = signum_of(hook.exc_value)
    if signum is None:
        previous(hook)
    elif _ANSWERING is not None and _ANSWERING.running:
        _ANSWERING.resend(signum)


@contextlib.contextmanager
def answered() -> Iterator[list[int]]:
    """SIGINT and SIGTERM raised as above while inside; yields the signals received (a
    signal still being sent again when the command ends is in it). The handlers before are
    restored on leaving. pycolmap's glog installs a failure handler for SIGTERM when
    imported (a native stack dump), so pycolmap is imported first and replaced here. (Holding
    the signals back in the main thread during that import would not close the moment
    glog's handler is in place: the kernel then gives them to another thread, OpenBLAS's.)"""
    global _ANSWERING
    import pycolmap  # noqa: F401  (its import installs glog's handler, replaced below)

    answering = _ANSWERING = _Answering()
    previous = {signum: signal.signal(signum, _on_signal) for signum in HANDLED}
    hook = sys.unraisablehook
    sys.unraisablehook = functools.partial(_on_unraisable, previous=hook)
    try:
        yield answering.received
    finally:
        answering.stop()
        for signum, handler in previous.items():  # None: one installed from C (glog's)
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        sys.unraisablehook = hook
        _ANSWERING = None
