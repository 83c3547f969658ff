"""The defgoal/v1 wire format without Zenoh: round trips, the README's hex example,
interoperability with the independent safetensors implementation, and one rejection per
kind of defect (with the error code and a message naming the problem)."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load as safetensors_load
from safetensors.numpy import save as safetensors_save

from defgoal_sys.services import wire

README = Path(__file__).resolve().parents[2] / "services" / "README.md"
GOAL_META = {
    "schema": "defgoal/v1",
    "kind": "goal_request",
    "unit.current_W": "m",
    "unit.context_W": "m",
}


def goal_arrays(rows_current: int = 5, rows_context: int = 4) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {
        "current_W": rng.normal(size=(rows_current, 3)).astype(np.float32),
        "context_W": rng.normal(size=(rows_context, 3)).astype(np.float32),
    }


def test_round_trip_is_bit_exact_and_copies() -> None:
    arrays = goal_arrays()
    arrays["current_W"][0, 0] = np.float32(-0.0)
    arrays["current_W"][1, 1] = np.float32(1e-45)  # subnormal survives
    payload = wire.encode_request("goal", arrays, request_id="abc.1")
    assert (len(payload) - 8 - struct.unpack("<Q", payload[:8])[0]) == 4 * 3 * 9
    assert (8 + struct.unpack("<Q", payload[:8])[0]) % 8 == 0
    decoded = wire.decode_request("goal", payload, wire.ENCODING)
    assert decoded.request_id == "abc.1"
    for name, array in arrays.items():
        assert decoded.arrays[name].dtype == np.float32
        assert decoded.arrays[name].tobytes() == array.tobytes()
        assert decoded.arrays[name].flags.writeable


def test_reply_round_trip_with_model_time() -> None:
    rotation = np.stack([np.eye(3), np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])]).astype(
        np.float32
    )
    arrays = {"delta_p_W": np.full((2, 3), 0.002, np.float32), "delta_R_W": rotation}
    payload = wire.encode_reply("action", arrays, request_id="r9", model_time_ns=12345)
    decoded = wire.decode_reply("action", payload)
    assert decoded.model_time_ns == 12345
    assert np.array_equal(decoded.arrays["delta_R_W"], rotation)


def test_readme_hex_example_decodes() -> None:
    text = README.read_text()
    dump = re.findall(r"^[0-9a-f]{8}  ((?:[0-9a-f]{2} ){1,16})", text, flags=re.MULTILINE)
    payload = bytes.fromhex("".join(dump))
    assert len(payload) == 288
    decoded = wire.decode_request("goal", payload, wire.ENCODING)
    assert decoded.request_id == "r1"
    assert np.array_equal(decoded.arrays["current_W"], np.array([[0.1, 0.2, 0.3]], np.float32))
    assert np.array_equal(decoded.arrays["context_W"], np.array([[1.0, -0.5, 0.0]], np.float32))
    rebuilt = wire.encode_request("goal", decoded.arrays, request_id="r1")
    assert rebuilt == payload


def test_interoperates_with_safetensors_library() -> None:
    arrays = goal_arrays(9, 3)
    ours = wire.encode_request("goal", arrays, request_id="x")
    theirs = safetensors_load(ours)
    assert set(theirs) == set(arrays)
    assert all(np.array_equal(theirs[name], arrays[name]) for name in arrays)
    written_by_library = safetensors_save(arrays, metadata=GOAL_META)
    decoded = wire.decode_request("goal", written_by_library)
    assert all(np.array_equal(decoded.arrays[name], arrays[name]) for name in arrays)


def _header_edit(payload: bytes, edit: callable) -> bytes:
    """Re-frames ``payload`` after ``edit(header_dict)`` (data region kept)."""
    header_len = struct.unpack("<Q", payload[:8])[0]
    header = json.loads(payload[8 : 8 + header_len])
    edit(header)
    text = json.dumps(header).encode()
    return struct.pack("<Q", len(text)) + text + payload[8 + header_len :]


VALID = wire.encode_request("goal", goal_arrays(), request_id="r1")


def _with_arrays(arrays: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    return safetensors_save(arrays, metadata=metadata or dict(GOAL_META))


def _bad_payloads() -> list[tuple[str, bytes, str, str]]:
    """(case id, payload, expected code, text the message must contain)."""
    good = goal_arrays()
    nan = {**good, "context_W": good["context_W"].copy()}
    nan["context_W"][1, 2] = np.nan
    inf = {**good, "current_W": good["current_W"].copy()}
    inf["current_W"][0, 0] = np.inf
    extra_meta = {**GOAL_META, "unit.normals_W": "m"}
    return [
        ("truncated_data", VALID[:-5], "truncated", "data bytes"),
        ("truncated_header", VALID[:40], "truncated", "header length"),
        ("too_short", VALID[:5], "truncated", "8 bytes"),
        ("garbage", b"\xde\xad\xbe\xef" * 40, "malformed", "header length"),
        ("not_json", struct.pack("<Q", 6) + b"\xff\xfe{}}}" + b"\0" * 4, "malformed", "JSON"),
        ("trailing_bytes", VALID + b"\0\0\0\0", "malformed", "trailing"),
        (
            "float64",
            _with_arrays({k: v.astype(np.float64) for k, v in good.items()}),
            "bad_dtype",
            "F64",
        ),
        (
            "int32",
            _with_arrays({**good, "current_W": good["current_W"].astype(np.int32)}),
            "bad_dtype",
            "I32",
        ),
        (
            "shape_n4",
            _with_arrays({**good, "current_W": np.zeros((5, 4), np.float32)}),
            "bad_shape",
            "(N, 3)",
        ),
        (
            "shape_1d",
            _with_arrays({**good, "context_W": np.zeros(12, np.float32)}),
            "bad_shape",
            "context_W",
        ),
        (
            "zero_points",
            _with_arrays({**good, "current_W": np.zeros((0, 3), np.float32)}),
            "bad_count",
            "got 0",
        ),
        (
            "too_many_points",
            _with_arrays({**good, "context_W": np.zeros((wire.MAX_POINTS + 1, 3), np.float32)}),
            "bad_count",
            "100001",
        ),
        ("nan", _with_arrays(nan), "non_finite", "context_W"),
        ("inf", _with_arrays(inf), "non_finite", "current_W"),
        ("missing", _with_arrays({"current_W": good["current_W"]}), "missing_array", "context_W"),
        (
            "extra",
            _with_arrays({**good, "normals_W": good["current_W"]}, extra_meta),
            "unknown_array",
            "normals_W",
        ),
        ("oversize", b"\0" * (wire.MAX_PAYLOAD_BYTES + 1), "oversize", str(wire.MAX_PAYLOAD_BYTES)),
        (
            "schema_v2",
            _with_arrays(good, {**GOAL_META, "schema": "defgoal/v2"}),
            "bad_schema",
            "defgoal/v2",
        ),
        ("no_metadata", safetensors_save(good), "bad_schema", "__metadata__"),
        (
            "wrong_kind",
            _with_arrays(good, {**GOAL_META, "kind": "action_request"}),
            "bad_kind",
            "action_request",
        ),
        (
            "millimetres",
            _with_arrays(good, {**GOAL_META, "unit.current_W": "mm"}),
            "bad_units",
            "'mm'",
        ),
        (
            "no_unit",
            _with_arrays(good, {"schema": "defgoal/v1", "kind": "goal_request"}),
            "bad_units",
            "unit.",
        ),
        (
            "bad_request_id",
            _with_arrays(good, {**GOAL_META, "request_id": "a b"}),
            "bad_metadata",
            "request_id",
        ),
        (
            "unknown_meta",
            _with_arrays(good, {**GOAL_META, "colour": "red"}),
            "bad_metadata",
            "colour",
        ),
        (
            "offset_gap",
            _header_edit(VALID, lambda h: h["context_W"].update(data_offsets=[64, 112])),
            "malformed",
            "data_offsets",
        ),
        (
            "entry_keys",
            _header_edit(VALID, lambda h: h["current_W"].pop("shape")),
            "malformed",
            "shape",
        ),
    ]


@pytest.mark.parametrize(
    ("payload", "code", "needle"),
    [case[1:] for case in _bad_payloads()],
    ids=[case[0] for case in _bad_payloads()],
)
def test_rejects_each_defect_with_specific_error(payload: bytes, code: str, needle: str) -> None:
    with pytest.raises(wire.WireError) as caught:
        wire.decode_request("goal", payload, wire.ENCODING)
    assert caught.value.code == code, str(caught.value)
    assert needle in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_encoding_checks() -> None:
    wire.decode_request("goal", VALID, "zenoh/bytes")
    wire.decode_request("goal", VALID, "application/octet-stream")
    with pytest.raises(wire.WireError, match="bad_encoding: .*application/json"):
        wire.decode_request("goal", VALID, "application/json")
    with pytest.raises(wire.WireError, match="bad_schema"):
        wire.decode_request("goal", VALID, "application/octet-stream;defgoal/v2+safetensors")


def test_request_id_is_kept_on_late_errors() -> None:
    payload = _with_arrays(
        goal_arrays(), {**GOAL_META, "request_id": "q-7", "unit.context_W": "cm"}
    )
    with pytest.raises(wire.WireError) as caught:
        wire.decode_request("goal", payload)
    assert caught.value.request_id == "q-7"


def test_encoder_validates_like_decoder() -> None:
    good = goal_arrays()
    with pytest.raises(
        wire.WireError, match="bad_dtype: current_W: expected dtype float32, got float64"
    ):
        wire.encode_request("goal", {**good, "current_W": good["current_W"].astype(np.float64)})
    with pytest.raises(wire.WireError, match="missing_array"):
        wire.encode_request("goal", {"current_W": good["current_W"]})
    with pytest.raises(wire.WireError, match="bad_count"):
        wire.encode_request("goal", {**good, "context_W": np.zeros((0, 3), np.float32)})
    with pytest.raises(wire.WireError, match="bad_metadata"):
        wire.encode_request("goal", good, request_id="x" * 65)
    with pytest.raises(ValueError, match="service: expected one of"):
        wire.encode_request("teleport", good)


def test_reply_validation_rotation_and_arm_rows() -> None:
    skew = np.array([[[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]], np.float32)
    with pytest.raises(wire.WireError, match="bad_rotation"):
        wire.encode_reply("action", {"delta_p_W": np.zeros((1, 3), np.float32), "delta_R_W": skew})
    mirror = np.diag([1.0, 1.0, -1.0]).astype(np.float32)[None]
    with pytest.raises(wire.WireError, match="bad_rotation"):
        wire.encode_reply(
            "action", {"delta_p_W": np.zeros((1, 3), np.float32), "delta_R_W": mirror}
        )
    with pytest.raises(wire.WireError, match="expected 1 rows like delta_p_W, got 2"):
        wire.encode_reply(
            "action",
            {
                "delta_p_W": np.zeros((1, 3), np.float32),
                "delta_R_W": np.stack([np.eye(3)] * 2).astype(np.float32),
            },
        )
    with pytest.raises(wire.WireError, match=r"goal_W: expected 512 <= 512 <= 512 rows, got 511"):
        wire.encode_reply("goal", {"goal_W": np.zeros((511, 3), np.float32)})


def test_error_payload_is_json() -> None:
    body = json.loads(wire.error_payload("bad_dtype", "current_W: expected F32, got F64", "r1"))
    assert body == {
        "error": "bad_dtype",
        "message": "current_W: expected F32, got F64",
        "schema": "defgoal/v1",
        "request_id": "r1",
    }
    with pytest.raises(ValueError, match="WireError code"):
        wire.WireError("no_such_code", "x")


def _raw_message(header: str) -> bytes:
    encoded = header.encode("utf-8")
    return struct.pack("<Q", len(encoded)) + encoded


@pytest.mark.parametrize(
    ("header", "needle"),
    [
        ('{"__metadata__":' + "[" * 8000 + "]" * 8000 + "}", "nesting depth <= 8, got 8001"),
        ('{"a":[[[[[[[[]]]]]]]]}', "nesting depth <= 8, got 9"),
        ('{"a":' + "1" * 5000 + "}", "at most 20 characters, got one of 5000"),
        ('{"a":1.' + "5" * 40 + "}", "at most 20 characters"),
        ('{"a":Infinity}', "got Infinity"),
        ('{"a":-Infinity}', "got -Infinity"),
    ],
    ids=["deep", "depth9", "long_int", "long_float", "inf", "minus_inf"],
)
def test_header_depth_and_number_size_are_bounded(header: str, needle: str) -> None:
    with pytest.raises(wire.WireError, match=re.escape(needle)) as caught:
        wire.decode_request("goal", _raw_message(header))
    assert caught.value.code == "malformed"


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    payload = safetensors_save(
        goal_arrays(), metadata={**GOAL_META, "x-note": "[[[[{{{{[[[[{{{{\\\"[[["}
    )
    assert wire.decode_request("goal", payload).metadata["x-note"].startswith("[[[[")


def test_rank_beyond_numpy_limit_is_bad_shape() -> None:
    header = json.dumps(
        {
            "__metadata__": GOAL_META,
            "current_W": {"dtype": "F32", "shape": [1] * 70, "data_offsets": [0, 4]},
            "context_W": {"dtype": "F32", "shape": [1, 3], "data_offsets": [4, 16]},
        }
    )
    with pytest.raises(wire.WireError, match="expected shape \\(N, 3\\), got rank 70") as caught:
        wire.decode_request("goal", _raw_message(header) + bytes(16))
    assert caught.value.code == "bad_shape"


def test_coordinates_beyond_10_m_are_out_of_range_both_ways() -> None:
    arrays = goal_arrays()
    arrays["context_W"][2, 1] = np.float32(-3e38)
    with pytest.raises(wire.WireError, match="context_W: expected \\|coordinates\\| <= 10 m"):
        wire.encode_request("goal", arrays)
    payload = safetensors_save(arrays, metadata=GOAL_META)
    with pytest.raises(wire.WireError) as caught:
        wire.decode_request("goal", payload)
    assert caught.value.code == "out_of_range" and "largest 3e+38" in str(caught.value)
    arrays["context_W"][2, 1] = np.float32(wire.MAX_ABS_COORDINATE_M)  # the bound itself is fine
    wire.decode_request("goal", safetensors_save(arrays, metadata=GOAL_META))
    action = {
        "current_W": arrays["current_W"],
        "goal_W": arrays["current_W"],
        "p_manip_W": np.array([[0.0, 11.0, 0.0]], np.float32),
    }
    with pytest.raises(wire.WireError, match="p_manip_W: expected \\|coordinates\\| <= 10 m"):
        wire.encode_request("action", action)


def test_long_messages_are_shortened_in_error_replies() -> None:
    body = json.loads(wire.error_payload("bad_metadata", "x" * 5000))
    assert len(body["message"]) < 400 and body["message"].endswith("(4700 more characters)")


def _goal_message(current: dict, context: dict | None = None, data: bytes = bytes(12)) -> bytes:
    """A goal request with hand-written entries for ``current_W`` (and ``context_W``)."""
    header = {
        "__metadata__": GOAL_META,
        "current_W": current,
        "context_W": context or {"dtype": "F32", "shape": [1, 3], "data_offsets": [0, 12]},
    }
    return _raw_message(json.dumps(header)) + data


@pytest.mark.parametrize(
    ("shape", "code", "needle"),
    [
        ([2**63, 0], "bad_shape", "got (9223372036854775808, 0)"),
        ([2**64 - 1, 0], "bad_shape", "got (18446744073709551615, 0)"),
        ([0, 2**63], "bad_shape", "got (0, 9223372036854775808)"),
        ([99_999_999_999_999_999_999 // 10, 0], "bad_shape", "(9999999999999999999, 0)"),
        ([99_999_999_999_999_999_999, 0], "malformed", "safetensors library"),  # > u64
    ],
    ids=["2^63_rows", "u64_max_rows", "2^63_columns", "19_digits", "beyond_u64"],
)
def test_empty_array_with_huge_dimension_is_refused(shape: list[int], code: str, needle: str) -> None:
    # Zero elements, so the data offsets agree; numpy cannot even reshape to such a shape
    # (it used to raise a plain ValueError, an internal_error reply).
    payload = _goal_message({"dtype": "F32", "shape": shape, "data_offsets": [0, 0]})
    with pytest.raises(wire.WireError, match=re.escape(needle)) as caught:
        wire.decode_request("goal", payload)
    assert caught.value.code == code


@pytest.mark.parametrize(
    ("payload", "code", "needle"),
    [
        (struct.pack("<Q", 2**64 - 1) + VALID[8:], "malformed", "header length in [2, 16384]"),
        (struct.pack("<Q", wire.MAX_HEADER_BYTES + 1) + bytes(20_000), "malformed", "16385"),
        (
            _goal_message({"dtype": "F32", "shape": [2**30, 3], "data_offsets": [12, 12 + 12 * 2**30]}),
            "truncated",
            "12884901900 data bytes, only 12 present",
        ),
        (
            _goal_message({"dtype": "F32", "shape": [2**61, 2], "data_offsets": [12, 2**64 - 1]}),
            "malformed",
            "needs 18446744073709551616 bytes",
        ),
        (
            _goal_message({"dtype": "BF16", "shape": [1, 3], "data_offsets": [12, 18]}),
            "bad_dtype",
            "'BF16'",
        ),
    ],
    ids=["u64_max_header", "header_over_limit", "huge_array", "huge_offsets", "bf16"],
)
def test_huge_declared_sizes_are_refused_before_reading(payload: bytes, code: str, needle: str) -> None:
    with pytest.raises(wire.WireError, match=re.escape(needle)) as caught:
        wire.decode_request("goal", payload)
    assert caught.value.code == code


@pytest.mark.parametrize(
    ("entry", "data_bytes"),
    [
        ('{"dtype":"F32","dtype":"F32","shape":[1,3],"data_offsets":[12,24]}', 24),  # field twice
        ('{"dtype":"F32","shape":[-0,3],"data_offsets":[12,12]}', 12),  # -0 is no JSON unsigned
    ],
    ids=["duplicate_field", "minus_zero"],
)
def test_headers_the_safetensors_library_refuses_are_malformed(entry: str, data_bytes: int) -> None:
    # Both pass the header checks (Python's JSON parser keeps the last field, reads -0 as 0);
    # the library refuses them, ahead of the array checks (0 rows would be bad_count).
    meta = json.dumps(GOAL_META)
    context = '{"dtype":"F32","shape":[1,3],"data_offsets":[0,12]}'
    header = f'{{"__metadata__":{meta},"context_W":{context},"current_W":{entry}}}'
    with pytest.raises(wire.WireError, match="safetensors library") as caught:
        wire.decode_request("goal", _raw_message(header) + bytes(data_bytes))
    assert caught.value.code == "malformed"


def test_an_array_the_library_reads_differently_is_malformed(monkeypatch: pytest.MonkeyPatch) -> None:
    real = wire.deserialize

    def reshaped(payload: bytes) -> list:
        return [(name, {**tensor, "shape": tensor["shape"][::-1]}) for name, tensor in real(payload)]

    monkeypatch.setattr(wire, "deserialize", reshaped)
    with pytest.raises(wire.WireError, match="expected the safetensors library to read F32") as caught:
        wire.decode_request("goal", VALID)
    assert caught.value.code == "malformed"


def test_decoded_arrays_are_the_libraries_reading_and_own_their_memory() -> None:
    decoded = wire.decode_request("goal", bytearray(VALID))
    theirs = safetensors_load(VALID)
    for name, array in decoded.arrays.items():
        assert array.dtype == np.float32 and array.flags.c_contiguous and array.flags.writeable
        assert array.tobytes() == theirs[name].tobytes()
    decoded.arrays["current_W"][0, 0] = 5.0  # a copy: the payload stays as it was
    assert wire.decode_request("goal", VALID).arrays["current_W"][0, 0] != 5.0


def test_every_truncation_and_byte_corruption_gives_a_wire_error() -> None:
    """No cut or single-byte change of a valid request escapes as another exception."""
    outcomes: dict[str, int] = {}
    corrupted = [VALID[:length] for length in range(len(VALID))]
    for position in range(len(VALID)):
        for flip in (0x01, 0x20, 0xFF):
            changed = bytearray(VALID)
            changed[position] ^= flip
            corrupted.append(bytes(changed))
    for payload in corrupted:
        try:
            wire.decode_request("goal", payload)
            outcomes["ok"] = outcomes.get("ok", 0) + 1
        except wire.WireError as error:
            outcomes[error.code] = outcomes.get(error.code, 0) + 1
    assert set(outcomes) <= set(wire.ERROR_CODES) | {"ok"}
    assert outcomes["truncated"] >= len(VALID) // 2 and outcomes["malformed"] > 0
