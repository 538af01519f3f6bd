"""What the benchmarks share: free ports, `mdb` processes started and waited for, percentiles.

Benchmarks run as scripts (``python bench/NAME.py``), so this module is found beside them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], ready: str | None = None, quiet: bool = False) -> subprocess.Popen:
    """``python -m mdb <args>``; with ``ready``, wait for that text on its stderr; ``quiet``:
    its standard output goes nowhere."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MDB_")}
    proc = subprocess.Popen([sys.executable, "-m", "mdb", *args], cwd=REPO, env=env,
                            stderr=subprocess.PIPE, text=True, stdout=subprocess.DEVNULL if quiet else None)
    if ready:
        for line in proc.stderr:
            if ready in line:
                break
    threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()  # keep draining
    return proc


def isolated_deployment(tmp: Path, name: str = "paper", experiment_edits: dict[str, str] | None = None,
                        extra: str = "") -> tuple[Path, int]:
    """``deploy/<name>.toml`` and its experiment rewritten for a run of its own: free router
    and robot ports, the run dir in ``tmp``, no Rerun, ``experiment_edits`` (old -> new text)
    applied to the experiment and ``extra`` TOML inserted before the DMS process. Returns
    (deployment file, router port)."""
    zport, rport = free_port(), free_port()
    exp = (REPO / f"deploy/experiments/{name}.toml").read_text().replace("port = 7600", f"port = {rport}")
    for old, new in (experiment_edits or {}).items():
        exp = exp.replace(old, new)
    (tmp / "exp.toml").write_text(exp)
    text = (REPO / f"deploy/{name}.toml").read_text().replace(f"deploy/experiments/{name}.toml", str(tmp / "exp.toml"))
    text = text.replace('run_dir = "runs"', f'run_dir = "{tmp / "runs"}"').replace('rerun = "file"', 'rerun = "off"')
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{zport}").replace(
        '"--robot-config", "deploy/robots/aibo.toml"]', f'"--robot-config", "deploy/robots/aibo.toml", "--port", "{rport}"]')
    marker = '[[process]]\nname = "dms"'
    text = text.replace(marker, extra + "\n" + marker)
    (tmp / "deploy.toml").write_text(text)
    return tmp / "deploy.toml", zport


def _stop_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def _die_with(parent: int) -> None:
    """Pool worker initializer: on Linux the kernel kills the worker when its parent ends,
    however it ends (SIGKILL too, or a SIGTERM that lands while the pool is starting this
    worker and does not yet know it)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:   # the parent ended before the line above took effect
        os._exit(1)


@contextmanager
def worker_pool(jobs: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``jobs`` spawned worker processes that stops with the benchmark.

    A plain ``ProcessPoolExecutor`` outlives a benchmark stopped with SIGTERM (``kill``,
    ``timeout``): the parent dies without cleaning up and its workers, re-parented to init, go
    on running their experiments. Here SIGTERM ends the benchmark as ``SystemExit(143)``, and
    on any error or stop the workers are terminated rather than waited for."""
    pool = ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_die_with,
                               initargs=(os.getpid(),))
    previous = signal.signal(signal.SIGTERM, _stop_on_sigterm)
    try:
        yield pool
    except BaseException:
        # The executor has no public way to stop running work; its worker processes are
        # plain multiprocessing processes, so terminate them.
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    else:
        pool.shutdown()
    finally:
        signal.signal(signal.SIGTERM, previous)


def percentiles(samples_s: list[float]) -> dict[str, float]:
    a = np.array(samples_s) * 1000
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "p999_ms": float(np.percentile(a, 99.9)), "max_ms": float(a.max()), "mean_ms": float(a.mean())}


def parse_seeds(text: str) -> list[int]:
    """``0-11`` or ``3,5,8`` (or a mix: ``0-3,7``) as a list of seeds."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            out += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
        except ValueError:
            raise SystemExit(f"--seeds: expected A-B or A,B,C, got {text!r}") from None
    return out


def _finite(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: str | Path, result: dict) -> None:
    """The result as JSON (non-finite numbers as null, keys as strings)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(_finite(result), indent=2, default=str))


def check_overrides(settings: list[str] | None, deployment: str) -> None:
    """Fail before any worker starts on a malformed ``--set`` or on one whose PROCESS
    prefix names no process of ``deployment`` (it would change nothing, silently: the
    shared ``[division]`` table is set through a process, ``memory.division.X`` and
    ``behavior.division.X``)."""
    from mdb.config import resolve_path
    from mdb.deployment import load_deployment

    config_overrides(settings)("", None)
    names = [p.name for p in load_deployment(resolve_path(deployment)).process]
    for item in settings or []:
        process = item.partition("=")[0].strip().split(".")[0]
        if not any(n.startswith(process) for n in names):
            raise SystemExit(f"--set {item!r}: no process of {deployment} has a name starting with {process!r} "
                             f"(its processes: {', '.join(names)})")


def config_overrides(settings: list[str] | None):
    """``--set PROCESS.FIELD[.FIELD...]=VALUE`` (VALUE in TOML) as an ``InProcessRun`` edit:
    applied to every process of the deployment whose name starts with PROCESS, e.g.
    ``memory.stm.strategy="saliency"`` or ``evolver.generations_per_version=40``. The
    result is validated as the configuration it changes."""
    import tomllib

    import msgspec

    parsed = []
    for item in settings or []:
        path, sep, text = item.partition("=")
        parts = path.strip().split(".")
        if not sep or len(parts) < 2:
            raise SystemExit(f"--set {item!r}: expected PROCESS.FIELD=VALUE")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: a string
        parsed.append((parts[0], parts[1:], value))

    def edit(name: str, conf):
        matched = [(fields, value) for process, fields, value in parsed if name.startswith(process)]
        if not matched or not isinstance(conf, msgspec.Struct):
            return conf
        data = msgspec.to_builtins(conf)
        for fields, value in matched:
            node = data
            for f in fields[:-1]:
                if not isinstance(node.get(f), dict):
                    raise SystemExit(f"--set: process {name!r} has no table {f!r}")
                node = node[f]
            if fields[-1] not in node:
                raise SystemExit(f"--set: process {name!r} has no setting {'.'.join(fields)!r}")
            node[fields[-1]] = value
        try:
            return msgspec.convert(data, type(conf))
        except (msgspec.ValidationError, ValueError) as exc:
            raise SystemExit(f"--set for process {name!r}: {exc}") from None

    return edit
