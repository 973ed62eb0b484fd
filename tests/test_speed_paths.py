"""The campaign's per-run shortcuts give what the plain code gives: the analysis' whole-list conversions
(flat rows in one numpy call, a topic's records decoded in one pass) equal the record-by-record definition
on every shape a log can hold; the profile TOML cache and the LQR gain cache hand out fresh objects."""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import orjson
import pytest

from firmware_profiles import load_profile
from firmware_profiles.loader import _parse_toml, profile_path
from flightsvc.analysis.flightlog import _to_array
from flightsvc.analysis.mcap import _decode_topic
from flightsvc.control.model import lqr_gain
from flightsvc.telemetry.reader import McapMessage


def _rows_reference(values: list[Any]) -> np.ndarray | None:
    """A list/tuple column, row by row (missing rows and short rows NaN-padded; non-numeric -> None)."""
    n = max(len(v) for v in values if v is not None)
    out = np.full((len(values), n), np.nan)
    for i, v in enumerate(values):
        if v is None:
            continue
        try:
            out[i, : len(v)] = [np.nan if x is None else x for x in v]
        except (TypeError, ValueError):
            return None
    return out


@pytest.mark.parametrize("values", [
    [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],  # the common case: flat rows of one length
    [[1, None, 3], [4, 5, 6]],  # a null inside a row
    [[1.0, 2.0], [4.0, 5.0, 6.0]],  # ragged: NaN-padded
    [None, [1.0, 2.0]], [[1.0, 2.0], None],  # a record without the field
    [[[1.0, 2.0], [3.0, 4.0]], [[1.0, 2.0], [3.0, 4.0]]],  # nested: not a column
    [["a", 1.0], [2.0, 3.0]],  # a string inside
    [(1.5, 2), (3, True)],  # tuples, ints and a bool
    [[1e300, float("nan")], [-0.0, 3.0]],
])
def test_list_columns_equal_the_row_by_row_fill(values: list[Any]) -> None:
    got, ref = _to_array(values), _rows_reference(values)
    if ref is None:
        assert got is None
    else:
        assert got is not None and got.shape == ref.shape and got.dtype == np.float64
        assert np.array_equal(got, ref, equal_nan=True)
        assert np.array_equal(np.signbit(got), np.signbit(ref))


def _decode_reference(ms: list[McapMessage]) -> tuple[list[Any], list[int], list[int]]:
    rs, ts, ps = [], [], []
    for m in ms:
        try:
            payload = orjson.loads(m.data)
        except orjson.JSONDecodeError:
            continue
        if not isinstance(payload, dict):
            continue
        t = payload.get("t_us")
        rs.append(payload)
        ts.append(int(t) if isinstance(t, int | float) else m.log_time_ns // 1000)
        ps.append(m.publish_time_ns)
    return rs, ts, ps


@pytest.mark.parametrize("datas", [
    [b'{"t_us":1,"x":[1.0,2.0]}', b'{"t_us":2,"x":[3.0,4.0]}'],
    [b'{"t_us":1}', b'{"t_us":2.5}', b'{"y":1}'],  # a float time, a record without one (log time)
    [b'{"t_us":1}', b"[1,2]", b"{not json", b'{"t_us":3}'],  # a non-object and a broken payload skipped
    [memoryview(b'{"t_us":7,"k":"text"}')],  # the file reader hands out memoryviews
])
def test_topic_decoding_equals_record_by_record(datas: list[Any]) -> None:
    ms = [McapMessage("/x", 1000 * (10 + i), 5 + i, d) for i, d in enumerate(datas)]
    assert _decode_topic(ms) == _decode_reference(ms)


def test_profile_toml_cache_hands_out_fresh_documents() -> None:
    text = profile_path("crazyflie21").read_bytes()
    a = _parse_toml(text, "crazyflie21.toml")
    a["vehicle"].clear()  # a caller that changes its document changes nobody else's
    b = _parse_toml(text, "crazyflie21.toml")
    assert b is not a and b == tomllib.loads(text.decode())
    assert repr(load_profile("crazyflie21")) == repr(load_profile("crazyflie21"))


def test_lqr_gain_cache_returns_new_arrays_of_the_same_solution() -> None:
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Q, R = np.eye(2), np.eye(1)
    K1, P1 = lqr_gain(A, B, Q, R)
    # double integrator, Q = I, R = 1: K = [1, sqrt(3)] (closed form)
    assert K1[0, 0] == pytest.approx(1.0) and K1[0, 1] == pytest.approx(math.sqrt(3.0))
    K1[0, 0] = 99.0
    K2, P2 = lqr_gain(A.copy(), B.copy(), Q.copy(), R.copy())
    assert K2[0, 0] == pytest.approx(1.0) and np.array_equal(P1, P2)
    K3, _ = lqr_gain(A, B, 2.0 * Q, R)  # another problem, another answer
    assert K3[0, 1] > K2[0, 1]
