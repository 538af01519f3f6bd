"""Logging with the service's name on every line, and burst-limited warnings."""

from __future__ import annotations

import logging
import os
import sys
import time


def setup_logging(name: str, level: str | int | None = None) -> None:
    """Log to stderr as ``time LEVEL [name] logger: message`` (``MDB_LOG_LEVEL`` default)."""
    level = level or os.environ.get("MDB_LOG_LEVEL", "INFO")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        f"%(asctime)s %(levelname)-7s [{name}] %(name)s: %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level if isinstance(level, int) else str(level).upper())


class BurstLog:
    """Logs the first event of a burst at once, then one summary per ``window_s``.

    A flood of malformed messages must not flood the log, but the first one and the
    count must be visible: that is what someone debugging a sender needs.
    """

    def __init__(self, logger: logging.Logger, window_s: float = 5.0,
                 clock=time.monotonic) -> None:
        self._log, self._window, self._clock = logger, window_s, clock
        self._opened: dict[str, float] = {}
        self._suppressed: dict[str, tuple[int, str]] = {}

    def event(self, topic: str, message: str) -> None:
        now = self._clock()
        opened = self._opened.get(topic)
        if opened is None or now - opened >= self._window:
            self._flush_topic(topic)
            self._opened[topic] = now
            self._log.warning("%s", message)
        else:
            count, _ = self._suppressed.get(topic, (0, ""))
            self._suppressed[topic] = (count + 1, message)

    def flush(self) -> None:
        """Summarise bursts whose window has passed (call now and then)."""
        now = self._clock()
        for topic, opened in list(self._opened.items()):
            if now - opened >= self._window:
                self._flush_topic(topic)
                del self._opened[topic]

    def _flush_topic(self, topic: str) -> None:
        count, last = self._suppressed.pop(topic, (0, ""))
        if count:
            self._log.warning("%d more like this on %s in the last %.0f s; last: %s",
                              count, topic, self._window, last)
