"""A minimal real service for runtime tests: perceptions in, one action per perception out."""

from __future__ import annotations

from mdb import keys
from mdb.config import Config
from mdb.messages import Action, Perception
from mdb.runtime import Runtime
from mdb.service import ServiceSpec


class RelayConfig(Config):
    gain: float = 1.0


def setup(rt: Runtime, conf: RelayConfig) -> None:
    out = rt.publisher(keys.action(rt.robot))

    def on_perception(p: Perception, key: str) -> None:
        out.put(Action(seq=p.seq, stamp=p.stamp,
                       actuators={"turn": conf.gain * p.sensors.get("ball_angle", 0.0)}))
        rt.set_status(last_seq=p.seq)

    rt.subscribe(keys.perception(rt.robot), Perception, on_perception, max_bytes=64 * 1024)


SPEC = ServiceSpec(name="relay", summary="test relay: perception -> action", config=RelayConfig,
                   setup=setup)
