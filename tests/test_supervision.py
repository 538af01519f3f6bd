"""Stop signals and the supervisor's death, with real processes and real signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mdb.supervision import ENV, die_with_supervisor


def _python(code: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], **kw)


def test_a_burst_of_stop_signals_reaches_the_callback_and_never_hangs_the_process():
    # The main thread waits on an Event and clears it, over and over, while another thread
    # floods the process with SIGTERM and SIGINT. A handler that took a lock could block on
    # the Event's own lock here; the callback runs on the watcher thread instead.
    proc = _python("""
        import os, signal, threading, time
        from mdb.signals import on_stop_signals
        woken = threading.Event()
        seen = []
        def on_stop(signum):
            seen.append((signum, threading.current_thread().name))
            woken.set()
        assert on_stop_signals(on_stop)
        def flood():
            for i in range(2000):
                os.kill(os.getpid(), signal.SIGTERM if i % 2 else signal.SIGINT)
        sender = threading.Thread(target=flood)
        sender.start()
        while sender.is_alive():
            woken.wait(0.001)
            woken.clear()
        sender.join()
        # Both kinds were sent: the watcher reports each at least once, however loaded the
        # machine (signals of one kind that arrive while one is pending merge into one).
        deadline = time.monotonic() + 60
        while {s for s, _ in seen} != {signal.SIGINT, signal.SIGTERM} and time.monotonic() < deadline:
            woken.wait(0.05)
            woken.clear()
        names = {name for _, name in seen}
        kinds = {signum for signum, _ in seen}
        print(len(seen), sorted(names), sorted(kinds))
    """, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    count, rest = out.split(" ", 1)
    assert int(count) >= 1
    assert "['stop-signals']" in rest                       # never the main thread
    assert f"{int(signal.SIGINT)}, {int(signal.SIGTERM)}" in rest


def test_stop_signals_can_only_be_taken_on_the_main_thread():
    import threading

    from mdb.signals import on_stop_signals

    result = []
    t = threading.Thread(target=lambda: result.append(on_stop_signals(lambda s: None)))
    t.start()
    t.join()
    assert result == [False]


def test_a_process_whose_supervisor_is_already_gone_exits_at_once():
    with pytest.raises(SystemExit):
        die_with_supervisor({ENV: "999999999"})             # not our parent: it is gone


def test_without_a_supervisor_nothing_is_watched():
    die_with_supervisor({})                                 # returns, starts nothing


def test_a_child_whose_stop_hangs_is_ended_after_the_grace_when_its_launcher_is_killed(tmp_path: Path):
    # The child's stop callback does nothing, as if its graceful shutdown hung: the death
    # signal and the watcher's SIGTERM cannot stop it, only the hard exit after the grace.
    log = tmp_path / "child.log"
    child_code = textwrap.dedent("""
        import logging, sys, threading
        logging.basicConfig(level=logging.INFO)
        from mdb.signals import on_stop_signals
        from mdb.supervision import die_with_supervisor
        on_stop_signals(lambda signum: logging.info("stop asked by signal %d; ignored", signum))
        die_with_supervisor(grace_s=1.0, poll_s=0.05)
        print("ready", flush=True)
        threading.Event().wait()
    """)
    launcher = _python(f"""
        import os, subprocess, sys, time
        env = dict(os.environ, {ENV}=str(os.getpid()))
        with open({str(log)!r}, "w") as log:
            child = subprocess.Popen([sys.executable, "-c", {child_code!r}], env=env,
                                     stdout=subprocess.PIPE, stderr=log, text=True)
            assert child.stdout.readline() == "ready\\n"
            print(child.pid, flush=True)
            time.sleep(600)
    """, stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(launcher.stdout.readline())
    finally:
        launcher.kill()                                      # SIGKILL: it stops nothing itself
        launcher.wait(10)

    def running(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 60
    while running(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)                                     # polling a process we do not own
    if running(child_pid):
        os.kill(child_pid, signal.SIGKILL)
        pytest.fail(f"the child outlived its launcher: {log.read_text()}")
    text = log.read_text()
    assert "the launcher" in text and "is gone; stopping" in text
    assert "exiting now" in text
