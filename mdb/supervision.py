"""A supervised process dies with its supervisor.

``mdb up`` starts its processes with ``MDB_SUPERVISOR_PID`` set. A process that finds it
asks Linux to send it SIGTERM when its parent goes away (``PR_SET_PDEATHSIG``), and exits
at once if the parent is already gone: a launcher killed with SIGKILL, which cannot stop
its children, leaves none running. Elsewhere (no ``prctl``) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal

log = logging.getLogger("mdb.supervision")

ENV = "MDB_SUPERVISOR_PID"
_PR_SET_PDEATHSIG = 1


def die_with_supervisor(env: dict[str, str] | os._Environ = os.environ) -> None:
    supervisor = env.get(ENV)
    if not supervisor:
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            return
    except (OSError, AttributeError):
        return  # not Linux: the launcher's own stop is all there is
    if str(os.getppid()) != supervisor:   # it died before we asked
        log.warning("the launcher (pid %s) is gone; exiting", supervisor)
        raise SystemExit(1)
