"""The wire codec against golden bytes, and against random and mutated input."""

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common import codec
from telemu.common.codec import Datagram, Kind, Reason, Rejection

# A feedback datagram (docs/protocol.md): session 0x01020304, seq 5, sent at 123 ns,
# the samples of ticks 5 and 4 as (theta, omega).
GOLDEN_FEEDBACK = bytes.fromhex(
    "02" "02" "00" "02" "04030201" "0500000000000000" "7b00000000000000"
    "000000000000f03f" "0000000000000040" "0000000000000840" "0000000000001040"
    "102217d9"  # CRC-32 of all the bytes above, little-endian
)
GOLDEN_KEY = b"telemu-test-key"


def golden_fields():
    return {"kind": Kind.FEEDBACK, "session": 0x01020304, "seq": 5, "send_time_ns": 123,
                "samples": [1.0, 2.0, 3.0, 4.0]}


def test_golden_vector_encodes_byte_for_byte():
    assert codec.encode(**golden_fields()) == GOLDEN_FEEDBACK


def test_golden_vector_decodes():
    d = codec.decode(GOLDEN_FEEDBACK)
    assert d == Datagram(Kind.FEEDBACK, 0x01020304, 5, 123, (1.0, 2.0, 3.0, 4.0))
    assert d.n_samples == 2


def test_header_layout_matches_the_documented_offsets():
    version, kind, flags, count, session, seq, t = struct.unpack_from("<BBBBIQq", GOLDEN_FEEDBACK)
    assert (version, kind, flags, count, session, seq, t) == (2, 2, 0, 2, 0x01020304, 5, 123)
    crc, = struct.unpack_from("<I", GOLDEN_FEEDBACK, len(GOLDEN_FEEDBACK) - 4)
    import zlib
    assert crc == zlib.crc32(GOLDEN_FEEDBACK[:-4])


def test_full_control_datagram_round_trips_and_fits():
    u = [float(i) / 7 for i in range(32)]
    data = codec.encode(Kind.CONTROL, 9, 1 << 40, -5, u)
    assert len(data) == 24 + 32 * 8 + 4
    d = codec.decode(data)
    assert d.samples == tuple(u) and d.seq == 1 << 40 and d.send_time_ns == -5


def test_largest_datagram_is_under_the_limit():
    data = codec.encode(Kind.FEEDBACK, 1, 1, 1, [0.0] * 64, key=b"k")
    assert len(data) <= codec.MAX_DATAGRAM_BYTES
    assert isinstance(codec.decode(data, key=b"k"), Datagram)


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b"\x01" + b[1:], Reason.BAD_VERSION),
    (lambda b: b[:1] + b"\x07" + b[2:], Reason.BAD_KIND),
    (lambda b: b[:2] + b"\x80" + b[3:], Reason.BAD_FLAGS),
    (lambda b: b[:3] + b"\x00" + b[4:], Reason.BAD_COUNT),
    (lambda b: b[:3] + b"\x21" + b[4:], Reason.BAD_COUNT),
    (lambda b: b[:3] + b"\x03" + b[4:], Reason.BAD_LENGTH),
    (lambda b: b[:-1], Reason.BAD_LENGTH),
    (lambda b: b[:10], Reason.TRUNCATED),
    (lambda b: b + b"\x00" * 1400, Reason.OVERSIZE),
    (lambda b: b[:30] + bytes([b[30] ^ 0x10]) + b[31:], Reason.BAD_CRC),
])
def test_each_fault_is_rejected_with_its_reason(mutate, reason):
    assert codec.decode(mutate(GOLDEN_FEEDBACK)) == Rejection(reason)


def test_version_1s_actual_state_flag_is_refused():
    data = bytearray(codec.encode(Kind.FEEDBACK, 1, 1, 1, [1.0, 2.0]))
    data[2] = 0x01
    assert codec.decode(bytes(data)) == Rejection(Reason.BAD_FLAGS)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_samples_are_rejected(bad):
    data = codec.encode(Kind.CONTROL, 1, 1, 1, [1.0, bad, 2.0])
    assert codec.decode(data) == Rejection(Reason.NON_FINITE)
    data = codec.encode(Kind.FEEDBACK, 1, 1, 1, [1.0, 2.0, bad, 0.0])
    assert codec.decode(data) == Rejection(Reason.NON_FINITE)


