"""Test-side bus helpers: a real router on a free loopback port, services as real processes,
and waits on bus events (liveliness, replies) instead of sleeps."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import zenoh

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, MSGPACK, BusOptions, open_session
from mdb.messages import Status, decode

REPO = Path(__file__).resolve().parents[2]

# The bound on each wait for an evolver's progress (a join, a generation, a best, a
# counter). Evolvers run at nice 10, and on a 2-core machine busy with other work a
# generation can take tens of seconds; every wait returns as soon as its event comes, so a
# passing run is no slower.
PROGRESS_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MDB_")}
    # CI's machine is busy with other work: an evolver in the idle scheduling class would
    # get no CPU there at all. Tests that check the class ask for it.
    env["MDB_SCHED"] = "normal"
    env.update(extra)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


class Router:
    """``mdb router`` as a real process on a free loopback port."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 20.0) -> "Router":
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mdb", "router", "--listen", self.endpoint],
            cwd=REPO, env=child_env(), stderr=subprocess.PIPE, text=True)
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=_pump, args=(self.proc.stderr, lines), daemon=True).start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=deadline - time.monotonic())
            except queue.Empty:
                break
            if "listening on" in line:
                return self
        self.stop()
        raise RuntimeError("router did not start")

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def opts(self, robot: str = "aibo") -> BusOptions:
        return BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[self.endpoint], robot=robot)


def _pump(stream, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line)
        sys.stderr.write(line)


def spawn(args: list[str], router: Router | None, robot: str = "aibo", **popen) -> subprocess.Popen:
    """``python -m mdb <args>``, connected to ``router`` (None: a process with no bus, the sim)."""
    bus = ["--connect", router.endpoint, "--robot", robot] if router is not None else []
    return subprocess.Popen([sys.executable, "-m", "mdb", *args, *bus], cwd=REPO, env=child_env(), **popen)


class AliveWatch:
    """Liveliness joins and leaves under a key, as events to wait on."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._cv = threading.Condition()
        self.present: set[str] = set()
        self.left: dict[str, float] = {}
        self._sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._cv:
            k = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self.present.add(k)
                self.left.pop(k, None)
            else:
                self.present.discard(k)
                self.left[k] = time.monotonic()
            self._cv.notify_all()

    def wait(self, predicate, timeout: float = 20.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: predicate(self), timeout)

    def wait_join(self, service: str, robot: str = "aibo", timeout: float = 20.0) -> str:
        prefix = f"mdb/{robot}/alive/{service}/"
        ok = self.wait(lambda w: any(k.startswith(prefix) for k in w.present), timeout)
        if not ok:
            raise TimeoutError(f"{service} did not come up")
        return next(k for k in self.present if k.startswith(prefix))

    def close(self) -> None:
        self._sub.undeclare()


def query_status(session: zenoh.Session, robot: str, service: str, instance: str = "*",
                 timeout: float = 5.0) -> list[Status]:
    return [decode(Status, r.ok.payload.to_bytes())
            for r in session.get(keys.status(robot, service, instance), timeout=timeout)
            if r.ok is not None]


def wait_status(session: zenoh.Session, robot: str, service: str, predicate,
                timeout: float = 20.0) -> Status:
    """Query status until ``predicate(status)`` holds (each query is an event round-trip)."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        for st in query_status(session, robot, service):
            last = st
            if predicate(st):
                return st
        time.sleep(0.05)
    raise TimeoutError(f"status of {service} never satisfied the condition; last: {last}")


@contextlib.contextmanager
def session_for(router: Router, robot: str = "aibo") -> Iterator[zenoh.Session]:
    with open_session(router.opts(robot)) as s:
        yield s


def terminate(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


def publisher(session: zenoh.Session, key: str, timeout: float = 10.0) -> zenoh.Publisher:
    """A reliable publisher on ``key``, returned once some subscriber matches it: puts made
    before the route exists would be lost, so tests wait for the matching event first."""
    pub = session.declare_publisher(key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    if not (pub.matching_status.matching or matched.wait(timeout)):
        raise TimeoutError(f"no subscriber matched {key} within {timeout} s")
    listener.undeclare()
    return pub


class Inbox:
    """Every message published on ``key``, decoded as ``schema``, with waits on arrivals."""

    def __init__(self, session: zenoh.Session, key: str, schema) -> None:
        self.items: list = []
        self._cv = threading.Condition()
        self._schema = schema
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._cv:
            self.items.append(decode(self._schema, sample.payload.to_bytes()))
            self._cv.notify_all()

    def wait_for(self, predicate, timeout: float = 20.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: predicate(self.items), timeout)

    def wait_len(self, n: int, timeout: float = 20.0) -> bool:
        return self.wait_for(lambda items: len(items) >= n, timeout)


@contextlib.contextmanager
def stm_version_reached(session: zenoh.Session, model: str, version: int,
                        robot: str = "aibo") -> Iterator[threading.Event]:
    """An event set once the memory announces ``model``'s STM at ``version`` or later;
    subscribed before the body feeds the memory, so no announcement is missed."""
    from mdb.messages import StmVersion

    reached = threading.Event()
    sub = session.declare_subscriber(
        keys.stm_version(robot, model),
        lambda s: decode(StmVersion, s.payload.to_bytes()).version >= version and reached.set())
    try:
        yield reached
    finally:
        sub.undeclare()
