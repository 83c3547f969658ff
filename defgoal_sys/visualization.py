"""MeshCat inspection: a loopback-only server, scene guides, camera framing, recordings.

* :func:`make_meshcat` serves Meshcat on ``127.0.0.1`` only (Drake listens on all
  interfaces unless told otherwise) and checks the listening socket where the OS shows it.
* :func:`AddMeshcatInspection` adds the overlays of :mod:`defgoal_sys.systems.meshcat_overlay`
  to a task diagram, draws the target plane (and the demonstrator's target path), and
  frames the camera on the tissue.
* :func:`start_episode_recording` / :meth:`EpisodeRecording.finish` write a self-contained
  HTML that replays an episode offline, **the tissue's deformation included**: Drake's
  recordings animate transforms and properties but not a deformable mesh's vertices, so
  the tissue surface is recorded as one triangle mesh per frame under
  ``/recording/tissue/frame_<k>``, each shown only during its own time slot by an animated
  ``visible`` property (and likewise the tissue cloud under ``/recording/object_cloud``).

Paths (Meshcat scene tree): ``/overlay/...`` live overlays, ``/guides/...`` target plane and
path, ``/recording/...`` recorded frames (hidden in the live view, shown by the replay).
"""

import base64
import dataclasses
import html.parser
import ipaddress
import logging
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Meshcat, MeshcatAnimation, MeshcatParams, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.primitives import Multiplexer

from defgoal_sys.systems.meshcat_overlay import (
    MeshcatOverlay,
    OverlayStyle,
    PointOnBody,
    TissueRecorder,
    point_cloud,
    validate_cloud,
)

LOGGER = logging.getLogger(__name__)

LOOPBACK_HOST = "127.0.0.1"
RECORDING_ROOT = "/recording"
GUIDES_ROOT = "/guides"
TARGET_PLANE_PATH = "/guides/target_plane"
TARGET_PATH_PATH = "/guides/target_path"
# Where Drake's MeshcatVisualizer (default prefix "visualizer") draws deformable bodies.
DRAKE_DEFORMABLES_PATH = "/drake/visualizer/deformable_geometries"
# Meshcat's default perspective camera: vertical field of view, degrees.
MESHCAT_FOV_Y_DEG = 75.0

TARGET_PLANE_RGBA = Rgba(0.55, 0.85, 1.0, 0.3)
TARGET_PATH_RGBA = Rgba(1.0, 0.5, 0.0, 1.0)
TARGET_PLANE_THICKNESS_M = 0.0005

_TCP_LISTEN = "0A"
# Tag attributes through which a page loads resources.
_RESOURCE_ATTRIBUTES = {"script": ("src",), "link": ("href",), "img": ("src", "srcset"),
                        "iframe": ("src",), "source": ("src", "srcset"), "video": ("src", "poster"),
                        "audio": ("src",), "embed": ("src",), "object": ("data",)}
_REMOTE_URL = re.compile(r"^\s*(https?:)?//", re.IGNORECASE)
# Loads issued from inline code or CSS: fetch("http..."), import("http..."), url(http...).
_EMBEDDED_COMMAND = re.compile(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)")
_INLINE_REMOTE_LOAD = re.compile(
    r"""(?:fetch|import)\s*\(\s*["'](?:https?:)?//[^"']*|url\(\s*["']?(?:https?:)?//[^)"']*""", re.IGNORECASE)


class VisualizationError(ValueError):
    """Bad input to the MeshCat inspection helpers (shapes, options, recording state)."""


class LoopbackBindingError(RuntimeError):
    """The Meshcat server listens on more than the loopback address."""


# --------------------------------------------------------------------------------------
# The server.


