"""The robot protocol's frame decoder and frame checks (pure, property-based)."""

from __future__ import annotations

import struct

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_gateway import protocol as proto

RANGES = {"battery": (0.0, 1.0), "head_angle": (-1.6, 1.6)}


def frame(message) -> bytes:
    return proto.encode_frame(message)


def sensors(**over):
    msg = {"type": "sensors", "seq": 1, "time": 0.5,
           "camera": {"width": 4, "height": 2, "encoding": "rgb8", "data": bytes(24)},
           "sensors": {"battery": 0.5, "head_angle": 0.0}}
    msg.update(over)
    return msg


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_arbitrary_bytes_only_ever_raise_protocol_errors(data):
    decoder = proto.FrameDecoder(max_frame=1024)
    try:
        for f in decoder.feed(data):
            assert isinstance(f, dict) and f["type"] in proto.ROBOT_TYPES
    except proto.ProtocolError as err:
        assert err.code in {proto.BAD_FRAME, proto.FRAME_TOO_LARGE, proto.BAD_MESSAGE}


_values = st.recursive(st.none() | st.booleans() | st.integers(-2**31, 2**31) | st.floats(allow_nan=False)
                       | st.text(max_size=8) | st.binary(max_size=8),
                       lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
                       max_leaves=8)
_messages = st.builds(lambda kind, extra: {**extra, "type": kind},
                      st.sampled_from(proto.ROBOT_TYPES), st.dictionaries(st.text(max_size=6), _values, max_size=4))


@settings(max_examples=200, deadline=None)
@given(st.lists(_messages, min_size=1, max_size=5), st.data())
def test_frames_split_anywhere_decode_to_the_same_messages(messages, data):
    stream = b"".join(frame(m) for m in messages)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    decoder = proto.FrameDecoder()
    out, last = [], 0
    for cut in [*cuts, len(stream)]:
        out += decoder.feed(stream[last:cut])
        last = cut
    assert out == messages
    assert decoder.pending == 0


def test_oversized_frame_is_refused_from_its_header():
    decoder = proto.FrameDecoder(max_frame=100)
    with pytest.raises(proto.ProtocolError) as err:
        decoder.feed(struct.pack(">I", 101))
    assert err.value.code == proto.FRAME_TOO_LARGE


@pytest.mark.parametrize("body, code", [
    (b"\xc1", proto.BAD_FRAME),
    (msgpack.packb([1, 2]), proto.BAD_FRAME),
    (msgpack.packb({"type": "teleport"}), proto.BAD_MESSAGE),
    (msgpack.packb({"no": "type"}), proto.BAD_MESSAGE),
])
def test_bad_bodies(body, code):
    with pytest.raises(proto.ProtocolError) as err:
        proto.FrameDecoder().feed(struct.pack(">I", len(body)) + body)
    assert err.value.code == code


def test_incomplete_frame_is_pending():
    decoder = proto.FrameDecoder()
    data = frame({"type": "heartbeat"})
    assert decoder.feed(data[:-1]) == [] and decoder.pending == len(data) - 1


@pytest.mark.parametrize("hello, code", [
    ({"type": "sensors"}, proto.HANDSHAKE_REQUIRED),
    ({"type": "hello", "robot": "", "protocol": 1}, proto.BAD_MESSAGE),
    ({"type": "hello", "robot": "aibo", "protocol": 2}, proto.BAD_VERSION),
    ({"type": "hello", "robot": "aibo", "protocol": 1, "token": 5}, proto.BAD_MESSAGE),
])
def test_bad_hello(hello, code):
    with pytest.raises(proto.ProtocolError) as err:
        proto.check_hello(hello)
    assert err.value.code == code


def test_good_sensors():
    seq, stamp, data, values = proto.check_sensors(sensors(), 4, 2, RANGES)
    assert (seq, stamp, len(data), values) == (1, 0.5, 24, {"battery": 0.5, "head_angle": 0.0})


@pytest.mark.parametrize("over, code, fragment", [
    ({"seq": -1}, proto.BAD_MESSAGE, "sensors.seq"),
    ({"time": float("nan")}, proto.BAD_MESSAGE, "sensors.time: must be finite"),
    ({"camera": {"width": 4, "height": 2, "encoding": "jpeg", "data": b""}}, proto.BAD_MESSAGE, "encoding"),
    ({"camera": {"width": 8, "height": 2, "encoding": "rgb8", "data": bytes(48)}}, proto.BAD_MESSAGE, "8x2 image"),
    ({"camera": {"width": 4, "height": 2, "encoding": "rgb8", "data": bytes(23)}}, proto.BAD_MESSAGE, "expected 24 bytes"),
    ({"sensors": {"battery": 0.5}}, proto.BAD_MESSAGE, "missing sensor 'head_angle'"),
    ({"sensors": {"battery": 1.5, "head_angle": 0.0}}, proto.OUT_OF_RANGE, "battery: 1.5 outside"),
    ({"sensors": {"battery": "full", "head_angle": 0.0}}, proto.BAD_MESSAGE, "battery: expected a finite number"),
    ({"sensors": {"battery": 0.5, "head_angle": 0.0, "lidar": 1.0}}, proto.BAD_MESSAGE, "unknown sensors ['lidar']"),
])
def test_bad_sensors(over, code, fragment):
    with pytest.raises(proto.ProtocolError) as err:
        proto.check_sensors(sensors(**over), 4, 2, RANGES)
    assert err.value.code == code and fragment in err.value.message


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.one_of(st.text(max_size=8), st.binary(max_size=8)),
                       st.one_of(st.floats(), st.integers(), st.text(max_size=4), st.binary(max_size=4), st.none(),
                                 st.booleans()), max_size=6))
def test_sensor_maps_with_keys_of_mixed_types_only_ever_raise_protocol_errors(extra):
    # Text and binary keys in one map (b"laser" beside "sonar") once broke the error message.
    raw = {"battery": 0.5, "head_angle": 0.0, **extra}
    try:
        proto.check_sensors(sensors(sensors=raw), 4, 2, RANGES)
    except proto.ProtocolError as err:
        assert err.code in (proto.BAD_MESSAGE, proto.OUT_OF_RANGE) and err.message.startswith("sensors.sensors")


def test_unknown_text_and_binary_sensor_keys_are_named_in_the_error():
    raw = {"battery": 0.5, "head_angle": 0.0, "sonar": 1.0, b"laser": 1.0}
    with pytest.raises(proto.ProtocolError) as err:
        proto.check_sensors(sensors(sensors=raw), 4, 2, RANGES)
    assert err.value.code == proto.BAD_MESSAGE and "b'laser'" in err.value.message and "'sonar'" in err.value.message
