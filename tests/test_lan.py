"""Three hosts of a LAN, made of network namespaces joined by veth to a bridge: each runs
its share of deploy/lan.toml with `mdb up --host` and the routers connect.

In lockstep the three hosts make exactly the decisions one process makes (so what the
robot learns across them is what tests/test_closed_loop.py asserts for one machine); free-
running, an evolver island started on another host at run time joins and feeds the brain.
What a free-running run learns depends on the machine's load, so it is not asserted here."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers.bus import REPO, child_env

pytestmark = pytest.mark.system

HOSTS = {"robot": "10.231.0.10", "brain": "10.231.0.11", "evolvers": "10.231.0.12"}
LOCKSTEP_ITERATIONS = 60
SEED = 0


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


def netns_available() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip) to create network namespaces"
    probe = f"mdbprobe{os.getpid()}"
    try:
        sh("ip", "netns", "add", probe)
        sh("ip", "netns", "delete", probe)
    except subprocess.CalledProcessError as exc:
        return f"ip netns does not work here: {exc.stderr.decode().strip()}"
    return None


@pytest.fixture
def lan():
    why = netns_available()
    if why:
        pytest.skip(why)
    tag = str(os.getpid() % 100000)
    names = {h: f"mdb{h[:3]}{tag}" for h in HOSTS}
    switch = f"mdbsw{tag}"
    created = []
    try:
        sh("ip", "netns", "add", switch)
        created.append(switch)
        sh("ip", "-n", switch, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", switch, "link", "set", "br0", "up")
        for i, (host, address) in enumerate(HOSTS.items()):
            ns = names[host]
            sh("ip", "netns", "add", ns)
            created.append(ns)
            sh("ip", "link", "add", f"h{i}{tag}", "type", "veth", "peer", "name", f"s{i}{tag}")
            sh("ip", "link", "set", f"h{i}{tag}", "netns", ns)
            sh("ip", "link", "set", f"s{i}{tag}", "netns", switch)
            sh("ip", "-n", switch, "link", "set", f"s{i}{tag}", "master", "br0")
            sh("ip", "-n", switch, "link", "set", f"s{i}{tag}", "up")
            sh("ip", "-n", ns, "addr", "add", f"{address}/24", "dev", f"h{i}{tag}")
            sh("ip", "-n", ns, "link", "set", f"h{i}{tag}", "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield names
    finally:
        for ns in reversed(created):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)


def in_ns(ns: str, args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "mdb", *args], cwd=REPO,
                            env=child_env(), **kw)


def files(tmp_path, iterations: int) -> str:
    """deploy/lan.toml on the namespaces' addresses, its run dir and experiment in ``tmp_path``."""
    experiment = (REPO / "deploy/experiments/paper.toml").read_text().replace(
        "iterations = 300", f"iterations = {iterations}")
    (tmp_path / "paper.toml").write_text(experiment)
    text = (REPO / "deploy/lan.toml").read_text()
    for old, new in (("192.168.1.10", HOSTS["robot"]), ("192.168.1.11", HOSTS["brain"]),
                     ("192.168.1.12", HOSTS["evolvers"])):
        text = text.replace(old, new)
    text = text.replace("deploy/experiments/paper.toml", str(tmp_path / "paper.toml"))
    text = text.replace('run_dir = "runs"', f'run_dir = "{tmp_path / "runs"}"').replace('rerun = "file"', 'rerun = "off"')
    (tmp_path / "lan.toml").write_text(text)
    return str(tmp_path / "lan.toml")


def up_all(lan, path: str, *extra: str) -> dict[str, subprocess.Popen]:
    """Each host's share; its output goes to a file beside the run (a pipe nobody reads
    would fill up and block a long run)."""
    logs = Path(path).parent
    return {h: in_ns(lan[h], ["up", path, "--host", h, "--run-id", "lan-test", *extra],
                     stdout=subprocess.DEVNULL, stderr=open(logs / f"up-{h}.log", "w"))
            for h in ("brain", "evolvers", "robot")}


def tail(tmp_path, host: str) -> str:
    return (tmp_path / f"up-{host}.log").read_text()[-3000:]


def stop_all(procs: list[subprocess.Popen | None]) -> None:
    for proc in procs:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in procs:
        if proc is not None:
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()


