"""`mdb up`, the real launcher, with tiny budgets: a whole run, restarts, host shares,
a clean Ctrl-C, and the Rerun recordings it leaves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import pytest
from rerun.chunk import RrdReader

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, BusOptions, open_session
from tests.helpers.bus import REPO, AliveWatch, child_env, query_status
from tests.helpers.deploy import tiny_deployment

pytestmark = pytest.mark.system


def up(path, *args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mdb", "up", str(path), *args], cwd=REPO,
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def run_dir(tmp_path):
    (d,) = list((tmp_path / "runs").iterdir())
    return d


def test_a_whole_run_finishes_and_prints_its_summary(tmp_path):
    path, _, _ = tiny_deployment(tmp_path, iterations=15, rerun="file")
    proc = up(path)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    assert "robot: 15 iterations" in out
    d = run_dir(tmp_path)
    summary = json.loads((d / "summary.json").read_text())
    assert summary["processes"]["robot"]["exit_codes"] == [0]
    assert summary["robot"]["iterations"] == 15
    assert summary["iterations_seen"] == 15
    # Every process logged into the same recording, each under its own prefix.
    entities, recordings = set(), set()
    for rrd in (d / "rrd").glob("*.rrd"):
        reader = RrdReader(rrd)
        entities |= {c.entity_path for c in reader.stream().to_chunks()}
        recordings |= {r.recording_id for r in reader.recordings()}
    for entity in ["/gateway/aibo/camera", "/gateway/aibo/camera/blobs", "/gateway/aibo/perception/ball_angle",
                   "/gateway/aibo/action/angular_speed", "/sim/aibo/world/robot", "/sim/aibo/world/ball",
                   "/sim/aibo/world/path"]:
        assert entity in entities, entity
    assert recordings == {summary["run_id"]}
    # `mdb view` merges the run's recordings with the default blueprint.
    merged = subprocess.run([sys.executable, "-m", "mdb", "view", str(d), "--no-open"], cwd=REPO, env=child_env(),
                            capture_output=True, text=True, timeout=120)
    assert merged.returncode == 0, merged.stderr
    reader = RrdReader(d / "all.rrd")
    assert entities <= {c.entity_path for c in reader.stream().to_chunks()}
    assert reader.blueprints()


def test_a_killed_gateway_is_restarted_and_the_robot_reconnects(tmp_path):
    path, zport, _ = tiny_deployment(tmp_path, iterations=150)
    proc = up(path)
    try:
        opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
        with open_session_retry(opts) as s:
            watch = AliveWatch(s, keys.alive("aibo"))
            key = watch.wait_join("robot_gateway", timeout=60)
            seen = threading.Semaphore(0)
            sub = s.declare_subscriber(keys.action("aibo"), lambda _: seen.release())
            for _ in range(10):  # the robot is connected and iterating
                assert seen.acquire(timeout=60)
            sub.undeclare()
            (st,) = query_status(s, "aibo", "robot_gateway")
            os.kill(st.pid, signal.SIGKILL)
            assert watch.wait(lambda w: key not in w.present, timeout=60)
            assert watch.wait(lambda w: key in w.present, timeout=60)  # restarted
            watch.close()
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads((run_dir(tmp_path) / "summary.json").read_text())
    assert summary["processes"]["gateway"]["restarts"] == 1
    assert summary["robot"]["iterations"] == 150
    assert summary["robot"]["reconnects"] >= 1


def open_session_retry(opts, attempts: int = 100):
    """The launcher's router may still be starting: retry opening until it answers."""
    import time

    from mdb.bus import BusError

    for _ in range(attempts):
        try:
            return open_session(opts)
        except BusError:
            time.sleep(0.1)
    return open_session(opts)


def test_ctrl_c_stops_every_process_cleanly(tmp_path):
    path, zport, _ = tiny_deployment(tmp_path, iterations=0)  # the robot would run forever
    proc = up(path)
    opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
    with open_session_retry(opts) as s:
        seen = threading.Semaphore(0)
        sub = s.declare_subscriber(keys.action("aibo"), lambda _: seen.release())
        assert seen.acquire(timeout=60)  # the robot is iterating
        sub.undeclare()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads((run_dir(tmp_path) / "summary.json").read_text())
    assert summary["processes"]["gateway"]["exit_codes"] == [0]
    assert summary["processes"]["robot"]["exit_codes"] == [0]


def test_host_share_of_a_multi_host_file(tmp_path):
    path, _, _ = tiny_deployment(tmp_path, iterations=5, extra="""
[[hosts]]
name = "elsewhere"
router = false
connect = ["tcp/127.0.0.1:1"]

[[process]]
name = "far_gateway"
host = "elsewhere"
command = ["run", "robot_gateway", "--port", "1"]
""")
    out = subprocess.run([sys.executable, "-m", "mdb", "up", str(path)], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "choose one with --host" in out.stderr
    proc = up(path, "--host", "local")
    stdout, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "runs").glob("*-local").__next__().joinpath("summary.json").read_text())
    assert set(summary["processes"]) == {"gateway", "robot"}


