"""Soak: the whole MDB (the paper deployment through `mdb up`, the robot never stopping)
for a while, sampling every process's resident memory and the loop's rate.

    python bench/soak.py [--quick] [--minutes M] [--json PATH]

Reports per process the resident memory at the start (after a warm-up), at the end and
its growth per minute, and the robot's iterations per second in each sampling window.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchlib import REPO, free_port

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, BusOptions, open_session
from mdb.status import collect


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def deployment(tmp: Path, zport: int) -> Path:
    rport = free_port()
    exp = (REPO / "deploy/experiments/paper.toml").read_text().replace("iterations = 300", "iterations = 0")
    exp = exp.replace("port = 7600", f"port = {rport}")
    (tmp / "paper.toml").write_text(exp)
    text = (REPO / "deploy/paper.toml").read_text().replace("deploy/experiments/paper.toml", str(tmp / "paper.toml"))
    text = text.replace('run_dir = "runs"', f'run_dir = "{tmp / "runs"}"').replace('rerun = "file"', 'rerun = "off"')
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{zport}").replace(
        '"--robot-config", "deploy/robots/aibo.toml"]', f'"--robot-config", "deploy/robots/aibo.toml", "--port", "{rport}"]')
    (tmp / "deploy.toml").write_text(text)
    return tmp / "deploy.toml"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="45 s instead of --minutes")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    duration = 45.0 if ns.quick else ns.minutes * 60
    warmup, every = (10.0, 5.0) if ns.quick else (30.0, 30.0)
    tmp = Path(tempfile.mkdtemp())
    zport = free_port()
    up = subprocess.Popen([sys.executable, "-m", "mdb", "up", str(deployment(tmp, zport))], cwd=REPO,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples: list[dict] = []
    iterations = [0]
    try:
        time.sleep(3)  # let the launcher start its router
        opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
        with open_session(opts) as s:
            lock = threading.Lock()

            def on_action(_):
                with lock:
                    iterations[0] += 1

            sub = s.declare_subscriber(keys.action("aibo"), on_action)
            time.sleep(warmup)
            t0 = time.monotonic()
            last_n, last_t = iterations[0], t0
            while time.monotonic() - t0 < duration:
                time.sleep(every)
                now = time.monotonic()
                entries = collect(s, "aibo", timeout=2.0)
                rss = {f"{e.service}/{e.instance}": rss_mb(e.status.pid) for e in entries if e.status}
                n = iterations[0]
                samples.append({"t_s": round(now - t0, 1), "iterations_per_s": (n - last_n) / (now - last_t),
                                "rss_mb": rss})
                last_n, last_t = n, now
            sub.undeclare()
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(120)
    minutes = max(samples[-1]["t_s"] - samples[0]["t_s"], 1e-9) / 60 if len(samples) > 1 else 1.0
    procs = sorted({p for smp in samples for p in smp["rss_mb"]})
    table = {}
    for p in procs:
        series = [smp["rss_mb"].get(p) for smp in samples if smp["rss_mb"].get(p) is not None]
        if series:
            table[p] = {"rss_start_mb": series[0], "rss_end_mb": series[-1], "rss_max_mb": max(series),
                        "growth_mb_per_min": (series[-1] - series[0]) / minutes}
    rates = [smp["iterations_per_s"] for smp in samples]
    result = {"duration_s": duration, "samples": samples, "processes": table,
              "iterations_per_s_min": min(rates) if rates else None,
              "iterations_per_s_mean": sum(rates) / len(rates) if rates else None}
    print(f"\nSoak: the paper deployment for {duration / 60:.1f} min after {warmup:.0f} s of warm-up")
    print(f"{'process':<34} {'start MB':>9} {'end MB':>8} {'max MB':>8} {'MB/min':>8}")
    for p, r in table.items():
        print(f"{p:<34} {r['rss_start_mb']:>9.1f} {r['rss_end_mb']:>8.1f} {r['rss_max_mb']:>8.1f} "
              f"{r['growth_mb_per_min']:>8.2f}")
    if rates:
        print(f"robot iterations/s per window: min {min(rates):.2f}, mean {result['iterations_per_s_mean']:.2f}")
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
