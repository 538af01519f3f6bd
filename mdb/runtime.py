"""The service runtime every MDB process shares.

It owns the transport (a Zenoh session, or the in-process bus of :mod:`mdb.localbus`), the
liveliness token ``mdb/<robot>/alive/<service>/<instance>``, the status queryable
``mdb/<robot>/status/<service>/<instance>``, the work loop, timers, counters and rates,
rejection accounting, the run's context (id, directory, seed, timing) and the clean stop
on SIGINT/SIGTERM.

Bus callbacks only enqueue (a slow callback stalls every subscriber of the session);
decoding, validation and the service's handlers all run one at a time on the work loop,
so service logic never needs locks. On Zenoh that loop is the thread that calls
:meth:`Runtime.run`; on the in-process bus it is whoever drives the bus. Status is the
exception: it is answered from the callback because it only copies counters, and it must
answer while the work loop is busy.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import itertools
import logging
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

from mdb import keys
from mdb.bus import BusOptions, open_session
from mdb.logs import BurstLog
from mdb.messages import DEFAULT_MAX_PAYLOAD, ErrorReply, Message, MessageError, Status, decode, encode
from mdb.run_context import RunContext
from mdb.signals import on_stop_signals
from mdb.transport import Handle, PublisherHandle, Query, Request, Transport, ZenohTransport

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

    _pub: PublisherHandle
    key: str

    def put(self, message: Message) -> None:
        self._pub.put(encode(message))


class _ThreadLoop:
    """The work loop of a runtime on Zenoh: one queue, timers, run on one thread."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._timers: list[tuple[float, int, float, Callable[[], None]]] = []
        self._ids = itertools.count()

    def post(self, fn: Callable[[], None] | None) -> None:
        self._queue.put(fn)

    def pending(self) -> int:
        return self._queue.qsize()

    def every(self, period_s: float, fn: Callable[[], None], first_in: float | None = None) -> None:
        due = self.clock.monotonic() + (period_s if first_in is None else first_in)
        heapq.heappush(self._timers, (due, next(self._ids), period_s, fn))

    def _due(self) -> float:
        while self._timers:
            due, tid, period, fn = self._timers[0]
            now = self.clock.monotonic()
            if due > now:
                return min(due - now, 0.5)
            heapq.heapreplace(self._timers, (max(due + period, now), tid, period, fn))
            fn()
        return 0.5

    def run(self, stop: threading.Event, until: Callable[[], bool] | None) -> None:
        while not stop.is_set():
            timeout = self._due()
            try:
                fn = self._queue.get(timeout=timeout)
            except queue.Empty:
                continue
            if fn is None:
                continue
            fn()
            if until is not None and until():
                return


