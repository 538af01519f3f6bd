"""``mdb status``: every live service of a robot, from liveliness, with its status."""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from mdb import keys
from mdb.messages import MessageError, Status, decode


@dataclass
class Entry:
    robot: str
    service: str
    instance: str
    status: Status | None
    error: str = ""


def collect(session: zenoh.Session, robot: str = "*", timeout: float = 2.0) -> list[Entry]:
    """Live services (liveliness tokens) joined with their status replies."""
    alive = []
    for reply in session.liveliness().get(keys.alive(robot), timeout=timeout):
        if reply.ok is not None:
            with_key = str(reply.ok.key_expr)
            try:
                alive.append(keys.parse_alive(with_key))
            except keys.KeySegmentError:
                continue
    statuses: dict[tuple[str, str, str], Status] = {}
    errors: dict[tuple[str, str, str], str] = {}
    for reply in session.get(keys.status(robot), timeout=timeout):
        if reply.ok is None:
            continue
        try:
            ident = keys.parse_status(str(reply.ok.key_expr))
        except keys.KeySegmentError:
            continue
        try:
            statuses[ident] = decode(Status, reply.ok.payload.to_bytes())
        except MessageError as exc:
            errors[ident] = str(exc)
    return [Entry(r, s, i, statuses.get((r, s, i)), errors.get((r, s, i), ""))
            for r, s, i in sorted(set(alive))]


def _fmt_uptime(seconds: float) -> str:
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def table(entries: list[Entry]) -> str:
    header = ["ROBOT", "SERVICE", "INSTANCE", "HOST", "PID", "UPTIME", "IN/S", "REJECTED", "LAST ERROR"]
    rows = [header]
    for e in entries:
        st = e.status
        if st is None:
            rows.append([e.robot, e.service, e.instance, "?", "?", "?", "?", "?",
                         e.error or "(no status reply)"])
            continue
        in_rate = sum(v for k, v in st.rates.items() if k.startswith("in."))
        rows.append([e.robot, e.service, e.instance, st.host, str(st.pid), _fmt_uptime(st.uptime_s),
                     f"{in_rate:.1f}", str(st.counters.get("rejected", 0)), st.last_error[:60]])
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)