def listening_addresses(port: int) -> list[str]:
    """Local addresses of the TCP sockets listening on ``port`` (Linux ``/proc/net``).

    Args:
        port: TCP port.

    Returns:
        Addresses such as ``["127.0.0.1"]`` (``"0.0.0.0"`` / ``"::"`` = all interfaces);
        empty where ``/proc/net/tcp`` is unavailable.
    """
    addresses = []
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) < 4 or fields[3] != _TCP_LISTEN:
                continue
            address_hex, port_hex = fields[1].split(":")
            if int(port_hex, 16) != port or len(address_hex) != width:
                continue
            # The kernel prints each 32-bit word in host (little-endian) byte order.
            raw = b"".join(bytes.fromhex(address_hex[i:i + 8])[::-1] for i in range(0, width, 8))
            addresses.append(str(ipaddress.ip_address(raw)))
    return addresses


def make_meshcat(port: int | None = None, *, max_tries: int = 100) -> Meshcat:
    """A Meshcat server bound to ``127.0.0.1`` only.

    Args:
        port: First port to try (then the next ``max_tries - 1``); ``None`` lets Drake
            pick the first free one from 7000; ``0`` an ephemeral port.
        max_tries: How many consecutive ports to try.

    Returns:
        The Meshcat; ``web_url()`` is ``http://127.0.0.1:<port>``.

    Raises:
        VisualizationError: On a port outside ``0`` / ``1024..65535`` or ``max_tries < 1``.
        RuntimeError: If no port in the range could be opened.
        LoopbackBindingError: If the OS shows the server listening beyond loopback.
    """
    if port is not None and not (isinstance(port, int) and (port == 0 or 1024 <= port <= 65535)):
        raise VisualizationError(f"make_meshcat: port expected None, 0 or 1024..65535, got {port!r}")
    if not (isinstance(max_tries, int) and max_tries >= 1):
        raise VisualizationError(f"make_meshcat: max_tries expected an int >= 1, got {max_tries!r}")
    candidates = [port] if port in (None, 0) else list(range(port, min(port + max_tries, 65536)))
    error = None
    for candidate in candidates:
        params = MeshcatParams()
        params.host = LOOPBACK_HOST
        params.port = candidate
        try:
            meshcat = Meshcat(params)
        except RuntimeError as failure:  # port in use
            error = failure
            continue
        bound = listening_addresses(meshcat.port())
        if any(address != LOOPBACK_HOST for address in bound):
            raise LoopbackBindingError(f"Meshcat on port {meshcat.port()}: expected to listen on "
                                       f"{LOOPBACK_HOST} only, got {bound}")
        LOGGER.info("MeshCat listening at %s", meshcat.web_url())
        return meshcat
    raise RuntimeError(f"make_meshcat: no free port in {candidates[0]}..{candidates[-1]} ({error})")


# --------------------------------------------------------------------------------------
# Camera and guides.


def frame_camera_on_points(meshcat: Meshcat, points_W: np.ndarray, *, view_direction_W: np.ndarray,
                           margin: float = 1.15) -> tuple[np.ndarray, np.ndarray]:
    """Points the default camera at the points' bounding-box centre, all of them in view.

    Args:
        meshcat: The Meshcat.
        points_W: (N, 3) points to frame, world, metres (N >= 1).
        view_direction_W: (3,) direction from the target to the camera.
        margin: Distance factor over the tightest fit of the bounding sphere.

    Returns:
        ``(camera_W, target_W)``, both (3,), metres.

    Raises:
        VisualizationError: On an empty or malformed cloud or a zero view direction.
    """
    points_W = validate_cloud("points_W", points_W).astype(float)
    if points_W.shape[0] == 0:
        raise VisualizationError("frame_camera_on_points: expected at least one point, got none")
    direction = np.asarray(view_direction_W, float)
    if direction.shape != (3,) or not np.all(np.isfinite(direction)) or np.linalg.norm(direction) < 1e-9:
        raise VisualizationError(f"frame_camera_on_points: view_direction_W expected a finite non-zero (3,), "
                                 f"got {direction.tolist()}")
    low, high = points_W.min(axis=0), points_W.max(axis=0)
    target_W = 0.5 * (low + high)
    radius = max(0.5 * float(np.linalg.norm(high - low)), 0.01)
    distance = margin * radius / math.sin(math.radians(0.5 * MESHCAT_FOV_Y_DEG))
    camera_W = target_W + distance * direction / np.linalg.norm(direction)
    meshcat.SetCameraPose(camera_W, target_W)
    return camera_W, target_W