def test_finite_values_whose_sum_overflows_are_accepted():
    data = codec.encode(Kind.CONTROL, 1, 1, 1, [1e308, 1e308])
    assert codec.decode(data).samples == (1e308, 1e308)


@settings(max_examples=2000)
@given(st.integers(0, 2**64 - 1))
def test_a_sample_is_refused_as_non_finite_exactly_when_math_says_it_is(bits):
    """frame_verdict reads finiteness off a double's exponent bits; every bit pattern, NaN payloads
    and subnormals included, is judged as math.isfinite judges its value."""
    value = struct.unpack("<d", struct.pack("<Q", bits))[0]
    data = codec.encode(Kind.CONTROL, 1, 1, 1, [0.5, value])
    assert (codec.decode(data) == Rejection(Reason.NON_FINITE)) == (not math.isfinite(value))


def test_authentication_tag():
    key = GOLDEN_KEY
    data = codec.encode(**golden_fields(), key=key)
    assert isinstance(codec.decode(data, key=key), Datagram)
    assert codec.decode(data, key=b"another key") == Rejection(Reason.BAD_TAG)
    assert codec.decode(GOLDEN_FEEDBACK, key=key) == Rejection(Reason.MISSING_TAG)
    forged = bytearray(data)
    forged[-1] ^= 1
    assert codec.decode(bytes(forged), key=key) == Rejection(Reason.BAD_TAG)


def test_encode_refuses_a_bad_sample_count():
    with pytest.raises(ValueError):
        codec.encode(Kind.FEEDBACK, 1, 1, 1, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        codec.encode(Kind.CONTROL, 1, 1, 1, [0.0] * 33)


def _valid_datagrams():
    kinds = st.sampled_from([Kind.CONTROL, Kind.FEEDBACK])
    finite = st.floats(allow_nan=False, allow_infinity=False)
    return kinds.flatmap(lambda kind: st.builds(
        lambda session, seq, t, samples: codec.encode(kind, session, seq, t, samples),
        st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.integers(-2**63, 2**63 - 1),
        st.integers(1, 32).flatmap(lambda n: st.lists(finite, min_size=n * codec.SAMPLE_WIDTH[kind],
                                                      max_size=n * codec.SAMPLE_WIDTH[kind]))))


@settings(max_examples=500)
@given(st.binary(max_size=2000))
def test_random_bytes_are_rejected_with_a_reason_and_never_raise(data):
    result = codec.decode(data)
    assert isinstance(result, Rejection) and isinstance(result.reason, Reason)


@settings(max_examples=300)
@given(_valid_datagrams())
def test_valid_datagrams_round_trip(data):
    d = codec.decode(data)
    assert isinstance(d, Datagram)
    assert codec.encode(d.kind, d.session, d.seq, d.send_time_ns, d.samples) == data


@pytest.mark.slow
@settings(max_examples=500)
@given(_valid_datagrams(), st.data())
def test_mutated_datagrams_are_always_rejected(data, draw):
    how = draw.draw(st.sampled_from(["flip", "overwrite", "truncate", "extend"]))
    if how == "flip":
        i = draw.draw(st.integers(0, len(data) * 8 - 1))
        mutated = bytearray(data)
        mutated[i // 8] ^= 1 << (i % 8)
    elif how == "overwrite":
        i = draw.draw(st.integers(0, len(data) - 1))
        value = draw.draw(st.integers(0, 255).filter(lambda v: v != data[i]))
        mutated = bytearray(data)
        mutated[i] = value
    elif how == "truncate":
        mutated = data[:draw.draw(st.integers(0, len(data) - 1))]
    else:
        mutated = data + draw.draw(st.binary(min_size=1, max_size=64))
    result = codec.decode(bytes(mutated))
    assert isinstance(result, Rejection), f"{how} was accepted"
