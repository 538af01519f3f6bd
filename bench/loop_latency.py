"""Reactive loop latency: sensor frame in -> perception published -> command received ->
action frame out, through a real router and the real gateway process on loopback.

Side by side: the bare Zenoh round trip through the same router (what the bus alone costs),
and the simulator's own iterations per second (physics + camera). Then the same again,
loaded: the full experiment's brain running on the same machine with its evolvers
evolving free (as on a robot's own computer).

    python bench/loop_latency.py [--quick] [--no-loaded] [--mode client|peer] [--json PATH]
"""

from __future__ import annotations

import argparse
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


def gateway_loop(endpoint: str, port: int, image: bytes, n: int, mode: str) -> tuple[list[float], list[float]]:
    """(frame -> action round trips, frame -> perception at the controller) in seconds."""
    sent_at: dict[int, float] = {}
    perceived: list[float] = []
    with open_session(bus_options(endpoint, mode)) as s:
        pub = s.declare_publisher(keys.command("aibo"), encoding=MSGPACK, express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)

        def on_perception(sample) -> None:  # the fastest possible behaviour service
            p = decode(Perception, sample.payload.to_bytes())
            if p.seq in sent_at:
                perceived.append(time.perf_counter() - sent_at[p.seq])
            pub.put(encode(Command(seq=p.seq, actuators={"angular_speed": 0.1})))

        sub = s.declare_subscriber(keys.perception("aibo"), on_perception)
        sock = socket.create_connection(("127.0.0.1", port))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reader = sock.makefile("rb")

        def send(msg: dict) -> None:
            body = msgpack.packb(msg, use_bin_type=True)
            sock.sendall(struct.pack(">I", len(body)) + body)

        def receive() -> dict:
            (length,) = struct.unpack(">I", reader.read(4))
            return msgpack.unpackb(reader.read(length), raw=False)

        send({"type": "hello", "robot": "aibo", "protocol": 1})
        assert receive()["type"] == "welcome"
        rtts, sources = [], {}
        warmup = min(200, n // 5)
        for seq in range(n + warmup):
            frame = {"type": "sensors", "seq": seq, "time": seq * 0.8,
                     "camera": {"width": 160, "height": 120, "encoding": "rgb8", "data": image},
                     "sensors": {"head_angle": 0.0, "body_roll": 0.0, "body_pitch": 0.0,
                                 "battery": 0.9, "bump": 0.0}}
            t0 = time.perf_counter()
            sent_at[seq] = t0
            send(frame)
            reply = receive()
            if seq >= warmup:
                rtts.append(time.perf_counter() - t0)
                sources[reply["source"]] = sources.get(reply["source"], 0) + 1
        send({"type": "bye"})
        sock.close()
        sub.undeclare()
    if sources.get("command", 0) != n:
        print(f"warning: {n - sources.get('command', 0)} iterations fell back ({sources})", file=sys.stderr)
    return rtts, perceived[warmup:]


def bare_zenoh_rtt(endpoint: str, n: int, mode: str) -> list[float]:
    """Ping-pong of a perception-sized message between two sessions."""
    opts = bus_options(endpoint, mode)
    payload = encode(Perception(seq=0, stamp=0.0, sensors={f"s{i}": 0.0 for i in range(15)}))
    with open_session(opts) as a, open_session(opts) as b:
        echo = b.declare_publisher("bench/pong", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        sub_b = b.declare_subscriber("bench/ping", lambda s: echo.put(s.payload))
        got = threading.Semaphore(0)
        sub_a = a.declare_subscriber("bench/pong", lambda s: got.release())
        ping = a.declare_publisher("bench/ping", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        while not ping.matching_status.matching:
            time.sleep(0.01)
        out = []
        for i in range(n + 100):
            t0 = time.perf_counter()
            ping.put(payload)
            got.acquire()
            if i >= 100:
                out.append(time.perf_counter() - t0)
        sub_a.undeclare()
        sub_b.undeclare()
    return out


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
    """The gateway loop and the bare Zenoh round trip on a fresh router and gateway."""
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
        rtts, perceived = gateway_loop(endpoint, gport, image, n, mode)
        bare = bare_zenoh_rtt(endpoint, n, mode)
    finally:
        for proc in (gateway, router):
            proc.terminate()
            proc.wait(10)
    return {"loop": percentiles(rtts), "frame_to_perception": percentiles(perceived),
            "bare_zenoh_rtt": percentiles(bare)}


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
        ratio = loaded["loop"]["p99_ms"] / loaded["bare_zenoh_rtt"]["p99_ms"]
        print(f"loaded: loop p99 / bare round trip p99 = {ratio:.1f} (goal: within 3x)")
    print(f"{'simulator (physics + camera), iterations per second':<58} {sim_its:>7.1f}")
    result = {"iterations": n, "zenoh_mode": ns.mode, **idle, "loaded": loaded,
              "sim_iterations_per_s": sim_its, "sim_realtime_factor": sim_its * 0.8}
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
