"""dfav_fc.schema: round trips, key layout, checksum, and hostile payloads -> SchemaError only."""

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dfav_fc import schema
from dfav_fc.schema import (
    MAX_MESSAGE_BYTES,
    SCHEMA,
    ActuatorMsg,
    ChecksumError,
    DiagnosticsMsg,
    LearnerEvent,
    MeasurementMsg,
    ModelUpdate,
    ReferenceMsg,
    SchemaError,
    StateMsg,
    WindMsg,
    decode,
    encode,
    key,
    key_expr,
    parse_key,
)

VID = "dfav-7_x"
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                      HealthCheck.filter_too_much])


def examples() -> list[schema.Message]:
    x = np.linspace(-1.0, 1.0, 12)
    coef = np.zeros((5, 6))
    coef[0, 2], coef[3, 4] = 0.3, -1.25e-3
    return [
        StateMsg.from_x(1_000_000, VID, x),
        ReferenceMsg.from_x(1_000_000, VID, x, "helix", np.outer(np.arange(4), np.ones(12)),
                            0.05),
        ReferenceMsg.from_x(0, VID, x),
        ActuatorMsg.from_inputs(50_000, VID, 735.8, [0.01, -0.02, 0.0, 0.35],
                                [15.68, 0.001, -0.002, 0.0], [15.6, 0.001, -0.002, 0.0],
                                ("delta_4",)),
        DiagnosticsMsg(50_000, VID, "mpc", "", 3.2, 4.1, 2, 12.5, 0.3, 4, 0.0,
                       ((0.0, 0.0, -50.0), (0.1, 0.0, -50.0))),
        DiagnosticsMsg(100_000, VID, "fallback_lqr", "solver:deadline", 0.0, 0.2, 0,
                       float("nan"), 0.01, 0),
        LearnerEvent(7, VID, "divergence", "error grows", 3, 0.15),
        LearnerEvent(8, VID, "learner_up"),
        MeasurementMsg(9, VID, x, [15.68, 0, 0, 0], [0.0, 0.0, -9.8], [0.0, 0.01, 0.0]),
        WindMsg(10, VID, [1.0, -0.5, 0.2]),
        ModelUpdate.create(11, VID, 4, 3, [f"f{i}" for i in range(5)],
                           ["ax", "ay", "az", "pd", "qd", "rd"], coef,
                           {"score": 0.12, "n_holdout": 40}),
        ModelUpdate.create(12, VID, 1, None, ["1"], ["ax"], [[0.0]], {}),
    ]


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_round_trip_every_message(msg):
    data = encode(msg)
    assert isinstance(data, bytes) and len(data) < 4096
    doc = json.loads(data)
    assert doc["schema"] == SCHEMA and doc["type"] == msg.TYPE and doc["vehicle_id"] == VID
    assert list(doc["data"])[0] == "t_us"
    back = decode(data, type(msg))
    assert back == msg and type(back) is type(msg)
    assert decode(data) == msg                          # any type
    assert decode(bytearray(data)) == msg and decode(memoryview(data)) == msg


def test_every_message_type_has_a_topic_and_an_example():
    assert {type(m) for m in examples()} == set(schema.MESSAGE_TYPES)
    assert set(schema.TYPE_BY_TOPIC) == set(schema.TOPICS)
    for cls in schema.MESSAGE_TYPES:
        names = [f.name for f in dataclasses.fields(cls)]
        assert names[:2] == ["t_us", "vehicle_id"]


def test_vectors_convert_back_to_numpy():
    x = np.arange(12.0)
    s = StateMsg.from_x(5, VID, x)
    np.testing.assert_array_equal(s.x, x)
    a = examples()[3]
    np.testing.assert_allclose(a.u_cmd, [15.68, 0.001, -0.002, 0.0])
    m = examples()[-2]
    assert m.coef.shape == (5, 6) and m.coef[3, 4] == -1.25e-3


def test_nan_cost_becomes_none_and_floats_round_trip_exactly():
    d = examples()[5]
    assert d.cost is None
    d2 = dataclasses.replace(d, slack_max=float("nan"))
    assert d2.slack_max is None and decode(encode(d2)) == d2
    v = 0.1 + 0.2
    w = WindMsg(1, VID, [v, 1e-300, -1.7976931348623157e308])
    assert decode(encode(w)).wind_frd_m_s == (v, 1e-300, -1.7976931348623157e308)