def tissue_view_direction(layout) -> np.ndarray:
    """A three-quarter view of the retraction: along the hinge, from the free side, above.

    The flap turns about the hinge line (tissue x), so looking mostly along it shows the
    arc in profile; the side and height components keep the kidney and plane in view.

    Args:
        layout: The :class:`defgoal_sys.tasks.retraction.RetractionLayout`.

    Returns:
        (3,) unit vector from the tissue toward the camera, world frame.
    """
    hinge = np.asarray(layout.hinge_axis_W, float)
    free_side = -np.asarray(layout.plane_normal_W, float)
    direction = 0.55 * hinge + 0.65 * free_side + 0.75 * np.array([0.0, 0.0, 1.0])
    return direction / np.linalg.norm(direction)


def draw_target_plane(meshcat: Meshcat, layout, *, extent_points_W: np.ndarray,
                      rgba: Rgba = TARGET_PLANE_RGBA) -> None:
    """Draws the target plane as a thin translucent box over the points' extent.

    The plane is vertical (the kidney's long-axis plane, or the hand task's clearance
    plane); the box spans the
    points' extent along that axis (plus a 2 cm margin) and rises from the base
    (``z = 0``) to 2 cm above their highest point.

    Args:
        meshcat: The Meshcat.
        layout: The task layout (``plane_point_W``, ``plane_normal_W``).
        extent_points_W: (N, 3) points whose extent sizes the box (N >= 1).
        rgba: Colour and opacity.
    """
    points_W = validate_cloud("extent_points_W", extent_points_W).astype(float)
    if points_W.shape[0] == 0:
        raise VisualizationError("draw_target_plane: expected at least one extent point, got none")
    # Box frame: x along the plane (horizontal), y along its normal, z up.
    normal = np.asarray(layout.plane_normal_W, float)
    x_K = np.cross([0.0, 0.0, 1.0], normal)
    x_K /= np.linalg.norm(x_K)
    R_WK = RotationMatrix(np.column_stack([x_K, np.cross([0.0, 0.0, 1.0], x_K), [0.0, 0.0, 1.0]]))
    along = (points_W - layout.plane_point_W) @ x_K
    low, high = float(along.min()) - 0.02, float(along.max()) + 0.02
    height = float(points_W[:, 2].max()) + 0.02
    centre_W = np.asarray(layout.plane_point_W, float) + 0.5 * (low + high) * x_K
    centre_W[2] = 0.5 * height
    meshcat.SetObject(TARGET_PLANE_PATH, Box(high - low, TARGET_PLANE_THICKNESS_M, height), rgba)
    meshcat.SetTransform(TARGET_PLANE_PATH, RigidTransform(R_WK, centre_W))


def draw_target_path(meshcat: Meshcat, path_W: np.ndarray, *, rgba: Rgba = TARGET_PATH_RGBA,
                     line_width: float = 3.0, meshcat_path: str = TARGET_PATH_PATH) -> None:
    """Draws the demonstrator's tool-tip waypoints as a polyline.

    Args:
        meshcat: The Meshcat.
        path_W: (K, 3) waypoints, world, metres (K >= 2).
        rgba: Line colour.
        line_width: Width in pixels (where WebGL honours it).
        meshcat_path: Where to draw it (one path per arm for several arms).
    """
    path_W = validate_cloud("target_path_W", path_W).astype(float)
    if path_W.shape[0] < 2:
        raise VisualizationError(f"draw_target_path: expected at least 2 waypoints, got {path_W.shape[0]}")
    meshcat.SetLine(meshcat_path, path_W.T, line_width, rgba)


# --------------------------------------------------------------------------------------
# Recording.


