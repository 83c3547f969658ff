"""The ``defgoal/v1`` wire format: named float32 arrays in safetensors framing.

This module is the single place that encodes, decodes and validates every message the
goal, action and grasp-point services exchange. Servers and clients both call it, so a
request the client accepts is exactly a request the server accepts. The byte layout is
documented for implementers in other languages in ``services/README.md``.

Layout of one message (all integers little-endian)::

    [0, 8)            u64 header_len H
    [8, 8 + H)        UTF-8 JSON object, right-padded with spaces (0x20)
    [8 + H, end)      data region: the arrays' raw float32 bytes, C order, back to back

The JSON object maps each array name to ``{"dtype": "F32", "shape": [...],
"data_offsets": [begin, end]}`` (offsets relative to the data region, contiguous, no gaps)
and holds ``"__metadata__"``: a string-to-string map with ``schema`` (``"defgoal/v1"``),
``kind`` (e.g. ``"goal_request"``), ``unit.<array>`` per array, an optional
``request_id`` and, in replies, ``model_time_ns``. Keys starting with ``x-`` are free for
extensions. Every violation raises :class:`WireError` whose ``code`` is one of
:data:`ERROR_CODES` and whose message says what was expected and what was got.

Decoding checks the header itself first (bounded JSON parsing, then metadata, array
entries and offsets, each fault with its own code), then hands the payload to the
safetensors library (``safetensors.deserialize``), which reads the arrays' bytes; a
payload the library refuses is ``malformed``. Encoding writes the bytes itself, in the
layout the library reads (``tests/services/test_service_wire.py`` checks both ways),
because the library's writer cannot give what the format promises: it orders arrays by
dtype and then name instead of the spec's order (``context_W`` before ``current_W``) and
writes ``__metadata__`` in hash order, which changes from call to call, so the same
request would not give the same bytes (``services/README.md``'s worked example).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import struct
from collections.abc import Mapping

import numpy as np
from safetensors import SafetensorError, deserialize

from defgoal_sys.constants import CLOUD_SIZE, SERVICE_ACTION, SERVICE_GOAL, SERVICE_GRASP_POINT

SCHEMA = "defgoal/v1"
# Zenoh encoding of every successful message (requests and replies).
ENCODING = "application/octet-stream;defgoal/v1+safetensors"
# Zenoh encoding of error replies: UTF-8 JSON {"error", "message", "schema", "request_id"}.
ERROR_ENCODING = "application/json"
# Request encodings a server accepts besides ENCODING (clients that set none send
# "zenoh/bytes"); the payload's own "schema" field is authoritative.
ACCEPTED_PLAIN_ENCODINGS = frozenset({"zenoh/bytes", "application/octet-stream"})

MAX_POINTS = 100_000  # upper bound on N, M, K (points per cloud)
MIN_POINTS = 1
MAX_ARMS = 2  # rows of per-arm arrays: 1 (single arm) or 2 (bimanual)
MAX_HEADER_BYTES = 16_384
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024  # 4 MiB; two 100k-point clouds take 2.4 MB
MAX_REQUEST_ID_CHARS = 64
MAX_HEADER_DEPTH = 8  # JSON nesting levels in the header; a valid header needs 3
MAX_HEADER_NUMBER_CHARS = 20  # characters of one JSON number (any u64 fits in 20 digits)
MAX_ABS_COORDINATE_M = 10.0  # bound on |x|, |y|, |z| of every request coordinate, metres
MAX_MESSAGE_CHARS = 300  # error messages (replies and log lines) are cut to this length
MAX_TIMEOUT_MS = 3_600_000  # largest timeout_ms a request may carry (one hour)
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| entry and |det R - 1| for rotation arrays

UNIT_METRE = "m"
UNIT_ONE = "1"  # dimensionless (rotation matrices)

_DTYPE_F32 = "F32"
_LE_F32 = np.dtype("<f4")
_REQUEST_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
_METADATA = "__metadata__"
_META_SCHEMA = "schema"
_META_KIND = "kind"
_META_REQUEST_ID = "request_id"
_META_MODEL_TIME = "model_time_ns"
_META_CLIENT_ID = "client_id"
_META_TIMEOUT_MS = "timeout_ms"
_META_UNIT_PREFIX = "unit."
_META_EXTENSION_PREFIX = "x-"

ERROR_CODES = (
    "bad_key",  # query key is not the service's exact key (extra chunks, wildcards)
    "no_payload",  # query carried no payload
    "oversize",  # payload larger than MAX_PAYLOAD_BYTES
    "bad_encoding",  # Zenoh encoding is neither ENCODING nor a plain bytes encoding
    "malformed",  # not a safetensors message (bad header length, not JSON, bad entry)
    "truncated",  # fewer bytes than the header describes
    "bad_schema",  # schema is not "defgoal/v1"
    "bad_kind",  # kind does not match the service (e.g. action_request sent to goal)
    "bad_metadata",  # unknown metadata key, bad request_id, non-string value
    "missing_array",  # a required array is absent
    "unknown_array",  # an array the message kind does not define
    "bad_dtype",  # dtype other than F32
    "bad_shape",  # wrong rank, wrong trailing dims, inconsistent per-arm rows
    "bad_count",  # point/arm count outside its allowed range
    "bad_units",  # unit.<array> missing or different from the documented unit
    "non_finite",  # NaN or inf in an array
    "out_of_range",  # a request coordinate beyond MAX_ABS_COORDINATE_M metres
    "bad_rotation",  # a rotation array is not orthonormal with det +1
    "busy",  # the service's request queue is full (or the service is stopping)
    "expired",  # the request's timeout_ms ran out before its computation could finish
    "model_error",  # the model raised or returned something invalid
    "internal_error",  # an unexpected server fault (logged server-side)
)


class WireError(ValueError):
    """A message violates the ``defgoal/v1`` wire format.

    Attributes:
        code: One of :data:`ERROR_CODES`.
        request_id: The request id if it could be read before the error, else ``None``.
    """

    def __init__(self, code: str, message: str, request_id: str | None = None) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"WireError code: expected one of {ERROR_CODES}, got {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.detail = message
        self.request_id = request_id


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One named array of a message.

    Attributes:
        name: Array name on the wire (frame suffix ``_W`` = world frame).
        trailing_shape: Dimensions after the leading row axis, e.g. ``(3,)`` for ``(N, 3)``.
        unit: Unit string required in ``unit.<name>`` metadata.
        min_rows: Smallest allowed leading dimension.
        max_rows: Largest allowed leading dimension.
        rows_label: Symbol of the leading dimension in messages (``N``, ``M``, ``A``...).
        same_rows_as: Name of an earlier array whose leading dimension this one must equal.
        rotation: Whether each ``(3, 3)`` block must be a rotation matrix.
        max_abs: Largest allowed absolute value of any entry (``out_of_range`` beyond it),
            or ``None`` for no bound.
    """

    name: str
    trailing_shape: tuple[int, ...]
    unit: str
    min_rows: int
    max_rows: int
    rows_label: str
    same_rows_as: str | None = None
    rotation: bool = False
    max_abs: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.min_rows <= self.max_rows:
            raise ValueError(
                f"ArraySpec {self.name}: expected 1 <= min_rows <= max_rows, got "
                f"{self.min_rows}, {self.max_rows}"
            )

    @property
    def shape_text(self) -> str:
        """Human-readable expected shape, e.g. ``(N, 3)``."""
        return "(" + ", ".join([self.rows_label, *map(str, self.trailing_shape)]) + ")"


