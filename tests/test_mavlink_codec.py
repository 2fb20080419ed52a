"""MavCodec: round trip, malformed input counted by reason (exact numbers), signing, key files."""

from __future__ import annotations

import os
import random
import struct
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.codec import (
    SAMPLE_BYTES,
    LinkSigning,
    MavCodec,
    SigningKeyError,
    describe_sample,
    load_signing_key,
)


def autopilot_heartbeat() -> object:
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_AUTOPILOT_PX4,
        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        6 << 16,
        4,
        3,
    )


def distance(cm: int = 1234) -> object:
    return mavlink2.MAVLink_distance_sensor_message(1000, 20, 20000, cm, 3, 7, 0, 100)


def test_round_trip_several_frames_in_one_datagram() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    data = tx.encode(autopilot_heartbeat()) + tx.encode(distance()) + tx.encode(m.statustext("x" * 80))
    msgs = rx.decode(data)
    assert [x.get_type() for x in msgs] == ["HEARTBEAT", "DISTANCE_SENSOR", "STATUSTEXT"]
    assert (
        msgs[1].current_distance == 1234 and msgs[1].get_srcSystem() == 1 and msgs[1].get_srcComponent() == 1
    )
    assert msgs[2].text == "x" * 50
    assert [x.get_seq() for x in msgs] == [0, 1, 2]
    assert bytes(msgs[0].get_msgbuf()) == data[: len(msgs[0].get_msgbuf())]  # raw frame kept for the tlog
    assert rx.stats.messages == 3 and rx.stats.datagrams == 1 and not rx.stats.bad
    assert tx.stats.sent == 3


def test_malformed_frames_counted_exactly() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    good = tx.encode(distance())
    bad_crc = bytearray(tx.encode(distance()))
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(good)
    unknown[7:10] = (60000).to_bytes(3, "little")  # id 60000 is in no dialect
    # A payload longer than DISTANCE_SENSOR's 39 bytes, with a correct CRC: a wrong length.
    long_payload = bytes(good[10:-2]) + bytes(60)
    hdr = bytearray(good[:10])
    hdr[1] = len(long_payload)
    crc = mavlink2.x25crc(bytes(hdr[1:]) + long_payload)
    crc.accumulate(bytes([mavlink2.MAVLink_distance_sensor_message.crc_extra]))
    too_long = bytes(hdr) + long_payload + struct.pack("<H", crc.crc)

    assert rx.decode(bytes(bad_crc)) == []
    assert rx.decode(bytes(unknown)) == []
    assert rx.decode(too_long) == []
    assert rx.decode(good[:-5]) == []  # truncated
    assert rx.decode(b"\x01\x02\x03" + good) != []  # junk prefix, then a good frame
    assert len(rx.decode(bytes(bad_crc) + good)) == 1  # a bad frame does not take the next one down
    assert dict(rx.stats.bad) == {
        "bad_crc": 2,
        "unknown_id": 1,
        "bad_length": 1,
        "truncated": 1,
        "bad_prefix": 1,
    }
    assert rx.stats.messages == 2
    # the first input dropped for each reason is kept (its start), not the later ones
    assert rx.stats.first_bad["bad_crc"] == bytes(bad_crc)[:SAMPLE_BYTES]
    assert rx.stats.first_bad["truncated"] == good[:-5][:SAMPLE_BYTES]
    assert rx.stats.first_bad["bad_prefix"] == b"\x01\x02\x03"  # the junk run itself
    assert rx.stats.first_bad["unknown_id"] == bytes(unknown)[:SAMPLE_BYTES]
    assert set(rx.stats.first_bad) == set(rx.stats.bad)
    assert rx.stats.as_dict()["first_bad"]["bad_prefix"] == "010203"