def test_modes_match_the_controller():
    from dfav_fc.core.controller import MODES

    assert schema.CONTROLLER_MODES == MODES


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=12, max_size=12),
       st.integers(0, schema.INT64_MAX))
@settings(FAST, max_examples=200)
def test_state_round_trip_property(x, t_us):
    msg = StateMsg.from_x(t_us, VID, x)
    assert decode(encode(msg), StateMsg) == msg


# --------------------------------------------------------------------------- keys


def test_key_layout():
    assert key("v1", "model") == "dfav/v1/model"
    assert key_expr("*", "state") == "dfav/*/state"
    assert parse_key("dfav/A-b_9/diagnostics") == ("A-b_9", "diagnostics")
    for topic in ("model", "state", "reference", "actuators", "diagnostics", "learner"):
        assert key("x", topic).endswith("/" + topic)


@pytest.mark.parametrize("bad", ["", "a" * 33, "a/b", "a*", "**", "ä", "a\n", "a b", None, 3])
def test_bad_vehicle_ids(bad):
    with pytest.raises(SchemaError):
        key(bad, "state")
    with pytest.raises(SchemaError):
        StateMsg.from_x(0, bad, np.zeros(12))


@pytest.mark.parametrize("bad", ["dfav/v1", "dfav/v1/unknown", "other/v1/state",
                                 "dfav/v 1/state", "dfav/v1/state/extra"])
def test_bad_keys(bad):
    with pytest.raises(SchemaError):
        parse_key(bad)
    with pytest.raises(SchemaError):
        key("v1", "nope")


# --------------------------------------------------------------------------- checksum


def test_checksum_mismatch_detected():
    msg = examples()[-2]
    assert msg.verify_checksum()
    doc = json.loads(encode(msg))
    doc["data"]["coefficients"][0][2] = 0.30000000000000004   # one ulp
    with pytest.raises(ChecksumError) as exc:
        decode(json.dumps(doc).encode())
    assert exc.value.kind == "checksum" and "checksum" in str(exc.value)
    for field_, value in (("version", 5), ("parent", 2), ("feature_names",
                                                          ["g0", "f1", "f2", "f3", "f4"])):
        doc = json.loads(encode(msg))
        doc["data"][field_] = value
        with pytest.raises(ChecksumError):
            decode(json.dumps(doc).encode())
    doc = json.loads(encode(msg))
    doc["vehicle_id"] = "other"
    with pytest.raises(ChecksumError):
        decode(json.dumps(doc).encode())
    forged = dataclasses.replace(msg, checksum="0" * 64)
    assert not forged.verify_checksum()
    with pytest.raises(ChecksumError):
        decode(encode(forged))


def test_model_update_consistency_checks():
    with pytest.raises(SchemaError):     # shape vs names
        ModelUpdate.create(0, VID, 2, 1, ["a", "b"], ["o"], [[1.0]])
    with pytest.raises(SchemaError):     # parent must be older
        ModelUpdate.create(0, VID, 2, 2, ["a"], ["o"], [[1.0]])
    with pytest.raises(SchemaError):     # duplicate names
        ModelUpdate.create(0, VID, 2, 1, ["a", "a"], ["o"], [[1.0], [2.0]])
    with pytest.raises(SchemaError):     # version >= 1
        ModelUpdate.create(0, VID, 0, None, ["a"], ["o"], [[1.0]])
    with pytest.raises(SchemaError):
        ModelUpdate.create(0, VID, 1, None, ["a"], ["o"], [[math.inf]])


# --------------------------------------------------------------------------- hostile payloads


def _doc(msg) -> dict:
    return json.loads(encode(msg))


def _expect(payload, kind=None, expected=None):
    with pytest.raises(SchemaError) as exc:
        decode(payload, expected)
    if kind is not None:
        assert exc.value.kind == kind, str(exc.value)
    assert str(exc.value)
    return exc.value


