"""Message schemas: round trips, validation errors that name the field, compatible evolution."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from mdb.genome import Genome
from mdb.messages import (
    Action,
    BehaviorCurrent,
    Command,
    LtmEntry,
    Matrix,
    MessageError,
    Migrants,
    ModelBest,
    Motivation,
    Perception,
    Satisfaction,
    Status,
    StmSnapshot,
    StmVersion,
    decode,
    encode,
)

RNG = np.random.default_rng(0)
G = Genome.random([3, 4, 1], RNG)

EXAMPLES = [
    Perception(seq=3, stamp=1.5, sensors={"ball_distance": 0.5}, visible={"ball": True}),
    Action(seq=3, stamp=1.5, actuators={"angular_speed": -0.2}, source="hold"),
    Command(seq=3, actuators={"angular_speed": 0.2}),
    BehaviorCurrent(genome=G, inputs=["a", "b", "c"], outputs=["angular_speed"], fitness=0.1),
    Satisfaction(seq=3, value=0.7, motivation="play"),
    Motivation(stamp=1.0, motivation="play", skill="chase_ball", drives={"play": 0.4},
               wellbeing=0.6, q_values={"ball": {"chase_ball": 1.0}}),
    StmVersion(model="ball_distance", version=4, size=20),
    StmSnapshot(model="ball_distance", version=4, inputs=Matrix.of(np.ones((5, 3))),
                targets=Matrix.of(np.zeros(5)), input_names=["d", "a", "w"], target_names=["d1"]),
    LtmEntry(model="ball_distance", genome=G, fitness=0.01, fitness_history=[0.1, 0.01]),
    ModelBest(model="m", worker="w1", genome=G, fitness=0.02, stm_version=4, generation=60),
    Migrants(model="m", worker="w1", generation=60, genomes=[G, G], fitness=[0.1, 0.2]),
    Status(service="s", instance="i", robot="aibo", host="h", pid=1, started=0.0, uptime_s=1.0),
]


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(message):
    assert decode(type(message), encode(message)) == message


def _raw(**fields):
    return msgpack.packb(fields)


@pytest.mark.parametrize("payload, fragment", [
    (b"\xc1", "malformed MessagePack"),
    (_raw(stamp=1.0, sensors={}), "missing required field `seq`"),
    (_raw(seq="1", stamp=1.0, sensors={}), "Expected `int`, got `str` - at `$.seq`"),
    (_raw(seq=1, stamp=1.0, sensors={"d": "far"}), "at `$.sensors[...]`"),
    (_raw(seq=1, stamp=1.0, sensors={"d": float("nan")}), "sensors['d']: must be finite"),
    (_raw(seq=1, stamp=float("inf"), sensors={}), "stamp: must be finite"),
    (_raw(seq=-1, stamp=1.0, sensors={}), "seq: must be >= 0"),
    (msgpack.packb([1, 2]), "Expected `object`, got `array`"),
])
def test_perception_errors_name_the_problem(payload, fragment):
    with pytest.raises(MessageError) as err:
        decode(Perception, payload)
    assert str(err.value).startswith("Perception: ")
    assert fragment in str(err.value)


def test_oversized_payload_rejected_before_decoding():
    with pytest.raises(MessageError, match="exceeds the limit of 100"):
        decode(Perception, b"\x00" * 101, max_bytes=100)


def test_unknown_fields_from_newer_senders_are_ignored_and_new_fields_default():
    payload = _raw(seq=1, stamp=1.0, sensors={"d": 1.0}, future_field=[1, 2, 3])
    p = decode(Perception, payload)
    assert p.visible == {}  # absent in the older sender's payload: default


def test_matrix_checks_size_and_finiteness():
    with pytest.raises(MessageError, match="expected 24"):
        decode(Matrix, _raw(rows=2, cols=3, data=b"\x00" * 20))
    nan = np.array([[np.nan]], dtype="<f4").tobytes()
    with pytest.raises(MessageError, match="NaN or infinity"):
        decode(Matrix, _raw(rows=1, cols=1, data=nan))


def test_snapshot_rows_must_agree():
    payload = msgpack.packb({
        "model": "m", "version": 1,
        "inputs": {"rows": 2, "cols": 1, "data": np.zeros(2, "<f4").tobytes()},
        "targets": {"rows": 3, "cols": 1, "data": np.zeros(3, "<f4").tobytes()},
    })
    with pytest.raises(MessageError, match="targets: 3 rows but inputs has 2"):
        decode(StmSnapshot, payload)


@pytest.mark.parametrize("delta", [float("nan"), -0.1, float("inf")])
def test_a_snapshot_asks_for_a_finite_non_negative_huber_delta(delta):
    payload = msgpack.packb({
        "model": "m", "version": 1, "huber_delta": delta,
        "inputs": {"rows": 1, "cols": 1, "data": np.zeros(1, "<f4").tobytes()},
        "targets": {"rows": 1, "cols": 1, "data": np.zeros(1, "<f4").tobytes()},
    })
    with pytest.raises(MessageError, match="huber_delta: must be a finite number >= 0"):
        decode(StmSnapshot, payload)


def test_genome_in_message_is_validated():
    payload = msgpack.packb({"model": "m", "worker": "w", "fitness": 0.1, "stm_version": 1,
                             "generation": 1,
                             "genome": {"layers": [3, 4, 1], "weights": b"\x00" * 8}})
    with pytest.raises(MessageError, match="weights: 8 bytes for layers"):
        decode(ModelBest, payload)


def test_behavior_names_must_match_network():
    payload = encode(EXAMPLES[3]).replace(b"angular_speed", b"angular_speeX")
    assert decode(BehaviorCurrent, payload).outputs == ["angular_speeX"]
    raw = msgpack.unpackb(encode(EXAMPLES[3]))
    raw["inputs"] = ["a"]
    with pytest.raises(MessageError, match="inputs: 1 names for a network with 3 inputs"):
        decode(BehaviorCurrent, msgpack.packb(raw))