def test_the_sample_is_what_was_dropped_not_what_came_with_it() -> None:
    """Junk after good frames, a frame whose bad CRC shows only in the next stream chunk, and a
    partial frame forgotten at a reconnect: each reason keeps the bytes it dropped."""
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    ds = mavlink2.MAVLink_distance_sensor_message(1, 20, 20000, 5000, 3, 7, 0, 0)
    good = tx.encode(ds)
    assert len(rx.decode(good * 2 + b"JUNKJUNK")) == 2
    assert rx.stats.first_bad == {"bad_prefix": b"JUNKJUNK"}
    broken = bytearray(tx.encode(ds))
    broken[-1] ^= 0xFF  # CRC
    assert rx.feed(bytes(broken[:10])) == [] and rx.feed(bytes(broken[10:]) + good) != []
    assert rx.stats.first_bad["bad_crc"] == bytes(broken)[:SAMPLE_BYTES]
    assert rx.feed(good[:7]) == []
    rx.reset_stream()
    assert rx.stats.first_bad["truncated"] == good[:7]
    assert rx.stats.bad == {"bad_prefix": 1, "bad_crc": 1, "truncated": 1}


def test_a_dropped_input_is_described_as_text_when_it_reads_as_text() -> None:
    """What an autopilot's console prints on a MAVLink port reads as text in the log; a binary
    frame shows as hex only."""
    text = b"Init ArduCopter\n"
    assert describe_sample(text) == f"{text.hex(' ')} ('Init ArduCopter\\n')"
    assert describe_sample(b"\xfd\x09\x00\x00\x07") == "fd 09 00 00 07"
    assert describe_sample(bytes(range(0x80, 0x90))) == bytes(range(0x80, 0x90)).hex(" ")  # not text
    assert describe_sample(b"") == ""
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    ds = mavlink2.MAVLink_distance_sensor_message(1, 20, 20000, 5000, 3, 7, 0, 0)
    assert rx.feed(b"Init ArduCopter V4.8.0\n") == [] and rx.feed(tx.encode(ds)) != []
    assert rx.stats.first_bad == {"bad_prefix": b"Init ArduCopter V4.8.0\n"}


def test_datagram_state_does_not_leak_into_the_next() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    frame = tx.encode(distance())
    assert rx.decode(frame[:20]) == []
    assert len(rx.decode(frame[20:] + frame)) == 1  # the first half is not glued to the second
    assert rx.stats.bad["truncated"] == 1


def test_stream_feed_reassembles_frames_split_anywhere() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    data = b"".join(tx.encode(distance(100 + i)) for i in range(50))
    rng = random.Random(1)
    got = []
    i = 0
    while i < len(data):
        n = rng.randint(1, 40)
        got += rx.feed(data[i : i + n])
        i += n
    assert [x.current_distance for x in got] == [100 + i for i in range(50)]
    assert not rx.stats.bad


def test_random_bytes_never_raise_and_are_counted() -> None:
    rx = MavCodec(1, 191)
    rng = random.Random(7)
    total = 0
    for _ in range(2000):
        total += len(rx.decode(rng.randbytes(rng.randint(0, 300))))
        rx.feed(rng.randbytes(rng.randint(0, 300)))
    assert sum(rx.stats.bad.values()) > 1000
    assert set(rx.stats.bad) <= {
        "bad_prefix",
        "bad_incompat_flags",
        "truncated",
        "bad_crc",
        "unknown_id",
        "bad_length",
        "decode_error",
    }
    assert total < 5  # a random frame must pass a 16-bit CRC and a length check


# --- signing ----------------------------------------------------------------------------------


def key_file(tmp_path: Path, key: bytes, name: str = "key", mode: int = 0o600) -> str:
    p = tmp_path / name
    p.write_bytes(key)
    p.chmod(mode)
    return str(p)