@dataclasses.dataclass(frozen=True)
class MessageSpec:
    """The arrays of one message kind, in wire order.

    Attributes:
        kind: Value of the ``kind`` metadata field.
        arrays: The array specs; every one is required and no other array is allowed.
    """

    kind: str
    arrays: tuple[ArraySpec, ...]

    @property
    def names(self) -> tuple[str, ...]:
        """Array names in wire order."""
        return tuple(spec.name for spec in self.arrays)


def _cloud(name: str, label: str) -> ArraySpec:
    return ArraySpec(
        name, (3,), UNIT_METRE, MIN_POINTS, MAX_POINTS, label, max_abs=MAX_ABS_COORDINATE_M
    )


def _per_arm(name: str, trailing: tuple[int, ...], unit: str, **kwargs: object) -> ArraySpec:
    return ArraySpec(name, trailing, unit, 1, MAX_ARMS, "A", **kwargs)


REQUEST_SPECS: dict[str, MessageSpec] = {
    SERVICE_GOAL: MessageSpec("goal_request", (_cloud("current_W", "N"), _cloud("context_W", "M"))),
    SERVICE_ACTION: MessageSpec(
        "action_request",
        (
            _cloud("current_W", "N"),
            _cloud("goal_W", "K"),
            _per_arm("p_manip_W", (3,), UNIT_METRE, max_abs=MAX_ABS_COORDINATE_M),
        ),
    ),
    SERVICE_GRASP_POINT: MessageSpec(
        "grasp_point_request", (_cloud("current_W", "N"), _cloud("goal_W", "K"))
    ),
}
REPLY_SPECS: dict[str, MessageSpec] = {
    SERVICE_GOAL: MessageSpec(
        "goal_reply", (ArraySpec("goal_W", (3,), UNIT_METRE, CLOUD_SIZE, CLOUD_SIZE, "512"),)
    ),
    SERVICE_ACTION: MessageSpec(
        "action_reply",
        (
            _per_arm("delta_p_W", (3,), UNIT_METRE),
            _per_arm("delta_R_W", (3, 3), UNIT_ONE, same_rows_as="delta_p_W", rotation=True),
        ),
    ),
    SERVICE_GRASP_POINT: MessageSpec(
        "grasp_point_reply", (_per_arm("p_grasp_W", (3,), UNIT_METRE),)
    ),
}


