"""Frame format: Python and compiled codecs agree, malformed frames are rejected with their reason."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rt_core.protocol import (
    ACTUATOR_FRAME_SIZE,
    ACTUATOR_MAGIC,
    PROTOCOL_VERSION,
    SENSOR_FRAME_SIZE,
    SENSOR_MAGIC,
    ActuatorFrame,
    FrameCounters,
    ProtocolError,
    SensorFrame,
    actuator_buffer,
    check_actuator,
    check_sensor,
    nb_check_actuator,
    nb_check_sensor,
    nb_pack_actuator,
    nb_pack_sensor,
    pack_actuator,
    pack_sensor,
    sensor_buffer,
    unpack_actuator,
    unpack_sensor,
)
from rt_core.status import FrameError

SENSOR = SensorFrame(seq=2**40 + 3, t_send_ns=123_456_789_012, F_x_N=2500.25, y_V=(0.125, -3.5))
ACTUATOR = ActuatorFrame(seq=7, status=0x0205, t_sensor_ns=11, t_rx_ns=22, t_tx_ns=33, compute_ns=11, u_V=(-9.75, 1e-3))


def test_sizes_and_magic_bytes():
    assert (SENSOR_FRAME_SIZE, ACTUATOR_FRAME_SIZE) == (48, 64)
    assert pack_sensor(SENSOR)[:4] == b"BMSF" and pack_actuator(ACTUATOR)[:4] == b"BMAF"
    # little-endian layout as documented in docs/protocol.md
    b = pack_sensor(SENSOR)
    assert struct.unpack_from("<H", b, 4)[0] == PROTOCOL_VERSION
    assert struct.unpack_from("<Q", b, 8)[0] == SENSOR.seq
    assert struct.unpack_from("<d", b, 24)[0] == SENSOR.F_x_N


def test_python_round_trip():
    assert unpack_sensor(pack_sensor(SENSOR)) == SENSOR
    assert unpack_actuator(pack_actuator(ACTUATOR)) == ACTUATOR


def test_compiled_and_python_codecs_agree():
    raw, rec = sensor_buffer()
    nb_pack_sensor(rec, SENSOR.seq, SENSOR.t_send_ns, SENSOR.F_x_N, *SENSOR.y_V)
    assert raw.tobytes() == pack_sensor(SENSOR)
    assert nb_check_sensor(rec, SENSOR_FRAME_SIZE) == FrameError.NONE
    raw_a, rec_a = actuator_buffer()
    a = ACTUATOR
    nb_pack_actuator(rec_a, a.seq, a.status, a.t_sensor_ns, a.t_rx_ns, a.t_tx_ns, a.compute_ns, *a.u_V)
    assert raw_a.tobytes() == pack_actuator(a)
    assert nb_check_actuator(rec_a, ACTUATOR_FRAME_SIZE) == FrameError.NONE


def _bad_sensor_frames() -> list[tuple[bytes, FrameError]]:
    good = pack_sensor(SENSOR)
    return [
        (good[:-1], FrameError.SIZE),
        (good + b"\0", FrameError.SIZE),
        (b"", FrameError.SIZE),
        (b"XXXX" + good[4:], FrameError.MAGIC),
        (pack_actuator(ACTUATOR)[:48], FrameError.MAGIC),  # an actuator header is not a sensor frame
        (good[:4] + struct.pack("<H", PROTOCOL_VERSION + 1) + good[6:], FrameError.VERSION),
        (pack_sensor(SensorFrame(1, 2, float("nan"), (0.0, 0.0))), FrameError.NONFINITE),
        (pack_sensor(SensorFrame(1, 2, 1.0, (float("inf"), 0.0))), FrameError.NONFINITE),
        (pack_sensor(SensorFrame(1, 2, 1.0, (0.0, -float("inf")))), FrameError.NONFINITE),
    ]


@pytest.mark.parametrize("data, reason", _bad_sensor_frames())
def test_malformed_sensor_frame_rejected_with_reason(data, reason):
    assert check_sensor(data) == reason
    with pytest.raises(ProtocolError, match="sensor frame: expected") as ei:
        unpack_sensor(data)
    assert ei.value.reason == reason
    raw, rec = sensor_buffer()
    n = len(data)
    raw[: min(n, SENSOR_FRAME_SIZE)] = np.frombuffer(data[:SENSOR_FRAME_SIZE], np.uint8)
    assert nb_check_sensor(rec, n) == reason  # n as zmq_recv reports it (full size even when truncated)


def test_malformed_actuator_frame_rejected_with_reason():
    good = pack_actuator(ACTUATOR)
    cases = [(good[:10], FrameError.SIZE), (b"BMSF" + good[4:], FrameError.MAGIC),
             (good[:4] + struct.pack("<H", 9) + good[6:], FrameError.VERSION),
             (pack_actuator(ActuatorFrame(1, 0, 0, 0, 0, 0, (float("nan"), 0.0))), FrameError.NONFINITE)]
    for data, reason in cases:
        assert check_actuator(data) == reason
        with pytest.raises(ProtocolError) as ei:
            unpack_actuator(data)
        assert ei.value.reason == reason


def test_frame_counters_count_by_reason():
    c = FrameCounters()
    assert c.record(check_sensor(pack_sensor(SENSOR)))
    for data, _ in _bad_sensor_frames():
        assert not c.record(check_sensor(data))
    assert c.accepted == 1 and c.malformed == 9
    assert c.rejected == {"SIZE": 3, "MAGIC": 2, "VERSION": 1, "NONFINITE": 3}


def test_magic_constants_are_the_documented_bytes():
    assert SENSOR_MAGIC.to_bytes(4, "little") == b"BMSF" and ACTUATOR_MAGIC.to_bytes(4, "little") == b"BMAF"
