"""``mdb up``: start this host's share of a deployment, keep it running, stop it cleanly.

The router starts first (its "listening" line is the readiness event); then every process
of the host, each as its own ``python -m mdb ...`` process in its own session (so that a
Ctrl-C reaches the launcher only, which then stops them in reverse order). A process that
exits is restarted by its policy with exponential back-off; a ``main`` process that exits
with 0 ends the run. Logs, Rerun recordings and the summary go to the run directory.
"""

from __future__ import annotations

import json
import math
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import msgspec

from mdb import keys
from mdb.bus import BusOptions, open_session
from mdb.config import resolve_path
from mdb.deployment import Deployment, GoalConfig, HostConfig, ProcessConfig, service_of
from mdb.division import is_behavior_id
from mdb.messages import Action, MessageError, ModelBest, Motivation, Perception, decode
from mdb.restart import RestartBudget
from mdb.signals import on_stop_signals
from mdb.supervision import ENV as SUPERVISOR_ENV
from mdb.run_context import RunContext

log = logging.getLogger("mdb.launcher")



@dataclass
class Child:
    config: ProcessConfig
    proc: subprocess.Popen | None = None
    log_file: IO | None = None
    restarts: int = 0
    budget: RestartBudget | None = None
    started_at: float = 0.0
    next_start: float = 0.0
    exit_codes: list[int] = field(default_factory=list)
    done: bool = False             # will not be started again

    @property
    def state(self) -> str:
        if self.proc is not None and self.proc.poll() is None:
            return "up"
        return "done" if self.done else "restarting"


