"""Readers of point-cloud files (PLY, PCD, NPZ, NPY) for importing real recordings.

Every reader validates what it returns and raises :class:`CloudFileError`, whose message
starts with the file's path, on anything it cannot turn into a valid cloud: a missing or
empty file, a garbled or truncated header, truncated data, a wrong dtype, a shape other
than ``(N, 3)``, zero points, NaN/inf coordinates. The units are not interpreted here
(see :mod:`defgoal_sys.data.importer`).

Supported (no third-party dependency):

* **PLY**: ``format ascii``, ``binary_little_endian`` (and ``binary_big_endian``);
  ``float``/``double`` (``float32``/``float64``) ``x``, ``y``, ``z`` properties of
  ``element vertex``; other vertex properties and other elements (faces, ...) are
  skipped.
* **PCD** (PCL, v0.7 header): ``DATA ascii`` and ``DATA binary``, ``FIELDS`` with ``x y
  z`` of ``TYPE F`` (``SIZE`` 4 or 8, ``COUNT`` 1); other fields ignored.
  ``binary_compressed`` is refused with a message saying how to convert it.
* **NPY**: one ``(N, 3)`` float array (:func:`read_npy_cloud`: of one given dtype, kept
  as stored). **NPZ**: exactly one array, or an array named
  ``points`` (:func:`read_npz_arrays` gives all arrays, for the one-file-per-demo form).

Nothing is unpickled (``allow_pickle=False``).
"""

from __future__ import annotations

import io
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

PLY_SUFFIX = ".ply"
PCD_SUFFIX = ".pcd"
NPZ_SUFFIX = ".npz"
NPY_SUFFIX = ".npy"
CLOUD_SUFFIXES = (PLY_SUFFIX, PCD_SUFFIX, NPZ_SUFFIX, NPY_SUFFIX)
# Name of the cloud in an .npz cloud file holding more than one array.
NPZ_POINTS_KEY = "points"
# A header longer than this is treated as garbled (real headers are a few hundred bytes).
MAX_HEADER_BYTES = 1 << 16

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
_AXES = ("x", "y", "z")
_PREVIEW_CHARS = 40

# PLY scalar type names (both spellings of the spec) -> numpy type code without byte order.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# PLY format name -> numpy byte order ("" for ascii).
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_FLOAT_CODES = ("f4", "f8")
# PCD (TYPE, SIZE) -> numpy type code; PCL writes binary data little-endian.
_PCD_TYPES = {
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
    ("F", 4): "f4", ("F", 8): "f8",
}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")