def test_signed_link_accepts_good_and_drops_unsigned_wrong_key_and_replay(tmp_path: Path) -> None:
    key = bytes(range(32))
    tx = MavCodec(1, 1, LinkSigning(key_file(tmp_path, key, "a")))
    rx = MavCodec(1, 191, LinkSigning(key_file(tmp_path, key, "b")))
    wrong = MavCodec(1, 1, LinkSigning(key_file(tmp_path, bytes(32), "c")))
    unsigned = MavCodec(1, 1)

    f1 = tx.encode(distance())
    assert f1[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    assert len(rx.decode(f1)) == 1
    assert rx.decode(f1) == []  # the same frame again: a replay
    assert rx.decode(unsigned.encode(distance())) == []
    assert rx.decode(wrong.encode(distance())) == []
    assert len(rx.decode(tx.encode(distance()))) == 1
    assert dict(rx.stats.bad) == {"replayed": 1, "unsigned": 1, "bad_signature": 1}


def test_forged_future_timestamp_does_not_lock_out_the_real_sender(tmp_path: Path) -> None:
    # pymavlink's own check stores the timestamp before checking the hash; ours must not.
    key = os.urandom(32)
    tx = MavCodec(1, 1, LinkSigning(key_file(tmp_path, key, "a")))
    rx = MavCodec(1, 191, LinkSigning(key_file(tmp_path, key, "b")))
    forged = bytearray(tx.encode(distance()))
    forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # far-future timestamp, signature now wrong
    assert rx.decode(bytes(forged)) == []
    assert len(rx.decode(tx.encode(distance()))) == 1
    assert dict(rx.stats.bad) == {"bad_signature": 1}


def test_allow_unsigned_by_name(tmp_path: Path) -> None:
    rx = MavCodec(1, 191, LinkSigning(key_file(tmp_path, bytes(32)), allow_unsigned=("RADIO_STATUS",)))
    plain = MavCodec(1, 1)
    assert len(rx.decode(plain.encode(mavlink2.MAVLink_radio_status_message(1, 2, 3, 4, 5, 6, 7)))) == 1
    assert rx.decode(plain.encode(distance())) == []


def test_old_recording_replayed_as_a_new_stream_is_dropped(tmp_path: Path) -> None:
    key = bytes(32)
    tx = MavCodec(1, 1, LinkSigning(key_file(tmp_path, key, "a")))
    tx.mav.signing.timestamp -= 10 * 60 * 100_000  # recorded ten minutes ago
    old = tx.mav.signing.timestamp
    frame = distance().pack(tx.mav)  # pack without encode's clock catch-up
    assert int.from_bytes(frame[-12:-6], "little") == old
    rx = MavCodec(1, 191, LinkSigning(key_file(tmp_path, key, "b")))
    assert rx.decode(frame) == []
    assert dict(rx.stats.bad) == {"replayed": 1}


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_key_file_readable_by_others_is_refused(tmp_path: Path, mode: int) -> None:
    path = key_file(tmp_path, bytes(32), mode=mode)
    with pytest.raises(SigningKeyError, match="chmod 600") as exc:
        MavCodec(1, 191, LinkSigning(path))
    assert "\n" not in str(exc.value) and path in str(exc.value)


def test_key_file_formats(tmp_path: Path) -> None:
    key = os.urandom(32)
    assert load_signing_key(key_file(tmp_path, key, "raw")) == key
    assert load_signing_key(key_file(tmp_path, key.hex().encode() + b"\n", "hex")) == key
    with pytest.raises(SigningKeyError, match="32 raw bytes"):
        load_signing_key(key_file(tmp_path, b"short", "bad"))
    with pytest.raises(SigningKeyError, match="No such file"):
        load_signing_key(tmp_path / "missing")


def test_decode_throughput(capsys: pytest.CaptureFixture[str]) -> None:
    """Measured, printed, and held to a floor far below the measurement (CI machines vary)."""
    tx, rx = MavCodec(1, 1), MavCodec(1, 191)
    frames = [
        tx.encode(distance()),
        tx.encode(autopilot_heartbeat()),
        tx.encode(mavlink2.MAVLink_local_position_ned_message(1, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)),
        tx.encode(mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
    ]
    datagrams = [b"".join(frames)] * 5000  # 20,000 messages, four per datagram
    t0 = time.perf_counter()
    n = sum(len(rx.decode(d)) for d in datagrams)
    rate = n / (time.perf_counter() - t0)
    with capsys.disabled():
        print(f"\ndecode throughput: {rate:,.0f} msg/s ({n} messages)")
    assert n == 20000
    # A defect bound, not the speed figure (60k-120k msg/s measured; docs/mavlink.md): quadratic
    # buffering or a per-message re-parse drops it by orders of magnitude, a busy machine does not.
    assert rate > 2_000
