"""Tetrahedral and triangle mesh I/O and small mesh utilities.

Formats written here are the ones Drake's ``pydrake.geometry.Mesh`` reads:

* legacy ASCII VTK ``UNSTRUCTURED_GRID`` with only linear tetrahedra (VTK cell type 10),
  used for deformable bodies (``DeformableModel.RegisterDeformableBody``) and for
  compliant-hydroelastic rigid geometry;
* Wavefront OBJ with triangle faces, used for display (illustration/perception roles).

Conventions: vertices are ``(V, 3)`` float64 arrays in metres; tetrahedra are ``(T, 4)``
int64 vertex indices; a tetrahedron ``(a, b, c, d)`` is *positively oriented* when
``det(b - a, c - a, d - a) > 0``; triangles are ``(F, 3)`` int64 vertex indices whose
right-hand-rule normal points out of the solid.

All writers are atomic: they write a temporary file in the target directory and move it
into place with ``os.replace``, so a reader never sees a half-written file.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

_LOGGER = logging.getLogger(__name__)

VTK_TETRA_CELL_TYPE = 10
_FILE_MODE = 0o644

# Local faces of a positively oriented tetrahedron (a, b, c, d), each ordered so that its
# right-hand normal points away from the opposite vertex (i.e. out of the tetrahedron).
_TET_OUTWARD_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


class MeshValueError(ValueError):
    """A mesh array (vertices, tetrahedra, triangles) has the wrong shape, type or values."""


class MeshFileError(ValueError):
    """A mesh file is missing, malformed, or not of the expected kind."""


@dataclasses.dataclass(frozen=True)
class TetMesh:
    """A tetrahedral volume mesh.

    Attributes:
        vertices: ``(V, 3)`` float64 vertex positions in metres.
        tets: ``(T, 4)`` int64 vertex indices, every tetrahedron positively oriented.
    """

    vertices: np.ndarray
    tets: np.ndarray

    def __post_init__(self) -> None:
        vertices = validate_vertices(self.vertices)
        tets = validate_tets(self.tets, num_vertices=vertices.shape[0])
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "tets", tets)

    @property
    def num_vertices(self) -> int:
        """Number of vertices V."""
        return int(self.vertices.shape[0])

    @property
    def num_tets(self) -> int:
        """Number of tetrahedra T."""
        return int(self.tets.shape[0])

    def signed_volumes(self) -> np.ndarray:
        """Returns the ``(T,)`` signed tetrahedron volumes in m^3."""
        return tet_signed_volumes(self.vertices, self.tets)

    def total_volume(self) -> float:
        """Returns the sum of the tetrahedron volumes in m^3."""
        return float(self.signed_volumes().sum())

    def boundary_triangles(self) -> np.ndarray:
        """Returns the ``(F, 3)`` outward-oriented boundary triangles."""
        return boundary_triangles(self.tets, vertices=self.vertices)

    def write_vtk(self, path: str | os.PathLike) -> Path:
        """Writes the mesh as a legacy ASCII VTK file; returns the path written."""
        return write_tet_vtk(path, self.vertices, self.tets)


def validate_vertices(vertices: np.ndarray, *, name: str = "vertices") -> np.ndarray:
    """Checks a vertex array and returns it as a read-only float64 copy.

    Args:
        vertices: ``(V, 3)`` real array, V >= 1, all finite.
        name: Argument name used in error messages.

    Returns:
        ``(V, 3)`` float64 array (a new, read-only array).

    Raises:
        MeshValueError: On a wrong shape, non-real dtype, empty array or NaN/inf.
    """
    array = np.asarray(vertices)
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshValueError(f"{name}: expected shape (V, 3), got {array.shape}")
    if array.shape[0] == 0:
        raise MeshValueError(f"{name}: expected at least one vertex, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise MeshValueError(f"{name}: expected a real numeric dtype, got {array.dtype}")
    result = np.array(array, dtype=np.float64, copy=True)
    if not np.all(np.isfinite(result)):
        bad = int(np.count_nonzero(~np.isfinite(result).all(axis=1)))
        raise MeshValueError(f"{name}: expected finite coordinates, got {bad} rows with NaN/inf")
    result.setflags(write=False)
    return result


def _validate_index_array(
    indices: np.ndarray, *, width: int, num_vertices: int | None, name: str
) -> np.ndarray:
    array = np.asarray(indices)
    if array.ndim != 2 or array.shape[1] != width:
        raise MeshValueError(f"{name}: expected shape (N, {width}), got {array.shape}")
    if array.shape[0] == 0:
        raise MeshValueError(f"{name}: expected at least one element, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.integer):
        raise MeshValueError(f"{name}: expected an integer dtype, got {array.dtype}")
    result = np.array(array, dtype=np.int64, copy=True)
    if result.min() < 0:
        raise MeshValueError(f"{name}: expected indices >= 0, got minimum {int(result.min())}")
    if num_vertices is not None and result.max() >= num_vertices:
        raise MeshValueError(
            f"{name}: expected indices < number of vertices {num_vertices}, "
            f"got maximum {int(result.max())}"
        )
    repeated = np.any(np.diff(np.sort(result, axis=1), axis=1) == 0, axis=1)
    if np.any(repeated):
        first = int(np.flatnonzero(repeated)[0])
        raise MeshValueError(
            f"{name}: expected {width} distinct vertices per element, "
            f"got repeated indices in element {first}: {result[first].tolist()}"
        )
    result.setflags(write=False)
    return result


def validate_tets(tets: np.ndarray, *, num_vertices: int | None = None) -> np.ndarray:
    """Checks a tetrahedron index array and returns it as a read-only int64 copy.

    Args:
        tets: ``(T, 4)`` integer vertex indices, T >= 1, four distinct indices per row.
        num_vertices: If given, every index must be below it.

    Returns:
        ``(T, 4)`` int64 array.

    Raises:
        MeshValueError: On a wrong shape/dtype, empty array, out-of-range or repeated index.
    """
    return _validate_index_array(tets, width=4, num_vertices=num_vertices, name="tets")


def validate_triangles(triangles: np.ndarray, *, num_vertices: int | None = None) -> np.ndarray:
    """Checks a triangle index array and returns it as a read-only int64 copy.

    Args:
        triangles: ``(F, 3)`` integer vertex indices, F >= 1.
        num_vertices: If given, every index must be below it.

    Returns:
        ``(F, 3)`` int64 array.

    Raises:
        MeshValueError: On a wrong shape/dtype, empty array, out-of-range or repeated index.
    """
    return _validate_index_array(triangles, width=3, num_vertices=num_vertices, name="triangles")


def tet_signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes of tetrahedra.

    Args:
        vertices: ``(V, 3)`` vertex positions in metres.
        tets: ``(T, 4)`` vertex indices.

    Returns:
        ``(T,)`` float64 signed volumes in m^3, ``det(b - a, c - a, d - a) / 6``; positive
        for positively oriented tetrahedra.

    Raises:
        MeshValueError: On invalid inputs.
    """
    verts = validate_vertices(vertices)
    cells = validate_tets(tets, num_vertices=verts.shape[0])
    corners = verts[cells]  # (T, 4, 3)
    edges = corners[:, 1:, :] - corners[:, :1, :]  # (T, 3, 3)
    return np.linalg.det(edges) / 6.0