def _spec_for(specs: Mapping[str, MessageSpec], service: str) -> MessageSpec:
    if service not in specs:
        raise ValueError(f"service: expected one of {sorted(specs)}, got {service!r}")
    return specs[service]


# --------------------------------------------------------------------------- encoding


def encode_message(
    spec: MessageSpec,
    arrays: Mapping[str, object],
    *,
    request_id: str | None = None,
    extra_metadata: Mapping[str, str] | None = None,
) -> bytes:
    """Validates ``arrays`` against ``spec`` and serialises them.

    Args:
        spec: The message kind to produce.
        arrays: Name to array-like; each converted to ``float32`` only if it already is
            float32 (other dtypes raise, so no silent precision change happens).
        request_id: Optional id echoed by the peer (``[A-Za-z0-9._:-]``, 1-64 chars).
        extra_metadata: Additional metadata (``model_time_ns`` or ``x-*`` keys).

    Returns:
        The message bytes.

    Raises:
        WireError: If any array or metadata value violates the spec.
    """
    checked = validate_arrays(spec, arrays, request_id=request_id)
    metadata = {_META_SCHEMA: SCHEMA, _META_KIND: spec.kind}
    if request_id is not None:
        _check_request_id(request_id)
        metadata[_META_REQUEST_ID] = request_id
    for array_spec in spec.arrays:
        metadata[_META_UNIT_PREFIX + array_spec.name] = array_spec.unit
    for key, value in (extra_metadata or {}).items():
        _check_metadata_entry(key, value, request_id)
        metadata[key] = value
    header: dict[str, object] = {_METADATA: metadata}
    chunks: list[bytes] = []
    offset = 0
    for array_spec in spec.arrays:
        raw = np.ascontiguousarray(checked[array_spec.name], dtype=_LE_F32).tobytes()
        header[array_spec.name] = {
            "dtype": _DTYPE_F32,
            "shape": list(checked[array_spec.name].shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        chunks.append(raw)
        offset += len(raw)
    header_bytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    header_bytes += b" " * (-(8 + len(header_bytes)) % 8)
    return b"".join([struct.pack("<Q", len(header_bytes)), header_bytes, *chunks])


def encode_request(
    service: str,
    arrays: Mapping[str, object],
    request_id: str | None = None,
    *,
    client_id: str | None = None,
    timeout_ms: int | None = None,
) -> bytes:
    """Encodes a request for ``service`` (``goal``, ``action`` or ``grasp_point``).

    Args:
        service: Service name.
        arrays: Request arrays, see :data:`REQUEST_SPECS` (e.g. ``current_W (N, 3)``).
        request_id: Optional request id.
        client_id: Optional id of the caller (same characters as ``request_id``); the
            service queues requests per client id and serves the clients in turn.
        timeout_ms: Optional milliseconds (1 to :data:`MAX_TIMEOUT_MS`) the caller will wait
            from the moment the service receives the request; the service answers
            ``expired`` instead of computing a result that would come too late.

    Returns:
        Message bytes.

    Raises:
        WireError: If the arrays are invalid.
        ValueError: If ``service`` is unknown.
    """
    extra = {}
    if client_id is not None:
        extra[_META_CLIENT_ID] = client_id
    if timeout_ms is not None:
        if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int):
            raise WireError("bad_metadata", f"{_META_TIMEOUT_MS}: expected an int, got {timeout_ms!r}")
        extra[_META_TIMEOUT_MS] = str(timeout_ms)
    return encode_message(
        _spec_for(REQUEST_SPECS, service), arrays, request_id=request_id, extra_metadata=extra
    )


def encode_reply(
    service: str,
    arrays: Mapping[str, object],
    request_id: str | None = None,
    model_time_ns: int | None = None,
) -> bytes:
    """Encodes a reply of ``service``; ``model_time_ns`` is the model's own run time.

    Args:
        service: Service name.
        arrays: Reply arrays, see :data:`REPLY_SPECS` (e.g. ``goal_W (512, 3)``).
        request_id: Id of the request being answered.
        model_time_ns: Model inference time in nanoseconds (informational).

    Returns:
        Message bytes.

    Raises:
        WireError: If the arrays are invalid (servers report this as ``model_error``).
    """
    extra = {} if model_time_ns is None else {_META_MODEL_TIME: str(int(model_time_ns))}
    return encode_message(
        _spec_for(REPLY_SPECS, service), arrays, request_id=request_id, extra_metadata=extra
    )


def error_payload(code: str, message: str, request_id: str | None = None) -> bytes:
    """UTF-8 JSON error body ``{"error", "message", "schema", "request_id"}``.

    Args:
        code: One of :data:`ERROR_CODES`.
        message: What was wrong (expected vs. got).
        request_id: Request id if known.

    Returns:
        The JSON bytes.
    """
    body = {
        "error": code,
        "message": shorten(message),
        "schema": SCHEMA,
        "request_id": request_id,
    }
    return json.dumps(body).encode("utf-8")


def shorten(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters (with a marker saying how much was cut), so an
    attacker-sized value quoted in a message cannot make replies or log lines large."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


# --------------------------------------------------------------------------- decoding


@dataclasses.dataclass(frozen=True)
class DecodedMessage:
    """A validated message.

    Attributes:
        arrays: Name to a writable, C-contiguous float32 array (a copy of the wire bytes).
        request_id: The ``request_id`` metadata value, or ``None``.
        metadata: The whole ``__metadata__`` map.
    """

    arrays: dict[str, np.ndarray]
    request_id: str | None
    metadata: dict[str, str]

    @property
    def model_time_ns(self) -> int | None:
        """The reply's ``model_time_ns`` metadata as an int, if present."""
        value = self.metadata.get(_META_MODEL_TIME)
        return None if value is None else int(value)


def decode_message(
    spec: MessageSpec, payload: bytes, encoding: str | None = None
) -> DecodedMessage:
    """Parses and fully validates one message of kind ``spec``.

    Checks, in order: size limit, encoding, framing (header length, JSON), metadata
    (schema, kind, request id, units, unknown keys), array names (missing, unknown),
    per-array dtype and shape, data offsets (truncation, gaps), ranks, the safetensors
    library's reading of the payload, then per array in wire order: shape and count,
    finiteness, range, rotations.

    Args:
        spec: Expected message kind.
        payload: Raw message bytes.
        encoding: The Zenoh encoding string that came with the payload, or ``None``.

    Returns:
        The decoded message.

    Raises:
        WireError: On the first violation found.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(
            "oversize", f"expected at most {MAX_PAYLOAD_BYTES} bytes, got {len(payload)} bytes"
        )
    _check_encoding(encoding)
    header, data_start = _parse_header(payload)
    metadata = _parse_metadata(header)
    request_id = metadata.get(_META_REQUEST_ID)
    _check_metadata(spec, metadata, request_id)
    _check_names(spec, header, request_id)
    _check_units(spec, metadata, request_id)
    entries = {name: _parse_entry(name, header[name], request_id) for name in spec.names}
    _check_offsets(spec, entries, len(payload) - data_start, request_id)
    for array_spec in spec.arrays:
        rank = len(entries[array_spec.name][0])
        if rank != 1 + len(array_spec.trailing_shape):  # before numpy sees the rank
            raise WireError(
                "bad_shape",
                f"{array_spec.name}: expected shape {array_spec.shape_text}, got rank {rank}",
                request_id,
            )
    tensors = _read_tensors(payload, request_id)
    arrays: dict[str, np.ndarray] = {}
    for array_spec in spec.arrays:  # the checks of validate_arrays, in its order
        shape = entries[array_spec.name][0]
        # The shape is checked before numpy sees it: an empty array may declare any
        # dimension up to 2^64 - 1, beyond what numpy can reshape to.
        _check_shape(array_spec, shape, arrays, request_id)
        array = _as_array(array_spec.name, tensors.get(array_spec.name), shape, request_id)
        _check_values(array_spec, array, request_id)
        arrays[array_spec.name] = array
    return DecodedMessage(arrays=arrays, request_id=request_id, metadata=metadata)


def decode_request(service: str, payload: bytes, encoding: str | None = None) -> DecodedMessage:
    """Decodes a request to ``service``; see :func:`decode_message`."""
    return decode_message(_spec_for(REQUEST_SPECS, service), payload, encoding)


def decode_reply(service: str, payload: bytes, encoding: str | None = None) -> DecodedMessage:
    """Decodes a reply from ``service``; see :func:`decode_message`."""
    return decode_message(_spec_for(REPLY_SPECS, service), payload, encoding)


def _read_tensors(payload: bytes, request_id: str | None) -> dict[str, dict]:
    """The message's arrays as the safetensors library reads them (its ``deserialize``).

    Called once the header has passed every check above, so the library parses a header
    of at most :data:`MAX_HEADER_BYTES` describing only the spec's arrays, tiling a data
    region of at most :data:`MAX_PAYLOAD_BYTES`; it copies each array's bytes. A header
    the library still refuses (one the checks above let through, such as a field given
    twice in one array entry, ``-0`` as a dimension or a lone UTF-16 surrogate escape) is
    ``malformed``: every message is a safetensors buffer that library reads.

    Args:
        payload: The message bytes.
        request_id: Request id to attach to errors.

    Returns:
        Array name to ``{"dtype": str, "shape": list[int], "data": bytearray}``.

    Raises:
        WireError: ``malformed`` if the library refuses the message.
    """
    try:
        tensors = deserialize(payload if isinstance(payload, bytes) else bytes(payload))
    except SafetensorError as error:
        raise WireError(
            "malformed",
            f"expected a message the safetensors library reads, got: {error}",
            request_id,
        ) from None
    return dict(tensors)


def _as_array(
    name: str, tensor: Mapping[str, object] | None, shape: tuple[int, ...], request_id: str | None
) -> np.ndarray:
    """One array read by the library as a writable float32 array of the header's shape.

    Raises:
        WireError: ``malformed`` if the library read the array differently from the
            header checks (absent, another dtype, shape or byte count).
    """
    if (
        tensor is None
        or tensor["dtype"] != _DTYPE_F32
        or tuple(tensor["shape"]) != shape
        or len(tensor["data"]) != 4 * math.prod(shape)
    ):
        got = None if tensor is None else (tensor["dtype"], tensor["shape"], len(tensor["data"]))
        raise WireError(
            "malformed",
            f"{name}: expected the safetensors library to read F32 {list(shape)}, got {got}",
            request_id,
        )
    # The library's bytearray is this array's own copy (writable); ``astype`` copies only
    # on a big-endian host, where the wire's little-endian floats need swapping.
    array = np.frombuffer(tensor["data"], dtype=_LE_F32).reshape(shape)
    return array.astype(np.float32, copy=False)


def _check_encoding(encoding: str | None) -> None:
    if encoding is None or encoding == ENCODING or encoding in ACCEPTED_PLAIN_ENCODINGS:
        return
    if encoding.startswith("application/octet-stream;defgoal/"):
        raise WireError("bad_schema", f"expected encoding {ENCODING!r}, got {encoding!r}")
    raise WireError(
        "bad_encoding",
        f"expected encoding {ENCODING!r} (or plain bytes), got {encoding!r}",
    )


def _parse_header(payload: bytes) -> tuple[dict, int]:
    """Returns the header JSON object and the data region's start offset."""
    if len(payload) < 8:
        raise WireError(
            "truncated", f"expected at least 8 bytes (u64 header length), got {len(payload)}"
        )
    (header_len,) = struct.unpack_from("<Q", payload, 0)
    if header_len < 2 or header_len > MAX_HEADER_BYTES:
        raise WireError(
            "malformed",
            f"expected header length in [2, {MAX_HEADER_BYTES}] bytes, got {header_len} "
            "(not a defgoal/v1 safetensors message?)",
        )
    if 8 + header_len > len(payload):
        raise WireError(
            "truncated",
            f"header length says {header_len} bytes but only {len(payload) - 8} follow",
        )
    try:
        text = payload[8 : 8 + header_len].decode("utf-8")
    except UnicodeDecodeError as error:
        raise WireError(
            "malformed", f"expected a UTF-8 JSON header, got undecodable bytes ({error})"
        ) from None
    _check_header_depth(text)
    try:
        header = json.loads(
            text,
            parse_int=_bounded_int,
            parse_float=_bounded_float,
            parse_constant=_refuse_constant,
        )
    except json.JSONDecodeError as error:
        raise WireError(
            "malformed", f"expected a UTF-8 JSON header, got undecodable bytes ({error})"
        ) from None
    except RecursionError:  # not reachable past _check_header_depth; kept as a backstop
        raise WireError(
            "malformed", f"expected header nesting depth <= {MAX_HEADER_DEPTH}, got deeper"
        ) from None
    if not isinstance(header, dict):
        raise WireError("malformed", f"expected a JSON object header, got {type(header).__name__}")
    return header, 8 + header_len


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_JSON_BRACKETS = re.compile(r"[\[\]{}]+")


def _check_header_depth(text: str) -> None:
    """Refuses (``malformed``) a header nested deeper than :data:`MAX_HEADER_DEPTH`, before
    the recursive JSON parser sees it. Brackets inside JSON strings do not count."""
    if text.count("[") + text.count("{") <= MAX_HEADER_DEPTH:
        return  # cannot be deeper than the number of openers (every valid header)
    brackets = "".join(_JSON_BRACKETS.findall(_JSON_STRING.sub('""', text))).encode("ascii")
    codes = np.frombuffer(brackets, dtype=np.uint8)
    steps = np.where((codes == ord("[")) | (codes == ord("{")), 1, -1)
    deepest = int(np.cumsum(steps).max()) if steps.size else 0
    if deepest > MAX_HEADER_DEPTH:
        raise WireError(
            "malformed",
            f"expected header JSON nesting depth <= {MAX_HEADER_DEPTH}, got {deepest}",
        )


def _check_number_size(text: str) -> str:
    if len(text) > MAX_HEADER_NUMBER_CHARS:
        raise WireError(
            "malformed",
            f"expected header numbers of at most {MAX_HEADER_NUMBER_CHARS} characters, got "
            f"one of {len(text)}",
        )
    return text


def _bounded_int(text: str) -> int:
    return int(_check_number_size(text))


def _bounded_float(text: str) -> float:
    return float(_check_number_size(text))


def _refuse_constant(name: str) -> float:
    raise WireError("malformed", f"expected standard JSON in the header, got {name}")


def _parse_metadata(header: Mapping[str, object]) -> dict[str, str]:
    metadata = header.get(_METADATA)
    if not isinstance(metadata, dict):
        raise WireError(
            "bad_schema",
            f"expected a __metadata__ object with schema {SCHEMA!r}, got {type(metadata).__name__}",
        )
    schema = metadata.get(_META_SCHEMA)
    if schema != SCHEMA:
        raise WireError("bad_schema", f"expected schema {SCHEMA!r}, got {schema!r}")
    for key, value in metadata.items():
        if not isinstance(value, str):
            raise WireError(
                "bad_metadata",
                f"metadata {key!r}: expected a string value, got {type(value).__name__}",
            )
    return metadata


def _check_request_id(request_id: object) -> None:
    if not isinstance(request_id, str) or not _REQUEST_ID_PATTERN.match(request_id):
        raise WireError(
            "bad_metadata",
            f"request_id: expected 1-{MAX_REQUEST_ID_CHARS} chars of [A-Za-z0-9._:-], "
            f"got {request_id!r}",
        )


def _check_metadata_entry(key: str, value: object, request_id: str | None) -> None:
    if not isinstance(value, str):
        raise WireError(
            "bad_metadata",
            f"metadata {key!r}: expected str, got {type(value).__name__}",
            request_id,
        )
    if key == _META_MODEL_TIME:
        if not value.isdigit():
            raise WireError(
                "bad_metadata", f"{key}: expected decimal digits, got {value!r}", request_id
            )
    elif key == _META_CLIENT_ID:
        if not _REQUEST_ID_PATTERN.match(value):
            raise WireError(
                "bad_metadata",
                f"{key}: expected 1-{MAX_REQUEST_ID_CHARS} chars of [A-Za-z0-9._:-], got {value!r}",
                request_id,
            )
    elif key == _META_TIMEOUT_MS:
        if _timeout_ms(value) is None:
            raise WireError(
                "bad_metadata",
                f"{key}: expected decimal milliseconds in [1, {MAX_TIMEOUT_MS}], got {value!r}",
                request_id,
            )
    elif not key.startswith(_META_EXTENSION_PREFIX):
        raise WireError(
            "bad_metadata",
            f"unknown metadata key {key!r}: expected schema, kind, request_id, unit.<array>, "
            f"{_META_CLIENT_ID}, {_META_TIMEOUT_MS}, {_META_MODEL_TIME} or x-*",
            request_id,
        )


def _timeout_ms(value: object) -> int | None:
    """``timeout_ms`` metadata as an int, or ``None`` unless 1-7 digits within range."""
    if not isinstance(value, str) or not value.isdigit() or not value.isascii() or len(value) > 7:
        return None
    number = int(value)
    return number if 1 <= number <= MAX_TIMEOUT_MS else None


@dataclasses.dataclass(frozen=True)
class Routing:
    """What a service needs to queue a request, read from its header alone.

    Attributes:
        client_id: The ``client_id`` metadata, or ``None`` (absent or invalid).
        timeout_ms: The ``timeout_ms`` metadata, or ``None`` (absent or invalid).
    """

    client_id: str | None = None
    timeout_ms: int | None = None


def peek_routing(payload: bytes) -> Routing:
    """``client_id`` and ``timeout_ms`` of a request without validating the rest.

    Cheap (the header only, at most :data:`MAX_HEADER_BYTES`) and never raises: a payload
    that is not a readable message gives ``Routing()``; the full decode reports its fault.
    """
    try:
        header, _start = _parse_header(payload)
    except WireError:
        return Routing()
    metadata = header.get(_METADATA)
    if not isinstance(metadata, dict):
        return Routing()
    client_id = metadata.get(_META_CLIENT_ID)
    if not isinstance(client_id, str) or not _REQUEST_ID_PATTERN.match(client_id):
        client_id = None
    return Routing(client_id, _timeout_ms(metadata.get(_META_TIMEOUT_MS)))


def _check_metadata(spec: MessageSpec, metadata: Mapping[str, str], request_id: str | None) -> None:
    if request_id is not None:
        _check_request_id(request_id)
    kind = metadata.get(_META_KIND)
    if kind != spec.kind:
        raise WireError("bad_kind", f"expected kind {spec.kind!r}, got {kind!r}", request_id)
    unit_keys = {_META_UNIT_PREFIX + name for name in spec.names}
    for key, value in metadata.items():
        if key in (_META_SCHEMA, _META_KIND, _META_REQUEST_ID) or key in unit_keys:
            continue
        if key.startswith(_META_UNIT_PREFIX):
            raise WireError(
                "unknown_array",
                f"unit given for {key[len(_META_UNIT_PREFIX) :]!r}; "
                f"expected arrays {list(spec.names)}",
                request_id,
            )
        _check_metadata_entry(key, value, request_id)


def _check_units(spec: MessageSpec, metadata: Mapping[str, str], request_id: str | None) -> None:
    for array_spec in spec.arrays:
        unit = metadata.get(_META_UNIT_PREFIX + array_spec.name)
        if unit != array_spec.unit:
            raise WireError(
                "bad_units",
                f"unit.{array_spec.name}: expected {array_spec.unit!r}, got {unit!r}",
                request_id,
            )


def _check_names(spec: MessageSpec, header: Mapping[str, object], request_id: str | None) -> None:
    present = [key for key in header if key != _METADATA]
    missing = [name for name in spec.names if name not in header]
    unknown = sorted(set(present) - set(spec.names))
    if missing:
        raise WireError(
            "missing_array",
            f"{spec.kind}: expected arrays {list(spec.names)}, missing {missing} (got {present})",
            request_id,
        )
    if unknown:
        raise WireError(
            "unknown_array",
            f"{spec.kind}: expected only arrays {list(spec.names)}, got unknown {unknown}",
            request_id,
        )


def _parse_entry(
    name: str, entry: object, request_id: str | None
) -> tuple[tuple[int, ...], tuple[int, int]]:
    """Returns ``(shape, (begin, end))`` of one header entry after structural checks."""
    if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
        got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise WireError(
            "malformed",
            f"{name}: expected keys ['data_offsets', 'dtype', 'shape'], got {got}",
            request_id,
        )
    if entry["dtype"] != _DTYPE_F32:
        raise WireError(
            "bad_dtype",
            f"{name}: expected dtype 'F32' (float32 little-endian), got {entry['dtype']!r}",
            request_id,
        )
    shape, offsets = entry["shape"], entry["data_offsets"]
    if not _is_int_list(shape, None):
        raise WireError(
            "malformed", f"{name}: expected shape as a list of ints >= 0, got {shape!r}", request_id
        )
    if not _is_int_list(offsets, 2) or offsets[0] > offsets[1]:
        raise WireError(
            "malformed",
            f"{name}: expected data_offsets [begin, end] with begin <= end, got {offsets!r}",
            request_id,
        )
    expected_bytes = 4 * math.prod(shape)
    if offsets[1] - offsets[0] != expected_bytes:
        raise WireError(
            "malformed",
            f"{name}: shape {shape} needs {expected_bytes} bytes, data_offsets span "
            f"{offsets[1] - offsets[0]}",
            request_id,
        )
    return tuple(shape), (offsets[0], offsets[1])


def _is_int_list(value: object, length: int | None) -> bool:
    if not isinstance(value, list) or (length is not None and len(value) != length):
        return False
    return all(isinstance(item, int) and not isinstance(item, bool) and item >= 0 for item in value)


def _check_offsets(
    spec: MessageSpec,
    entries: Mapping[str, tuple[tuple[int, ...], tuple[int, int]]],
    data_len: int,
    request_id: str | None,
) -> None:
    spans = sorted(span for _shape, span in entries.values())
    cursor = 0
    for begin, end in spans:
        if begin != cursor:
            raise WireError(
                "malformed",
                f"data_offsets: expected arrays back to back from 0, got a span starting "
                f"at {begin} where {cursor} was expected",
                request_id,
            )
        cursor = end
    if cursor > data_len:
        raise WireError(
            "truncated",
            f"{spec.kind}: header describes {cursor} data bytes, only {data_len} present",
            request_id,
        )
    if cursor < data_len:
        raise WireError(
            "malformed",
            f"{spec.kind}: header describes {cursor} data bytes, got {data_len} (trailing bytes)",
            request_id,
        )


# --------------------------------------------------------------------------- validation


def validate_arrays(
    spec: MessageSpec, arrays: Mapping[str, object], *, request_id: str | None = None
) -> dict[str, np.ndarray]:
    """Checks names, dtype, shape, counts, finiteness and rotations of ``arrays``.

    Shared by encoding (client-side validation, server-side model-output checks) and
    decoding (server-side request validation).

    Args:
        spec: The message kind.
        arrays: Name to array-like. Only ``float32`` arrays are accepted; use
            ``np.asarray(x, dtype=np.float32)`` to convert deliberately.
        request_id: Request id to attach to errors.

    Returns:
        Name to the same data as C-contiguous float32 ``np.ndarray`` (inputs not modified).

    Raises:
        WireError: ``missing_array``, ``unknown_array``, ``bad_dtype``, ``bad_shape``,
            ``bad_count``, ``non_finite``, ``out_of_range`` or ``bad_rotation``.
    """
    if not isinstance(arrays, Mapping):
        raise WireError(
            "malformed", f"expected a mapping of array names to arrays, got {type(arrays).__name__}"
        )
    _check_names(spec, arrays, request_id)
    result: dict[str, np.ndarray] = {}
    for array_spec in spec.arrays:
        array = _as_float32(array_spec.name, arrays[array_spec.name], request_id)
        _check_shape(array_spec, array.shape, result, request_id)
        _check_values(array_spec, array, request_id)
        result[array_spec.name] = np.ascontiguousarray(array)
    return result


def _check_values(spec: ArraySpec, array: np.ndarray, request_id: str | None) -> None:
    """Finiteness, ``max_abs`` and rotations of one array whose shape passed."""
    if not np.isfinite(array).all():
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise WireError(
            "non_finite",
            f"{spec.name}: expected finite values, got {bad} NaN/inf entries",
            request_id,
        )
    if spec.max_abs is not None and array.size:
        largest = float(np.abs(array).max())
        if largest > spec.max_abs:
            beyond = int(np.count_nonzero(np.abs(array) > spec.max_abs))
            raise WireError(
                "out_of_range",
                f"{spec.name}: expected |coordinates| <= {spec.max_abs:g} "
                f"{spec.unit}, got {beyond} entries beyond (largest {largest:.3g})",
                request_id,
            )
    if spec.rotation:
        _check_rotations(spec.name, array, request_id)


def _as_float32(name: str, value: object, request_id: str | None) -> np.ndarray:
    if hasattr(value, "detach") and hasattr(value, "numpy"):  # torch.Tensor without importing torch
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if array.dtype != np.float32:
        raise WireError(
            "bad_dtype", f"{name}: expected dtype float32, got {array.dtype}", request_id
        )
    return array


def _check_shape(
    spec: ArraySpec,
    shape: tuple[int, ...],
    earlier: Mapping[str, np.ndarray],
    request_id: str | None,
) -> None:
    """Rank, trailing dimensions and row count of one array of ``shape``; ``earlier`` holds
    the arrays before it in wire order (for ``same_rows_as``)."""
    if len(shape) != 1 + len(spec.trailing_shape) or shape[1:] != spec.trailing_shape:
        raise WireError(
            "bad_shape",
            f"{spec.name}: expected shape {spec.shape_text}, got {shape}",
            request_id,
        )
    rows = shape[0]
    if not spec.min_rows <= rows <= spec.max_rows:
        raise WireError(
            "bad_count",
            f"{spec.name}: expected {spec.min_rows} <= {spec.rows_label} <= {spec.max_rows} "
            f"rows, got {rows}",
            request_id,
        )
    if spec.same_rows_as is not None and rows != earlier[spec.same_rows_as].shape[0]:
        raise WireError(
            "bad_shape",
            f"{spec.name}: expected {earlier[spec.same_rows_as].shape[0]} rows like "
            f"{spec.same_rows_as}, got {rows}",
            request_id,
        )


def _check_rotations(name: str, rotations: np.ndarray, request_id: str | None) -> None:
    """Requires each ``(3, 3)`` block of ``rotations (A, 3, 3)`` to be a proper rotation."""
    as_double = rotations.astype(np.float64)
    gram_error = np.abs(np.einsum("aji,ajk->aik", as_double, as_double) - np.eye(3)).max()
    det_error = np.abs(np.linalg.det(as_double) - 1.0).max()
    if gram_error > ROTATION_TOLERANCE or det_error > ROTATION_TOLERANCE:
        raise WireError(
            "bad_rotation",
            f"{name}: expected rotation matrices (|R^T R - I| and |det R - 1| <= "
            f"{ROTATION_TOLERANCE}), got errors {gram_error:.3g} and {det_error:.3g}",
            request_id,
        )
