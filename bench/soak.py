"""Soak: the whole MDB (the paper deployment through `mdb up`, the robot never stopping)
for a while, sampling every process's resident memory, threads and open file descriptors
and the loop's rate; optionally a random service is SIGKILLed every few minutes (the
launcher restarts it).

    python bench/soak.py [--quick] [--minutes M] [--kill-every MIN] [--seed N] [--json PATH]

Reports per process (by service and instance, across its restarts) the resident memory,
threads and descriptors at the start (after a warm-up) and at the end, memory growth per
minute, the kills, and the robot's iterations per second in every 5-minute window (every
sampling window with --quick).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchlib import REPO, isolated_deployment

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, BusOptions, open_session
from mdb.status import collect


def proc_figures(pid: int) -> dict | None:
    """Resident memory (MB), threads and open file descriptors of ``pid``."""
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if ":" in line)
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    return {"rss_mb": int(fields["VmRSS"].split()[0]) / 1024, "threads": int(fields["Threads"]), "fds": fds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 s instead of --minutes (with start and stop, within a minute)")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--kill-every", type=float, default=0.0, metavar="MIN",
                    help="SIGKILL a random service (not the router, not the robot) every MIN minutes")
    ap.add_argument("--seed", type=int, default=0, help="which services are killed")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    duration = 30.0 if ns.quick else ns.minutes * 60
    warmup, every = (10.0, 5.0) if ns.quick else (30.0, 30.0)
    window_s = every if ns.quick else 300.0
    rng = random.Random(ns.seed)
    kills: list[dict] = []
    tmp = Path(tempfile.mkdtemp())
    path, zport = isolated_deployment(tmp, "paper", {"iterations = 300": "iterations = 0"})
    up = subprocess.Popen([sys.executable, "-m", "mdb", "up", str(path)], cwd=REPO,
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
            next_kill = t0 + ns.kill_every * 60 if ns.kill_every > 0 else float("inf")
            while time.monotonic() - t0 < duration:
                time.sleep(every)
                now = time.monotonic()
                entries = collect(s, "aibo", timeout=2.0)
                figures = {f"{e.service}/{e.instance}": proc_figures(e.status.pid) for e in entries if e.status}
                n = iterations[0]
                samples.append({"t_s": round(now - t0, 1), "iterations": n,
                                "iterations_per_s": (n - last_n) / (now - last_t),
                                "processes": {k: v for k, v in figures.items() if v is not None}})
                last_n, last_t = n, now
                if now >= next_kill:
                    victims = sorted((e for e in entries if e.status), key=lambda e: f"{e.service}/{e.instance}")
                    if victims:
                        v = rng.choice(victims)
                        os.kill(v.status.pid, signal.SIGKILL)
                        kills.append({"t_s": round(now - t0, 1), "process": f"{v.service}/{v.instance}"})
                    next_kill += ns.kill_every * 60
            sub.undeclare()
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(120)
    minutes = max(samples[-1]["t_s"] - samples[0]["t_s"], 1e-9) / 60 if len(samples) > 1 else 1.0
    procs = sorted({p for smp in samples for p in smp["processes"]})
    table = {}
    for p in procs:
        series = [smp["processes"][p] for smp in samples if p in smp["processes"]]
        if series:
            first, last = series[0], series[-1]
            table[p] = {"rss_start_mb": first["rss_mb"], "rss_end_mb": last["rss_mb"],
                        "rss_max_mb": max(x["rss_mb"] for x in series),
                        "growth_mb_per_min": (last["rss_mb"] - first["rss_mb"]) / minutes,
                        "threads_start": first["threads"], "threads_end": last["threads"],
                        "threads_max": max(x["threads"] for x in series),
                        "fds_start": first["fds"], "fds_end": last["fds"], "fds_max": max(x["fds"] for x in series),
                        "killed": sum(k["process"] == p for k in kills)}
    windows = []   # the robot's rate in each window of window_s, from the cumulative counts
    start_t, start_n = (samples[0]["t_s"], samples[0]["iterations"]) if samples else (0.0, 0)
    for smp in samples[1:]:
        if smp["t_s"] - start_t >= window_s - 1e-6 or smp is samples[-1]:
            windows.append({"from_s": start_t, "to_s": smp["t_s"],
                            "iterations_per_s": (smp["iterations"] - start_n) / max(smp["t_s"] - start_t, 1e-9)})
            start_t, start_n = smp["t_s"], smp["iterations"]
    rates = [w["iterations_per_s"] for w in windows]
    result = {"duration_s": duration, "kill_every_min": ns.kill_every, "kills": kills, "samples": samples,
              "processes": table, "windows": windows,
              "iterations_per_s_min": min(rates) if rates else None,
              "iterations_per_s_mean": sum(rates) / len(rates) if rates else None}
    print(f"\nSoak: the paper deployment for {duration / 60:.1f} min after {warmup:.0f} s of warm-up; "
          f"{len(kills)} services SIGKILLed")
    print(f"{'process':<30} {'MB start':>8} {'end':>7} {'MB/min':>7} {'threads':>9} {'fds':>9} {'killed':>6}")
    for p, r in table.items():
        print(f"{p:<30} {r['rss_start_mb']:>8.1f} {r['rss_end_mb']:>7.1f} {r['growth_mb_per_min']:>7.2f} "
              f"{r['threads_start']:>4}->{r['threads_end']:<4} {r['fds_start']:>4}->{r['fds_end']:<4} {r['killed']:>6}")
    if rates:
        print(f"robot iterations/s per {window_s / 60:g}-minute window: "
              + " ".join(f"{w['iterations_per_s']:.2f}" for w in windows))
    if ns.json:
        Path(ns.json).parent.mkdir(parents=True, exist_ok=True)
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
