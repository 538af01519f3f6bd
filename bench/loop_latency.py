"""Reactive loop latency: sensor frame in -> perception published -> command received ->
action frame out, through a real router and the real gateway process on loopback.

Side by side: the bare Zenoh round trip through the same router (what the bus alone costs),
and the simulator's own iterations per second (physics + camera).

    python bench/loop_latency.py [--quick] [--json PATH]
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
from benchlib import free_port, percentiles, start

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (well under a minute)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--mode", choices=["client", "peer"], default="client",
                    help="Zenoh mode of the gateway and the controller (client: through the router)")
    ns = ap.parse_args(argv)
    n = ns.iterations or (1000 if ns.quick else 5000)

    zport, gport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    router = start(["router", "--listen", endpoint], ready="listening on")
    gateway = start(["run", "robot_gateway", "--connect", endpoint, "--port", str(gport),
                     "--command-timeout-ms", "1000", "--log-level", "WARNING", *mode_args(ns.mode)])
    try:
        for _ in range(200):  # the gateway's TCP port answers once it is up
            try:
                socket.create_connection(("127.0.0.1", gport), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        image = camera_frame()
        time.sleep(0.5)  # let the gateway's command subscription meet our publisher
        rtts, perceived = gateway_loop(endpoint, gport, image, n, ns.mode)
        bare = bare_zenoh_rtt(endpoint, n, ns.mode)
    finally:
        for proc in (gateway, router):
            proc.terminate()
            proc.wait(10)
    sim_its = sim_rate(50 if ns.quick else 200)

    rows = {
        "gateway loop (frame in -> action out)": percentiles(rtts),
        "  of which frame in -> perception at the controller": percentiles(perceived),
        "bare zenoh round trip, same sessions' mode": percentiles(bare),
    }
    print(f"\nReactive loop on loopback, {n} iterations, 160x120 camera frames, zenoh {ns.mode} mode")
    print(f"{'path':<52} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for name, r in rows.items():
        print(f"{name:<52} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['max_ms']:>8.3f}")
    print(f"{'simulator (physics + camera), iterations per second':<52} {sim_its:>8.1f}")
    result = {
        "iterations": n,
        "zenoh_mode": ns.mode,
        "loop": rows["gateway loop (frame in -> action out)"],
        "frame_to_perception": rows["  of which frame in -> perception at the controller"],
        "bare_zenoh_rtt": rows["bare zenoh round trip, same sessions' mode"],
        "sim_iterations_per_s": sim_its,
        "sim_realtime_factor": sim_its * 0.8,
    }
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