@dataclasses.dataclass(frozen=True)
class RecordingOptions:
    """How an episode is recorded.

    Attributes:
        frames_per_second: Animation frame rate (rigid transforms are keyed per frame).
        frame_period_s: Seconds between recorded tissue (and cloud) frames.
        max_cloud_points: Points kept per recorded cloud frame (evenly strided), which
            bounds the file size; the live view shows every point.
    """

    frames_per_second: float = 30.0
    frame_period_s: float = 0.1
    max_cloud_points: int = 512

    def __post_init__(self) -> None:
        if not (isinstance(self.max_cloud_points, int) and self.max_cloud_points >= 1):
            raise VisualizationError(f"RecordingOptions.max_cloud_points: expected an int >= 1, "
                                     f"got {self.max_cloud_points!r}")
        for name in ("frames_per_second", "frame_period_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise VisualizationError(f"RecordingOptions.{name}: expected a finite number > 0, got {value!r}")
        if self.frame_period_s * self.frames_per_second < 1.0 - 1e-9:
            raise VisualizationError(
                f"RecordingOptions: expected frame_period_s ({self.frame_period_s}) to span at least one "
                f"animation frame (1 / frames_per_second = {1.0 / self.frames_per_second:.4g} s)")


class FrameSequence:
    """Shapes shown one at a time in a recording (frame ``k`` from its time to the next's).

    Each frame is a Meshcat object at ``<root>/frame_<k>`` with ``visible`` keyed in the
    animation: false at frame 0 (unless it is the first), true at its own time, false from
    the next frame's time. A frame that falls on the same animation frame as the previous
    one replaces it.
    """

    def __init__(self, meshcat: Meshcat, *, root: str, frames_per_second: float, max_cloud_points: int) -> None:
        """Creates an empty sequence.

        Args:
            meshcat: The recording Meshcat.
            root: Meshcat path of the sequence.
            frames_per_second: The animation's frame rate.
            max_cloud_points: Points kept per cloud frame.
        """
        self._meshcat = meshcat
        self._root = root
        self._fps = float(frames_per_second)
        self._max_cloud_points = int(max_cloud_points)
        self._times_s: list[float] = []
        self._animation_frames: list[int] = []
        self.closed = False

    @property
    def root(self) -> str:
        """The sequence's Meshcat path."""
        return self._root

    @property
    def num_frames(self) -> int:
        """Recorded frames so far."""
        return len(self._times_s)

    @property
    def times_s(self) -> list[float]:
        """Episode time of each frame, seconds."""
        return list(self._times_s)

    def frame_path(self, index: int) -> str:
        """Meshcat path of frame ``index``."""
        return f"{self._root}/frame_{index}"

    def _next_slot(self, time_s: float) -> int | None:
        """Index for a frame at ``time_s`` (keying its visibility); ``None`` when closed."""
        if self.closed:
            return None
        if not math.isfinite(time_s) or time_s < 0:
            raise VisualizationError(f"FrameSequence {self._root}: time expected finite >= 0, got {time_s}")
        frame = int(round(time_s * self._fps))
        if self._animation_frames and frame <= self._animation_frames[-1]:
            self._times_s[-1] = time_s
            return len(self._times_s) - 1
        index = len(self._times_s)
        animation = self._meshcat.get_mutable_recording()
        if frame > 0:
            animation.SetProperty(0, self.frame_path(index), "visible", False)
        if index > 0:
            animation.SetProperty(frame, self.frame_path(index - 1), "visible", False)
        animation.SetProperty(frame, self.frame_path(index), "visible", True)
        self._times_s.append(time_s)
        self._animation_frames.append(frame)
        return index

    def add_mesh(self, time_s: float, vertices_W: np.ndarray, triangles: np.ndarray, *,
                 rgba: Rgba) -> int | None:
        """Adds a triangle mesh frame.

        Args:
            time_s: Episode time, seconds.
            vertices_W: (V, 3) vertices, world, metres.
            triangles: (F, 3) int32 vertex indices.
            rgba: Surface colour.

        Returns:
            The frame's index (the previous one's when it replaced it), ``None`` once closed.
        """
        index = self._next_slot(time_s)
        if index is not None:
            self._meshcat.SetTriangleMesh(self.frame_path(index), np.asarray(vertices_W, float).T,
                                          np.asarray(triangles, np.int32).T, rgba)
        return index

    def add_cloud(self, time_s: float, points_W: np.ndarray, *, point_size_m: float, rgba: Rgba) -> None:
        """Adds a point-cloud frame (strided down to ``max_cloud_points``).

        Args:
            time_s: Episode time, seconds.
            points_W: (N, 3) float32 points, world, metres.
            point_size_m: Point size, metres.
            rgba: Colour.
        """
        index = self._next_slot(time_s)
        if index is not None:
            points_W = np.asarray(points_W, np.float32)
            stride = max(1, math.ceil(points_W.shape[0] / self._max_cloud_points))
            self._meshcat.SetObject(self.frame_path(index), point_cloud(points_W[::stride]), point_size_m, rgba)


@dataclasses.dataclass(frozen=True)
class RecordingSummary:
    """What :meth:`EpisodeRecording.finish` wrote.

    Attributes:
        path: The HTML file.
        size_bytes: Its size.
        frames: Recorded frames per sequence (``{"tissue": 29, "object_cloud": 29}``).
        duration_s: Episode time of the last tissue frame, seconds.
    """

    path: Path
    size_bytes: int
    frames: dict[str, int]
    duration_s: float


_ACTIVE_RECORDINGS: dict[int, "EpisodeRecording"] = {}

# Appended to the recording's page: ``episode.html#t=1.5`` opens the replay paused at
# 1.5 s of episode time, ``#t=end`` at its last frame; without a ``t`` it autoplays.
# The page applies its embedded commands asynchronously, so this waits until the
# animation has been loaded before seeking (``viewer`` is the page's MeshCat viewer).
SEEK_SCRIPT = """
<script id="defgoal-seek">
(function () {
  const match = /[#&]t=([0-9]+(?:\\.[0-9]*)?|end)/.exec(window.location.hash);
  if (!match) { return; }
  function seekWhenLoaded() {
    const animator = viewer.animator;
    if (!(animator.duration > 0)) { requestAnimationFrame(seekWhenLoaded); return; }
    const time = match[1] === "end" ? animator.duration : Math.min(parseFloat(match[1]), animator.duration);
    animator.pause();
    animator.seek(time);
    animator.display_progress(time);
    document.body.dataset.seekedTo = String(time);
  }
  requestAnimationFrame(seekWhenLoaded);
})();
</script>
"""


class EpisodeRecording:
    """An episode being recorded into a Meshcat animation (see the module docstring).

    Created by :func:`start_episode_recording`; diagrams built on the same Meshcat while it
    is active add a :class:`TissueRecorder` and record the overlay's tissue cloud.
    """

    def __init__(self, meshcat: Meshcat, options: RecordingOptions) -> None:
        """Args: meshcat: The Meshcat (recording already started). options: Options."""
        self.meshcat = meshcat
        self.options = options
        self.deformables_path = DRAKE_DEFORMABLES_PATH
        self._sequences: dict[str, FrameSequence] = {}
        self.closed = False

    @property
    def sequences(self) -> dict[str, FrameSequence]:
        """Sequences by name (``tissue``, ``object_cloud``)."""
        return dict(self._sequences)

    def add_sequence(self, name: str, *, replaces_path: str | None = None) -> FrameSequence:
        """A new frame sequence under ``/recording/<name>``.

        Args:
            name: Sequence name (a single path element).
            replaces_path: Live path hidden during the replay (the object the sequence
                stands in for), or ``None``.

        Returns:
            The sequence.

        Raises:
            VisualizationError: If the name is taken, malformed, or the recording is closed.
        """
        if self.closed:
            raise VisualizationError(f"EpisodeRecording: cannot add sequence {name!r}, the recording is finished")
        if not re.fullmatch(r"[A-Za-z0-9_]+", name or "") or name in self._sequences:
            raise VisualizationError(f"EpisodeRecording: sequence name expected a new [A-Za-z0-9_]+ name, "
                                     f"got {name!r} (existing: {sorted(self._sequences)})")
        if replaces_path is not None:
            self.meshcat.get_mutable_recording().SetProperty(0, replaces_path, "visible", False)
        sequence = FrameSequence(self.meshcat, root=f"{RECORDING_ROOT}/{name}",
                                 frames_per_second=self.options.frames_per_second,
                                 max_cloud_points=self.options.max_cloud_points)
        self._sequences[name] = sequence
        return sequence

    def finish(self, html_path: str | os.PathLike) -> RecordingSummary:
        """Stops recording, publishes the animation and writes the self-contained HTML.

        Args:
            html_path: Output file (parent directories are created).

        Returns:
            The summary.

        Raises:
            VisualizationError: If no tissue frame was recorded (the diagram was built
                before :func:`start_episode_recording`) or already finished.
            RuntimeError: If the HTML would load anything from the network.
        """
        tissue = self._sequences.get("tissue")
        if self.closed:
            raise VisualizationError("EpisodeRecording.finish: expected an active recording, got a finished one")
        if tissue is None or tissue.num_frames == 0:
            raise VisualizationError("EpisodeRecording.finish: expected tissue frames, got none (build the "
                                     "diagram after start_episode_recording and simulate it)")
        meshcat = self.meshcat
        meshcat.StopRecording()
        animation = meshcat.get_mutable_recording()
        animation.set_autoplay(True)
        animation.set_loop_mode(MeshcatAnimation.LoopMode.kLoopOnce)
        animation.set_clamp_when_finished(True)
        meshcat.PublishRecording()
        page = meshcat.StaticHtml()
        if "</body>" not in page:
            raise VisualizationError("EpisodeRecording.finish: the Meshcat page has no </body> to add the seek script to")
        head, _, tail = page.rpartition("</body>")
        page = head + SEEK_SCRIPT + "</body>" + tail
        remote = external_resource_urls(page)
        if remote:
            raise RuntimeError(f"recording HTML: expected no network resources, got {remote[:5]}")
        path = write_text_atomic(Path(html_path), page)
        for sequence in self._sequences.values():
            sequence.closed = True
        self.closed = True
        _ACTIVE_RECORDINGS.pop(id(meshcat), None)
        summary = RecordingSummary(path=path, size_bytes=path.stat().st_size,
                                   frames={name: s.num_frames for name, s in self._sequences.items()},
                                   duration_s=tissue.times_s[-1])
        LOGGER.info("recording: %s (%.2f MB, %s frames)", path, summary.size_bytes / 1e6, summary.frames)
        return summary


def start_episode_recording(meshcat: Meshcat, options: RecordingOptions | None = None) -> EpisodeRecording:
    """Starts recording the next episode built on ``meshcat`` (call before building it).

    Clears any earlier recording and ``/recording`` objects, starts Drake's recording
    (live updates stay on), hides ``/recording`` in the live view and shows it in the replay.

    Args:
        meshcat: The Meshcat.
        options: Frame rate and tissue frame period (default :class:`RecordingOptions`).

    Returns:
        The active recording.

    Raises:
        VisualizationError: If a recording is already active on this Meshcat.
    """
    if id(meshcat) in _ACTIVE_RECORDINGS:
        raise VisualizationError("start_episode_recording: expected no active recording on this Meshcat, "
                                 "got one (finish it first)")
    options = options or RecordingOptions()
    meshcat.DeleteRecording()
    meshcat.Delete(RECORDING_ROOT)
    meshcat.StartRecording(options.frames_per_second, True)
    meshcat.SetProperty(RECORDING_ROOT, "visible", False)
    meshcat.get_mutable_recording().SetProperty(0, RECORDING_ROOT, "visible", True)
    recording = EpisodeRecording(meshcat, options)
    _ACTIVE_RECORDINGS[id(meshcat)] = recording
    return recording


def active_recording(meshcat: Meshcat) -> EpisodeRecording | None:
    """The recording :func:`start_episode_recording` started on ``meshcat``, if any."""
    recording = _ACTIVE_RECORDINGS.get(id(meshcat))
    return recording if recording is not None and recording.meshcat is meshcat else None


class _ResourceFinder(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        wanted = _RESOURCE_ATTRIBUTES.get(tag, ())
        for name, value in attrs:
            if name in wanted and value and _REMOTE_URL.match(value):
                self.urls.append(value)


def external_resource_urls(page: str) -> list[str]:
    """Network URLs a page would load: tag attributes (script src, link href, img src, ...)
    and inline ``fetch(...)`` / ``import(...)`` / CSS ``url(...)`` calls.

    Args:
        page: HTML text.

    Returns:
        The remote URLs found (empty for a self-contained page). ``data:`` URLs are local.
    """
    finder = _ResourceFinder()
    finder.feed(page)
    finder.close()
    return finder.urls + _INLINE_REMOTE_LOAD.findall(page)


def embedded_commands(page: str) -> list[bytes]:
    """The msgpack-encoded Meshcat commands a static HTML page carries, in page order.

    ``Meshcat.StaticHtml()`` embeds every scene-tree command (``set_object``,
    ``set_transform``, ``set_property``, ``set_animation``) as a base64 ``data:`` URL.

    Args:
        page: The HTML text.

    Returns:
        One ``bytes`` per command.
    """
    return [base64.b64decode(chunk) for chunk in _EMBEDDED_COMMAND.findall(page)]


def write_text_atomic(path: Path, text: str) -> Path:
    """Writes ``text`` to ``path`` through a temporary file in the same directory."""
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------------------
# Diagram wiring.


def draw_guides_and_frame_camera(meshcat: Meshcat, layout, *,
                                 target_path_W: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Draws the target plane (and path), hides the axes triad, frames the camera.

    Args:
        meshcat: The Meshcat.
        layout: The retraction layout.
        target_path_W: Optional (K, 3) demonstrator waypoints (drawn when K >= 2).

    Returns:
        ``(camera_W, target_W)``: (3,) each, metres; the target is the centre of the
        tissue (and path) bounding box.
    """
    vertices_W = layout.tissue_mesh_W.vertices
    paths_W = []
    if target_path_W is not None:
        stacked = np.asarray(target_path_W, float)
        # (A, K, 3): one path per arm (the bimanual wrapping demonstrator).
        for index, path in enumerate(stacked if stacked.ndim == 3 else stacked[None]):
            paths_W.append(validate_cloud(f"target_path_W[{index}]" if stacked.ndim == 3 else "target_path_W",
                                          path).astype(float))
    paths_W = [path for path in paths_W if path.shape[0] >= 2]
    framed = np.concatenate([vertices_W, *paths_W], axis=0)
    meshcat.Delete(GUIDES_ROOT)
    has_plane = getattr(layout, "plane_point_W", None) is not None
    if has_plane:
        draw_target_plane(meshcat, layout, extent_points_W=framed)
    for index, path in enumerate(paths_W):
        draw_target_path(meshcat, path, meshcat_path=TARGET_PATH_PATH if index == 0 else f"{TARGET_PATH_PATH}_{index}")
    meshcat.SetProperty("/Axes", "visible", False)
    if has_plane:
        direction = tissue_view_direction(layout)
    else:
        # Wrapping: mostly along the cylinder's axis (its cross-section in profile), from above.
        axis = np.asarray(layout.hinge_axis_W, float)
        direction = 0.7 * axis + 0.35 * np.cross([0.0, 0.0, 1.0], axis) + 0.6 * np.array([0.0, 0.0, 1.0])
        direction /= np.linalg.norm(direction)
    return frame_camera_on_points(meshcat, framed, view_direction_W=direction)


@dataclasses.dataclass
class MeshcatInspection:
    """What :func:`AddMeshcatInspection` added.

    Attributes:
        overlay: The :class:`MeshcatOverlay`.
        manipulation_point: The :class:`PointOnBody` giving the tool tip's point (the
            jaw-held one), or the Multiplexer of every arm's.
        tissue_recorder: The :class:`TissueRecorder` (only while a recording is active).
        recording: The active recording, if any.
        camera_W: (3,) camera position the view opens with, metres.
        camera_target_W: (3,) the point it looks at (the tissue's centre), metres.
    """

    overlay: MeshcatOverlay
    manipulation_point: object
    tissue_recorder: TissueRecorder | None
    recording: EpisodeRecording | None
    camera_W: np.ndarray
    camera_target_W: np.ndarray


def AddMeshcatInspection(builder, meshcat: Meshcat, station, *, tissue_rgba: Rgba,
                         goal_cloud_port=None, target_path_W: np.ndarray | None = None,
                         style: OverlayStyle | None = None) -> MeshcatInspection:
    """Adds the overlays, guides and (while recording) the tissue recorder to a task diagram.

    Args:
        builder: The task's DiagramBuilder.
        meshcat: The Meshcat (MeshcatVisualizer draws the plant in it separately).
        station: The :class:`defgoal_sys.station.Station` in ``builder``.
        tissue_rgba: Colour of the recorded tissue surface.
        goal_cloud_port: Optional output port of the goal cloud ((K, 3) world metres),
            drawn green.
        target_path_W: Optional (K, 3) demonstrator waypoints, or (A, K, 3) one path per
            arm, to draw (fewer than 2 waypoints are not drawn).
        style: Overlay style.

    Returns:
        The added systems and the camera pose.
    """
    plant, layout = station.plant, station.layout
    extractor, tissue = station.cloud_extractor, station.tissue
    recording = active_recording(meshcat)
    if recording is not None and recording.sequences:
        raise VisualizationError("AddMeshcatInspection: a recording covers one episode, but this one already "
                                 f"holds {sorted(recording.sequences)}; finish it before building another diagram")
    with_goal = goal_cloud_port is not None
    style = style or OverlayStyle()
    meshcat.Delete(style.prefix)  # a previous episode's overlays (e.g. its goal cloud)
    # Several arms (wrapping): one manipulation point per arm, following its jaw.
    robots = [arm.robot for arm in station.arms]
    overlay_arguments = {"num_grasp_points": len(robots)} if len(robots) > 1 else {}
    overlay = builder.AddNamedSystem("meshcat_overlay", MeshcatOverlay(
        meshcat, with_goal=with_goal, style=style, recording=recording, **overlay_arguments))
    builder.Connect(extractor.GetOutputPort("object_cloud_W"), overlay.GetInputPort("object_cloud_W"))
    builder.Connect(extractor.GetOutputPort("context_cloud_W"), overlay.GetInputPort("context_cloud_W"))
    if with_goal:
        builder.Connect(goal_cloud_port, overlay.GetInputPort("goal_cloud_W"))
    if len(robots) > 1:
        point = builder.AddNamedSystem("manipulation_points", Multiplexer([3] * len(robots)))
        for index, arm_robot in enumerate(robots):
            tip = arm_robot.tool_tip_frame
            arm_point = builder.AddNamedSystem(f"manipulation_point_{index}", PointOnBody(
                body_index=tip.body().index(), p_B=tip.GetFixedPoseInBodyFrame().translation()))
            builder.Connect(plant.get_body_poses_output_port(), arm_point.get_input_port())
            builder.Connect(arm_point.get_output_port(), point.get_input_port(index))
    else:
        tip = robots[0].tool_tip_frame
        point = builder.AddNamedSystem("manipulation_point", PointOnBody(
            body_index=tip.body().index(), p_B=tip.GetFixedPoseInBodyFrame().translation()))
        builder.Connect(plant.get_body_poses_output_port(), point.get_input_port())
    builder.Connect(point.get_output_port(), overlay.GetInputPort("p_grasp_W"))
    recorder = None
    if recording is not None:
        recorder = builder.AddNamedSystem("tissue_recorder", TissueRecorder(
            recording, geometry_id=tissue.geometry_id, triangles=layout.tissue_mesh_W.boundary_triangles(),
            num_vertices=layout.tissue_mesh_W.num_vertices, period_s=recording.options.frame_period_s,
            rgba=tissue_rgba))
        builder.Connect(plant.get_deformable_body_configuration_output_port(), recorder.get_input_port())
    camera_W, target_W = draw_guides_and_frame_camera(meshcat, layout, target_path_W=target_path_W)
    return MeshcatInspection(overlay=overlay, manipulation_point=point, tissue_recorder=recorder,
                             recording=recording, camera_W=camera_W, camera_target_W=target_W)