class Progress:
    """What the progress line shows, from the bus: iterations and who decided them, the
    deployment's goal as the robot perceives it (e.g. catches of the ball), the DMS's
    motivation, each model's latest error and each controller island's imagined satisfaction."""

    def __init__(self, goal: GoalConfig | None = None) -> None:
        self.goal = goal or GoalConfig()
        self.iterations = 0
        self.last_seq = -1
        self.sources: dict[str, int] = {}
        self.reached = 0
        self._near = False
        self.motivation = ""
        self.errors: dict[str, float] = {}
        self.imagined: dict[str, float] = {}     # behaviour id -> its best controller's imagined satisfaction
        self._lock = threading.Lock()

    def on_action(self, sample) -> None:
        try:
            a = decode(Action, sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self.iterations += 1
            self.last_seq = a.seq
            self.sources[a.source] = self.sources.get(a.source, 0) + 1

    def on_perception(self, sample) -> None:
        try:
            p = decode(Perception, sample.payload.to_bytes())
        except MessageError:
            return
        g = self.goal
        if not g.target:
            return
        near = bool(p.visible.get(g.target)) and p.sensors.get(f"{g.target}_distance", math.inf) < g.distance \
            and abs(p.sensors.get(f"{g.target}_angle", math.inf)) < g.angle
        with self._lock:
            if near and not self._near:
                self.reached += 1
            self._near = near

    def on_motivation(self, sample) -> None:
        try:
            m = decode(Motivation, sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self.motivation = f"{m.motivation}/{m.skill}"

    def on_best(self, sample) -> None:
        try:
            b = decode(ModelBest, sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            if is_behavior_id(b.model):   # a controller island: its fitness is minus a satisfaction
                self.imagined[b.model] = -b.fitness
            else:
                self.errors[b.model] = b.fitness

    def line(self, elapsed: float) -> str:
        with self._lock:
            src = ",".join(f"{k}={v}" for k, v in sorted(self.sources.items()))
            errs = " ".join(f"{m}={e:.2g}" for m, e in sorted(self.errors.items()))
            imagined = " ".join(f"{m}={v:.2f}" for m, v in sorted(self.imagined.items()))
            return (f"iteration {self.iterations} ({self.iterations / max(elapsed, 1e-9):.1f}/s) [{src}]"
                    + (f" {self.goal.name}~{self.reached}" if self.goal.target else "")
                    + (f" | {self.motivation}" if self.motivation else "")
                    + (f" | err {errs}" if errs else "")
                    + (f" | imagined satisfaction {imagined}" if imagined else ""))


def _client_endpoint(host: HostConfig) -> list[str]:
    if host.router:
        listen = host.listen or ["tcp/127.0.0.1:7447"]
        return [e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1").split("#")[0] for e in listen[:1]]
    return list(host.connect)


class Launcher:
    def __init__(self, deployment: Deployment, host: HostConfig, run_id: str, run_dir: Path,
                 rerun: str | None = None) -> None:
        self.deployment, self.host, self.run_id, self.run_dir = deployment, host, run_id, run_dir
        self.rerun = rerun or deployment.rerun
        sink = {"off": "off", "file": f"file:{run_dir / 'rrd'}"}.get(self.rerun, self.rerun)
        self.context = RunContext(run_id=run_id, run_dir=run_dir, rerun=sink, seed=deployment.seed,
                                  timing=deployment.timing)
        self.children = [Child(p) for p in deployment.processes_of(host.name)]
        # Every service of the deployment, on any host, that must be up before the robot starts.
        self.expected = {keys.alive(deployment.robot, *ident) for p in deployment.process
                         if not p.main and (ident := service_of(p)) is not None}
        self.alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._ready_reported = False
        self.router: subprocess.Popen | None = None
        self.router_restarts = 0
        self.stopping = threading.Event()
        self.failed = False
        self.progress = Progress(deployment.goal)
        self.started = time.monotonic()

    # --- environment ---------------------------------------------------------------------

    def _env(self, child: Child | None = None) -> dict[str, str]:
        env = dict(os.environ)
        env.update(BusOptions(connect=_client_endpoint(self.host), robot=self.deployment.robot,
                              zenoh_config=None).to_env())
        env.pop("MDB_ZENOH_CONFIG", None)
        env.update(self.context.to_env())
        env["PYTHONUNBUFFERED"] = "1"
        env[SUPERVISOR_ENV] = str(os.getpid())   # the children die with this launcher
        if child is not None:
            env["MDB_INSTANCE"] = child.config.name
            env.update(child.config.env)
        return env

    # --- router --------------------------------------------------------------------------

    def start_router(self, timeout: float = 30.0) -> None:
        h = self.host
        cmd = [sys.executable, "-m", "mdb", "router", "--zenoh-config", resolve_path(h.router_config)]
        for e in h.listen:
            cmd += ["--listen", e]
        for e in h.connect:
            cmd += ["--connect", e]
        env = self._env()
        for k in ("MDB_CONNECT", "MDB_LISTEN", "MDB_MODE"):
            env.pop(k, None)
        self.router = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                       text=True, start_new_session=True)
        ready = threading.Event()
        out = open(self.run_dir / "router.log", "a")

        def pump() -> None:
            for line in self.router.stderr:
                out.write(line)
                out.flush()
                if "listening on" in line:
                    ready.set()
            out.close()

        threading.Thread(target=pump, daemon=True).start()
        if not ready.wait(timeout):
            self.router.kill()
            raise RuntimeError(f"the router did not start; see {self.run_dir / 'router.log'}")
        log.info("router up (%s)", ", ".join(h.listen) or "endpoints of " + h.router_config)

    # --- processes ------------------------------------------------------------------------

    def _start(self, child: Child) -> None:
        c = child.config
        if child.log_file is None:
            child.log_file = open(self.run_dir / f"{c.name}.log", "a")
        cmd = [sys.executable, "-m", "mdb", *c.command]
        child.proc = subprocess.Popen(cmd, env=self._env(child), stdout=child.log_file,
                                      stderr=subprocess.STDOUT, start_new_session=True)
        child.started_at = time.monotonic()
        log.info("started %s (pid %d): mdb %s", c.name, child.proc.pid, " ".join(c.command))

    def _on_alive(self, sample) -> None:
        import zenoh

        with self._alive_lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(str(sample.key_expr))

    def _main_may_start(self, now: float) -> bool:
        """The robot starts once every other service of the deployment is up (in lockstep a
        missing one would stall its first iteration; free-running it would act on holds)."""
        with self._alive_lock:
            missing = sorted(self.expected - self.alive)
        if not missing:
            return True
        if now - self.started < self.deployment.ready_timeout_s:
            return False
        names = ", ".join("/".join(keys.parse_alive(k)[1:]) for k in missing)
        if self.deployment.timing == "lockstep":
            log.error("lockstep: %s not up after %.0f s; the robot does not start", names, self.deployment.ready_timeout_s)
            self.failed = True
            self.stopping.set()
            return False
        if not self._ready_reported:
            log.warning("%s not up after %.0f s; starting the robot anyway", names, self.deployment.ready_timeout_s)
            self._ready_reported = True
        return True

    def _check(self, child: Child, now: float) -> None:
        if child.done or self.stopping.is_set():
            return
        if child.proc is None:
            if now >= child.next_start and (not child.config.main or child.exit_codes or self._main_may_start(now)):
                self._start(child)
            return
        rc = child.proc.poll()
        if rc is None:
            return
        child.exit_codes.append(rc)
        child.proc = None
        c = child.config
        if c.main and rc == 0:
            log.info("%s finished", c.name)
            child.done = True
            self.stopping.set()
            return
        again = c.restart == "always" or (c.restart == "on-failure" and rc != 0)
        if not again:
            log.info("%s exited with %d (restart policy %s)", c.name, rc, c.restart)
            child.done = True
            return
        if child.budget is None:
            child.budget = RestartBudget(burst=c.max_restarts, window_s=c.restart_window_s)
        if not child.budget.allow(now):
            window = f"within {c.restart_window_s:g} s" if c.restart_window_s else "in this run"
            log.error("%s exited with %d and was restarted %d times %s (max_restarts = %d): giving up; see %s",
                      c.name, rc, len(child.budget.recent), window, c.max_restarts, self.run_dir / f"{c.name}.log")
            child.done = True
            self.failed = True
            if c.main:
                self.stopping.set()
            return
        # Quickly failing processes back off; one that ran a while restarts at once.
        delay = child.budget.delay(now, ran_s=now - child.started_at)
        child.restarts += 1
        child.next_start = now + delay
        log.warning("%s exited with %d; restart %d (%d of %d within %g s) in %.1f s", c.name, rc, child.restarts,
                    len(child.budget.recent), c.max_restarts, c.restart_window_s, delay)

    def _check_router(self) -> None:
        """A dead router is started again on the same endpoints; Zenoh clients reconnect
        by themselves and restore their subscriptions, so the services carry on."""
        if self.router is None or self.router.poll() is None or self.stopping.is_set():
            return
        log.warning("the router exited with %s; starting it again", self.router.returncode)
        self.router_restarts += 1
        self.start_router()

    def stop_all(self) -> None:
        """Stop in reverse start order, each before the next: the robot before its gateway."""
        for child in reversed(self.children):
            if child.proc is None:
                continue
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(self.deployment.stop_timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s; killing it", child.config.name, self.deployment.stop_timeout_s)
                child.proc.kill()
                child.proc.wait()
            child.exit_codes.append(child.proc.returncode)
        for child in self.children:
            if child.log_file is not None:
                child.log_file.close()
        if self.router is not None and self.router.poll() is None:
            self.router.send_signal(signal.SIGINT)
            try:
                self.router.wait(10)
            except subprocess.TimeoutExpired:
                self.router.kill()

    # --- the loop -----------------------------------------------------------------------

    def progress_line(self) -> str:
        elapsed = time.monotonic() - self.started
        down = [f"{c.config.name}:{c.state}" + (f"(r{c.restarts})" if c.restarts else "")
                for c in self.children if c.state != "up" or c.restarts]
        procs = f"{sum(c.state == 'up' for c in self.children)}/{len(self.children)} up" + (
            f" ({' '.join(down)})" if down else "")
        return f"[{elapsed:6.1f}s] {self.progress.line(elapsed)} | {procs}"

    def run(self, progress_every: float = 2.0) -> int:
        on_stop_signals(lambda _signum: self.stopping.set())
        if self.host.router:
            self.start_router()
        with open_session(BusOptions(connect=_client_endpoint(self.host), robot=self.deployment.robot)) as session:
            r, p = self.deployment.robot, self.progress
            subs = [session.declare_subscriber(keys.action(r), p.on_action),
                    session.declare_subscriber(keys.perception(r), p.on_perception),
                    session.declare_subscriber(keys.motivation(r), p.on_motivation),
                    session.declare_subscriber(keys.model_best(r, "*", "*"), p.on_best),
                    session.liveliness().declare_subscriber(keys.alive(r), self._on_alive, history=True)]
            next_progress = time.monotonic() + progress_every
            try:
                while not self.stopping.is_set():
                    now = time.monotonic()
                    self._check_router()
                    for child in self.children:
                        self._check(child, now)
                    if all(c.done for c in self.children) and self.children:
                        break
                    if now >= next_progress:
                        print(self.progress_line(), flush=True)
                        next_progress = now + progress_every
                    self.stopping.wait(0.05)
            finally:
                print(self.progress_line(), flush=True)
                self.stop_all()
                for sub in subs:
                    sub.undeclare()
        return self.finish()

    def finish(self) -> int:
        summary = {
            "run_id": self.run_id, "host": self.host.name, "run_dir": str(self.run_dir),
            "wall_time_s": round(time.monotonic() - self.started, 2), "failed": self.failed,
            "iterations_seen": self.progress.iterations, "action_sources": self.progress.sources,
            "goal_perceived": {self.deployment.goal.name: self.progress.reached} if self.deployment.goal.target else {},
            "model_errors": self.progress.errors,
            "router_restarts": self.router_restarts,
            "processes": {c.config.name: {"restarts": c.restarts, "exit_codes": c.exit_codes} for c in self.children},
        }
        for child in self.children:  # a process may leave its own summary in the run dir
            path = self.run_dir / f"{child.config.name}-summary.json"
            if path.exists():
                data = json.loads(path.read_text())
                data.pop("events", None)
                summary[child.config.name] = data
        summary["learned"] = learned(summary)
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        print(format_summary(summary))
        return 1 if self.failed else 0


def learned(summary: dict) -> dict:
    """What the run shows was learned: every process summary's own ``learned`` part."""
    out: dict = {}
    for data in summary.values():
        if isinstance(data, dict) and isinstance(data.get("learned"), dict):
            out.update(data["learned"])
    return out


def format_summary(summary: dict) -> str:
    names = list(summary["processes"])
    width = max([len("PROCESS"), *map(len, names)])
    lines = [f"run {summary['run_id']} on {summary['host']}: {summary['wall_time_s']} s, "
             f"{'FAILED' if summary['failed'] else 'ok'}; files in {summary['run_dir']}",
             f"{'PROCESS':<{width}}  {'RESTARTS':>8}  EXIT CODES"]
    for name, p in summary["processes"].items():
        lines.append(f"{name:<{width}}  {p['restarts']:>8}  {p['exit_codes']}")
    for name in names:   # each process's own lines (the robot's catches, the DMS's choices)
        data = summary.get(name)
        if isinstance(data, dict):
            lines += [str(line) for line in data.get("report", [])]
    return "\n".join(lines)


def up(path: str, host_name: str | None, run_id: str | None = None, rerun: str | None = None,
       timing: str | None = None, seed: int | None = None) -> int:
    from mdb.deployment import load_deployment

    d = load_deployment(resolve_path(path))
    if timing is not None or seed is not None:
        d = msgspec.structs.replace(d, timing=timing or d.timing, seed=d.seed if seed is None else seed)
    host = d.host(host_name)
    run_id = run_id or f"{d.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = Path(d.run_dir) / (run_id if len(d.hosts) == 1 else f"{run_id}-{host.name}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "deployment.json").write_text(json.dumps(msgspec.to_builtins(d), indent=2))
    if d.rerun != "off":
        from mdb.dashboard import save_blueprint

        save_blueprint(run_dir, d.robot)
    from mdb.evolution.kernels import warm

    log.info("loading the compiled evolution kernels (compiled once per machine, ~10 s the first time)")
    warm()
    return Launcher(d, host, run_id, run_dir, rerun).run()
