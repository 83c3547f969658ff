"""Point-cloud file readers: PLY/PCD/NPZ/NPY round trips and every kind of broken file.

The files are written here by hand (independent of the reader): PLY with an extra vertex
property before ``x`` and a face element (list property), PCD with extra fields including
one of ``COUNT 3``. The writers are reused by ``tests/data/test_import.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.data.cloud_files import (
    MAX_HEADER_BYTES,
    CloudFileError,
    read_cloud,
    read_npy_cloud,
    read_npz_arrays,
)

FACES = np.array([[0, 1, 2], [1, 2, 3]], dtype=np.int32)


def sample_points(count: int = 50, seed: int = 0, scale: float = 0.05) -> np.ndarray:
    """``(count, 3)`` float32 points, ``scale``-sized blob around (0.1, -0.2, 0.3) * scale/0.05."""
    rng = np.random.default_rng(seed)
    offset = np.array([0.1, -0.2, 0.3]) * (scale / 0.05)
    return (offset + scale * rng.standard_normal((count, 3))).astype(np.float32)


def write_ply(
    path: Path, points: np.ndarray, *, binary: bool = False, big_endian: bool = False,
    double: bool = False, faces_first: bool = False, xyz_type: str | None = None,
) -> Path:
    """Writes a PLY: vertex props intensity, x, y, z, red, green, blue plus a face element.

    Args:
        path: Target file.
        points: ``(N, 3)`` coordinates.
        binary: binary (little-endian unless ``big_endian``) instead of ascii.
        big_endian: With ``binary``: ``binary_big_endian``.
        double: x, y, z as ``double`` instead of ``float``.
        faces_first: Put the face element before the vertex element.
        xyz_type: Override the type name of x, y, z (e.g. ``"int"``, to test refusal).
    """
    count = len(points)
    coordinate = xyz_type or ("double" if double else "float")
    vertex_header = [f"element vertex {count}", "property float intensity"] + [
        f"property {coordinate} {axis}" for axis in "xyz"
    ] + ["property uchar red", "property uchar green", "property uchar blue"]
    face_header = [f"element face {len(FACES)}", "property list uchar int vertex_indices"]
    fmt = "ascii" if not binary else ("binary_big_endian" if big_endian else "binary_little_endian")
    elements = face_header + vertex_header if faces_first else vertex_header + face_header
    header = "\n".join(["ply", f"format {fmt} 1.0", "comment written by the test",
                        *elements, "end_header"]) + "\n"
    intensity = np.linspace(0.0, 1.0, count, dtype=np.float32)
    colours = (np.arange(count * 3) % 256).reshape(count, 3).astype(np.uint8)
    if not binary:
        vertex_lines = [
            f"{intensity[i]:.9g} " + " ".join(f"{value:.17g}" for value in points[i])
            + " " + " ".join(str(c) for c in colours[i])
            for i in range(count)
        ]
        face_lines = [f"3 {a} {b} {c}" for a, b, c in FACES]
        lines = face_lines + vertex_lines if faces_first else vertex_lines + face_lines
        path.write_bytes(header.encode("ascii") + ("\n".join(lines) + "\n").encode("ascii"))
        return path
    order = ">" if big_endian else "<"
    code = {"float": "f4", "double": "f8", "int": "i4"}[coordinate]
    vertex_dtype = np.dtype([("i", order + "f4"), ("x", order + code), ("y", order + code),
                             ("z", order + code), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    vertices = np.zeros(count, dtype=vertex_dtype)
    vertices["i"] = intensity
    for index, axis in enumerate("xyz"):
        vertices[axis] = points[:, index]
    vertices["r"], vertices["g"], vertices["b"] = colours.T
    faces = b"".join(bytes([3]) + face.astype(order + "i4").tobytes() for face in FACES)
    body = faces + vertices.tobytes() if faces_first else vertices.tobytes() + faces
    path.write_bytes(header.encode("ascii") + body)
    return path


def write_pcd(
    path: Path, points: np.ndarray, *, binary: bool = False, double: bool = False,
    with_fields: bool = True, data: str | None = None,
) -> Path:
    """Writes a PCD: fields intensity, x, y, z, normal (COUNT 3).

    Args:
        path: Target file.
        points: ``(N, 3)`` coordinates.
        binary: ``DATA binary`` instead of ``DATA ascii``.
        double: x, y, z with SIZE 8.
        with_fields: False drops the FIELDS line (a broken file).
        data: Override the DATA kind word (e.g. ``"binary_compressed"``).
    """
    count = len(points)
    size = 8 if double else 4
    lines = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7"]
    if with_fields:
        lines.append("FIELDS intensity x y z normal")
    lines += [f"SIZE 4 {size} {size} {size} 4", "TYPE F F F F F", "COUNT 1 1 1 1 3",
              f"WIDTH {count}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {count}",
              f"DATA {data or ('binary' if binary else 'ascii')}"]
    header = ("\n".join(lines) + "\n").encode("ascii")
    intensity = np.linspace(0.0, 1.0, count, dtype=np.float32)
    normals = np.tile(np.array([0.0, 0.0, 1.0], dtype=np.float32), (count, 1))
    if not binary:
        rows = [
            f"{intensity[i]:.9g} " + " ".join(f"{value:.17g}" for value in points[i]) + " 0 0 1"
            for i in range(count)
        ]
        path.write_bytes(header + ("\n".join(rows) + "\n").encode("ascii"))
        return path
    code = "<f8" if double else "<f4"
    dtype = np.dtype([("i", "<f4"), ("x", code), ("y", code), ("z", code), ("n", "<f4", (3,))])
    table = np.zeros(count, dtype=dtype)
    table["i"] = intensity
    for index, axis in enumerate("xyz"):
        table[axis] = points[:, index]
    table["n"] = normals
    path.write_bytes(header + table.tobytes())
    return path


@pytest.mark.parametrize(
    ("name", "writer"),
    [
        ("ascii.ply", lambda p, x: write_ply(p, x)),
        ("ascii_faces_first.ply", lambda p, x: write_ply(p, x, faces_first=True)),
        ("binary.ply", lambda p, x: write_ply(p, x, binary=True)),
        ("binary_faces_first.ply", lambda p, x: write_ply(p, x, binary=True, faces_first=True)),
        ("binary_double.ply", lambda p, x: write_ply(p, x, binary=True, double=True)),
        ("big_endian.ply", lambda p, x: write_ply(p, x, binary=True, big_endian=True)),
        ("ascii.pcd", lambda p, x: write_pcd(p, x)),
        ("binary.pcd", lambda p, x: write_pcd(p, x, binary=True)),
        ("binary_double.pcd", lambda p, x: write_pcd(p, x, binary=True, double=True)),
        ("cloud.npy", lambda p, x: np.save(p, x)),
        ("cloud64.npy", lambda p, x: np.save(p, x.astype(np.float64))),
        ("single.npz", lambda p, x: np.savez(p, anything=x)),
        ("named.npz", lambda p, x: np.savez(p, points=x, colours=np.zeros((len(x), 3)))),
    ],
)
def test_round_trip(tmp_path: Path, name: str, writer) -> None:
    points = sample_points(37, seed=len(name))
    path = tmp_path / name
    writer(path, points)
    cloud = read_cloud(path)
    assert cloud.dtype == np.float64 and cloud.shape == (37, 3)
    np.testing.assert_array_equal(cloud, points.astype(np.float64))


def test_suffix_is_case_insensitive_and_unknown_suffix_refused(tmp_path: Path) -> None:
    points = sample_points(5)
    np.testing.assert_array_equal(read_cloud(write_ply(tmp_path / "UPPER.PLY", points)), points)
    other = tmp_path / "cloud.xyz"
    other.write_text("0 0 0\n")
    with pytest.raises(CloudFileError, match=r"cloud\.xyz: expected a file ending in one of"):
        read_cloud(other)


def _truncated_binary_ply(path: Path) -> None:
    write_ply(path, sample_points(20), binary=True)
    path.write_bytes(path.read_bytes()[:-60])  # cuts into the vertex data (faces are 26 B)


def _garbled_header_ply(path: Path) -> None:
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n" + b"\xff\xfe" * 10 + b"\n")


BROKEN = [
    ("empty.ply", lambda p: p.write_bytes(b""), "expected a cloud, got an empty file (0 bytes)"),
    ("zero.ply", lambda p: write_ply(p, np.zeros((0, 3), np.float32)),
     "expected at least one point, got 'element vertex 0'"),
    ("truncated.ply", _truncated_binary_ply,
     "PLY binary: truncated data: expected 20 vertices x 19 bytes = 380 bytes, got"),
    ("text.ply", lambda p: p.write_text("hello, this is a text file\n"),
     "not a PLY file: expected first line 'ply', got 'hello, this is a text file'"),
    ("no_end.ply", lambda p: p.write_text("ply\nformat ascii 1.0\nelement vertex 2\n"),
     "truncated or garbled PLY header: expected the 'end_header' line"),
    ("garbled.ply", _garbled_header_ply, "garbled PLY header: expected ASCII text"),
    ("huge_header.ply",
     lambda p: p.write_bytes(b"ply\n" + b"comment x\n" * (MAX_HEADER_BYTES // 8)),
     f"expected the 'end_header' line within {MAX_HEADER_BYTES} bytes"),
    ("bad_format.ply", lambda p: p.write_text("ply\nformat utf8 1.0\nend_header\n"),
     "PLY header: expected 'format ascii|binary_little_endian|binary_big_endian 1.0'"),
    ("int_xyz.ply", lambda p: write_ply(p, sample_points(4), binary=True, xyz_type="int"),
     "expected vertex property 'x' of type float or double, got int32"),
    ("ascii_short.ply", lambda p: p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 1 1\n"),
     "PLY ascii: truncated data: expected 3 vertex lines, got 2"),
    ("ascii_columns.ply", lambda p: p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 1\n"),
     "expected 3 values per point line, got 2 on data line 2"),
    ("no_vertex.ply", lambda p: p.write_text(
        "ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
        "end_header\n"),
     "expected an 'element vertex' line, got elements ['face']"),
    ("no_fields.pcd", lambda p: write_pcd(p, sample_points(5), with_fields=False),
     "PCD header: expected a FIELDS line (e.g. 'FIELDS x y z'), got none"),
    ("compressed.pcd", lambda p: write_pcd(p, sample_points(5), data="binary_compressed"),
     "expected DATA ascii or binary, got binary_compressed"),
    ("truncated.pcd", lambda p: p.write_bytes(write_pcd(p, sample_points(9), binary=True)
                                              .read_bytes()[:-7]),
     "PCD binary: truncated data: expected 9 points x 28 bytes = 252 bytes, got 245"),
    ("text.pcd", lambda p: p.write_text("just some notes\n"), "not a PCD file"),
    ("no_data.pcd", lambda p: p.write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\n"),
     "truncated or garbled PCD header: expected the 'DATA' line"),
    ("nan.npy", lambda p: np.save(p, np.array([[0, 0, 0], [np.nan, 1, 1]], np.float32)),
     "expected finite coordinates, got 1 of 2 points with NaN/inf"),
    ("inf.pcd", lambda p: write_pcd(p, np.array([[0, 0, np.inf], [1, 1, 1]], np.float32)),
     "expected finite coordinates, got 1 of 2 points with NaN/inf"),
    ("flat.npy", lambda p: np.save(p, np.zeros((10, 2), np.float32)),
     "expected shape (N, 3), got (10, 2)"),
    ("ints.npy", lambda p: np.save(p, np.zeros((4, 3), np.int64)),
     "expected a float array (float32/float64), got dtype int64"),
    ("empty_array.npy", lambda p: np.save(p, np.zeros((0, 3), np.float32)),
     "expected at least one point, got an empty cloud (0, 3)"),
    ("objects.npy", lambda p: np.save(p, np.array([None, 1], dtype=object)),
     "not a readable .npy file"),
    ("text.npy", lambda p: p.write_text("0 0 0\n"), "not an .npy file: expected the NumPy magic"),
    ("two.npz", lambda p: np.savez(p, a=np.zeros((2, 3)), b=np.zeros((2, 3))),
     "expected one array or an array named 'points', got arrays ['a', 'b']"),
    ("text.npz", lambda p: p.write_text("not a zip"), "expected an .npz (zip) archive"),
]


@pytest.mark.parametrize(("name", "make", "message"), BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_file_is_refused_by_name(tmp_path: Path, name: str, make, message: str) -> None:
    path = tmp_path / name
    make(path)
    with pytest.raises(CloudFileError) as raised:
        read_cloud(path)
    assert raised.value.path == path
    assert str(raised.value).startswith(f"{path}: ")
    assert message in raised.value.problem, raised.value.problem


def test_missing_file_and_directory_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CloudFileError, match="missing.ply: expected an existing file, got none"):
        read_cloud(tmp_path / "missing.ply")
    (tmp_path / "folder.npy").mkdir()
    with pytest.raises(CloudFileError, match="expected a regular file"):
        read_cloud(tmp_path / "folder.npy")


def test_npz_arrays_by_name(tmp_path: Path) -> None:
    path = tmp_path / "demo.npz"
    np.savez(path, initial=np.ones((3, 3)), units=np.array("mm"), seed=np.array(4))
    assert sorted(read_npz_arrays(path)) == ["initial", "seed", "units"]
    selected = read_npz_arrays(path, ("units", "absent"))
    assert list(selected) == ["units"] and selected["units"].item() == "mm"


def test_npy_cloud_of_one_dtype_is_kept_as_stored(tmp_path: Path) -> None:
    points = sample_points(20)
    np.save(tmp_path / "goal.npy", points)
    cloud = read_npy_cloud(tmp_path / "goal.npy")
    assert cloud.dtype == np.float32
    np.testing.assert_array_equal(cloud, points)
    np.save(tmp_path / "double.npy", points.astype(np.float64))
    with pytest.raises(CloudFileError, match="double.npy: expected dtype float32, got float64"):
        read_npy_cloud(tmp_path / "double.npy")
    assert read_npy_cloud(tmp_path / "double.npy", np.float64).dtype == np.float64
    write_ply(tmp_path / "goal.ply", points)
    with pytest.raises(CloudFileError, match=r"goal.ply: expected a file ending in '.npy', got '.ply'"):
        read_npy_cloud(tmp_path / "goal.ply")
