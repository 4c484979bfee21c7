"""The struct CDR codecs of the per-step messages agree with rclpy's serialisation."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from inv_ros.cdr import COMMAND, MEASUREMENT, VOLTAGE_TRUTH  # noqa: E402
from inv_interfaces.msg import Command, Measurement, VoltageTruth  # noqa: E402

CASES = [
    (MEASUREMENT, Measurement, dict(step=123456789012, run_id=42, ts=1e-3, p=500.25, q=-12.5,
                                    vg=110.1, v_alpha=55.0, v_beta=-95.3, theta=2.5), None),
    (COMMAND, Command, dict(step=7, run_id=3, u_p=12345.6, u_q=-78.9, u_alpha=110.0,
                            u_beta=-1.5, u_mag=111.1, p_ref=500.0, q_ref=0.0), 'abcdef01-000002'),
    (COMMAND, Command, dict(step=0, run_id=0, u_p=0.0, u_q=0.0, u_alpha=0.0, u_beta=0.0,
                            u_mag=0.0, p_ref=0.0, q_ref=0.0), ''),
    (VOLTAGE_TRUTH, VoltageTruth, dict(step=99, run_id=1, vg=114.4, u_mag=116.2, u_min=104.5,
                                       u_max=115.5, violation=True, violation_count=5), 'x'),
    (VOLTAGE_TRUTH, VoltageTruth, dict(step=1, run_id=1, vg=105.6, u_mag=110.0, u_min=104.5,
                                       u_max=115.5, violation=False, violation_count=0), ''),
]


@pytest.mark.parametrize('frame_id', ['inverter', '', 'a', 'abc', 'frame_of_13ch', 'x' * 20])
@pytest.mark.parametrize('codec, cls, values, trailing', CASES)
def test_codec_matches_rclpy(codec, cls, values, trailing, frame_id):
    msg = cls(**values)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1797162000, 123456789
    msg.header.frame_id = frame_id
    if trailing is not None:
        msg.certificate_id = trailing
    ref = serialize_message(msg)
    ours = codec.encode(1797162000 * 10**9 + 123456789, frame_id.encode(),
                        [values[n] for n in codec.names], trailing or '')
    # rclpy leaves alignment padding uninitialised, so compare layout and content:
    # same length, and each side decodes the other's bytes to the same message.
    assert len(ours) == len(ref)
    stamp, fid, vals, tr = codec.decode(ref)
    assert stamp == 1797162000 * 10**9 + 123456789 and fid == frame_id.encode()
    assert dict(zip(codec.names, vals)) == pytest.approx(values)
    assert tr == (trailing or '')
    back = deserialize_message(ours, cls)
    assert back == msg


@pytest.mark.parametrize('data', [b'', b'\x00\x01\x00\x00', b'\x00\x01\x00\x00' + b'\x01' * 11,
                                  b'\x00\x00\x00\x00' + b'\x00' * 100])
def test_codec_refuses_malformed(data):
    with pytest.raises(ValueError, match='Measurement|little-endian'):
        MEASUREMENT.decode(data)
