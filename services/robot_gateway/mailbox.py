"""Hands the command for iteration ``seq`` from the bus callback to the connection thread,
or lets the callback answer the robot itself.

A connection thread that waits for ``seq`` may leave an ``answer`` function: a command
for ``seq`` that comes while it waits is then answered on the bus's callback thread at
once (decide, send the action frame; nothing that publishes on the bus), and the waiting
thread learns that it was and does the rest.
That takes the wake-up of the sleeping connection thread off the robot's critical path
(one thread hand-off per iteration, measured by ``bench/loop_latency.py``). Exactly one
side answers an iteration: the callback when the command comes in time, the waiting
thread when the deadline passes first.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from mdb.messages import Command

Answer = Callable[[Command], None]


class _Answered:
    """What :meth:`CommandMailbox.take` returns when the callback answered the iteration."""

    def __repr__(self) -> str:
        return "ANSWERED"


ANSWERED = _Answered()


class CommandMailbox:
    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._commands: dict[int, Command] = {}
        self._waiting = -1
        self._answer: Answer | None = None      # the waiting thread's, while it waits
        self._answering = False                 # the callback has taken the iteration
        self._answered = False                  # ... and finished answering it
        self._error: BaseException | None = None
        self.stale = 0

    def put(self, command: Command) -> None:
        """Called on the bus callback thread: answer the waiting iteration inline when it
        left an ``answer``, otherwise store and wake."""
        with self._cv:
            if command.seq < self._waiting:
                self.stale += 1  # its iteration has already been acted on
                return
            answer = self._answer if command.seq == self._waiting else None
            if answer is None:
                self._commands[command.seq] = command
                if len(self._commands) > 64:  # commands for seqs that never came: forget them
                    for seq in sorted(self._commands)[:-64]:
                        del self._commands[seq]
                self._cv.notify_all()
                return
            self._answer, self._answering = None, True
        try:
            answer(command)
        except BaseException as exc:  # the waiting thread raises it: the connection is its to close
            self._error = exc
        finally:
            with self._cv:
                self._answered = True
                self._cv.notify_all()

    def has(self, seq: int) -> bool:
        with self._cv:
            return seq in self._commands

    def take(self, seq: int, timeout_s: float | None, *, abort: threading.Event | None = None,
             on_wait: Callable[[float], None] | None = None, report_every_s: float = 5.0,
             answer: Answer | None = None) -> Command | _Answered | None:
        """The command for ``seq``, waiting at most ``timeout_s`` (None: until it comes, or
        ``abort`` is set, telling ``on_wait(waited_s)`` every ``report_every_s``); None if
        none came. With ``answer``, a command that comes during the wait is answered by
        ``answer(command)`` on the putting thread and this returns :data:`ANSWERED` once it
        has finished (re-raising what ``answer`` raised)."""
        start = time.monotonic()
        deadline = None if timeout_s is None else start + timeout_s
        next_report = start + report_every_s
        with self._cv:
            self._waiting = seq
            for old in [s for s in self._commands if s < seq]:
                del self._commands[old]
            self._answering = self._answered = False
            self._error = None
            if seq not in self._commands and timeout_s != 0.0:
                self._answer = answer
            try:
                while seq not in self._commands and not self._answering:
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
                self._answer = None   # from here on a late command is stored or stale, not answered
                if self._answering:
                    # Taken just now (possibly after the deadline): the answer is on its way.
                    while not self._answered:
                        self._cv.wait()
                    self._waiting = seq + 1
                    if self._error is not None:
                        error, self._error = self._error, None
                        raise error
                    return ANSWERED
            finally:
                self._answer = None
            self._waiting = seq + 1
            return self._commands.pop(seq, None)