class Runtime:
    """One service on the bus. Use as ``with Runtime(...) as rt: setup; rt.run()``.

    ``transport`` is for compositions in one process (the in-process bus); without it the
    runtime opens a Zenoh session from ``bus``.
    """

    def __init__(self, service: str, bus: BusOptions, instance: str | None = None, *,
                 run: RunContext | None = None, transport: Transport | None = None,
                 max_queue: int = 100_000) -> None:
        self.service = keys.check_segment(service, "service")
        self.instance = keys.check_segment(instance or default_instance(), "instance")
        self.bus = bus
        self.robot = keys.check_segment(bus.robot, "robot")
        self.context = run or RunContext()
        self.log = logging.getLogger(f"mdb.{service}")
        self._max_queue = max_queue
        self._transport = transport
        self._owns_transport = transport is None
        self._loop: Any = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._counters: collections.Counter[str] = collections.Counter()
        self._rejected: collections.Counter[str] = collections.Counter()
        self._last_error = ""
        self._history: collections.deque[tuple[float, dict[str, int]]] = collections.deque()
        self._extra: dict[str, Any] = {}
        self._providers: list[Callable[[], dict[str, Any]]] = []
        self._burst = BurstLog(self.log)
        self._stack = contextlib.ExitStack()
        self._declared: list[Handle | PublisherHandle] = []
        self._token: Handle | None = None
        self.started = time.time()

    # --- lifecycle ------------------------------------------------------------------

    @property
    def clock(self):
        return self._transport.clock

    def __enter__(self) -> "Runtime":
        try:
            if self._transport is None:
                self._transport = ZenohTransport(self._stack.enter_context(open_session(self.bus)))
            shared = getattr(self._transport, "scheduler", None)
            self._loop = shared if shared is not None else _ThreadLoop(self._transport.clock)
            self.started = self._transport.clock.time()
            self._declared.append(self._transport.queryable(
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
            self._token = None
        if not self._owns_transport:
            self._transport.close()
        self._stack.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return; safe from any thread (not from a signal handler: see
        :mod:`mdb.signals`)."""
        self._stop.set()
        if isinstance(self._loop, _ThreadLoop):
            self._loop.post(None)

    def ready(self) -> None:
        """Declare the liveliness token: "alive" means "subscribed and ready", so anyone
        who waits for it can publish without losing the first messages."""
        if self._token is None:
            self._token = self._transport.declare_token(keys.alive(self.robot, self.service, self.instance))
            self.log.info("up as %s/%s on robot %s", self.service, self.instance, self.robot)

    def run(self, until: Callable[[], bool] | None = None) -> None:
        """Declare readiness, then do the work until stopped (Zenoh transport only: on the
        in-process bus, whoever drives the bus does the work)."""
        if not isinstance(self._loop, _ThreadLoop):
            raise RuntimeError("run(): this runtime is on an in-process bus; drive the bus instead")
        on_stop_signals(lambda _signum: self.stop())
        self.ready()
        self._loop.run(self._stop, until)
        self.log.info("stopping")

    # --- work loop and timers ---------------------------------------------------------

    def call_soon(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn(*args)`` on the work loop (thread-safe)."""
        if self._loop.pending() >= self._max_queue:
            self.reject("work-queue", f"work queue full ({self._max_queue} items); dropped")
            return
        self._loop.post(lambda: self._guard(fn, *args))

    def every(self, period_s: float, fn: Callable[[], None], *, first_in: float | None = None) -> None:
        """Call ``fn`` on the work loop every ``period_s`` seconds (of the transport's clock)."""
        self._loop.every(period_s, lambda: self._guard(fn), first_in)

    def _guard(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``'s value; None when it raised (counted, logged, the service goes on)."""
        try:
            return fn(*args)
        except Exception as exc:  # a handler bug must not stop the service
            self.count("handler_errors")
            self._set_error(f"{getattr(fn, '__qualname__', fn)}: {type(exc).__name__}: {exc}")
            self.log.exception("error in %s", getattr(fn, "__qualname__", fn))

    # --- bus entities -----------------------------------------------------------------

    def subscribe(self, key: str, schema: type[M], handler: Callable[[M, str], None],
                  *, max_bytes: int = DEFAULT_MAX_PAYLOAD, inline: bool = False) -> None:
        """Decode and validate every sample on ``key`` as ``schema``; call ``handler(msg, key)``.

        The handler runs on the work loop. With ``inline=True`` decoding and the handler
        run on the transport's callback instead: only for a handler that hands the message
        on at once (a mailbox a latency-critical thread waits on); raising ``ValueError``
        from it rejects the message.
        """

        def deliver(sample_key: str, payload: bytes) -> None:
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

        def on_sample(sample_key: str, payload: bytes) -> None:
            if inline:
                deliver(sample_key, payload)
            else:
                self.call_soon(deliver, sample_key, payload)

        self._declared.append(self._transport.subscribe(key, on_sample))

    def subscribe_liveliness(self, key: str, on_join: Callable[[str], None],
                             on_leave: Callable[[str], None], *, history: bool = True) -> None:
        """Joins and leaves of liveliness tokens under ``key``, on the work loop."""

        def on_sample(token: str, joined: bool) -> None:
            self.call_soon(on_join if joined else on_leave, token)

        self._declared.append(self._transport.subscribe_liveliness(key, on_sample, history))

    def declare_token(self, key: str) -> None:
        """A liveliness token of this service's own (e.g. an evolver island), kept until exit."""
        self._declared.append(self._transport.declare_token(key))

    def publisher(self, key: str, *, reliable: bool = True, express: bool = False) -> Publisher:
        """A publisher on ``key``. ``reliable`` blocks instead of dropping under congestion
        (the default DROP silently loses most of a fast burst; telemetry may pass False)."""
        pub = self._transport.publisher(key, reliable=reliable, express=express)
        self._declared.append(pub)
        return Publisher(pub, key)

    @property
    def answers_inline(self) -> bool:
        """Queries are answered where they arrive (the in-process bus): a ``ready`` answer
        of :meth:`queryable` is never asked for."""
        return self._transport.answers_inline

    def queryable(self, key: str, handler: Callable[[Request], Message | None],
                  ready: Callable[[Request], bytes | None] | None = None) -> None:
        """Answer queries on ``key`` with ``handler(request)``'s message, on the work loop.

        ``request.key`` is the key asked for, ``request.parameters`` the selector's
        parameters; a handler that returns None sends no reply (nothing to answer yet). A :class:`QueryError` becomes an error reply (``ErrorReply``), counted
        as rejected.

        ``ready(request)``, when given, runs in the bus's own thread first and may return an
        answer already encoded (None: not ready, the work loop answers). It saves the
        hand-off to the work loop (about 0.6 ms measured), so it must only read values the
        work loop replaces whole, never ones it changes in place.
        """

        def answer(query: Query) -> None:
            request = query.request
            try:
                reply = handler(request)
                if reply is not None:   # None: nothing to answer yet (the query gets no reply)
                    query.reply(request.key, encode(reply))
                self.count("queries")
            except QueryError as exc:
                where = f"{key}?{';'.join(f'{k}={v}' for k, v in request.parameters.items())}"
                self.reject(where, str(exc))
                query.reply_err(encode(ErrorReply(error=str(exc))))
            except Exception as exc:
                query.reply_err(encode(ErrorReply(error=f"internal error: {exc}")))
                raise
            finally:
                query.finish()

        def answer_ready(query: Query) -> bool:
            payload = ready(query.request)   # raising: the work loop answers instead
            if payload is None:
                return False
            try:
                query.reply(query.request.key, payload)
                self.count("queries")
            except Exception as exc:  # answered or not, this query is done
                self._set_error(f"reply on {key}: {type(exc).__name__}: {exc}")
            finally:
                query.finish()
            return True

        def on_query(query: Query) -> None:
            if self.answers_inline:
                self._guard(answer, query)
            elif ready is None or not self._guard(answer_ready, query):
                self.call_soon(answer, query)

        self._declared.append(self._transport.queryable(key, on_query))

    def query(self, selector: str, schema: type[M], timeout: float = 2.0) -> list[M]:
        """Ask the queryables on ``selector``; their replies decoded as ``schema``. Error
        replies are skipped; malformed ones are rejected (counted under ``selector``)."""
        out = []
        for reply in self._transport.get(selector, timeout):
            if not reply.ok:
                continue
            try:
                out.append(decode(schema, reply.payload))
            except MessageError as exc:
                self.reject(selector, str(exc))
        return out

    def recording(self, process: str):
        """This process's Rerun recording stream per the run's sink (None when off)."""
        from mdb.trace import open_recording

        return open_recording(process, self.context)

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

    def status_provider(self, provide: Callable[[], dict[str, Any]]) -> None:
        """``provide()`` is called on every status query and its values shown in status: for
        figures that must be current and consistent with each other when asked for."""
        self._providers.append(provide)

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
        now = self.clock.monotonic()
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
        for provide in list(self._providers):
            try:
                extra.update(provide())
            except Exception:  # status must answer even when a provider is broken
                log.exception("status provider failed")
        rates: dict[str, float] = {}
        if oldest is not None:
            dt = self.clock.monotonic() - oldest[0]
            if dt > 0.5:
                rates = {k: (v - oldest[1].get(k, 0)) / dt for k, v in counters.items()}
        return Status(
            service=self.service, instance=self.instance, robot=self.robot,
            host=socket.gethostname(), pid=os.getpid(), started=self.started,
            uptime_s=self.clock.time() - self.started, counters=counters, rates=rates,
            rejected=rejected, last_error=last_error, extra=extra)

    def _on_status_query(self, query: Query) -> None:
        try:
            query.reply(keys.status(self.robot, self.service, self.instance), encode(self.status()))
        finally:
            query.finish()


def run_path(rt: Runtime, configured: str, name: str, fallback: str) -> Path:
    """A service's file: as configured, else ``name`` in the run directory, else ``fallback``."""
    return Path(configured) if configured else rt.context.path(name, fallback)