def _all_tet_faces(tets: np.ndarray, orientation_sign: np.ndarray) -> np.ndarray:
    """Returns ``(4T, 3)`` faces of every tet, outward for its orientation sign."""
    faces = tets[:, _TET_OUTWARD_FACES]  # (T, 4, 3)
    flipped = faces[:, :, [0, 2, 1]]
    faces = np.where((orientation_sign < 0)[:, None, None], flipped, faces)
    return faces.reshape(-1, 3)


def boundary_triangles(tets: np.ndarray, *, vertices: np.ndarray | None = None) -> np.ndarray:
    """Boundary faces of a conforming tetrahedral mesh, oriented outward.

    A face is on the boundary when exactly one tetrahedron has it. Orientation follows from
    each tetrahedron's vertex order: for positively oriented tetrahedra the returned normals
    point out of the solid. If ``vertices`` is given, negatively oriented tetrahedra are
    detected and their faces flipped, so the result is outward for any orientation.

    Args:
        tets: ``(T, 4)`` vertex indices.
        vertices: Optional ``(V, 3)`` positions used to detect each tetrahedron's orientation.

    Returns:
        ``(F, 3)`` int64 triangles, in the order their tetrahedra appear.

    Raises:
        MeshValueError: On invalid input, or if a face is shared by more than two
            tetrahedra (a non-manifold mesh).
    """
    if vertices is not None:
        verts = validate_vertices(vertices)
        cells = validate_tets(tets, num_vertices=verts.shape[0])
        sign = np.sign(tet_signed_volumes(verts, cells))
    else:
        cells = validate_tets(tets)
        sign = np.ones(cells.shape[0])
    faces = _all_tet_faces(cells, sign)
    keys = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    if np.any(counts > 2):
        raise MeshValueError(
            "tets: expected every face shared by at most two tetrahedra, "
            f"got a face shared by {int(counts.max())}"
        )
    return np.ascontiguousarray(faces[counts[inverse] == 1])


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ASCII ``text`` to ``path`` via a temporary file and ``os.replace``.

    Args:
        path: Destination file; parent folders are created.
        text: ASCII content.

    Returns:
        The path written.

    Raises:
        MeshFileError: If ``path`` is an existing directory.
    """
    target = Path(path)
    if target.is_dir():
        raise MeshFileError(f"path: expected a file path, got existing directory {target}")
    target.parent.mkdir(parents=True, exist_ok=True)
    file_descriptor, temporary_name = tempfile.mkstemp(
        dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"
    )
    try:
        with os.fdopen(file_descriptor, "w", encoding="ascii", newline="\n") as stream:
            stream.write(text)
        os.chmod(temporary_name, _FILE_MODE)  # mkstemp creates 0600; assets are shared
        os.replace(temporary_name, target)
    except BaseException:
        Path(temporary_name).unlink(missing_ok=True)
        raise
    return target


def _format_rows(values: np.ndarray, fmt: str) -> str:
    return "\n".join(" ".join(fmt % value for value in row) for row in values.tolist())


def write_tet_vtk(
    path: str | os.PathLike,
    vertices: np.ndarray,
    tets: np.ndarray,
    *,
    title: str = "defgoal_sys tetrahedral mesh",
) -> Path:
    """Writes a legacy ASCII VTK unstructured grid of linear tetrahedra (cell type 10).

    Coordinates are written with 17 significant digits, so they read back bit-exact.

    Args:
        path: Destination file (conventionally ``*.vtk``); parent folders are created.
        vertices: ``(V, 3)`` positions in metres.
        tets: ``(T, 4)`` vertex indices; they should be positively oriented (Drake's
            deformable FEM and hydroelastic pressure fields assume it), a warning is logged
            otherwise.
        title: One-line description written in the VTK header (no newlines, <= 255 chars).

    Returns:
        The path written.

    Raises:
        MeshValueError: On invalid arrays or title.
        MeshFileError: If ``path`` is a directory.
    """
    verts = validate_vertices(vertices)
    cells = validate_tets(tets, num_vertices=verts.shape[0])
    if "\n" in title or len(title) > 255:
        raise MeshValueError(f"title: expected one line of <= 255 chars, got {title!r}")
    volumes = tet_signed_volumes(verts, cells)
    if np.any(volumes <= 0.0):
        _LOGGER.warning(
            "write_tet_vtk(%s): %d of %d tetrahedra are not positively oriented",
            path, int(np.count_nonzero(volumes <= 0.0)), cells.shape[0],
        )
    num_tets = cells.shape[0]
    cell_rows = np.hstack([np.full((num_tets, 1), 4, dtype=np.int64), cells])
    text = "\n".join(
        [
            "# vtk DataFile Version 3.0",
            title,
            "ASCII",
            "DATASET UNSTRUCTURED_GRID",
            f"POINTS {verts.shape[0]} double",
            _format_rows(verts, "%.17g"),
            f"CELLS {num_tets} {5 * num_tets}",
            _format_rows(cell_rows, "%d"),
            f"CELL_TYPES {num_tets}",
            "\n".join([str(VTK_TETRA_CELL_TYPE)] * num_tets),
            "",
        ]
    )
    return atomic_write_text(path, text)


class _TokenStream:
    """Whitespace-separated tokens of a file body, with position-aware errors."""

    def __init__(self, tokens: list[str], path: Path) -> None:
        self._tokens = tokens
        self._position = 0
        self._path = path

    def at_end(self) -> bool:
        return self._position >= len(self._tokens)

    def next_keyword(self) -> str:
        if self.at_end():
            raise MeshFileError(f"{self._path}: expected a section keyword, got end of file")
        token = self._tokens[self._position]
        self._position += 1
        return token.upper()

    def take_numbers(self, count: int, dtype: type, what: str) -> np.ndarray:
        end = self._position + count
        if end > len(self._tokens):
            raise MeshFileError(
                f"{self._path}: expected {count} values for {what}, "
                f"got {len(self._tokens) - self._position} before end of file"
            )
        chunk = self._tokens[self._position:end]
        self._position = end
        try:
            return np.array([dtype(token) for token in chunk])
        except ValueError as error:
            raise MeshFileError(f"{self._path}: non-numeric value in {what}: {error}") from error

    def take_int(self, what: str) -> int:
        value = int(self.take_numbers(1, int, what)[0])
        if value < 0:
            raise MeshFileError(f"{self._path}: expected a count >= 0 for {what}, got {value}")
        return value


def _read_header(path: Path) -> list[str]:
    if not path.is_file():
        raise MeshFileError(f"{path}: expected an existing VTK file, got no such file")
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except UnicodeDecodeError as error:
        raise MeshFileError(
            f"{path}: expected an ASCII legacy VTK file, got non-ASCII (binary?) data"
        ) from error
    if len(lines) < 4 or not lines[0].lower().startswith("# vtk datafile"):
        first = lines[0][:40] if lines else ""
        raise MeshFileError(f"{path}: expected header '# vtk DataFile ...', got {first!r}")
    if lines[2].strip().upper() != "ASCII":
        raise MeshFileError(f"{path}: expected ASCII format line, got {lines[2].strip()!r}")
    dataset = lines[3].split()
    if len(dataset) != 2 or [t.upper() for t in dataset] != ["DATASET", "UNSTRUCTURED_GRID"]:
        raise MeshFileError(
            f"{path}: expected 'DATASET UNSTRUCTURED_GRID', got {lines[3].strip()!r}"
        )
    return " ".join(lines[4:]).split()


def _parse_cells(stream: _TokenStream, path: Path) -> np.ndarray:
    num_cells = stream.take_int("CELLS count")
    size = stream.take_int("CELLS size")
    if size != 5 * num_cells:
        raise MeshFileError(
            f"{path}: expected only tetrahedra (CELLS size = 5 x {num_cells} = "
            f"{5 * num_cells}), got size {size}"
        )
    rows = stream.take_numbers(size, int, "CELLS").reshape(num_cells, 5)
    if np.any(rows[:, 0] != 4):
        raise MeshFileError(
            f"{path}: expected 4 vertices per cell, got {sorted(set(rows[:, 0].tolist()))}"
        )
    return rows[:, 1:]


def read_tet_vtk(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads a legacy ASCII VTK unstructured grid of linear tetrahedra.

    Accepts the files written by :func:`write_tet_vtk` and equivalent ones (any legacy
    ASCII unstructured grid holding only cell type 10); trailing data sections such as
    ``POINT_DATA``/``CELL_DATA`` are ignored.

    Args:
        path: The ``.vtk`` file.

    Returns:
        ``(vertices (V, 3) float64, tets (T, 4) int64)``.

    Raises:
        MeshFileError: If the file is missing, binary, not an unstructured grid, holds
            cells other than tetrahedra, or is truncated/inconsistent.
    """
    file_path = Path(path)
    stream = _TokenStream(_read_header(file_path), file_path)
    vertices = tets = cell_types = None
    while not stream.at_end() and (vertices is None or tets is None or cell_types is None):
        keyword = stream.next_keyword()
        if keyword == "POINTS":
            num_points = stream.take_int("POINTS count")
            stream.next_keyword()  # the scalar type name (float/double)
            vertices = stream.take_numbers(3 * num_points, float, "POINTS").reshape(-1, 3)
        elif keyword == "CELLS":
            tets = _parse_cells(stream, file_path)
        elif keyword == "CELL_TYPES":
            cell_types = stream.take_numbers(stream.take_int("CELL_TYPES count"), int, "types")
        else:
            raise MeshFileError(
                f"{file_path}: expected POINTS, CELLS or CELL_TYPES, got {keyword!r}"
            )
    if vertices is None or tets is None or cell_types is None:
        raise MeshFileError(f"{file_path}: expected POINTS, CELLS and CELL_TYPES sections")
    if cell_types.shape[0] != tets.shape[0] or np.any(cell_types != VTK_TETRA_CELL_TYPE):
        raise MeshFileError(
            f"{file_path}: expected {tets.shape[0]} cell types all equal to "
            f"{VTK_TETRA_CELL_TYPE} (tetra), got {sorted(set(cell_types.tolist()))}"
        )
    try:
        mesh = TetMesh(vertices, tets)
    except MeshValueError as error:
        raise MeshFileError(f"{file_path}: invalid mesh data: {error}") from error
    return np.array(mesh.vertices), np.array(mesh.tets)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Args:
        vertices: ``(V, 3)`` positions.
        triangles: ``(F, 3)`` vertex indices (right-hand rule gives the face normal).

    Returns:
        ``(V, 3)`` float64 unit normals; ``(0, 0, 1)`` for vertices in no (or only
        degenerate) triangles.
    """
    verts = validate_vertices(vertices)
    faces = validate_triangles(triangles, num_vertices=verts.shape[0])
    corners = verts[faces]  # (F, 3, 3)
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(verts)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(lengths > 0.0, normals / np.maximum(lengths, 1e-300), [0.0, 0.0, 1.0])


def write_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    triangles: np.ndarray,
    *,
    compact: bool = True,
) -> Path:
    """Writes a Wavefront OBJ triangle mesh: ``v``, ``vn`` and 1-based ``f a//a ...`` records.

    Per-vertex normals (area-weighted, outward for outward triangles) are included because
    Drake's VTK render engine rejects OBJ files without normals.

    Args:
        path: Destination file (conventionally ``*.obj``); parent folders are created.
        vertices: ``(V, 3)`` positions in metres.
        triangles: ``(F, 3)`` vertex indices, outward (counter-clockwise seen from outside).
        compact: If True, vertices not referenced by any triangle are dropped (e.g. the
            interior vertices of a tetrahedral mesh) and indices renumbered.

    Returns:
        The path written.

    Raises:
        MeshValueError: On invalid arrays.
        MeshFileError: If ``path`` is a directory.
    """
    verts = validate_vertices(vertices)
    faces = validate_triangles(triangles, num_vertices=verts.shape[0])
    if compact:
        used, faces = np.unique(faces, return_inverse=True)
        faces = faces.reshape(-1, 3)
        verts = verts[used]
    vertex_lines = _format_rows(verts, "%.17g").replace("\n", "\nv ")
    # Drake's VTK render engine refuses OBJ files without normals, so write them.
    normal_lines = _format_rows(vertex_normals(verts, faces), "%.9g").replace("\n", "\nvn ")
    face_lines = "\n".join(f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in (faces + 1).tolist())
    text = f"# defgoal_sys triangle mesh\nv {vertex_lines}\nvn {normal_lines}\n{face_lines}\n"
    return atomic_write_text(path, text)


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads the ``v``/``f`` records of a triangle OBJ (as written by :func:`write_obj`).

    Args:
        path: The ``.obj`` file.

    Returns:
        ``(vertices (V, 3) float64, triangles (F, 3) int64)`` with 0-based indices.

    Raises:
        MeshFileError: If missing, malformed, or holding non-triangle faces.
    """
    file_path = Path(path)
    if not file_path.is_file():
        raise MeshFileError(f"{file_path}: expected an existing OBJ file, got no such file")
    vertices, faces = [], []
    for line_number, line in enumerate(file_path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0] not in ("v", "f"):
            continue
        values = [field.split("/")[0] for field in fields[1:]]
        if len(values) != 3:
            raise MeshFileError(
                f"{file_path}:{line_number}: expected 3 values after {fields[0]!r}, "
                f"got {len(values)}"
            )
        try:
            (vertices if fields[0] == "v" else faces).append(
                [float(v) for v in values] if fields[0] == "v" else [int(v) - 1 for v in values]
            )
        except ValueError as error:
            raise MeshFileError(f"{file_path}:{line_number}: {error}") from error
    try:
        verts = validate_vertices(np.array(vertices, dtype=np.float64).reshape(-1, 3))
        tris = validate_triangles(np.array(faces, dtype=np.int64).reshape(-1, 3),
                                  num_vertices=verts.shape[0])
    except MeshValueError as error:
        raise MeshFileError(f"{file_path}: invalid mesh data: {error}") from error
    return np.array(verts), np.array(tris)
