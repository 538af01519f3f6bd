"""Faults during a real run of the whole MDB (the paper deployment through `mdb up`):
each kind of service SIGKILLed mid-run and the router too; the launcher restarts them, the
robot keeps acting (through the reactive executor while the deliberative side is down),
the evolver resumes from its checkpoint, and no LTM entry is lost."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading

import pytest

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, BusOptions
from tests.helpers.bus import REPO, AliveWatch, child_env, free_port, query_status
from tests.helpers.deploy import paper_deployment
from tests.test_launcher import open_session_retry

pytestmark = pytest.mark.system

ITERATIONS = 400


def ltm_count(run_dir) -> int:
    db = sqlite3.connect(str(run_dir / "memory.sqlite"))
    try:
        return db.execute("SELECT COUNT(*) FROM ltm").fetchone()[0]
    finally:
        db.close()


def test_every_kind_of_service_and_the_router_killed_mid_run(tmp_path):
    zport = free_port()
    path, _ = paper_deployment(tmp_path, ITERATIONS, zport, {"checkpoint_every = 200": "checkpoint_every = 40"})
    proc = subprocess.Popen([sys.executable, "-m", "mdb", "up", str(path)], cwd=REPO,
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = {}
    try:
        opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
        with open_session_retry(opts) as s:
            watch = AliveWatch(s, keys.alive("aibo"))
            actions = threading.Semaphore(0)
            sub = s.declare_subscriber(keys.action("aibo"), lambda _: actions.release())
            for _ in range(60):  # the run is under way
                assert actions.acquire(timeout=60)
            run_dir = next((tmp_path / "runs").iterdir())
            for service, instance in (("memory", "memory"), ("behavior", "behavior"), ("dms", "dms"),
                                      ("evolver", "evolver-angle"), ("robot_gateway", "gateway")):
                key = keys.alive("aibo", service, instance)
                assert watch.wait(lambda w: key in w.present, timeout=60)
                (st,) = query_status(s, "aibo", service, instance)
                if service == "memory":
                    killed["ltm_before"] = ltm_count(run_dir)
                if service == "evolver":
                    killed["evolver_generation"] = st.extra.get("generation", 0)
                os.kill(st.pid, signal.SIGKILL)
                assert watch.wait(lambda w: key not in w.present, timeout=60)
                assert watch.wait(lambda w: key in w.present, timeout=60), f"{service} restarted"
                for _ in range(10):  # the robot goes on acting
                    assert actions.acquire(timeout=60)
            # The router too: the launcher starts it again and every client reconnects.
            router_pid = int(subprocess.run(["pgrep", "-f", f"mdb router.*{zport}"], capture_output=True,
                                            text=True).stdout.split()[0])
            os.kill(router_pid, signal.SIGKILL)
            for _ in range(20):
                assert actions.acquire(timeout=60), "actions flow again after the router restart"
            sub.undeclare()
            watch.close()
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["robot"]["iterations"] == ITERATIONS
    assert summary["router_restarts"] == 1
    for name in ("memory", "behavior", "dms", "evolver-angle", "gateway"):
        assert summary["processes"][name]["restarts"] == 1, name
    assert summary["robot"]["reconnects"] >= 1                       # the gateway came back
    sources = summary["robot"]["action_sources"]
    assert sources.get("command", 0) > 0.7 * ITERATIONS and sources.get("hold", 0) > 0  # reactive fallback
    assert "resumed from" in (run_dir / "evolver-angle.log").read_text()
    assert ltm_count(run_dir) >= killed["ltm_before"]                 # no LTM entry lost