def status(lan, host: str = "robot") -> list[dict]:
    """`mdb status --json` asked on ``host`` of every service of the run (on any host)."""
    out = subprocess.run(["ip", "netns", "exec", lan[host], sys.executable, "-m", "mdb", "status", "--json",
                          "--connect", "tcp/127.0.0.1:7447"], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=60)
    return json.loads(out.stdout) if out.returncode == 0 and out.stdout.strip() else []


def summaries(tmp_path, host: str) -> dict[str, dict]:
    (run,) = [r for r in (tmp_path / "runs").iterdir() if r.name.endswith(f"-{host}")]
    return {f.name.removesuffix("-summary.json"): json.loads(f.read_text()) for f in run.glob("*-summary.json")}


def test_three_hosts_in_lockstep_decide_exactly_as_one_process(lan, tmp_path):
    from mdb.lab import InProcessRun

    path = files(tmp_path, LOCKSTEP_ITERATIONS)
    shares = up_all(lan, path, "--lockstep", "--seed", str(SEED))
    try:
        shares["robot"].wait(timeout=480)
        assert shares["robot"].returncode == 0, tail(tmp_path, "robot")
    finally:
        stop_all(list(shares.values()))
    robot = summaries(tmp_path, "robot")["robot"]
    behavior = summaries(tmp_path, "brain")["behavior"]
    assert robot["iterations"] == LOCKSTEP_ITERATIONS and robot["timing"] == "lockstep"
    assert robot["action_sources"] == {"command": LOCKSTEP_ITERATIONS}   # every one decided on the brain host
    # Every model's island ran on the evolver host and fed the brain host's behaviour.
    assert {m: sorted(w) for m, w in behavior["islands"].items()} == {
        "s_satisfaction": ["evolver-satisfaction"], "w_ball_angle": ["evolver-angle"],
        "w_ball_distance": ["evolver-distance"]}
    # The same deployment in one process over the in-process bus: bit-identical actions,
    # decisions and models, so a LAN learns what one machine learns.
    with InProcessRun(path, seed=SEED) as lab:
        lab.run(LOCKSTEP_ITERATIONS)
        assert robot["actions"]["sha256"] == lab.actions.summary()["sha256"]
        assert behavior["digest"]["sha256"] == lab.behavior.digest.summary()["sha256"]
        assert behavior["models"] == json.loads(json.dumps(lab.behavior.summary()["models"]))


def test_an_island_started_on_another_host_at_run_time_joins_and_feeds_the_brain(lan, tmp_path):
    path = files(tmp_path, 0)   # the robot runs until it is stopped
    shares = up_all(lan, path)
    extra = None
    try:
        deadline = time.monotonic() + 240
        listing: list[dict] = []
        while time.monotonic() < deadline:
            listing = status(lan)
            services = {e["service"] for e in listing}
            if {"behavior", "evolver", "memory", "dms", "robot_gateway"} <= services:
                break
            time.sleep(0.5)
        assert {"behavior", "evolver"} <= {e["service"] for e in listing}, listing  # the robot host sees the others
        # A worker joins at run time, started by hand on the brain host.
        extra = in_ns(lan["brain"], ["run", "evolver", "--config", str(tmp_path / "paper.toml"), "--model",
                                     "w_ball_angle", "--instance", "joined", "--checkpoint-dir", str(tmp_path / "ckpt"),
                                     "--connect", "tcp/127.0.0.1:7447"])

        def fed() -> bool:
            """The brain host's behaviour has received bests from the joined island."""
            for e in status(lan):
                if e["service"] == "behavior" and e["status"]:
                    islands = e["status"]["extra"].get("islands", {}).get("w_ball_angle", {})
                    return islands.get("joined", {}).get("bests", 0) > 0
            return False

        while time.monotonic() < deadline and not fed():
            time.sleep(0.5)
        assert fed(), "the behaviour on the brain host receives the joined island's bests"
        assert any(e["instance"] == "joined" and e["status"]["counters"].get("bests", 0) > 0 for e in status(lan))
    finally:
        stop_all([extra, shares["robot"], shares["brain"], shares["evolvers"]])
    assert shares["robot"].returncode == 0, tail(tmp_path, "robot")
    robot = summaries(tmp_path, "robot")["robot"]
    assert robot["iterations"] > 0 and robot["action_sources"].get("command", 0) > 0   # decided on the brain host
    islands = summaries(tmp_path, "brain")["behavior"]["islands"]
    assert islands["w_ball_angle"]["joined"]["bests"] > 0
    assert set(islands["w_ball_angle"]) == {"evolver-angle", "joined"}
