"""TCP server for robots: framing, handshake, heartbeats and timeouts; one thread per robot.

It knows nothing of the bus: for a robot that completed its handshake it asks ``attach``
for a link, hands it each sensor frame and sends back the action the link returns. Every
protocol violation gets an error frame (where the socket still takes one), the connection
is closed, ``on_error`` is told, and the server goes on serving the other robots.

What a hostile or broken peer can hold is bounded: a frame must be complete within
``stall_timeout_s`` of its first byte (trickling bytes does not extend it), the hello must
come within ``handshake_timeout_s``, and at most ``max_connections`` connections (of them
``max_handshaking`` before their hello) are served at once; more are refused with ``busy``.
The accept loop survives the operating system's errors (out of file descriptors, out of
threads): it tells ``on_accept_error``, backs off and goes on accepting.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Callable, Protocol

from mdb.robot_config import RobotConfig
from services.robot_gateway import protocol as proto

log = logging.getLogger("mdb.robot_gateway.server")

READ_CHUNK = 1 << 16
POLL_S = 0.05
ACCEPT_BACKOFF_MAX_S = 1.0


class Link(Protocol):
    def iteration(self, seq: int, stamp: float, image: bytes, sensors: dict[str, float],
                  send: Callable[[dict[str, float], str], None]) -> tuple[dict[str, float], str]:
        """One iteration's action; the link may send it itself with ``send`` (at most once,
        on any thread, before it returns), or the server sends what it returns."""
        ...

    def detach(self) -> None: ...


class GatewayServer:
    def __init__(self, config: RobotConfig, attach: Callable[[str], Link],
                 on_error: Callable[[str, proto.ProtocolError], None],
                 bind: str | None = None, port: int | None = None,
                 on_accept_error: Callable[[Exception], None] | None = None) -> None:
        self.config = config
        self.settings = config.gateway
        self._attach = attach
        self._on_error = on_error
        self._on_accept_error = on_accept_error or (lambda exc: None)
        self._open = 0          # connections being served
        # seq increases per robot across its sessions, for as long as this server runs; the
        # last answer is kept so that a robot that reconnects may resend the frame it was
        # waiting on and get the same action (nothing is published twice).
        self._last: dict[str, tuple[int, dict[str, float] | None, str]] = {}
        self._handshaking = 0   # of which before their hello
        self._tokens = {r.id: r.token for r in config.robots}
        self._ranges = config.raw_ranges()
        self._connected: set[str] = set()
        self._lock = threading.Lock()
        self._served = threading.Condition(self._lock)   # notified when a connection count changes
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock = socket.create_server(
            (bind or self.settings.bind, self.settings.port if port is None else port), reuse_port=False)
        self._sock.settimeout(POLL_S)
        self.address = self._sock.getsockname()[:2]

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> "GatewayServer":
        t = threading.Thread(target=self._accept_loop, name="gateway-accept", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("serving robots on %s:%d", *self.address)
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
        self._sock.close()

    def _accept_loop(self) -> None:
        backoff = POLL_S
        while not self._stop.is_set():
            try:
                conn, peer = self._sock.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                # EMFILE, ENFILE, ENOBUFS, ECONNABORTED...: the listening socket itself is
                # fine; wait a little (the condition may pass) and accept again.
                self._accept_failed(exc, backoff)
                backoff = min(2 * backoff, ACCEPT_BACKOFF_MAX_S)
                continue
            backoff = POLL_S
            name = f"{peer[0]}:{peer[1]}"
            refusal = self._reserve()
            if refusal is not None:
                self._on_error(name, refusal)
                _send_error(conn, refusal)
                conn.close()
                continue
            t = threading.Thread(target=self._serve, args=(conn, name), name=f"robot-{peer[1]}", daemon=True)
            # Listed before it starts, so that close() joins every thread that ever served.
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            try:
                t.start()
            except Exception as exc:  # RuntimeError: can't start new thread
                self._threads.remove(t)
                self._unreserve(welcomed=False)
                _send_error(conn, proto.ProtocolError(proto.BUSY, "the gateway cannot serve another connection now"))
                conn.close()
                self._accept_failed(exc, backoff)
                continue

    def _accept_failed(self, exc: Exception, wait_s: float) -> None:
        log.warning("accepting a robot connection failed (%s); trying again in %.2f s", exc, wait_s)
        try:
            self._on_accept_error(exc)
        except Exception:
            log.exception("on_accept_error failed")
        self._stop.wait(wait_s)

    def _reserve(self) -> proto.ProtocolError | None:
        s = self.settings
        with self._lock:
            if self._open >= s.max_connections:
                return proto.ProtocolError(proto.BUSY, f"the gateway already serves {self._open} connections "
                                                       f"(max_connections = {s.max_connections})")
            if self._handshaking >= s.max_handshaking:
                return proto.ProtocolError(proto.BUSY, f"{self._handshaking} connections are still before their "
                                                       f"hello (max_handshaking = {s.max_handshaking})")
            self._open += 1
            self._handshaking += 1
            return None

    def _unreserve(self, welcomed: bool) -> None:
        with self._lock:
            self._open -= 1
            if not welcomed:
                self._handshaking -= 1
            self._served.notify_all()

    def _welcomed(self) -> None:
        with self._lock:
            self._handshaking -= 1
            self._served.notify_all()

    def wait_open_connections(self, served: int, handshaking: int = 0, timeout_s: float | None = None) -> bool:
        """Wait until ``open_connections`` is ``(served, handshaking)``; False on timeout.
        A connection counts until its serving thread has finished with it, which can be
        after the peer has seen the socket close."""
        with self._served:
            return self._served.wait_for(lambda: (self._open, self._handshaking) == (served, handshaking), timeout_s)

    @property
    def open_connections(self) -> tuple[int, int]:
        """(connections served, of which before their hello)."""
        with self._lock:
            return self._open, self._handshaking

    # --- one connection ----------------------------------------------------------------

    def _serve(self, conn: socket.socket, peer: str) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(POLL_S)
        robot: str | None = None
        link: Link | None = None
        welcomed = False
        try:
            reader = _Reader(conn, proto.FrameDecoder(self.settings.max_frame_bytes), self.settings, self._stop)
            hello = reader.next_frame(deadline=time.monotonic() + self.settings.handshake_timeout_s)
            if hello is None:
                return
            robot, _, token = proto.check_hello(hello)
            self._admit(robot, token)
            try:
                link = self._attach(robot)
            except Exception:
                self._release(robot)
                raise
            s, c = self.settings, self.config.camera
            welcomed = True   # no longer before its hello: frees the slot before the peer can react
            self._welcomed()
            conn.sendall(proto.encode_frame({
                "type": "welcome", "protocol": proto.PROTOCOL_VERSION, "robot": robot,
                "heartbeat_s": s.heartbeat_s, "max_frame_bytes": s.max_frame_bytes,
                "camera": {"width": c.width, "height": c.height, "encoding": "rgb8"},
                "sensors": sorted(self._ranges), "actuators": self.config.actuator_defaults(),
                "next_seq": self._last.get(robot, (-1, None, ""))[0] + 1}))
            log.info("robot %s connected from %s", robot, peer)
            resumed = robot in self._last
            while not self._stop.is_set():
                frame = reader.next_frame()
                if frame is None:
                    break
                kind = frame["type"]
                if kind == "sensors":
                    seq, stamp, image, values = proto.check_sensors(frame, c.width, c.height, self._ranges)
                    last_seq, last_actuators, last_source = self._last.get(robot, (-1, None, ""))
                    if seq == last_seq and resumed:
                        resumed = False
                        if last_actuators is not None:
                            # The frame it was waiting on when the connection broke: the same answer.
                            conn.sendall(proto.encode_frame(
                                {"type": "action", "seq": seq, "actuators": last_actuators, "source": last_source}))
                            reader.answered()
                            continue
                        # Sensed but never answered (the break came inside the iteration): again.
                    elif seq <= last_seq:
                        where = " (its previous session's last)" if resumed else ""
                        raise proto.ProtocolError(
                            proto.BAD_MESSAGE, f"sensors.seq: {seq} after {last_seq}{where}; seq must increase per "
                                               "robot, across reconnects, while the gateway runs")
                    resumed = False
                    self._last[robot] = (seq, None, "")
                    sent: list[bool] = []

                    def send(actuators: dict[str, float], source: str, seq: int = seq) -> None:
                        # On whichever thread answers: this one, or the bus callback that
                        # brought the command while this one waited (it sends nothing then).
                        self._last[robot] = (seq, dict(actuators), source)
                        conn.sendall(proto.encode_frame(
                            {"type": "action", "seq": seq, "actuators": actuators, "source": source}))
                        sent.append(True)
                        # The robot owed nothing while it waited for this action (in lockstep that
                        # wait has no bound): its silence counts from the answer, not its frame.
                        reader.answered()

                    actuators, source = link.iteration(seq, stamp, image, values, send=send)
                    if not sent:   # a link that leaves the sending to the server
                        send(actuators, source)
                elif kind == "heartbeat":
                    conn.sendall(proto.encode_frame({"type": "heartbeat", "time": time.time()}))
                elif kind == "bye":
                    break
                else:
                    raise proto.ProtocolError(proto.BAD_MESSAGE, f"unexpected {kind!r} frame after the handshake")
        except proto.ProtocolError as err:
            self._on_error(robot or peer, err)
            _send_error(conn, err)
        except (ConnectionError, OSError) as exc:
            log.info("robot %s (%s) connection lost: %s", robot or "?", peer, exc)
        except Exception:  # a defect, not the peer's fault: log it, close, keep serving the others
            log.exception("robot %s (%s): unexpected error; closing the connection", robot or "?", peer)
        finally:
            if link is not None:
                link.detach()
                self._release(robot)
                log.info("robot %s disconnected", robot)
            conn.close()
            self._unreserve(welcomed)

    def _admit(self, robot: str, token: str) -> None:
        if robot not in self._tokens:
            raise proto.ProtocolError(proto.UNKNOWN_ROBOT, f"robot {robot!r} is not in the robot configuration")
        if self._tokens[robot] and token != self._tokens[robot]:
            raise proto.ProtocolError(proto.BAD_TOKEN, f"wrong token for robot {robot!r}")
        with self._lock:
            if robot in self._connected:
                raise proto.ProtocolError(proto.DUPLICATE_ROBOT, f"robot {robot!r} is already connected")
            self._connected.add(robot)

    def _release(self, robot: str | None) -> None:
        with self._lock:
            self._connected.discard(robot)


class _Reader:
    """Frames from a socket, enforcing the stall, silence and handshake timeouts."""

    def __init__(self, conn: socket.socket, decoder: proto.FrameDecoder, settings, stop: threading.Event) -> None:
        self.conn, self.decoder, self.settings, self.stop = conn, decoder, settings, stop
        self.frames: list[dict] = []
        self.last_bytes = time.monotonic()
        self.frame_started: float | None = None   # when the unfinished frame's first byte came

    def next_frame(self, deadline: float | None = None) -> dict | None:
        """The next frame; None when the peer closed or the server stops. ``deadline``
        (monotonic): the frame must be complete by then (the handshake)."""
        while not self.frames:
            if self.stop.is_set():
                return None
            try:
                data = self.conn.recv(READ_CHUNK)
            except (socket.timeout, TimeoutError):
                self._check_timeouts(deadline)
                continue
            if not data:
                if self.decoder.pending:
                    raise proto.ProtocolError(proto.BAD_FRAME,
                                              f"connection closed inside a frame ({self.decoder.pending} bytes pending)")
                return None
            now = time.monotonic()
            self.last_bytes = now
            if self.frame_started is None:
                self.frame_started = now
            self.frames.extend(self.decoder.feed(data))
            if not self.decoder.pending:
                self.frame_started = None
            elif self.frames:
                self.frame_started = now   # one frame ended and the next began in this read
            self._check_timeouts(deadline)
        return self.frames.pop(0)

    def answered(self) -> None:
        """The gateway has just replied: the robot's silence is measured from now."""
        self.last_bytes = max(self.last_bytes, time.monotonic())

    def _check_timeouts(self, deadline: float | None) -> None:
        now = time.monotonic()
        if self.frame_started is not None and now - self.frame_started > self.settings.stall_timeout_s:
            raise proto.ProtocolError(proto.TIMEOUT, f"frame stalled: {self.decoder.pending} bytes in "
                                                     f"{now - self.frame_started:.1f} s, not complete within "
                                                     f"stall_timeout_s = {self.settings.stall_timeout_s}")
        if deadline is not None and now > deadline and not self.frames:
            raise proto.ProtocolError(proto.TIMEOUT, f"no hello within handshake_timeout_s = "
                                                     f"{self.settings.handshake_timeout_s}")
        idle = now - self.last_bytes
        if idle > 3 * self.settings.heartbeat_s:
            raise proto.ProtocolError(proto.TIMEOUT, f"silent for {idle:.1f} s (heartbeat is {self.settings.heartbeat_s} s)")


def _send_error(conn: socket.socket, err: proto.ProtocolError) -> None:
    try:
        conn.settimeout(0.5)
        conn.sendall(proto.encode_frame({"type": "error", "code": err.code, "message": err.message}))
    except OSError:
        pass  # the peer is gone or not reading: closing is all that is left
