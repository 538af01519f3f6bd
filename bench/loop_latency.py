"""Reactive loop latency: sensor frame in -> perception published -> command received ->
action frame out, through a real router and the real gateway process on loopback.

Side by side: the bare Zenoh round trip through the same router (what the bus alone costs),
and the simulator's own iterations per second (physics + camera). Then the same again,
loaded: the full experiment's brain running on the same machine with its evolvers
evolving free (as on a robot's own computer). The loop and the bare round trip alternate
in blocks on the same sessions, so that the two see the same phases of the load.

    python bench/loop_latency.py [--quick] [--no-loaded] [--mode client|peer] [--json PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from benchlib import free_port, isolated_deployment, percentiles, start

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, MSGPACK, BusOptions, open_session
from mdb.messages import Command, Perception, decode, encode

# The loop and the bare round trip alternate in blocks of at least this many iterations
# (a block's p99 needs a few hundred samples), at most MAX_BLOCKS of them.
BLOCK = 250
MAX_BLOCKS = 10


def block_count(n: int) -> int:
    return max(1, min(MAX_BLOCKS, n // BLOCK))


def camera_frame() -> bytes:
    """A real camera image of the default world (160x120), so perception does real work."""
    from sim.world import World, WorldConfig

    with World(WorldConfig()) as w:
        w.reset(0)
        return w.render().tobytes()


def bus_options(endpoint: str, mode: str) -> BusOptions:
    listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
    return BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[endpoint], mode=mode, listen=listen)


def mode_args(mode: str) -> list[str]:
    return ["--mode", "peer", "--listen", "tcp/127.0.0.1:0"] if mode == "peer" else []


class GatewayLoop:
    """The robot side and the fastest possible behaviour service, in this process: frames
    go to the gateway over TCP, the perception comes back over the bus and is answered at
    once with a command, the action frame comes back over TCP."""

    def __init__(self, endpoint: str, port: int, image: bytes, mode: str) -> None:
        self.image = image
        self.sent_at: dict[int, float] = {}
        self.perceived: dict[int, float] = {}
        self.sources: dict[str, int] = {}
        self.seq = 0
        self.stack = contextlib.ExitStack()
        self.session = self.stack.enter_context(open_session(bus_options(endpoint, mode)))
        self.pub = self.session.declare_publisher(keys.command("aibo"), encoding=MSGPACK, express=True,
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self.sub = self.session.declare_subscriber(keys.perception("aibo"), self._on_perception)
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.reader = self.sock.makefile("rb")
        self._send({"type": "hello", "robot": "aibo", "protocol": 1})
        assert self._receive()["type"] == "welcome"

    def _on_perception(self, sample) -> None:
        p = decode(Perception, sample.payload.to_bytes())
        if p.seq in self.sent_at:
            self.perceived[p.seq] = time.perf_counter() - self.sent_at[p.seq]
        self.pub.put(encode(Command(seq=p.seq, actuators={"angular_speed": 0.1})))

    def _send(self, msg: dict) -> None:
        body = msgpack.packb(msg, use_bin_type=True)
        self.sock.sendall(struct.pack(">I", len(body)) + body)

    def _receive(self) -> dict:
        (length,) = struct.unpack(">I", self.reader.read(4))
        return msgpack.unpackb(self.reader.read(length), raw=False)

    def run(self, n: int) -> tuple[list[float], list[float]]:
        """``n`` iterations: (frame -> action round trips, frame -> perception at the
        controller) in seconds."""
        rtts, first = [], self.seq
        for _ in range(n):
            seq, self.seq = self.seq, self.seq + 1
            frame = {"type": "sensors", "seq": seq, "time": seq * 0.8,
                     "camera": {"width": 160, "height": 120, "encoding": "rgb8", "data": self.image},
                     "sensors": {"head_angle": 0.0, "body_roll": 0.0, "body_pitch": 0.0,
                                 "battery": 0.9, "bump": 0.0}}
            t0 = time.perf_counter()
            self.sent_at[seq] = t0
            self._send(frame)
            reply = self._receive()
            rtts.append(time.perf_counter() - t0)
            self.sources[reply["source"]] = self.sources.get(reply["source"], 0) + 1
        return rtts, [self.perceived[s] for s in range(first, self.seq) if s in self.perceived]

    def close(self) -> None:
        self._send({"type": "bye"})
        self.sock.close()
        self.sub.undeclare()
        self.stack.close()
        if self.sources.get("command", 0) != self.seq:
            print(f"warning: {self.seq - self.sources.get('command', 0)} iterations fell back ({self.sources})",
                  file=sys.stderr)


class BareRoundTrip:
    """Ping-pong of a perception-sized message between two sessions through the same router."""

    def __init__(self, endpoint: str, mode: str) -> None:
        opts = bus_options(endpoint, mode)
        self.payload = encode(Perception(seq=0, stamp=0.0, sensors={f"s{i}": 0.0 for i in range(15)}))
        self.stack = contextlib.ExitStack()
        self.a = self.stack.enter_context(open_session(opts))
        self.b = self.stack.enter_context(open_session(opts))
        echo = self.b.declare_publisher("bench/pong", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sub_b = self.b.declare_subscriber("bench/ping", lambda s: echo.put(s.payload))
        self.got = threading.Semaphore(0)
        self.sub_a = self.a.declare_subscriber("bench/pong", lambda s: self.got.release())
        self.ping = self.a.declare_publisher("bench/ping", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        while not self.ping.matching_status.matching:
            time.sleep(0.01)

    def run(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            self.ping.put(self.payload)
            self.got.acquire()
            out.append(time.perf_counter() - t0)
        return out

    def close(self) -> None:
        self.sub_a.undeclare()
        self.sub_b.undeclare()
        self.stack.close()


def sim_rate(iterations: int) -> float:
    from sim.world import World, WorldConfig

    with World(WorldConfig()) as w:
        w.reset(0)
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for _ in range(iterations):
            w.step({"angular_speed": float(rng.uniform(-0.25, 0.25))})
        return iterations / (time.perf_counter() - t0)


def measure(n: int, mode: str) -> dict[str, dict]:
    """The gateway loop and the bare Zenoh round trip on a fresh router and gateway,
    alternating in blocks (:func:`block_count`) of the same length, so that both see the same
    machine: under load, one measured after the other met another phase of the load."""
    zport, gport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    router = start(["router", "--listen", endpoint], ready="listening on")
    gateway = start(["run", "robot_gateway", "--connect", endpoint, "--port", str(gport),
                     "--command-timeout-ms", "1000", "--log-level", "WARNING", *mode_args(mode)])
    try:
        for _ in range(200):  # the gateway's TCP port answers once it is up
            try:
                socket.create_connection(("127.0.0.1", gport), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        image = camera_frame()
        time.sleep(0.5)  # let the gateway's command subscription meet our publisher
        loop, bare = GatewayLoop(endpoint, gport, image, mode), BareRoundTrip(endpoint, mode)
        try:
            loop.run(min(200, n // 5))   # warm-up: connections, caches, the gateway's first frames
            bare.run(100)
            rtts, perceived, pings, ratios = [], [], [], []
            blocks = block_count(n)
            per_block = n // blocks
            for _ in range(blocks):
                r, p = loop.run(per_block)
                b = bare.run(per_block)
                rtts += r
                perceived += p
                pings += b
                ratios.append(float(np.percentile(r, 99) / np.percentile(b, 99)))
        finally:
            bare.close()
            loop.close()
    finally:
        for proc in (gateway, router):
            proc.terminate()
            proc.wait(10)
    loop_p, bare_p = percentiles(rtts), percentiles(pings)
    return {"loop": loop_p, "frame_to_perception": percentiles(perceived), "bare_zenoh_rtt": bare_p,
            "p99_ratio": loop_p["p99_ms"] / bare_p["p99_ms"], "block_iterations": per_block,
            "block_p99_ratios": ratios, "block_p99_ratio_median": float(np.median(ratios))}


class Load:
    """The full experiment's brain on this machine, its evolvers running free (a generation
    after another, not per STM version), fed by the simulated robot: what a robot's own
    computer carries beside the reactive loop. Its own router and ports."""

    def __init__(self) -> None:
        import tempfile

        self.tmp = Path(tempfile.mkdtemp(prefix="mdb-load-"))
        # No oracle reference run after the load's robot stops: it only slows the close.
        path, zport = isolated_deployment(self.tmp, "full", {'pace = "per_version"': 'pace = "continuous"',
                                                             "iterations = 600": "iterations = 0",
                                                             "oracle_reference = true": "oracle_reference = false"})
        self.endpoint = f"tcp/127.0.0.1:{zport}"
        self.proc = start(["up", str(path)], quiet=True)

    def wait_busy(self, timeout: float = 120.0) -> None:
        """Until every evolver of the load has published a best (they are evolving)."""
        from mdb.bus import BusError

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                with open_session(BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[self.endpoint])) as s:
                    seen: set[str] = set()
                    sub = s.declare_subscriber(keys.model_best("aibo", "*", "*"),
                                               lambda sample: seen.add(str(sample.key_expr)))
                    while time.monotonic() < deadline and len(seen) < 6:
                        time.sleep(0.2)
                    sub.undeclare()
                    if len(seen) >= 6:
                        return
            except BusError:
                time.sleep(0.5)
        raise SystemExit("the load's evolvers did not start evolving")

    def close(self) -> None:
        # The load has nothing to keep: kill its launcher, and its processes (supervised:
        # they get SIGTERM when it dies) stop together instead of one after the other
        # (20 s), which kept --quick over a minute.
        self.proc.kill()
        self.proc.wait(60)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (well under a minute)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--mode", choices=["client", "peer"], default="client",
                    help="Zenoh mode of the gateway and the controller (client: through the router)")
    ap.add_argument("--no-loaded", dest="loaded", action="store_false",
                    help="skip the loaded scenario (the full experiment's evolvers running free beside the loop)")
    ns = ap.parse_args(argv)
    n = ns.iterations or (500 if ns.quick else 5000)
    sim_its = sim_rate(20 if ns.quick else 200)   # first: nothing else runs yet
    idle = measure(n, ns.mode)
    loaded = None
    if ns.loaded:
        load = Load()
        try:
            load.wait_busy()
            loaded = measure(n, ns.mode)
        finally:
            load.close()

    print(f"\nReactive loop on loopback, {n} iterations, 160x120 camera frames, zenoh {ns.mode} mode")
    print(f"{'path':<58} {'p50 ms':>7} {'p99 ms':>7} {'p99.9':>7} {'max ms':>7}")
    names = {"loop": "gateway loop (frame in -> action out)",
             "frame_to_perception": "  of which frame in -> perception at the controller",
             "bare_zenoh_rtt": "bare zenoh round trip, same sessions' mode"}
    for label, figures in (("", idle), ("loaded: ", loaded)):
        if figures is None:
            continue
        for key, name in names.items():
            r = figures[key]
            print(f"{label + name:<58} {r['p50_ms']:>7.3f} {r['p99_ms']:>7.3f} {r['p999_ms']:>7.3f} {r['max_ms']:>7.3f}")
    if loaded is not None:
        blocks = loaded["block_p99_ratios"]
        print(f"loaded: loop p99 / bare round trip p99 = {loaded['p99_ratio']:.1f} (goal: within 3x); per block "
              f"of {loaded['block_iterations']}: median {loaded['block_p99_ratio_median']:.1f}, "
              f"{min(blocks):.1f} to {max(blocks):.1f}")
    print(f"{'simulator (physics + camera), iterations per second':<58} {sim_its:>7.1f}")
    result = {"iterations": n, "zenoh_mode": ns.mode, **idle, "loaded": loaded,
              "sim_iterations_per_s": sim_its, "sim_realtime_factor": sim_its * 0.8}
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
