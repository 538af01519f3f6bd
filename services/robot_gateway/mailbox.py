"""Hands the command for iteration ``seq`` from the bus callback to the connection thread."""

from __future__ import annotations

import threading
import time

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

    def take(self, seq: int, timeout_s: float) -> Command | None:
        """The command for ``seq``, waiting at most ``timeout_s``; None if none came."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            self._waiting = seq
            for old in [s for s in self._commands if s < seq]:
                del self._commands[old]
            while seq not in self._commands:
                left = deadline - time.monotonic()
                if left <= 0 or not self._cv.wait(left):
                    if seq not in self._commands:
                        self._waiting = seq + 1
                        return None
            self._waiting = seq + 1
            return self._commands.pop(seq)
