"""The benchmarks' own plumbing: a stopped benchmark leaves no worker running."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _stat(pid: int | str) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state, ppid, ...); None once gone."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _pool_workers(parent: int) -> list[int]:
    """The spawned pool workers whose parent is ``parent`` (from /proc)."""
    workers = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or (fields := _stat(entry.name)) is None or int(fields[1]) != parent:
            continue
        try:
            if b"spawn_main" in (entry / "cmdline").read_bytes():
                workers.append(int(entry.name))
        except OSError:
            continue
    return workers


def _running(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] != "Z"


def _until(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)  # polling /proc for an event that has no notification
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("benchmark", ["dms.py", "learning.py"])
def test_a_benchmark_stopped_with_sigterm_stops_its_workers(benchmark):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MDB_")}
    proc = subprocess.Popen([sys.executable, f"bench/{benchmark}", "--quick", "--jobs", "2"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers: list[int] = []
    try:
        workers = _until(lambda: _pool_workers(proc.pid), 60, "the benchmark's pool workers")
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
        assert proc.returncode == 128 + signal.SIGTERM, stderr.decode(errors="replace")[-2000:]
        _until(lambda: not any(_running(w) for w in workers), 30, f"workers {workers} to stop")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for w in workers:
            if _running(w):
                os.kill(w, signal.SIGKILL)


@pytest.mark.parametrize("benchmark, setting, match", [
    ("learning.py", 'division.satisfaction_even=["ball_angle"]', "no process of deploy/paper.toml has a name "
                                                                "starting with 'division'"),
    ("dms.py", "dms.alpha_min", "expected PROCESS.FIELD=VALUE"),
    ("ltm_recovery.py", "evolver.no_such_setting=1", "has no setting 'no_such_setting'"),
])
def test_a_set_that_would_change_nothing_or_is_malformed_stops_the_benchmark_naming_it(benchmark, setting,
                                                                                      match):
    """A --set whose PROCESS prefix names no process (the shared [division] table is set
    through one: memory.division.X) would have run the baseline under the variant's name."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MDB_")}
    proc = subprocess.run([sys.executable, f"bench/{benchmark}", "--quick", "--set", setting], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and match in proc.stderr, proc.stderr[-2000:]
