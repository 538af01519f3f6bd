"""Hands the command for iteration ``seq`` from the bus callback to the connection thread."""

from __future__ import annotations

import threading
import time
from typing import Callable

from mdb.messages import Command


class CommandMailbox:
    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._commands: dict[int, Command] = {}
        self._waiting = -1
        self.stale = 0

    def put(self, command: Command) -> None:
        """Called on the bus callback thread: store and wake, nothing else."""
        with self._cv:
            if command.seq < self._waiting:
                self.stale += 1  # its iteration has already been acted on
                return
            self._commands[command.seq] = command
            if len(self._commands) > 64:  # commands for seqs that never came: forget them
                for seq in sorted(self._commands)[:-64]:
                    del self._commands[seq]
            self._cv.notify_all()

    def has(self, seq: int) -> bool:
        with self._cv:
            return seq in self._commands

    def take(self, seq: int, timeout_s: float | None, *, abort: threading.Event | None = None,
             on_wait: Callable[[float], None] | None = None, report_every_s: float = 5.0) -> Command | None:
        """The command for ``seq``, waiting at most ``timeout_s`` (None: until it comes, or
        ``abort`` is set, telling ``on_wait(waited_s)`` every ``report_every_s``); None if
        none came."""
        start = time.monotonic()
        deadline = None if timeout_s is None else start + timeout_s
        next_report = start + report_every_s
        with self._cv:
            self._waiting = seq
            for old in [s for s in self._commands if s < seq]:
                del self._commands[old]
            while seq not in self._commands:
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if abort is not None and abort.is_set():
                    break
                if deadline is None and now >= next_report:
                    if on_wait is not None:
                        on_wait(now - start)
                    next_report = now + report_every_s
                wake = min(t for t in (deadline, next_report, now + 0.5) if t is not None)
                self._cv.wait(max(wake - now, 0.0))
            self._waiting = seq + 1
            return self._commands.pop(seq, None)
