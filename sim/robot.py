"""The simulated robot's own processor: it only senses and acts, over TCP, like hardware.

It speaks the robot protocol of the README with nothing but ``socket`` and plain
``msgpack`` (no MDB bus code), so a robot in any language can do the same: hello ->
welcome, then one sensors frame per iteration answered by one action frame. When the
gateway goes away it reconnects and resends the frame it was waiting on.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import msgspec

from mdb import config as cfg
from mdb.digest import Digest
from mdb.logs import setup_logging
from mdb.run_context import RunContext, add_run_arguments
from mdb.signals import on_stop_signals
from mdb.trace import open_recording
from sim import summary as run_summary
from sim.records import SensorFrame, iterations_of
from sim.reference import oracle_catches
from sim.world import World, WorldConfig

log = logging.getLogger("mdb.sim")
PROTOCOL = 1


class SimConfig(cfg.Config):
    host: str = "127.0.0.1"
    port: int = 7600
    robot: str = "aibo"
    token: str = ""
    iterations: int = 0              # 0: run until stopped
    seed: int | None = None          # the world's seed; None: the run seed
    connect_timeout_s: float = 30.0  # give up when no gateway answers for this long
    summary: str = ""                # write the ground-truth summary (JSON) here
    period_s: float = 0.0            # the robot's own period: at least this long per iteration (wall time)
    # After the run, the same seeded world driven by an oracle (steering with the true
    # bearing): its catches go into the summary, to compare the learner's with.
    oracle_reference: bool = False
    world: WorldConfig = WorldConfig()


class GatewayError(Exception):
    """The gateway sent an error frame."""


class Stopped(Exception):
    """SIGINT/SIGTERM arrived while waiting for the gateway."""


class Connection:
    """Length-prefixed MessagePack frames on a TCP socket (plain msgpack, as any robot)."""

    def __init__(self, host: str, port: int, timeout: float | None = 30.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)  # a dead gateway still shows
        self.sock.settimeout(timeout)

    def send(self, message: dict[str, Any]) -> None:
        body = msgpack.packb(message, use_bin_type=True)
        self.sock.sendall(struct.pack(">I", len(body)) + body)

    def _exactly(self, n: int) -> bytes:
        chunks, got = [], 0
        while got < n:
            chunk = self.sock.recv(n - got)
            if not chunk:
                raise ConnectionError("gateway closed the connection")
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def receive(self) -> dict[str, Any]:
        (length,) = struct.unpack(">I", self._exactly(4))
        message = msgpack.unpackb(self._exactly(length), raw=False)
        if message.get("type") == "error":
            raise GatewayError(f"{message.get('code')}: {message.get('message')}")
        return message

    def close(self) -> None:
        self.sock.close()


class SimRobot:
    """In a lockstep run the robot waits for each action as long as the gateway takes,
    with no period of its own; free-running it keeps its period and gives up on a silent
    gateway after ``connect_timeout_s``."""

    def __init__(self, config: SimConfig, stop: threading.Event | None = None,
                 run: RunContext | None = None) -> None:
        self.config = config
        self.run_context = run or RunContext()
        self.seed = self.run_context.seed if config.seed is None else config.seed
        self.lockstep = self.run_context.lockstep
        self.world = World(config.world)
        self.stop = stop or threading.Event()
        self.rec = open_recording(f"sim-{config.robot}", self.run_context)
        self.conn: Connection | None = None
        self.reconnects = 0
        self._lost_in_a_row = 0   # connections lost in a row without an answer
        # Added to the world's iteration to make the frame's seq: a simulator restarted while
        # the gateway runs goes on from the welcome's next_seq, as the protocol asks of a
        # robot that lost count. Fixed once this process has sent its first frame.
        self.seq_offset = 0
        self._sent_any = False
        self.sources: dict[str, int] = {}
        self.actions = Digest()

    def _connect(self) -> Connection:
        c = self.config
        deadline = time.monotonic() + c.connect_timeout_s
        delay = 0.1
        while not self.stop.is_set():
            try:
                conn = Connection(c.host, c.port, timeout=None if self.lockstep else 30.0)
                conn.send({"type": "hello", "robot": c.robot, "protocol": PROTOCOL, "token": c.token})
                welcome = conn.receive()
                if welcome.get("type") != "welcome":
                    raise ConnectionError(f"expected welcome, got {welcome.get('type')!r}")
                log.info("connected to the gateway at %s:%d", c.host, c.port)
                if not self._sent_any:
                    self.seq_offset = max(0, int(welcome.get("next_seq", 0)))
                    if self.seq_offset:
                        log.info("the gateway has seen this robot before: seq goes on from %d", self.seq_offset)
                return conn
            except (ConnectionError, OSError) as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no gateway at {c.host}:{c.port} for {c.connect_timeout_s} s ({exc})")
                time.sleep(delay)  # reconnect back-off: the gateway is (re)starting
                delay = min(delay * 2, 1.0)
        raise Stopped()

    def _exchange(self, frame: SensorFrame) -> dict[str, Any]:
        """Send one sensors frame, return the action for it (reconnecting as needed)."""
        while True:
            if self.conn is None:
                self.conn = self._connect()
            message = frame.message()
            message["seq"] = seq = frame.seq + self.seq_offset
            try:
                self.conn.send(message)
                self._sent_any = True
                while True:
                    reply = self.conn.receive()
                    if reply.get("type") == "action" and reply.get("seq") == seq:
                        self._lost_in_a_row = 0
                        return reply
            except (ConnectionError, OSError) as exc:
                log.warning("lost the gateway (%s); reconnecting", exc)
                self.conn.close()
                self.conn = None
                self.reconnects += 1
                # Back off while connections are lost before any answer (a gateway that
                # accepts and drops us at once), as _connect does for refused connections.
                self._lost_in_a_row += 1
                if self._lost_in_a_row > 1 and self.stop.wait(min(0.1 * 2 ** (self._lost_in_a_row - 2), 1.0)):
                    raise Stopped()

    def run(self) -> dict[str, Any]:
        c = self.config
        frame = self.world.reset(self.seed)
        started = time.perf_counter()
        try:
            while not self.stop.is_set() and (c.iterations <= 0 or self.world.seq < c.iterations):
                try:
                    reply = self._exchange(frame)
                except Stopped:
                    break
                source = reply.get("source", "?")
                self.sources[source] = self.sources.get(source, 0) + 1
                actuators = reply.get("actuators", {})
                self.actions.add([frame.seq, {k: float(v) for k, v in sorted(actuators.items())}, source])
                frame = self.world.step(actuators)
                self._trace()
                if c.period_s > 0 and not self.lockstep:  # a real robot iterates at its own pace
                    next_at = getattr(self, "_next_at", time.monotonic()) + c.period_s
                    self.stop.wait(max(0.0, next_at - time.monotonic()))
                    self._next_at = max(next_at, time.monotonic() - c.period_s)
            if self.conn is not None:
                try:
                    self.conn.send({"type": "bye"})
                except OSError:
                    pass  # the gateway is already gone
        finally:
            if self.conn is not None:
                self.conn.close()
        summary = self.summary(time.perf_counter() - started)
        if c.oracle_reference and summary["iterations"]:
            if self.stop.is_set():
                # Asked to stop: the launcher kills what has not stopped within its stop
                # timeout, and driving the oracle through the run again can take longer on
                # a busy machine, so the summary would be lost with it (seen in CI-like load).
                log.info("stopped: no oracle comparison for this run")
            else:
                log.info("driving the same seeded world with the oracle, for comparison")
                summary["oracle_catches"] = oracle_catches(c.world, self.seed, summary["iterations"])
        summary["learned"] = run_summary.learned(summary["iterations"], summary["catch_iterations"],
                                                 summary.get("oracle_catches"))
        summary["report"] = run_summary.report(summary)
        return summary

    def summary(self, wall_s: float) -> dict[str, Any]:
        w = self.world
        events = w.events
        return {
            "robot": self.config.robot, "seed": self.seed, "timing": self.run_context.timing, "iterations": w.seq,
            "sim_time_s": round(w.time, 3), "wall_time_s": round(wall_s, 3),
            "iterations_per_s": round(w.seq / wall_s, 2) if wall_s > 0 else 0.0,
            "catches": w.truth.catches,
            "lost": len(iterations_of(events, "lost")),
            "robot_moved": len(iterations_of(events, "robot_moved")),
            "battery": round(w.battery, 4), "upright": w.truth.upright,
            "action_sources": self.sources, "reconnects": self.reconnects,
            "catch_iterations": iterations_of(events, "catch"),
            "actions": self.actions.summary(), "events": [e.as_dict() for e in events],
        }

    def _trace(self) -> None:
        if self.rec is None:
            return
        import rerun as rr

        t, rec, base = self.world.truth, self.rec, f"sim/{self.config.robot}"
        rec.set_time("iteration", sequence=self.world.seq)
        rec.set_time("sim_time", duration=t.time)
        heading = (math.cos(t.robot_yaw) * 0.25, math.sin(t.robot_yaw) * 0.25)
        rec.log(f"{base}/world/robot", rr.Arrows2D(origins=[t.robot_xy], vectors=[heading],
                                                   colors=[(230, 230, 240)], labels=["robot"]))
        rec.log(f"{base}/world/ball", rr.Points2D([t.ball_xy], radii=[self.config.world.ball_radius],
                                                  colors=[(255, 102, 178)]))
        rec.log(f"{base}/world/dock", rr.Points2D([t.dock_xy], radii=[self.config.world.dock_radius],
                                                  colors=[(40, 90, 240)]))
        rec.log(f"{base}/world/path", rr.LineStrips2D([t.path[-2000:]], colors=[(150, 150, 150)]))
        rec.log(f"{base}/truth/catches", rr.Scalars(t.catches))
        rec.log(f"{base}/truth/ball_distance", rr.Scalars(t.ball_distance))
        rec.log(f"{base}/truth/ball_bearing", rr.Scalars(t.ball_bearing))
        rec.log(f"{base}/truth/battery", rr.Scalars(self.world.battery))

    def close(self) -> None:
        self.world.close()
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mdb sim", description="The simulated AIBO-like robot (a TCP client of the gateway).")
    parser.add_argument("--config", metavar="FILE", help="TOML file; its [sim] table (or the whole file)")
    parser.add_argument("--gui", action="store_true", help="show the PyBullet window")
    parser.add_argument("--log-level", default=None)
    add_run_arguments(parser)
    cfg.add_arguments(parser, SimConfig, skip=("seed",))
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    setup_logging("sim", ns.log_level)
    try:
        section = None
        if ns.config:
            ns.config = cfg.resolve_path(ns.config)
            section = "sim" if isinstance(cfg.read_toml(ns.config).get("sim"), dict) else None
        conf = cfg.from_args(ns, SimConfig, ns.config, section)
        if ns.gui:
            conf = msgspec.structs.replace(conf, world=msgspec.structs.replace(conf.world, gui=True))
        run = RunContext.from_env().with_args(ns)
    except (cfg.ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    on_stop_signals(lambda _signum: stop.set())  # before the world is built: that takes a while
    robot = SimRobot(conf, stop, run)
    try:
        summary = robot.run()
    except (ConnectionError, GatewayError) as exc:
        log.error("%s", exc)
        return 1
    finally:
        robot.close()
    log.info("done: %d iterations, %d catches, %.1f it/s", summary["iterations"], summary["catches"],
             summary["iterations_per_s"])
    path = conf.summary
    if not path and run.run_dir is not None:  # started by the launcher
        path = str(run.run_dir / f"{os.environ.get('MDB_INSTANCE', 'robot')}-summary.json")
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(summary, indent=2))
    return 0
