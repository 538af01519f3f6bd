"""The embedded Zenoh router: eclipse-zenoh in router mode, from broker_config's JSON5."""

from __future__ import annotations

import logging
import threading

from mdb.bus import BusOptions, open_session, zenoh_config
from mdb.signals import on_stop_signals

log = logging.getLogger("mdb.router")


def serve(opts: BusOptions, ready: threading.Event | None = None,
          stop: threading.Event | None = None) -> None:
    """Run a router until SIGINT/SIGTERM (or ``stop``)."""
    stop = stop or threading.Event()
    on_stop_signals(lambda _signum: stop.set())
    endpoints = zenoh_config(opts).get_json("listen/endpoints")
    with open_session(opts) as session:
        log.info("router %s listening on %s", session.zid(), endpoints or "(config file endpoints)")
        if ready is not None:
            ready.set()
        stop.wait()
    log.info("router stopped")