def test_hostile_structure():
    s = examples()[0]
    good = _doc(s)
    _expect(b"", "parse")
    _expect(b"\xff\xfe", "parse")
    _expect("not bytes", "parse")                                   # type: ignore[arg-type]
    _expect(None, "parse")                                          # type: ignore[arg-type]
    _expect(b"[1, 2, 3]", "parse")
    _expect(b'{"schema": "dfav/1"}', "field")
    _expect(json.dumps({**good, "schema": "dfav/2"}).encode(), "version")
    _expect(json.dumps({**good, "schema": 1}).encode(), "version")
    _expect(json.dumps({**good, "type": "nope"}).encode(), "type")
    _expect(json.dumps({**good, "type": ["state"]}).encode(), "type")
    _expect(encode(s), "type", expected=ModelUpdate)
    _expect(json.dumps({**good, "extra": 1}).encode(), "field")
    _expect(json.dumps({**good, "vehicle_id": "a/b"}).encode(), "vehicle")
    _expect(json.dumps({**good, "data": []}).encode(), "field")
    body = dict(good["data"])
    del body["t_us"]
    _expect(json.dumps({**good, "data": body}).encode(), "field")
    _expect(json.dumps({**good, "data": {**good["data"], "x": 1}}).encode(), "field")
    dup = encode(s).replace(b'"t_us":1000000', b'"t_us":1000000,"t_us":2')
    _expect(dup, "parse")
    _expect(b"[" * 200_000 + b"]" * 200_000, "parse")                # deep nesting
    _expect(b'{"a":' * 50_000 + b"1" + b"}" * 50_000, "parse")


def test_hostile_values():
    s = examples()[0]
    good = _doc(s)

    def with_field(name, value, msg=s):
        d = _doc(msg)
        d["data"][name] = value
        return json.dumps(d).encode()

    _expect(encode(s).replace(b'"pos_ned_m":[-1.0', b'"pos_ned_m":[NaN'), "nonfinite")
    _expect(encode(s).replace(b'"pos_ned_m":[-1.0', b'"pos_ned_m":[-Infinity'), "nonfinite")
    _expect(encode(s).replace(b'"t_us":1000000', b'"t_us":Infinity'), "nonfinite")
    _expect(with_field("pos_ned_m", [1e400, 0, 0]), "nonfinite")     # parses as inf
    _expect(with_field("t_us", True))
    _expect(with_field("t_us", 1.5))
    _expect(with_field("t_us", -1), "range")
    _expect(with_field("t_us", 2**63), "range")
    _expect(encode(s).replace(b'"t_us":1000000', b'"t_us":' + b"9" * 5000), "range")
    _expect(with_field("pos_ned_m", [0, 0]))
    _expect(with_field("pos_ned_m", [0, 0, 0, 0]))
    _expect(with_field("pos_ned_m", "abc"))
    _expect(with_field("pos_ned_m", {"0": 1}))
    _expect(with_field("pos_ned_m", [True, 0, 0]))
    _expect(with_field("pos_ned_m", [[0], 0, 0]))
    _expect(with_field("pos_ned_m", None))
    d = examples()[4]
    _expect(with_field("mode", "banana", d), "range")
    _expect(with_field("mode", 1, d))
    _expect(with_field("reason", "x" * 10_000, d), "range")
    _expect(with_field("reason", "\ud800", d))                      # lone surrogate
    _expect(with_field("iterations", 10**7, d), "range")
    _expect(with_field("solve_ms", -1.0, d), "range")
    _expect(with_field("plan_pos_ned_m", [[0, 0, 0]] * 10_000, d), "range")
    _expect(with_field("plan_pos_ned_m", [[0, 0]], d))
    m = examples()[-2]
    _expect(with_field("metrics", {"a": "b"}, m))
    _expect(with_field("metrics", {f"k{i}": 1.0 for i in range(1000)}, m), "range")
    _expect(with_field("metrics", [1.0], m))
    _expect(with_field("coefficients", [[0.0] * 6] * 4, m))          # rows != features
    _expect(with_field("coefficients", [[0.0] * 6, [0.0] * 5] + [[0.0] * 6] * 3, m))
    big = {**_doc(m)}
    big["data"] = {**big["data"], "feature_names": [f"f{i}" for i in range(5000)]}
    _expect(json.dumps(big).encode(), "range")
    assert good  # the fixture document itself stays valid
    assert decode(json.dumps(good).encode()) == s


