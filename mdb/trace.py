"""Live traces to Rerun: every process of a run logs into one recording.

Each process learns the run's recording id and where traces go from its
:class:`~mdb.run_context.RunContext` (the launcher sets them; a worker started by hand
takes ``--run-id`` and ``--rerun``): ``off`` (the default), ``file:DIR`` (each process writes
``DIR/<process>.rrd``; ``mdb view`` merges them) or ``grpc:URL`` (stream to a running
viewer: ``grpc:`` for the default ``rerun+http://127.0.0.1:9876/proxy``). Each process logs
under its own entity prefix, so the merged recording keeps them apart.

Logging happens on a background thread fed by a bounded queue: tracing never slows the
reactive path, and under overload it drops trace items (counted), never perceptions.
"""

from __future__ import annotations

import logging
import queue
import threading
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Callable

import rerun as rr

from mdb.run_context import RunContext

log = logging.getLogger("mdb.trace")

APP_ID = "mdb"
FILE_FLUSH_TICK_S = 2.0
FILE_FLUSH_BYTES = 4 << 20


def open_recording(process: str, run: RunContext) -> rr.RecordingStream | None:
    """A recording stream for ``process`` per the run's sink (None when tracing is off)."""
    spec = run.rerun
    if spec in ("", "off"):
        return None
    if spec.startswith("file:"):
        # A file is read later: batch small logs for seconds, not the default 0.2 s, so that a
        # long run writes a few large chunks rather than many tiny ones.
        batching = rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=FILE_FLUSH_TICK_S),
                                         flush_num_bytes=FILE_FLUSH_BYTES)
    else:
        batching = None
    rec = rr.RecordingStream(APP_ID, recording_id=run.run_id or uuid.uuid4().hex[:12], batcher_config=batching)
    if spec.startswith("file:"):
        directory = Path(spec[5:])
        directory.mkdir(parents=True, exist_ok=True)
        rec.save(directory / f"{process}.rrd")
    elif spec.startswith("grpc:"):
        url = spec[5:]
        if url:
            rec.connect_grpc(url)
        else:
            rec.connect_grpc()  # the viewer's default address
    else:
        raise ValueError(f"rerun: expected off, file:DIR or grpc:URL, got {spec!r}")
    return rec


class Tracer:
    """Runs trace functions ``fn(rec)`` on one background thread."""

    def __init__(self, rec: rr.RecordingStream | None, max_items: int = 256) -> None:
        self.rec = rec
        self.dropped = 0
        self._q: queue.Queue = queue.Queue(max_items)
        self._thread = None
        if rec is not None:
            self._thread = threading.Thread(target=self._loop, name="trace", daemon=True)
            self._thread.start()

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    def submit(self, fn: Callable[[rr.RecordingStream], None]) -> None:
        if self.rec is None:
            return
        try:
            self._q.put_nowait(fn)
        except queue.Full:
            self.dropped += 1

    def _loop(self) -> None:
        while True:
            fn = self._q.get()
            if fn is None:
                return
            try:
                fn(self.rec)
            except Exception:
                log.exception("trace failed")

    def close(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=10)
            self.rec.flush()
            self.rec.disconnect()
            self._thread = None
