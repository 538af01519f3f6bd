"""The bus contract, declared by the services themselves.

Each :class:`~mdb.service.ServiceSpec` lists its :class:`Port` s, in the spirit of a dora-rs
node manifest: what it publishes, subscribes to, answers (queryables, with their selector
parameters), asks (queries) and announces (liveliness tokens). Every service also has the
runtime's own ports (:data:`RUNTIME_PORTS`). The README's bus contract table is rendered
from these declarations (``mdb contract``), a test checks that the two agree, and another
that each service declares on the bus exactly what it says.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

from mdb import keys

PortKind = Literal["publishes", "subscribes", "answers", "asks", "announces", "watches"]
PORT_KINDS: tuple[str, ...] = ("publishes", "subscribes", "answers", "asks", "announces", "watches")
OUTPUTS = ("publishes", "answers", "announces")


@dataclass(frozen=True)
class Port:
    kind: PortKind
    key: Callable[..., str]          # the keys.py builder
    schema: str = ""                 # the message (payload, or a queryable's reply)
    parameters: str = ""             # a queryable's selector parameters
    note: str = ""
    lockstep_only: bool = False      # declared only in lockstep runs
    when: str = ""                   # declared only under this configuration (e.g. "evolved")

    @property
    def shape(self) -> str:
        return keys.shape(self.key)

    @property
    def selector(self) -> str:
        return keys.selector(self.key)


RUNTIME_PORTS: tuple[Port, ...] = (
    Port("announces", keys.alive, note="declared once the service is subscribed and ready"),
    Port("answers", keys.status, "Status", note="uptime, counters, rates, rejected counts, last error"),
)


@dataclass(frozen=True)
class Tool:
    """A program that is not a service but uses the bus (for the table)."""

    name: str
    ports: tuple[Port, ...]


TOOLS: tuple[Tool, ...] = (
    Tool("mdb up (progress)", (Port("subscribes", keys.perception), Port("subscribes", keys.action),
                               Port("subscribes", keys.motivation), Port("subscribes", keys.model_best),
                               Port("watches", keys.alive))),
    Tool("mdb status", (Port("watches", keys.alive), Port("asks", keys.status))),
)


def _names(services: list[str]) -> str:
    return ", ".join(sorted(set(services))) or "-"


def rows(specs) -> list[dict[str, str]]:
    """One row per key form: its producers (publish, answer, announce), its consumers
    (subscribe, ask, watch), the schema, parameters and notes."""
    table: dict[str, dict] = {}
    for spec in (*specs, *TOOLS):
        own = (*spec.ports, *RUNTIME_PORTS) if not isinstance(spec, Tool) else spec.ports
        for port in own:
            row = table.setdefault(port.shape, {"key": port.shape, "from": [], "to": [], "schema": "",
                                                "kind": "", "parameters": "", "notes": []})
            generic = port in RUNTIME_PORTS and not isinstance(spec, Tool)
            who = "every service" if generic else \
                spec.name + (" (lockstep)" if port.lockstep_only else "") + (f" ({port.when})" if port.when else "")
            (row["from"] if port.kind in OUTPUTS else row["to"]).append(who)
            if port.kind in ("answers", "asks"):
                row["kind"] = "queryable"
            elif port.kind in ("announces", "watches"):
                row["kind"] = "liveliness"
            else:
                row["kind"] = row["kind"] or "pub/sub"
            row["schema"] = row["schema"] or port.schema
            row["parameters"] = row["parameters"] or port.parameters
            if port.note and port.note not in row["notes"]:
                row["notes"].append(port.note)
    out = []
    for key in sorted(table):
        r = table[key]
        out.append({"key": key, "kind": r["kind"], "from": _names(r["from"]), "to": _names(r["to"]),
                    "schema": r["schema"], "parameters": r["parameters"], "notes": "; ".join(r["notes"])})
    return out


def markdown(specs) -> str:
    lines = ["| key | kind | from | to | schema | notes |", "|---|---|---|---|---|---|"]
    for r in rows(specs):
        schema = f"`{r['schema']}`" if r["schema"] else ""
        notes = r["notes"] + (f"; parameters: `{r['parameters']}`" if r["parameters"] else "")
        lines.append(f"| `{r['key']}` | {r['kind']} | {r['from']} | {r['to']} | {schema} | {notes.lstrip('; ')} |")
    return "\n".join(lines)


def shipped_specs():
    from mdb.service import SERVICES, load_spec

    return [load_spec(name) for name in sorted(SERVICES)]