class CloudFileError(ValueError):
    """A cloud file is missing, unreadable or holds no valid cloud.

    Attributes:
        path: The offending file.
        problem: What is wrong with it (expected vs got), without the path.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        """Builds the error; ``str(error)`` is ``"<path>: <problem>"``.

        Args:
            path: The offending file.
            problem: What is wrong with it.
        """
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def validate_cloud(value: Any, path: str | Path, label: str | None = None) -> np.ndarray:
    """Checks one cloud read from a file and returns it as float64.

    Args:
        value: The candidate cloud, expected an ``(N, 3)`` floating-point array with
            N >= 1 and only finite values.
        path: The file it came from (for the message).
        label: Which array of the file (e.g. ``"array 'initial'"``), or None.

    Returns:
        A new ``(N, 3)`` float64 array.

    Raises:
        CloudFileError: On a non-array, a non-float dtype, a shape other than ``(N, 3)``,
            zero points or NaN/inf coordinates.
    """
    prefix = f"{label}: " if label else ""
    if not isinstance(value, np.ndarray):
        raise CloudFileError(
            path, f"{prefix}expected an (N, 3) float array, got {type(value).__name__}"
        )
    if value.dtype.kind != "f":
        raise CloudFileError(
            path, f"{prefix}expected a float array (float32/float64), got dtype {value.dtype}"
        )
    if value.ndim != 2 or value.shape[1] != 3:
        raise CloudFileError(path, f"{prefix}expected shape (N, 3), got {value.shape}")
    if value.shape[0] == 0:
        raise CloudFileError(
            path, f"{prefix}expected at least one point, got an empty cloud {value.shape}"
        )
    finite = np.isfinite(value).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        raise CloudFileError(
            path,
            f"{prefix}expected finite coordinates, got {bad} of {value.shape[0]} points with "
            f"NaN/inf (remove invalid points before importing, e.g. PCL's "
            f"removeNaNFromPointCloud)",
        )
    return value.astype(np.float64)


def read_cloud(path: str | Path) -> np.ndarray:
    """Reads and validates the cloud in a ``.ply``, ``.pcd``, ``.npz`` or ``.npy`` file.

    Args:
        path: The file; the reader is chosen by its suffix (case-insensitive).

    Returns:
        The ``(N, 3)`` float64 cloud, N >= 1, finite, in the file's own units.

    Raises:
        CloudFileError: If the file is missing, empty, of an unknown suffix, unreadable,
            garbled or truncated, or holds no valid ``(N, 3)`` float cloud.
    """
    path = Path(path)
    readers = {
        PLY_SUFFIX: _read_ply,
        PCD_SUFFIX: _read_pcd,
        NPZ_SUFFIX: _read_npz_cloud,
        NPY_SUFFIX: _read_npy,
    }
    suffix = path.suffix.lower()
    if suffix not in readers:
        raise CloudFileError(
            path, f"expected a file ending in one of {CLOUD_SUFFIXES}, got {path.suffix!r}"
        )
    _check_non_empty_file(path)
    cloud = readers[suffix](path)
    return validate_cloud(cloud, path)


def read_npy_cloud(path: str | Path, dtype: np.dtype | type = np.float32) -> np.ndarray:
    """Reads and validates the cloud of an ``.npy`` file that holds exactly ``dtype``.

    Unlike :func:`read_cloud` the array keeps its dtype (e.g. a goal cloud saved by
    ``python -m defgoal_sys.sim --save-clouds``, float32 world metres).

    Args:
        path: The ``.npy`` file (suffix case-insensitive).
        dtype: The one accepted dtype.

    Returns:
        The ``(N, 3)`` cloud as stored, N >= 1, finite, in the file's own units.

    Raises:
        CloudFileError: If the file is missing, not a regular file, empty, not named or
            not formatted as ``.npy``, unreadable, holds an object (pickled) array,
            another dtype, a shape other than ``(N, 3)``, zero points or NaN/inf.
    """
    path = Path(path)
    if path.suffix.lower() != NPY_SUFFIX:
        raise CloudFileError(path, f"expected a file ending in {NPY_SUFFIX!r}, got {path.suffix!r}")
    _check_non_empty_file(path)
    cloud = _read_npy(path)
    validate_cloud(cloud, path)
    if cloud.dtype != np.dtype(dtype):
        raise CloudFileError(path, f"expected dtype {np.dtype(dtype)}, got {cloud.dtype}")
    return cloud


def read_npz_arrays(
    path: str | Path, names: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """Reads the arrays of an ``.npz`` archive (nothing unpickled).

    Args:
        path: The ``.npz`` file.
        names: Read only these arrays (those present), or None for all.

    Returns:
        Array name -> array, in the archive's order.

    Raises:
        CloudFileError: If the file is missing, empty, not a zip archive, damaged, or
            holds a pickled (object) array.
    """
    path = Path(path)
    _check_non_empty_file(path)
    with open(path, "rb") as handle:
        magic = handle.read(4)
    if magic not in _ZIP_MAGICS:
        raise CloudFileError(
            path, f"expected an .npz (zip) archive, got a file starting with {magic!r}"
        )
    try:
        with np.load(path, allow_pickle=False) as archive:
            wanted = [name for name in archive.files if names is None or name in names]
            return {name: archive[name] for name in wanted}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as error:
        raise CloudFileError(path, f"not a readable .npz archive: {error}") from error


def _check_non_empty_file(path: Path) -> None:
    """Raises CloudFileError unless ``path`` is an existing, non-empty regular file."""
    if not path.exists():
        raise CloudFileError(path, "expected an existing file, got none")
    if not path.is_file():
        raise CloudFileError(path, "expected a regular file, got a directory or special file")
    if path.stat().st_size == 0:
        raise CloudFileError(path, "expected a cloud, got an empty file (0 bytes)")


def _preview(raw: bytes) -> str:
    """A short printable preview of some bytes, for messages."""
    text = raw[:_PREVIEW_CHARS].decode("ascii", errors="replace").rstrip("\r\n")
    return repr(text + ("..." if len(raw) > _PREVIEW_CHARS else ""))


def _read_header_lines(
    handle: BinaryIO, path: Path, kind: str, is_last: Callable[[str], bool]
) -> list[str]:
    """Reads ASCII header lines up to and including the one ``is_last`` accepts.

    Args:
        handle: The file, positioned at its start.
        path: The file (for messages).
        kind: ``"PLY"`` or ``"PCD"`` (for messages).
        is_last: Predicate on a stripped line: True for the header's last line.

    Returns:
        The stripped lines; ``handle`` is left at the first byte of the data.

    Raises:
        CloudFileError: If the header is not ASCII, or has no last line within
            :data:`MAX_HEADER_BYTES`.
    """
    lines: list[str] = []
    consumed = 0
    while consumed < MAX_HEADER_BYTES:
        raw = handle.readline(MAX_HEADER_BYTES - consumed)
        if not raw:
            break
        consumed += len(raw)
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError as error:
            raise CloudFileError(
                path, f"garbled {kind} header: expected ASCII text, got {_preview(raw)}"
            ) from error
        lines.append(line)
        if is_last(line):
            return lines
    last = "end_header" if kind == "PLY" else "DATA"
    raise CloudFileError(
        path,
        f"truncated or garbled {kind} header: expected the '{last}' line within "
        f"{MAX_HEADER_BYTES} bytes, got {len(lines)} line(s) and no such line",
    )


# ------------------------------------------------------------------------------ PLY


@dataclass(frozen=True)
class _PlyProperty:
    """One PLY property: scalar (``count_code`` None) or list."""

    name: str
    code: str
    count_code: str | None = None


@dataclass
class _PlyElement:
    """One PLY element: its name, item count and properties."""

    name: str
    count: int
    properties: list[_PlyProperty]


def _parse_ply_header(lines: list[str], path: Path) -> tuple[str, list[_PlyElement]]:
    """Parses PLY header lines (after the magic line) into the format and elements."""
    format_name: str | None = None
    elements: list[_PlyElement] = []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise CloudFileError(
                    path,
                    f"PLY header: expected 'format ascii|binary_little_endian|"
                    f"binary_big_endian 1.0', got {line!r}",
                )
            format_name = words[1]
        elif keyword == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise CloudFileError(
                    path, f"PLY header: expected 'element <name> <count>', got {line!r}"
                )
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif keyword == "property":
            if not elements:
                raise CloudFileError(
                    path, f"PLY header: expected an 'element' line before {line!r}"
                )
            elements[-1].properties.append(_parse_ply_property(words, line, path))
        else:
            raise CloudFileError(path, f"PLY header: unknown line {line!r}")
    if format_name is None:
        raise CloudFileError(path, "PLY header: expected a 'format' line, got none")
    return format_name, elements


def _parse_ply_property(words: list[str], line: str, path: Path) -> _PlyProperty:
    """Parses ``property <type> <name>`` or ``property list <count> <item> <name>``."""
    if len(words) == 3 and words[1] in _PLY_TYPES:
        return _PlyProperty(words[2], _PLY_TYPES[words[1]])
    if (
        len(words) == 5 and words[1] == "list"
        and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES
    ):
        return _PlyProperty(words[4], _PLY_TYPES[words[3]], count_code=_PLY_TYPES[words[2]])
    raise CloudFileError(
        path,
        f"PLY header: expected 'property <type> <name>' or 'property list <type> <type> "
        f"<name>' with types in {sorted(set(_PLY_TYPES))}, got {line!r}",
    )


def _ply_xyz_columns(vertex: _PlyElement, path: Path) -> list[int]:
    """Indices of the x, y, z properties of the vertex element (checked float/double)."""
    names = [prop.name for prop in vertex.properties]
    missing = [axis for axis in _AXES if axis not in names]
    if missing:
        raise CloudFileError(
            path, f"PLY: expected vertex properties x, y, z, got {names} (no {missing})"
        )
    lists = [prop.name for prop in vertex.properties if prop.count_code is not None]
    if lists:
        raise CloudFileError(
            path, f"PLY: expected only scalar vertex properties, got list properties {lists}"
        )
    columns = [names.index(axis) for axis in _AXES]
    for axis, column in zip(_AXES, columns):
        code = vertex.properties[column].code
        if code not in _FLOAT_CODES:
            raise CloudFileError(
                path,
                f"PLY: expected vertex property {axis!r} of type float or double, got "
                f"{np.dtype(code)}",
            )
    return columns


def _read_ply(path: Path) -> np.ndarray:
    """Reads the ``(N, 3)`` vertex coordinates of a PLY file."""
    with open(path, "rb") as handle:
        first = handle.readline(256)
        if first.strip() != b"ply":
            raise CloudFileError(
                path, f"not a PLY file: expected first line 'ply', got {_preview(first)}"
            )
        handle.seek(0)
        lines = _read_header_lines(handle, path, "PLY", lambda line: line == "end_header")
        body = handle.read()
    format_name, elements = _parse_ply_header(lines, path)
    names = [element.name for element in elements]
    if "vertex" not in names:
        raise CloudFileError(path, f"PLY: expected an 'element vertex' line, got elements {names}")
    index = names.index("vertex")
    vertex = elements[index]
    columns = _ply_xyz_columns(vertex, path)
    if vertex.count == 0:
        raise CloudFileError(path, "PLY: expected at least one point, got 'element vertex 0'")
    if format_name == "ascii":
        return _read_ply_ascii(body, elements[:index], vertex, columns, path)
    return _read_ply_binary(body, elements[:index], vertex, columns,
                            _PLY_FORMATS[format_name], path)


def _read_ply_ascii(
    body: bytes, before: list[_PlyElement], vertex: _PlyElement, columns: list[int], path: Path
) -> np.ndarray:
    """Vertex coordinates of an ASCII PLY body (one element item per line)."""
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as error:
        raise CloudFileError(path, "PLY ascii: expected ASCII data, got binary bytes") from error
    lines = [line for line in text.splitlines() if line.strip()]
    start = sum(element.count for element in before)
    rows = lines[start:start + vertex.count]
    if len(rows) < vertex.count:
        raise CloudFileError(
            path,
            f"PLY ascii: truncated data: expected {vertex.count} vertex lines, got "
            f"{len(rows)}",
        )
    return _parse_ascii_rows(rows, len(vertex.properties), columns, path, "PLY ascii")


def _parse_ascii_rows(
    rows: list[str], width: int, columns: list[int], path: Path, kind: str
) -> np.ndarray:
    """Parses whitespace-separated numeric rows of ``width`` values; returns ``columns``."""
    for number, row in enumerate(rows):
        found = len(row.split())
        if found != width:
            raise CloudFileError(
                path,
                f"{kind}: expected {width} values per point line, got {found} on data line "
                f"{number + 1}",
            )
    try:
        table = np.loadtxt(io.StringIO("\n".join(rows)), dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise CloudFileError(path, f"{kind}: unparsable point data: {error}") from error
    return table[:, columns]


def _read_ply_binary(
    body: bytes, before: list[_PlyElement], vertex: _PlyElement, columns: list[int],
    order: str, path: Path,
) -> np.ndarray:
    """Vertex coordinates of a binary PLY body with byte order ``order``."""
    offset = 0
    for element in before:
        offset = _skip_binary_ply_element(body, offset, element, order, path)
    dtype = np.dtype([(f"p{i}", order + prop.code) for i, prop in enumerate(vertex.properties)])
    needed = vertex.count * dtype.itemsize
    available = len(body) - offset
    if available < needed:
        raise CloudFileError(
            path,
            f"PLY binary: truncated data: expected {vertex.count} vertices x "
            f"{dtype.itemsize} bytes = {needed} bytes, got {available}",
        )
    table = np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)
    return np.stack([table[f"p{column}"].astype(np.float64) for column in columns], axis=1)


def _skip_binary_ply_element(
    body: bytes, offset: int, element: _PlyElement, order: str, path: Path
) -> int:
    """The offset after the binary data of an element that precedes the vertices."""
    if all(prop.count_code is None for prop in element.properties):
        size = sum(np.dtype(prop.code).itemsize for prop in element.properties)
        end = offset + element.count * size
    else:
        end = offset
        for _ in range(element.count):
            for prop in element.properties:
                if prop.count_code is None:
                    end += np.dtype(prop.code).itemsize
                    continue
                count_dtype = np.dtype(order + prop.count_code)
                if end + count_dtype.itemsize > len(body):
                    end = len(body) + 1
                    break
                count = int(np.frombuffer(body, dtype=count_dtype, count=1, offset=end)[0])
                end += count_dtype.itemsize + count * np.dtype(prop.code).itemsize
    if end > len(body):
        raise CloudFileError(
            path,
            f"PLY binary: truncated data: element {element.name!r} ({element.count} items) "
            f"runs past the end of the file",
        )
    return end


# ------------------------------------------------------------------------------ PCD


@dataclass(frozen=True)
class _PcdHeader:
    """The parts of a PCD header the reader uses."""

    fields: list[str]
    codes: list[str]
    counts: list[int]
    points: int
    data: str


def _pcd_ints(values: list[str], key: str, line: str, path: Path, minimum: int) -> list[int]:
    """Parses the integers of a PCD header line (each >= ``minimum``)."""
    if not values or not all(value.isdigit() and int(value) >= minimum for value in values):
        raise CloudFileError(
            path, f"PCD header: expected {key} followed by integers >= {minimum}, got {line!r}"
        )
    return [int(value) for value in values]


def _parse_pcd_header(lines: list[str], path: Path) -> _PcdHeader:
    """Parses PCD header lines (comments allowed) up to the ``DATA`` line."""
    entries: dict[str, tuple[list[str], str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _PCD_KEYS:
            raise CloudFileError(
                path, f"garbled PCD header: expected one of {list(_PCD_KEYS)}, got {line!r}"
            )
        entries[key] = (values, line)
    if "FIELDS" not in entries or not entries["FIELDS"][0]:
        raise CloudFileError(path, "PCD header: expected a FIELDS line (e.g. 'FIELDS x y z'), "
                                   "got none")
    fields = entries["FIELDS"][0]
    for key in ("SIZE", "TYPE"):
        if key not in entries:
            raise CloudFileError(path, f"PCD header: expected a {key} line, got none")
    sizes = _pcd_ints(entries["SIZE"][0], "SIZE", entries["SIZE"][1], path, 1)
    types = entries["TYPE"][0]
    counts = (
        _pcd_ints(entries["COUNT"][0], "COUNT", entries["COUNT"][1], path, 1)
        if "COUNT" in entries else [1] * len(fields)
    )
    for key, values in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(values) != len(fields):
            raise CloudFileError(
                path,
                f"PCD header: expected {len(fields)} {key} values (one per field of "
                f"FIELDS {' '.join(fields)}), got {len(values)}",
            )
    codes = []
    for name, kind, size in zip(fields, types, sizes):
        if (kind, size) not in _PCD_TYPES:
            raise CloudFileError(
                path, f"PCD header: field {name!r}: expected TYPE I/U/F with a valid SIZE, "
                      f"got TYPE {kind} SIZE {size}"
            )
        codes.append(_PCD_TYPES[(kind, size)])
    return _PcdHeader(fields, codes, counts, _pcd_point_count(entries, path),
                      _pcd_data_kind(entries, path))


def _pcd_point_count(entries: dict[str, tuple[list[str], str]], path: Path) -> int:
    """POINTS, or WIDTH x HEIGHT when POINTS is absent."""
    if "POINTS" in entries:
        return _pcd_ints(entries["POINTS"][0][:1], "POINTS", entries["POINTS"][1], path, 0)[0]
    if "WIDTH" in entries:
        width = _pcd_ints(entries["WIDTH"][0][:1], "WIDTH", entries["WIDTH"][1], path, 0)[0]
        height = (
            _pcd_ints(entries["HEIGHT"][0][:1], "HEIGHT", entries["HEIGHT"][1], path, 0)[0]
            if "HEIGHT" in entries else 1
        )
        return width * height
    raise CloudFileError(path, "PCD header: expected a POINTS or WIDTH line, got none")


def _pcd_data_kind(entries: dict[str, tuple[list[str], str]], path: Path) -> str:
    """The DATA kind: ``"ascii"`` or ``"binary"``."""
    values, line = entries["DATA"]
    kind = values[0] if values else ""
    if kind == "binary_compressed":
        raise CloudFileError(
            path,
            "PCD: expected DATA ascii or binary, got binary_compressed (convert it, e.g. "
            "'pcl_convert_pcd_ascii_binary IN OUT 1')",
        )
    if kind not in ("ascii", "binary"):
        raise CloudFileError(path, f"PCD header: expected 'DATA ascii|binary', got {line!r}")
    return kind


def _read_pcd(path: Path) -> np.ndarray:
    """Reads the ``(N, 3)`` x, y, z coordinates of a PCD file."""
    with open(path, "rb") as handle:
        first = handle.readline(MAX_HEADER_BYTES)
        handle.seek(0)
        starts_like_pcd = first.startswith(b"#") or first.split(b" ", 1)[0] in {
            key.encode() for key in _PCD_KEYS
        }
        if not starts_like_pcd:
            raise CloudFileError(
                path, f"not a PCD file: expected a '# .PCD' comment or a header keyword first, "
                      f"got {_preview(first)}"
            )
        lines = _read_header_lines(handle, path, "PCD", lambda line: line.startswith("DATA"))
        body = handle.read()
    header = _parse_pcd_header(lines, path)
    missing = [axis for axis in _AXES if axis not in header.fields]
    if missing:
        raise CloudFileError(
            path, f"PCD: expected FIELDS to include x y z, got {header.fields} (no {missing})"
        )
    indices = [header.fields.index(axis) for axis in _AXES]
    for axis, index in zip(_AXES, indices):
        if header.codes[index] not in _FLOAT_CODES or header.counts[index] != 1:
            raise CloudFileError(
                path,
                f"PCD: expected field {axis!r} of TYPE F, SIZE 4 or 8, COUNT 1, got "
                f"{np.dtype(header.codes[index])} COUNT {header.counts[index]}",
            )
    if header.points == 0:
        raise CloudFileError(path, "PCD: expected at least one point, got POINTS 0")
    if header.data == "ascii":
        return _read_pcd_ascii(body, header, indices, path)
    return _read_pcd_binary(body, header, indices, path)


def _read_pcd_ascii(body: bytes, header: _PcdHeader, indices: list[int], path: Path) -> np.ndarray:
    """x, y, z of an ASCII PCD body (one point per line)."""
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as error:
        raise CloudFileError(path, "PCD ascii: expected ASCII data, got binary bytes") from error
    rows = [line for line in text.splitlines() if line.strip()][: header.points]
    if len(rows) < header.points:
        raise CloudFileError(
            path,
            f"PCD ascii: truncated data: expected {header.points} point lines, got {len(rows)}",
        )
    offsets = np.cumsum([0] + header.counts)
    columns = [int(offsets[index]) for index in indices]
    return _parse_ascii_rows(rows, int(offsets[-1]), columns, path, "PCD ascii")


def _read_pcd_binary(
    body: bytes, header: _PcdHeader, indices: list[int], path: Path
) -> np.ndarray:
    """x, y, z of a binary (little-endian, point-interleaved) PCD body."""
    dtype = np.dtype([
        (f"f{i}", "<" + code, (count,)) if count > 1 else (f"f{i}", "<" + code)
        for i, (code, count) in enumerate(zip(header.codes, header.counts))
    ])
    needed = header.points * dtype.itemsize
    if len(body) < needed:
        raise CloudFileError(
            path,
            f"PCD binary: truncated data: expected {header.points} points x {dtype.itemsize} "
            f"bytes = {needed} bytes, got {len(body)}",
        )
    table = np.frombuffer(body, dtype=dtype, count=header.points)
    return np.stack([table[f"f{index}"].astype(np.float64) for index in indices], axis=1)


# ------------------------------------------------------------------------------ NumPy


def _read_npy(path: Path) -> np.ndarray:
    """The array of an ``.npy`` file."""
    try:
        with open(path, "rb") as handle:
            magic = handle.read(len(_NPY_MAGIC))
    except OSError as error:
        raise CloudFileError(path, f"cannot read the file: {error.strerror or error}") from error
    if magic != _NPY_MAGIC:
        raise CloudFileError(
            path, f"not an .npy file: expected the NumPy magic, got {_preview(magic)}"
        )
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise CloudFileError(path, f"not a readable .npy file: {error}") from error


def _read_npz_cloud(path: Path) -> np.ndarray:
    """The cloud of an ``.npz`` cloud file: its only array, or the one named ``points``."""
    arrays = read_npz_arrays(path)
    if len(arrays) == 1:
        return next(iter(arrays.values()))
    if NPZ_POINTS_KEY in arrays:
        return arrays[NPZ_POINTS_KEY]
    raise CloudFileError(
        path,
        f"expected one array or an array named {NPZ_POINTS_KEY!r}, got arrays "
        f"{sorted(arrays)}",
    )
