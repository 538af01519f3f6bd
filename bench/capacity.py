"""Capacity: what the brain costs per robot iteration, and what one machine sustains.

Part 1, cost: the paper deployment through `mdb up --lockstep` (real processes, real bus):
CPU time (user + system, from /proc) of every process per robot iteration, over the
iterations after a warm-up, split by service.

Part 2, what one machine sustains: the same deployment free-running at the robot's period
(10 iterations/s) with more islands per model, larger populations and more generations
per STM version. A configuration is sustained when the robot kept its period (its rate
within 2 % of 10/s) and at least 99 % of the iterations were decided by the brain's
command, not by the gateway's fallback (both after a warm-up of 20 iterations). The table is
what to read before adding a machine. The simulated robot's own process is not counted: it
stands for the robot's computer.

    python bench/capacity.py [--quick] [--iterations N] [--json PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchlib import REPO, isolated_deployment, write_json

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, BusOptions, BusError, open_session
from mdb.messages import Action, MessageError, decode
from mdb.status import collect

TICK = os.sysconf("SC_CLK_TCK")
MODELS = {"w_ball_distance": "distance", "w_ball_angle": "angle", "s_satisfaction": "satisfaction"}


def cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK   # utime, stime


def deployment(tmp: Path, iterations: int, islands: int, population: int, generations: int) -> tuple[Path, int]:
    """deploy/paper.toml with ``islands`` per model, the population and generations given."""
    extra = "".join(f'\n[[process]]\nname = "evolver-{short}-{i}"\ncommand = ["run", "evolver", "--config", '
                    f'"{tmp / "exp.toml"}", "--model", "{model}"]\n'
                    for model, short in MODELS.items() for i in range(2, islands + 1))
    return isolated_deployment(tmp, "paper", {"iterations = 300": f"iterations = {iterations}",
                                              "generations_per_version = 20": f"generations_per_version = {generations}",
                                              "population = 20": f"population = {population}"}, extra)


def run(iterations: int, islands: int = 1, population: int = 20, generations: int = 20,
        lockstep: bool = False, warmup: int = 20) -> dict:
    """One run; per-process CPU per iteration after ``warmup`` iterations, and the robot's figures."""
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        path, zport = deployment(tmp, iterations, islands, population, generations)
        args = [sys.executable, "-m", "mdb", "up", str(path), "--run-id", "capacity"] + (["--lockstep"] if lockstep else [])
        up = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={k: v for k, v in os.environ.items() if not k.startswith("MDB_")})
        seen = {"n": 0, "after_warmup": 0, "commanded_after_warmup": 0}
        lock = threading.Lock()
        first: dict[str, float] = {}
        last: dict[str, float] = {}
        start_n = end_n = None
        try:
            opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
            with contextlib.ExitStack() as stack:
                s = None
                # The launcher's router is starting. open_session connects when entered, so
                # the retry wraps the entering (a bare call would only build the manager).
                for _ in range(200):
                    try:
                        s = stack.enter_context(open_session(opts))
                        break
                    except BusError:
                        time.sleep(0.1)
                if s is None:
                    raise SystemExit("the deployment's router did not come up")

                def on_action(sample):
                    try:
                        source = decode(Action, sample.payload.to_bytes()).source
                    except MessageError:
                        return
                    with lock:
                        seen["n"] += 1
                        if seen["n"] > warmup:
                            seen["after_warmup"] += 1
                            seen["commanded_after_warmup"] += source == "command"

                sub = s.declare_subscriber(keys.action("aibo"), on_action)
                pids: dict[str, int] = {}
                while up.poll() is None:
                    time.sleep(0.5)
                    with lock:
                        n = seen["n"]
                    if n >= warmup and start_n is None:
                        pids = {f"{e.service}/{e.instance}": e.status.pid for e in collect(s, "aibo", timeout=2.0)
                                if e.status}
                        pids["launcher+router"] = up.pid
                        first = {k: c for k, pid in pids.items() if (c := cpu_s(pid)) is not None}
                        start_n = n
                    if start_n is not None:
                        now = {k: c for k, pid in pids.items() if (c := cpu_s(pid)) is not None}
                        if now:
                            last.update(now)
                            end_n = n
                sub.undeclare()
        finally:
            if up.poll() is None:
                up.kill()
            up.wait(60)
        robot = json.loads((tmp / "runs" / "capacity" / "robot-summary.json").read_text())
    counted = (end_n or 0) - (start_n or 0)
    per_it = {k: (last[k] - first[k]) * 1000 / counted for k in first if k in last} if counted > 0 else {}
    return {"islands_per_model": islands, "population": population, "generations_per_version": generations,
            "lockstep": lockstep, "iterations": robot["iterations"], "iterations_per_s": robot["iterations_per_s"],
            "commanded_fraction": seen["commanded_after_warmup"] / max(seen["after_warmup"], 1),
            "cpu_ms_per_iteration": per_it, "cpu_ms_per_iteration_total": sum(per_it.values()),
            "measured_iterations": counted}


def _service(process: str) -> str:
    return process.split("/")[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one lockstep run and one free run (under a minute)")
    ap.add_argument("--iterations", type=int, help="iterations per run (default 150; --quick 60)")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    iterations = ns.iterations or (60 if ns.quick else 150)
    cost = run(iterations, lockstep=True)
    by_service: dict[str, float] = {}
    for process, ms in cost["cpu_ms_per_iteration"].items():
        by_service[_service(process)] = by_service.get(_service(process), 0.0) + ms
    print(f"\nCPU per robot iteration, paper deployment in lockstep ({cost['measured_iterations']} iterations "
          f"after a warm-up; 1 island of 20 per model, 20 generations per STM version):")
    for service, ms in sorted(by_service.items(), key=lambda kv: -kv[1]):
        print(f"  {service:<18} {ms:>7.1f} ms")
    print(f"  {'total':<18} {cost['cpu_ms_per_iteration_total']:>7.1f} ms "
          f"(a 2-core machine has 200 ms per 100 ms period)")
    grid = [(1, 20, 20)] if ns.quick else [(1, 20, 20), (2, 20, 20), (3, 20, 20), (1, 40, 20), (1, 20, 80),
                                           (2, 40, 50), (3, 40, 80)]
    rows = []
    for islands, population, generations in grid:
        r = run(iterations, islands, population, generations)
        r["sustained"] = abs(r["iterations_per_s"] - 10.0) <= 0.2 and r["commanded_fraction"] >= 0.99
        rows.append(r)
    print(f"\nFree-running at 10 iterations/s ({iterations} iterations each), 3 models:")
    print(f"{'islands/model':>13} {'population':>10} {'gens/version':>12} {'it/s':>6} {'commanded':>9} "
          f"{'CPU ms/it':>9}  sustained")
    for r in rows:
        print(f"{r['islands_per_model']:>13} {r['population']:>10} {r['generations_per_version']:>12} "
              f"{r['iterations_per_s']:>6.2f} {r['commanded_fraction']:>9.1%} {r['cpu_ms_per_iteration_total']:>9.1f}"
              f"  {'yes' if r['sustained'] else 'NO'}")
    result = {"lockstep_cpu_ms_per_iteration_by_service": by_service,
              "lockstep_cpu_ms_per_iteration_total": cost["cpu_ms_per_iteration_total"],
              "lockstep_run": cost, "free_running": rows, "cpu_count": os.cpu_count()}
    if ns.json:
        write_json(ns.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
