"""A second minimal service for runtime tests: counts the actions it hears in its status."""

from __future__ import annotations

from mdb import keys
from mdb.config import Config
from mdb.messages import Action
from mdb.runtime import Runtime
from mdb.service import ServiceSpec


class CounterConfig(Config):
    pass


def setup(rt: Runtime, conf: CounterConfig) -> None:
    seen: list[int] = []

    def on_action(a: Action, key: str) -> None:
        seen.append(a.seq)
        rt.set_status(actions=len(seen), last_seq=a.seq, in_order=seen == sorted(seen))

    rt.subscribe(keys.action(rt.robot), Action, on_action)


SPEC = ServiceSpec(name="counter", summary="test counter of actions", config=CounterConfig,
                   setup=setup)
