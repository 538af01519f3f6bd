"""The service runtime every MDB process shares.

It owns the bus session, the liveliness token ``mdb/<robot>/alive/<service>/<instance>``,
the status queryable ``mdb/<robot>/status/<service>/<instance>``, the work thread, timers,
counters and rates, rejection accounting and the clean stop on SIGINT/SIGTERM.

Zenoh callbacks only enqueue (a slow callback stalls every subscriber of the session);
decoding, validation and the service's handlers all run on the one work thread that
calls :meth:`Runtime.run`, so service logic never needs locks. Status is the exception:
it is answered from the callback because it only copies counters, and it must answer
while the work thread is busy.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import itertools
import logging
import os
import queue
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

import zenoh

from mdb import keys
from mdb.bus import MSGPACK, BusOptions, open_session
from mdb.logs import BurstLog
from mdb.messages import DEFAULT_MAX_PAYLOAD, ErrorReply, Message, MessageError, Status, decode, encode

M = TypeVar("M", bound=Message)
log = logging.getLogger("mdb.runtime")

RATE_WINDOW_S = 10.0


class QueryError(Exception):
    """Raised by a queryable handler: the query gets an error reply with this text."""


def default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    return f"{host or 'host'}-{os.getpid()}"


@dataclass
class Publisher:
    """Typed publisher: encodes messages as MessagePack."""

    _pub: zenoh.Publisher
    key: str

    def put(self, message: Message) -> None:
        self._pub.put(encode(message), encoding=MSGPACK)

    @property
    def matched(self) -> bool:
        return self._pub.matching_status.matching


class Runtime:
    """One service process on the bus. Use as ``with Runtime(...) as rt: setup; rt.run()``."""

    def __init__(self, service: str, bus: BusOptions, instance: str | None = None,
                 *, max_queue: int = 100_000) -> None:
        self.service = keys.check_segment(service, "service")
        self.instance = keys.check_segment(instance or default_instance(), "instance")
        self.bus = bus
        self.robot = keys.check_segment(bus.robot, "robot")
        self.log = logging.getLogger(f"mdb.{service}")
        self._max_queue = max_queue
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._timers: list[tuple[float, int, float, Callable[[], None]]] = []
        self._timer_ids = itertools.count()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._counters: collections.Counter[str] = collections.Counter()
        self._rejected: collections.Counter[str] = collections.Counter()
        self._last_error = ""
        self._history: collections.deque[tuple[float, dict[str, int]]] = collections.deque()
        self._extra: dict[str, Any] = {}
        self._burst = BurstLog(self.log)
        self._stack = contextlib.ExitStack()
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self.started = time.time()
        self.session: zenoh.Session | None = None

    # --- lifecycle ------------------------------------------------------------------

    def __enter__(self) -> "Runtime":
        try:
            self.session = self._stack.enter_context(open_session(self.bus))
            self._declared.append(self.session.declare_queryable(
                keys.status(self.robot, self.service, self.instance), self._on_status_query))
        except BaseException:
            self._stack.close()
            raise
        self.every(1.0, self._tick)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self._declared.clear()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
        self._stack.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return; safe from any thread or a signal handler."""
        self._stop.set()
        self._queue.put(None)

    @property
    def stopping(self) -> threading.Event:
        return self._stop

    def run(self, until: Callable[[], bool] | None = None) -> None:
        """Declare the liveliness token, then do the work until stopped.

        The token comes last so that "alive" means "subscribed and ready": anyone who
        waits for it can publish without losing the first messages.
        """
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop())
        self._token = self.session.liveliness().declare_token(
            keys.alive(self.robot, self.service, self.instance))
        self.log.info("up as %s/%s on robot %s", self.service, self.instance, self.robot)
        while not self._stop.is_set():
            timeout = self._run_due_timers()
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                continue
            if item is None:
                continue
            fn, args = item
            self._guard(fn, *args)
            if until is not None and until():
                break
        self.log.info("stopping")

    # --- work queue and timers --------------------------------------------------------

    def call_soon(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn(*args)`` on the work thread (thread-safe)."""
        if self._queue.qsize() >= self._max_queue:
            self.reject("work-queue", f"work queue full ({self._max_queue} items); dropped")
            return
        self._queue.put((fn, args))

    def every(self, period_s: float, fn: Callable[[], None], *, first_in: float | None = None) -> None:
        """Call ``fn`` on the work thread every ``period_s`` seconds."""
        due = time.monotonic() + (period_s if first_in is None else first_in)
        heapq.heappush(self._timers, (due, next(self._timer_ids), period_s, fn))

    def _run_due_timers(self) -> float:
        while self._timers:
            due, tid, period, fn = self._timers[0]
            now = time.monotonic()
            if due > now:
                return min(due - now, 0.5)
            heapq.heapreplace(self._timers, (max(due + period, now), tid, period, fn))
            self._guard(fn)
        return 0.5

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # a handler bug must not stop the service
            self.count("handler_errors")
            self._set_error(f"{getattr(fn, '__qualname__', fn)}: {type(exc).__name__}: {exc}")
            self.log.exception("error in %s", getattr(fn, "__qualname__", fn))

    # --- bus entities -----------------------------------------------------------------

    def subscribe(self, key: str, schema: type[M], handler: Callable[[M, str], None],
                  *, max_bytes: int = DEFAULT_MAX_PAYLOAD, inline: bool = False) -> None:
        """Decode and validate every sample on ``key`` as ``schema``; call ``handler(msg, key)``.

        The handler runs on the work thread. With ``inline=True`` decoding and the handler
        run on Zenoh's callback thread instead: only for a handler that hands the message
        on at once (a mailbox a latency-critical thread waits on); raising ``ValueError``
        from it rejects the message.
        """

        def deliver(payload: bytes, sample_key: str) -> None:
            try:
                message = decode(schema, payload, max_bytes)
            except MessageError as exc:
                self.reject(sample_key, str(exc))
                return
            if inline:
                try:
                    handler(message, sample_key)
                except ValueError as exc:
                    self.reject(sample_key, str(exc))
                    return
                self.count(f"in.{schema.__name__}")
                return
            self.count(f"in.{schema.__name__}")
            handler(message, sample_key)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if inline:
                deliver(sample.payload.to_bytes(), str(sample.key_expr))
            else:
                self.call_soon(deliver, sample.payload.to_bytes(), str(sample.key_expr))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_liveliness(self, key: str, on_join: Callable[[str], None],
                             on_leave: Callable[[str], None], *, history: bool = True) -> None:
        """Joins (PUT) and leaves (DELETE) of liveliness tokens under ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            fn = on_join if sample.kind == zenoh.SampleKind.PUT else on_leave
            self.call_soon(fn, str(sample.key_expr))

        self._declared.append(
            self.session.liveliness().declare_subscriber(key, on_sample, history=history))

    def publisher(self, key: str, *, reliable: bool = True, express: bool = False,
                  priority: zenoh.Priority | None = None) -> Publisher:
        """A publisher on ``key``. ``reliable`` blocks instead of dropping under congestion
        (the default DROP silently loses most of a fast burst; telemetry may pass False)."""
        pub = self.session.declare_publisher(
            key, encoding=MSGPACK, express=express, priority=priority,
            congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP)
        self._declared.append(pub)
        return Publisher(pub, key)

    def queryable(self, key: str, handler: Callable[[zenoh.Query], Message]) -> None:
        """Answer queries on ``key`` on the work thread with ``handler``'s message.

        A :class:`QueryError` becomes an error reply (``ErrorReply``), counted as rejected.
        """

        def answer(query: zenoh.Query) -> None:
            try:
                reply = handler(query)
                query.reply(key, encode(reply), encoding=MSGPACK)
                self.count("queries")
            except QueryError as exc:
                self.reject(f"{key}?{query.parameters}", str(exc))
                query.reply_err(encode(ErrorReply(error=str(exc))), encoding=MSGPACK)
            except Exception as exc:
                query.reply_err(encode(ErrorReply(error=f"internal error: {exc}")), encoding=MSGPACK)
                raise
            finally:
                # A query is finalized only when dropped; the asker waits until then.
                query.drop()

        self._declared.append(self.session.declare_queryable(
            key, lambda q: self.call_soon(answer, q)))

    def query(self, selector: str, schema: type[M], timeout: float = 2.0) -> list[M]:
        """Ask the queryables on ``selector``; their replies decoded as ``schema``. Error
        replies are skipped; malformed ones are rejected (counted under ``selector``)."""
        out = []
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                out.append(decode(schema, reply.ok.payload.to_bytes()))
            except MessageError as exc:
                self.reject(selector, str(exc))
        return out

    # --- counters and status ------------------------------------------------------------

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def counter(self, name: str) -> int:
        with self._lock:
            return self._counters[name]

    def set_status(self, **values: Any) -> None:
        """Service-specific values shown in status (must be MessagePack-able)."""
        with self._lock:
            self._extra.update(values)

    def reject(self, where: str, reason: str) -> None:
        """Count and log (once per burst) a message rejected at the boundary."""
        with self._lock:
            self._rejected[where] += 1
            self._counters["rejected"] += 1
        self._set_error(f"{where}: {reason}")
        self._burst.event(where, f"rejected on {where}: {reason}")

    def _set_error(self, text: str) -> None:
        with self._lock:
            self._last_error = text

    def _tick(self) -> None:
        now = time.monotonic()
        with self._lock:
            self._history.append((now, dict(self._counters)))
        while self._history and now - self._history[0][0] > RATE_WINDOW_S:
            self._history.popleft()
        self._burst.flush()

    def status(self) -> Status:
        with self._lock:
            counters = dict(self._counters)
            rejected = dict(self._rejected)
            extra = dict(self._extra)
            last_error = self._last_error
            oldest = self._history[0] if self._history else None
        rates: dict[str, float] = {}
        if oldest is not None:
            dt = time.monotonic() - oldest[0]
            if dt > 0.5:
                rates = {k: (v - oldest[1].get(k, 0)) / dt for k, v in counters.items()}
        return Status(
            service=self.service, instance=self.instance, robot=self.robot,
            host=socket.gethostname(), pid=os.getpid(), started=self.started,
            uptime_s=time.time() - self.started, counters=counters, rates=rates,
            rejected=rejected, last_error=last_error, extra=extra)

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(keys.status(self.robot, self.service, self.instance),
                        encode(self.status()), encoding=MSGPACK)
        finally:
            query.drop()
