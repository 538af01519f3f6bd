"""Three hosts of a LAN, made of network namespaces joined by veth to a bridge: each runs
its share of deploy/lan.toml with `mdb up --host`, routers connect, the robot learns across
them, and an evolver island started on another host at run time joins."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers.baselines import catches as reference_catches
from tests.helpers.baselines import iterations_per_catch
from tests.helpers.bus import REPO, child_env

pytestmark = pytest.mark.system

HOSTS = {"robot": "10.231.0.10", "brain": "10.231.0.11", "evolvers": "10.231.0.12"}
ITERATIONS = 200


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


def files(tmp_path) -> str:
    experiment = (REPO / "deploy/experiments/paper.toml").read_text().replace(
        "iterations = 300", f"iterations = {ITERATIONS}")
    (tmp_path / "paper.toml").write_text(experiment)
    text = (REPO / "deploy/lan.toml").read_text()
    for old, new in (("192.168.1.10", HOSTS["robot"]), ("192.168.1.11", HOSTS["brain"]),
                     ("192.168.1.12", HOSTS["evolvers"])):
        text = text.replace(old, new)
    text = text.replace("deploy/experiments/paper.toml", str(tmp_path / "paper.toml"))
    text = text.replace('run_dir = "runs"', f'run_dir = "{tmp_path / "runs"}"').replace('rerun = "file"', 'rerun = "off"')
    (tmp_path / "lan.toml").write_text(text)
    return str(tmp_path / "lan.toml")


def test_three_hosts_learn_together_and_a_worker_joins(lan, tmp_path):
    path = files(tmp_path)
    shares = {h: in_ns(lan[h], ["up", path, "--host", h, "--run-id", "lan-test"], stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, text=True) for h in ("brain", "evolvers", "robot")}
    extra = None
    try:
        # A worker joins at run time, started by hand on the brain host.
        deadline = time.monotonic() + 120
        listing = ""
        while time.monotonic() < deadline:
            out = subprocess.run(["ip", "netns", "exec", lan["robot"], sys.executable, "-m", "mdb", "status", "--json",
                                  "--connect", "tcp/127.0.0.1:7447"], cwd=REPO, env=child_env(),
                                 capture_output=True, text=True, timeout=60)
            listing = out.stdout
            if out.returncode == 0 and '"behavior"' in listing and '"evolver"' in listing:
                break
            time.sleep(0.5)
        assert '"behavior"' in listing and '"evolver"' in listing, listing  # the robot host sees the others
        extra = in_ns(lan["brain"], ["run", "evolver", "--config", str(tmp_path / "paper.toml"), "--model",
                                     "w_ball_angle", "--instance", "joined", "--checkpoint-dir", str(tmp_path / "ckpt"),
                                     "--connect", "tcp/127.0.0.1:7447"])
        joined = False
        while time.monotonic() < deadline and not joined:
            out = subprocess.run(["ip", "netns", "exec", lan["robot"], sys.executable, "-m", "mdb", "status", "--json",
                                  "--connect", "tcp/127.0.0.1:7447"], cwd=REPO, env=child_env(),
                                 capture_output=True, text=True, timeout=60)
            entries = json.loads(out.stdout or "[]")
            joined = any(e["instance"] == "joined" and e["status"] and e["status"]["counters"].get("bests", 0) > 0
                         for e in entries)
            time.sleep(0.5)
        assert joined, "the new island is seen from the robot host, publishing"
        stdout, stderr = shares["robot"].communicate(timeout=300)
        assert shares["robot"].returncode == 0, stderr[-2000:]
    finally:
        for proc in [extra, *shares.values()]:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT if proc is not extra else signal.SIGTERM)
        for proc in [extra, *shares.values()]:
            if proc is not None:
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    runs = list((tmp_path / "runs").iterdir())
    robot_dir = next(r for r in runs if r.name.endswith("-robot"))
    summary = json.loads((robot_dir / "robot-summary.json").read_text())
    assert summary["iterations"] == ITERATIONS
    assert summary["action_sources"].get("command", 0) >= 0.9 * ITERATIONS  # decided on the brain host
    # Learned, with models evolved on the third host: in the second half it catches far more
    # often than a random controller does on the same seeded world.
    learner = summary["catch_iterations"]
    half = ITERATIONS // 2
    random = reference_catches("random", 0, ITERATIONS)
    assert iterations_per_catch(learner, half, ITERATIONS) < iterations_per_catch(random, 0, ITERATIONS) / 1.5
