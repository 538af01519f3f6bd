"""Stop signals (SIGINT, SIGTERM) turned into a call on an ordinary thread.

A Python signal handler runs on the main thread between two bytecodes, wherever that
thread happens to be, and a second signal can interrupt the first handler. A handler that
takes a lock (``Event.set``, ``Queue.put``) can therefore block on a lock that the code it
interrupted holds, and the process never stops: a router that received its launcher's
death signal together with a stop was found hung that way. Here the handler only writes
the signal's number into a pipe, which is async-signal-safe, and a watcher thread makes
the call.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Callable

log = logging.getLogger("mdb.signals")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_lock = threading.Lock()
_callback: Callable[[int], None] | None = None
_write_fd: int | None = None


def _handler(signum: int, _frame: object) -> None:
    # Nothing here may block or take a lock; a full pipe (a flood of signals) loses
    # only repeats of a stop that is already on its way.
    try:
        os.write(_write_fd, bytes((signum,)))  # type: ignore[arg-type]
    except (BlockingIOError, OSError):
        pass


def _watch(read_fd: int) -> None:
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            callback = _callback
            if callback is None:
                continue
            try:
                callback(signum)
            except Exception:  # a stop callback that fails must not end the watcher
                log.exception("the stop callback for signal %d failed", signum)


def on_stop_signals(callback: Callable[[int], None]) -> bool:
    """Call ``callback(signum)`` on a watcher thread for every SIGINT and SIGTERM.

    Only the main thread can install signal handlers: elsewhere this does nothing and
    returns False. A later call replaces the callback.
    """
    global _callback, _write_fd
    if threading.current_thread() is not threading.main_thread():
        return False
    with _lock:
        _callback = callback
        if _write_fd is None:
            read_fd, write_fd = os.pipe()
            os.set_blocking(write_fd, False)
            _write_fd = write_fd
            threading.Thread(target=_watch, args=(read_fd,), name="stop-signals", daemon=True).start()
    for sig in STOP_SIGNALS:
        signal.signal(sig, _handler)
    return True
