"""The decode of a frame without per-reading Python work (issue 15): the landmark
frame's one-reduction check accepts and rejects exactly what the field-by-field checks
do, with their error; the vectorized map look-up equals the dict's."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.core.maps import LandmarkMap
from server.protocol import bounds
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    ProtocolError,
    _check_readings,
    decode,
    decode_landmarks,
    encode,
    f64,
    i64,
)

R, A = bounds.MAX_RANGE_M, bounds.MAX_ANGLE_RAD
EDGES = [0.0, -0.0, R, -R, A, -A, np.nextafter(R, np.inf), np.nextafter(A, np.inf),
         np.nextafter(0.0, -1.0), R * (1 - 1e-10), A * (1 - 1e-10), np.nan, np.inf, -np.inf,
         1e300, 1.5, -2.0]  # fmt: skip
values = st.one_of(st.sampled_from(EDGES), st.floats(allow_nan=True, allow_infinity=True))


def _reference(ranges: np.ndarray, bearings: np.ndarray) -> str | None:
    """The error of the field-by-field checks, or None."""
    try:
        _check_readings(ranges, bearings)
    except ProtocolError as err:
        return f"{err.kind}: {err}"
    return None


def _payload(ranges: list[float], bearings: list[float]) -> bytes:
    return encode(
        LandmarkObservations(
            robot_id="r1",
            seq=1,
            t=1.0,
            ids=i64(np.arange(len(ranges))),
            ranges=f64(ranges),
            bearings=f64(bearings),
        )
    )


@settings(max_examples=400, deadline=None)
@given(
    st.integers(0, 6).flatmap(
        lambda k: st.tuples(
            st.lists(values, min_size=k, max_size=k), st.lists(values, min_size=k, max_size=k)
        )
    )
)
def test_the_frame_check_equals_the_field_by_field_checks(rb: tuple[list[float], ...]) -> None:
    ranges, bearings = (np.array(v, dtype=np.float64) for v in rb)
    expected = _reference(ranges, bearings)
    try:
        frame = decode_landmarks(_payload(*rb))
    except ProtocolError as err:
        assert f"{err.kind}: {err}" == expected
        return
    assert expected is None
    np.testing.assert_array_equal(frame.ranges, ranges)
    np.testing.assert_array_equal(frame.bearings, bearings)
    np.testing.assert_array_equal(frame.z, np.column_stack([ranges, bearings]))
    assert not frame.z.flags.writeable and not frame.ids.flags.writeable


def test_a_bad_frame_is_rejected_with_the_field_that_is_wrong() -> None:
    with pytest.raises(ProtocolError, match="negative range"):
        decode_landmarks(_payload([1.0, -0.5], [0.0, 0.1]))
    with pytest.raises(ProtocolError, match="NaN or infinity") as err:
        decode_landmarks(_payload([1.0, 2.0], [np.nan, 0.1]))
    assert err.value.kind == "non_finite"
    with pytest.raises(ProtocolError, match="'bearings': a value beyond"):
        decode_landmarks(_payload([1.0], [A * 1.5]))
    bad = LandmarkObservations(robot_id="r1", seq=1, t=1.0, ids=i64([1]), ranges=b"1234567",
                               bearings=f64([0.0]))  # fmt: skip
    with pytest.raises(ProtocolError, match="'ranges': 7 bytes") as err:
        decode_landmarks(encode(bad))
    assert err.value.kind == "bad_array"
    with pytest.raises(ProtocolError, match="have 2, 1, 1 elements") as err:
        short = LandmarkObservations(
            robot_id="r1", seq=1, t=1.0, ids=i64([1, 2]), ranges=f64([1.0]), bearings=f64([0.0])
        )
        decode_landmarks(encode(short))
    assert err.value.kind == "length_mismatch"


@pytest.mark.parametrize(
    ("ids", "rssi", "match"),
    [
        (["b1"], [np.inf], "infinity"),
        (["b1", "b2"], [np.nan, -500.0], "outside"),
        (["b1", "x" * 65], [np.nan, np.nan], r"'ids\[1\]': 65 characters"),
        (["b1"], [np.nan, np.nan], "2 values for 1 ids"),
    ],
)
def test_a_bad_beacon_message_is_rejected(ids: list[str], rssi: list[float], match: str) -> None:
    msg = BeaconObservations(robot_id="r1", seq=1, t=1.0, ids=ids, rssi=f64(rssi))
    with pytest.raises(ProtocolError, match=match):
        decode(BeaconObservations, encode(msg))


def test_good_beacon_messages_pass() -> None:
    for ids, rssi in [([], []), (["b1"], [np.nan]), (["b1", "b2"], [-60.0, np.nan])]:
        msg = BeaconObservations(robot_id="r1", seq=1, t=1.0, ids=ids, rssi=f64(rssi))
        assert decode(BeaconObservations, encode(msg)).ids == ids


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-3, 40), max_size=30),
    st.lists(st.integers(-(2**63), 2**63 - 1) | st.integers(-5, 45), max_size=40),
)
def test_the_vectorized_lookup_equals_the_dict(map_ids: list[int], query: list[int]) -> None:
    lm = LandmarkMap.from_arrays(np.array(map_ids, dtype=np.int64), np.zeros((len(map_ids), 2)))
    expected = np.array([lm._index.get(i, -1) for i in query], dtype=np.int64)
    got = lm.indices(np.array(query, dtype=np.int64))
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, expected)  # (a duplicate id: its last row)
