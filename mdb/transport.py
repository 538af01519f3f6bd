"""How a runtime reaches the bus: publish, subscribe, query, liveliness, and a clock.

Two transports implement :class:`Transport`: :class:`ZenohTransport` (the real bus between
processes and machines) and the in-process bus of :mod:`mdb.localbus` (every runtime of one
process, delivered in one global FIFO order, with a manual clock) for fast, deterministic
compositions of the same services. Services never see a transport: they use the
:class:`~mdb.runtime.Runtime`, which uses one of these.

Payloads are bytes here; encoding and validation stay in the runtime, so both transports
run the same boundary checks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Protocol

import zenoh

from mdb.bus import MSGPACK


class Clock(Protocol):
    def monotonic(self) -> float: ...

    def time(self) -> float: ...


class SystemClock:
    """Wall and monotonic time of the machine."""

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()


class ManualClock:
    """A clock that moves only when told to (in-process runs: timers fire deterministically)."""

    def __init__(self, start: float = 0.0, epoch: float = 1_700_000_000.0) -> None:
        self.now = start
        self.epoch = epoch

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"advance: dt must be >= 0, got {dt}")
        self.now += dt

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:
        return self.epoch + self.now


def parse_parameters(text: str) -> dict[str, str]:
    """Selector parameters ``a=1;b=2`` as a dict (Zenoh's separator is ``;``)."""
    out: dict[str, str] = {}
    for part in text.split(";") if text else []:
        if part:
            name, _, value = part.partition("=")
            out[name] = value
    return out


@dataclass
class Request:
    """A query as a queryable handler sees it: the key asked for and its parameters."""

    key: str
    parameters: dict[str, str] = field(default_factory=dict)


class Query(Protocol):
    """A query to answer once: ``reply`` or ``reply_err``, then ``finish``."""

    request: Request

    def reply(self, key: str, payload: bytes) -> None: ...

    def reply_err(self, payload: bytes) -> None: ...

    def finish(self) -> None: ...


@dataclass
class Reply:
    key: str
    payload: bytes
    ok: bool = True


class Handle(Protocol):
    def undeclare(self) -> None: ...


class PublisherHandle(Protocol):
    def put(self, payload: bytes) -> None: ...

    def undeclare(self) -> None: ...


class Transport(Protocol):
    clock: Clock
    # True where a query must be answered inside the asker's call (the in-process bus):
    # the runtime then runs queryable handlers at once instead of on its work thread.
    answers_inline: bool

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> Handle: ...

    def publisher(self, key: str, *, reliable: bool, express: bool) -> PublisherHandle: ...

    def queryable(self, key: str, callback: Callable[[Query], None]) -> Handle: ...

    def get(self, selector: str, timeout: float) -> Iterable[Reply]: ...

    def declare_token(self, key: str) -> Handle: ...

    def subscribe_liveliness(self, key: str, callback: Callable[[str, bool], None], history: bool) -> Handle: ...

    def close(self) -> None: ...


# --- Zenoh --------------------------------------------------------------------------------


class _ZenohQuery:
    def __init__(self, query: zenoh.Query) -> None:
        self._q = query
        self.request = Request(str(query.key_expr), parse_parameters(str(query.parameters)))

    def reply(self, key: str, payload: bytes) -> None:
        self._q.reply(key, payload, encoding=MSGPACK)

    def reply_err(self, payload: bytes) -> None:
        self._q.reply_err(payload, encoding=MSGPACK)

    def finish(self) -> None:
        # A query is finalized only when dropped; the asker waits until then.
        self._q.drop()


class _ZenohPublisher:
    def __init__(self, pub: zenoh.Publisher) -> None:
        self._pub = pub

    def put(self, payload: bytes) -> None:
        self._pub.put(payload, encoding=MSGPACK)

    def undeclare(self) -> None:
        self._pub.undeclare()


class ZenohTransport:
    """The runtime's transport over an open Zenoh session (which the caller closes)."""

    answers_inline = False

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.clock = SystemClock()

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                callback(str(sample.key_expr), sample.payload.to_bytes())

        return self.session.declare_subscriber(key, on_sample)

    def publisher(self, key: str, *, reliable: bool, express: bool) -> PublisherHandle:
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        return _ZenohPublisher(self.session.declare_publisher(
            key, encoding=MSGPACK, express=express, congestion_control=cc))

    def queryable(self, key: str, callback: Callable[[Query], None]) -> Handle:
        return self.session.declare_queryable(key, lambda q: callback(_ZenohQuery(q)))

    def get(self, selector: str, timeout: float) -> Iterable[Reply]:
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                yield Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
            else:
                yield Reply(selector, reply.err.payload.to_bytes(), ok=False)

    def declare_token(self, key: str) -> Handle:
        return self.session.liveliness().declare_token(key)

    def subscribe_liveliness(self, key: str, callback: Callable[[str, bool], None], history: bool) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        return self.session.liveliness().declare_subscriber(key, on_sample, history=history)

    def close(self) -> None:
        """The session belongs to whoever opened it (the runtime closes it)."""