def test_bad_deployment_file_is_one_clear_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[[hosts]]\nname = "a"\n[[process]]\nname = "x"\ncommand = ["run"]\nrestart = "sometimes"\n')
    out = subprocess.run([sys.executable, "-m", "mdb", "up", str(path)], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert out.stderr.strip() == (f"error: {path}: key 'process[0].restart': expected one of "
                                  "'always', 'on-failure', 'never', got 'sometimes'")


def test_a_crash_looping_process_is_given_up_on_after_max_restarts_within_the_window(tmp_path):
    from tests.helpers.bus import free_port

    path = tmp_path / "deploy.toml"
    path.write_text(f'name = "crash"\nrun_dir = "{tmp_path / "runs"}"\nrerun = "off"\n'
                    f'[[hosts]]\nname = "local"\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
                    '[[process]]\nname = "broken"\ncommand = ["run", "memory", "--config", "/nonexistent/memory.toml"]\n'
                    'restart = "always"\nmax_restarts = 2\nrestart_window_s = 600\nmain = true\n')
    proc = up(path)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 1
    assert "broken exited with 2 and was restarted 2 times within 600 s (max_restarts = 2): giving up" in err
    summary = json.loads((run_dir(tmp_path) / "summary.json").read_text())
    assert summary["failed"] and summary["processes"]["broken"]["exit_codes"] == [2, 2, 2]


def test_an_island_started_by_hand_joins_the_runs_recording(tmp_path):
    from mdb.messages import ModelBest
    from tests.helpers.bus import Inbox, terminate
    from tests.helpers.deploy import paper_deployment

    path, zport = paper_deployment(tmp_path, 0, rerun="file")   # iterations 0: until stopped
    proc = up(path, "--run-id", "byhand")
    worker = None
    try:
        opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
        with open_session_retry(opts) as s:
            watch = AliveWatch(s, keys.alive("aibo"))
            watch.wait_join("evolver", timeout=90)
            bests = Inbox(s, keys.model_best("aibo", "w_ball_angle", "by-hand"), ModelBest)
            # The README's way to scale a model: one more worker, told the run's id and sink.
            worker = subprocess.Popen(
                [sys.executable, "-m", "mdb", "run", "evolver", "--config", str(tmp_path / "paper.toml"),
                 "--model", "w_ball_angle", "--instance", "by-hand", "--run-id", "byhand",
                 "--rerun", f"file:{tmp_path / 'runs' / 'byhand' / 'rrd'}", "--connect", f"tcp/127.0.0.1:{zport}"],
                cwd=REPO, env=child_env())
            assert bests.wait_len(3, timeout=120), "the hand-started island published no best"
            assert terminate(worker, timeout=30) == 0
            watch.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        for p in (worker, proc):
            if p is not None and p.poll() is None:
                p.kill()
    merged = subprocess.run([sys.executable, "-m", "mdb", "view", str(tmp_path / "runs" / "byhand"), "--no-open"],
                            cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=120)
    assert merged.returncode == 0, merged.stderr
    reader = RrdReader(tmp_path / "runs" / "byhand" / "all.rrd")
    entities = {c.entity_path for c in reader.stream().to_chunks()}
    islands = {e.split("/")[3] for e in entities if e.startswith("/evolver/w_ball_angle/")}
    assert islands == {"evolver-angle", "by-hand"}, islands
    assert {r.recording_id for r in reader.recordings()} == {"byhand"}


def test_a_killed_launcher_leaves_no_process_behind(tmp_path):
    path, zport, _ = tiny_deployment(tmp_path, iterations=0)   # the robot never finishes
    proc = up(path)
    try:
        opts = BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{zport}"])
        with open_session_retry(opts) as s:
            watch = AliveWatch(s, keys.alive("aibo"))
            watch.wait_join("robot_gateway", timeout=60)
            (st,) = query_status(s, "aibo", "robot_gateway")
            watch.close()
        children = [int(p) for p in (open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split())]
        assert st.pid in children
        proc.kill()                        # SIGKILL: the launcher cannot stop anything itself
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    import time

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(os.path.exists(f"/proc/{pid}") for pid in children):
        time.sleep(0.05)                   # waiting for the kernel's parent-death signal to act
    alive = [pid for pid in children if os.path.exists(f"/proc/{pid}")
             and open(f"/proc/{pid}/stat").read().split()[2] != "Z"]
    assert not alive, f"processes outlived their launcher: {alive}"


def test_the_progress_line_tells_model_errors_from_controllers_imagined_satisfaction():
    import numpy as np

    from mdb.genome import Genome
    from mdb.launcher import Progress
    from mdb.messages import ModelBest, encode

    class Sample:
        def __init__(self, message) -> None:
            self.payload = type("Payload", (), {"to_bytes": lambda _self: encode(message)})()

    p = Progress()
    net = Genome.from_vector([2, 1], np.zeros(3))
    p.on_best(Sample(ModelBest(model="w_ball_angle", worker="a", genome=net, fitness=0.004, stm_version=3,
                               generation=20)))
    p.on_best(Sample(ModelBest(model="b_angular_speed", worker="c", genome=net, fitness=-0.82, stm_version=2,
                               generation=10)))
    line = p.line(1.0)
    assert "err w_ball_angle=0.004" in line and "imagined satisfaction b_angular_speed=0.82" in line
    assert "b_angular_speed" not in p.errors
