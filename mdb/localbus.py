"""The in-process bus: the runtime's transport among runtimes of one process.

Every runtime attached to one :class:`LocalBus` publishes, subscribes, queries and declares
liveliness tokens as it would on Zenoh (the same key expressions, the same MessagePack
payloads, the same validation in the runtime), but delivery is one global FIFO run by
whoever drives the bus, and time is a :class:`~mdb.transport.ManualClock` that moves only
when :meth:`LocalBus.advance` is called. A composition of services over it depends on its
seeds alone, and runs without threads, sockets or a router: that is what the lab uses for
fast many-seed experiments (``mdb.lab``).

Semantics kept from Zenoh: a publication reaches every matching subscriber, the
publisher's own included, in declaration order; a query reaches every matching queryable
and returns their replies; liveliness subscribers see joins and leaves, and existing
tokens at declaration with ``history``. Handlers run one at a time, in the order their
events were posted; a query is answered inside the asker's call.
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

import zenoh

from mdb.transport import ManualClock, Query, Reply, Request, parse_parameters


class BusStalled(RuntimeError):
    """The bus ran out of work before the awaited condition held."""


@dataclass
class _Entry:
    key: zenoh.KeyExpr
    callback: Callable
    owner: "LocalTransport"
    alive: bool = True


@dataclass
class _LocalQuery:
    request: Request
    replies: list[Reply] = field(default_factory=list)

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append(Reply(key, payload))

    def reply_err(self, payload: bytes) -> None:
        self.replies.append(Reply(self.request.key, payload, ok=False))

    def finish(self) -> None:
        pass


class _Handle:
    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare = undeclare
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._undeclare()


class _Publisher:
    def __init__(self, bus: "LocalBus", key: str) -> None:
        self.bus, self.key = bus, key
        self.closed = False

    def put(self, payload: bytes) -> None:
        if not self.closed:
            self.bus.publish(self.key, payload)

    def undeclare(self) -> None:
        self.closed = True


class LocalBus:
    """One in-process bus; :meth:`transport` gives each runtime its own view of it."""

    def __init__(self, clock: ManualClock | None = None) -> None:
        self.clock = clock or ManualClock()
        self._subs: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._live_subs: list[_Entry] = []
        self._tokens: dict[int, str] = {}
        self._token_ids = itertools.count()
        self._work: deque[Callable[[], None]] = deque()
        self._timers: list[tuple[float, int, float, Callable[[], None]]] = []
        self._timer_ids = itertools.count()
        self.delivered = 0

    def transport(self) -> "LocalTransport":
        return LocalTransport(self)

    # --- scheduling (the runtimes' shared work loop) --------------------------------

    def post(self, fn: Callable[[], None]) -> None:
        self._work.append(fn)

    def pending(self) -> int:
        return len(self._work)

    def every(self, period_s: float, fn: Callable[[], None], first_in: float | None = None) -> None:
        due = self.clock.monotonic() + (period_s if first_in is None else first_in)
        heapq.heappush(self._timers, (due, next(self._timer_ids), period_s, fn))

    def run_until_idle(self, limit: int = 10_000_000) -> int:
        """Run posted work, and what it posts, until none is left; the number of items run."""
        return self._run(lambda: False, limit)[1]

    def run_until(self, done: Callable[[], bool], limit: int = 10_000_000) -> bool:
        """Run work until ``done()`` holds (True) or nothing is left to run (False)."""
        return self._run(done, limit)[0]

    def _run(self, done: Callable[[], bool], limit: int) -> tuple[bool, int]:
        n = 0
        try:
            while not done():
                if not self._work:
                    return False, n
                if n >= limit:
                    raise BusStalled(f"still busy after {limit} work items: a loop of messages?")
                self._work.popleft()()
                n += 1
            return True, n
        finally:
            self.delivered += n

    def advance(self, dt: float) -> None:
        """Move the clock by ``dt``, firing due timers in time order, each with what it causes."""
        target = self.clock.monotonic() + dt
        self.run_until_idle()
        while self._timers and self._timers[0][0] <= target:
            due, tid, period, fn = heapq.heappop(self._timers)
            self.clock.now = max(self.clock.now, due)
            heapq.heappush(self._timers, (due + period, tid, period, fn))
            fn()
            self.run_until_idle()
        self.clock.now = target

    # --- delivery -------------------------------------------------------------------

    def publish(self, key: str, payload: bytes) -> None:
        k = zenoh.KeyExpr(key)
        for sub in list(self._subs):
            if sub.alive and sub.key.intersects(k):
                sub.callback(key, payload)

    def get(self, selector: str, timeout: float) -> list[Reply]:
        key, _, params = selector.partition("?")
        k = zenoh.KeyExpr(key)
        replies: list[Reply] = []
        for q in list(self._queryables):
            if q.alive and q.key.intersects(k):
                query = _LocalQuery(Request(key, parse_parameters(params)))
                q.callback(query)
                replies.extend(query.replies)
        return replies

    def declare_token(self, key: str) -> int:
        tid = next(self._token_ids)
        self._tokens[tid] = key
        self._liveliness(key, True)
        return tid

    def undeclare_token(self, tid: int) -> None:
        key = self._tokens.pop(tid, None)
        if key is not None:
            self._liveliness(key, False)

    def tokens(self) -> list[str]:
        return list(self._tokens.values())

    def _liveliness(self, key: str, joined: bool) -> None:
        k = zenoh.KeyExpr(key)
        for sub in list(self._live_subs):
            if sub.alive and sub.key.intersects(k):
                sub.callback(key, joined)

    def _add(self, table: list[_Entry], key: str, callback: Callable, owner: "LocalTransport") -> _Handle:
        entry = _Entry(zenoh.KeyExpr(key), callback, owner)
        table.append(entry)

        def undeclare() -> None:
            entry.alive = False
            table[:] = [e for e in table if e is not entry]

        return _Handle(undeclare)


class LocalTransport:
    """One runtime's view of a :class:`LocalBus` (see :class:`mdb.transport.Transport`)."""

    answers_inline = True

    def __init__(self, bus: LocalBus) -> None:
        self.bus = bus
        self.clock = bus.clock
        self.scheduler = bus
        self._handles: list[_Handle] = []
        # (kind, key) of everything declared or asked through this view, in the words of
        # mdb.contract: what the contract test compares with a service's declared ports.
        self.declared: list[tuple[str, str]] = []

    def _keep(self, handle: _Handle) -> _Handle:
        self._handles.append(handle)
        return handle

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> _Handle:
        self.declared.append(("subscribes", key))
        return self._keep(self.bus._add(self.bus._subs, key, callback, self))

    def publisher(self, key: str, *, reliable: bool, express: bool) -> _Publisher:
        self.declared.append(("publishes", key))
        return _Publisher(self.bus, key)

    def queryable(self, key: str, callback: Callable[[Query], None]) -> _Handle:
        self.declared.append(("answers", key))
        return self._keep(self.bus._add(self.bus._queryables, key, callback, self))

    def get(self, selector: str, timeout: float) -> Iterable[Reply]:
        self.declared.append(("asks", selector.partition("?")[0]))
        return self.bus.get(selector, timeout)

    def declare_token(self, key: str) -> _Handle:
        self.declared.append(("announces", key))
        tid = self.bus.declare_token(key)
        return self._keep(_Handle(lambda: self.bus.undeclare_token(tid)))

    def subscribe_liveliness(self, key: str, callback: Callable[[str, bool], None], history: bool) -> _Handle:
        self.declared.append(("watches", key))
        handle = self._keep(self.bus._add(self.bus._live_subs, key, callback, self))
        if history:
            k = zenoh.KeyExpr(key)
            for token in self.bus.tokens():
                if k.intersects(zenoh.KeyExpr(token)):
                    callback(token, True)
        return handle

    def close(self) -> None:
        for handle in reversed(self._handles):
            handle.undeclare()
        self._handles.clear()