def test_size_limit_before_parsing():
    huge = b'{"schema":"dfav/1","pad":"' + b"x" * MAX_MESSAGE_BYTES + b'"}'
    e = _expect(huge, "parse")
    assert "exceeds" in str(e)


def test_constructor_rejects_bad_values_with_schema_error():
    with pytest.raises(SchemaError):
        StateMsg.from_x(0, VID, np.full(12, np.nan))
    with pytest.raises(SchemaError):
        StateMsg.from_x(0, VID, np.zeros(11))
    with pytest.raises(SchemaError):
        WindMsg(0, VID, [1.0, 2.0])
    with pytest.raises(SchemaError):
        LearnerEvent(0, VID, "explosion")
    with pytest.raises(ValueError):       # SchemaError is a ValueError
        WindMsg(-5, VID, [0.0, 0.0, 0.0])
    with pytest.raises(SchemaError):
        encode("not a message")           # type: ignore[arg-type]


# --------------------------------------------------------------------------- fuzz

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=6)
    | st.dictionaries(st.text(max_size=10), children, max_size=6),
    max_leaves=30)
VALID = [encode(m) for m in examples()]


def _decode_or_schema_error(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except SchemaError as exc:
        assert isinstance(exc.kind, str) and str(exc)
        return
    # Whatever decodes is a valid message that encodes and decodes to itself.
    assert decode(encode(msg)) == msg


@given(st.binary(max_size=400))
@settings(FAST, max_examples=600)
def test_fuzz_random_bytes(data):
    _decode_or_schema_error(data)


@given(json_values, st.sampled_from([None, *schema.TYPE_BY_NAME]), st.booleans())
@settings(FAST, max_examples=700)
def test_fuzz_random_json(value, type_name, wrap):
    doc = ({"schema": SCHEMA, "type": type_name, "vehicle_id": VID, "data": value}
           if wrap else value)
    _decode_or_schema_error(json.dumps(doc).encode())


@given(st.sampled_from(range(len(VALID))), st.data(), json_values)
@settings(FAST, max_examples=700)
def test_fuzz_one_field_replaced(i, data, value):
    doc = json.loads(VALID[i])
    name = data.draw(st.sampled_from(sorted(doc["data"])))
    doc["data"][name] = value
    _decode_or_schema_error(json.dumps(doc).encode())


@given(st.sampled_from(range(len(VALID))), st.lists(
    st.tuples(st.integers(0, 10_000), st.integers(0, 255), st.sampled_from("sid")),
    min_size=1, max_size=4))
@settings(FAST, max_examples=500)
def test_fuzz_byte_mutations(i, edits):
    buf = bytearray(VALID[i])
    for pos, byte, op in edits:
        p = pos % (len(buf) + 1)
        if op == "s" and p < len(buf):
            buf[p] = byte
        elif op == "i":
            buf.insert(p, byte)
        elif op == "d" and p < len(buf):
            del buf[p]
    _decode_or_schema_error(bytes(buf))


def test_model_update_signature_binds_every_field():
    key = bytes(range(32))
    msg = ModelUpdate.create(5, VID, 3, 2, ["1", "a"], ["ax"], [[0.5], [-1.0]], {"s": 1.0},
                             learner_id=f"{VID}/external", epoch_us=123)
    assert not msg.signature and not msg.verify_signature(key)
    signed = msg.signed(key)
    assert signed.verify_signature(key) and not signed.verify_signature(b"\x00" * 32)
    back = decode(encode(signed), ModelUpdate)
    assert back == signed and back.verify_signature(key) and back.source == (f"{VID}/external",
                                                                             123)
    for change in ({"version": 4}, {"epoch_us": 124}, {"learner_id": "x"}, {"t_us": 6},
                   {"metrics": {"s": 2.0}}):
        assert not dataclasses.replace(signed, **change).verify_signature(key), change
    with pytest.raises(SchemaError):
        dataclasses.replace(signed, signature="zz" * 32)
