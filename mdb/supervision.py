"""A supervised process dies with its supervisor.

``mdb up`` starts its processes with ``MDB_SUPERVISOR_PID`` set. A process that finds it
exits at once if that parent is already gone, and otherwise learns of the parent's death
two ways: Linux sends it SIGTERM (``PR_SET_PDEATHSIG``), and a watcher thread sees its
parent change. Either starts the ordinary graceful stop. A process whose graceful stop has
not ended ``grace_s`` seconds after the parent died is ended with ``os._exit``: a launcher
killed with SIGKILL, which cannot stop its children, must leave none running, also when a
child's shutdown hangs (a Zenoh session close that waits on a dead peer, a stuck thread).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal
import threading
import time

log = logging.getLogger("mdb.supervision")

ENV = "MDB_SUPERVISOR_PID"
GRACE_S = 10.0          # from the parent's death to the hard exit
POLL_S = 0.5            # how often the watcher looks at the parent
_PR_SET_PDEATHSIG = 1


def _ask_for_death_signal() -> None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the watcher thread alone notices the parent's death


def _watch(supervisor: str, grace_s: float, poll_s: float) -> None:
    while str(os.getppid()) == supervisor:
        time.sleep(poll_s)
    log.warning("the launcher (pid %s) is gone; stopping", supervisor)
    # The death signal may not have come (not Linux) or come already: one more SIGTERM
    # only repeats a stop that is on its way.
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    log.error("still running %.0f s after the launcher died; exiting now", grace_s)
    logging.shutdown()
    os._exit(1)


def die_with_supervisor(env: dict[str, str] | os._Environ = os.environ, *,
                        grace_s: float = GRACE_S, poll_s: float = POLL_S) -> None:
    supervisor = env.get(ENV)
    if not supervisor:
        return
    _ask_for_death_signal()
    if str(os.getppid()) != supervisor:   # it died before we asked
        log.warning("the launcher (pid %s) is gone; exiting", supervisor)
        raise SystemExit(1)
    threading.Thread(target=_watch, args=(supervisor, grace_s, poll_s),
                     name="supervisor-watch", daemon=True).start()
