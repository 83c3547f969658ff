"""MeshCat overlays for an episode: clouds, the manipulation point, and tissue recording.

Three systems live here:

* :class:`MeshcatOverlay` draws the current object (tissue) cloud, the context (kidney)
  cloud, the optional goal cloud (green, as in the paper's figures) and the manipulation
  point(s) in a :class:`pydrake.geometry.Meshcat`, at a fixed publish period.
* :class:`PointOnBody` turns the plant's body poses into the world position of a point
  fixed to a body (the jaw-held manipulation point).
* :class:`TissueRecorder` samples the deformable tissue's surface into an
  :class:`defgoal_sys.visualization.EpisodeRecording`, so the offline HTML replays the
  deformation (Drake's own recordings animate rigid transforms only).

All clouds are ``(N, 3)`` arrays in the world frame, metres.
"""

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryConfigurationVector, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem


class OverlayInputError(ValueError):
    """An overlay input (cloud, point, style) has the wrong shape, type or values."""


def _check_rgba(name: str, rgba: tuple[float, ...]) -> None:
    values = np.asarray(rgba, float)
    if values.shape != (4,) or not np.all(np.isfinite(values)) or np.any(values < 0) or np.any(values > 1):
        raise OverlayInputError(f"{name}: expected 4 values (r, g, b, a) in [0, 1], got {rgba!r}")


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
        raise OverlayInputError(f"{name}: expected a finite number > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class OverlayStyle:
    """How :class:`MeshcatOverlay` draws (colours are ``(r, g, b, a)`` in [0, 1]).

    Attributes:
        prefix: Meshcat path under which every overlay object lives.
        publish_period_s: Seconds between redraws (10 Hz by default).
        object_rgba: Current tissue cloud (blue).
        context_rgba: Context (kidney) cloud (magenta).
        goal_rgba: Predicted goal cloud (green, as in the paper's figures).
        grasp_rgba: Manipulation point sphere (yellow).
        cloud_point_size_m: Point size of the object and context clouds, metres.
        goal_point_size_m: Point size of the goal cloud, metres.
        grasp_radius_m: Radius of the manipulation point sphere, metres.
    """

    prefix: str = "/overlay"
    publish_period_s: float = 0.1
    object_rgba: tuple[float, float, float, float] = (0.15, 0.45, 1.0, 1.0)
    context_rgba: tuple[float, float, float, float] = (0.85, 0.25, 0.85, 1.0)
    goal_rgba: tuple[float, float, float, float] = (0.1, 0.85, 0.15, 1.0)
    grasp_rgba: tuple[float, float, float, float] = (1.0, 0.85, 0.0, 1.0)
    cloud_point_size_m: float = 0.001
    goal_point_size_m: float = 0.002
    grasp_radius_m: float = 0.004

    def __post_init__(self) -> None:
        if not (isinstance(self.prefix, str) and self.prefix.startswith("/") and len(self.prefix) > 1
                and not self.prefix.endswith("/")):
            raise OverlayInputError(f"OverlayStyle.prefix: expected an absolute path like '/overlay', "
                                    f"got {self.prefix!r}")
        for name in ("publish_period_s", "cloud_point_size_m", "goal_point_size_m", "grasp_radius_m"):
            _check_positive(f"OverlayStyle.{name}", getattr(self, name))
        for name in ("object_rgba", "context_rgba", "goal_rgba", "grasp_rgba"):
            _check_rgba(f"OverlayStyle.{name}", getattr(self, name))

    def path(self, name: str) -> str:
        """The Meshcat path of one overlay object, e.g. ``/overlay/goal_cloud``."""
        return f"{self.prefix}/{name}"


def validate_cloud(name: str, value) -> np.ndarray:
    """Checks a cloud read from a port and returns it as ``(N, 3)`` float32.

    Args:
        name: Port name (for the message).
        value: The port value, expected ``(N, 3)`` real numbers, finite (N may be 0).

    Returns:
        (N, 3) float32 copy.

    Raises:
        OverlayInputError: On another shape, a non-numeric dtype or non-finite values.
    """
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != 3:
        raise OverlayInputError(f"{name}: expected an (N, 3) cloud, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise OverlayInputError(f"{name}: expected a real-valued cloud, got dtype {array.dtype}")
    if not np.all(np.isfinite(array)):
        raise OverlayInputError(f"{name}: expected finite coordinates, got {int(np.sum(~np.isfinite(array)))} "
                                f"non-finite values")
    return np.array(array, np.float32, copy=True)


def point_cloud(points_W: np.ndarray) -> PointCloud:
    """A Drake :class:`PointCloud` holding ``points_W`` (N, 3), metres."""
    cloud = PointCloud(points_W.shape[0])
    if points_W.shape[0]:
        cloud.mutable_xyzs()[:] = points_W.T
    return cloud


class MeshcatOverlay(LeafSystem):
    """Draws the episode's clouds and manipulation point(s) in Meshcat.

    .. pydrake_system::

        name: MeshcatOverlay
        input_ports:
        - object_cloud_W
        - context_cloud_W
        - goal_cloud_W (only with ``with_goal=True``)
        - p_grasp_W

    Cloud ports hold ``(N, 3)`` arrays (world, m); ``p_grasp_W`` is a ``(3 * K,)`` vector of
    K manipulation points. The overlay publishes at initialization, every
    ``style.publish_period_s`` and on forced publishes. A cloud is re-sent only when it
    changed. Sphere poses go through ``SetTransform(..., time_in_recording=t)``, so they
    are part of a Meshcat recording. With ``recording`` (an
    :class:`defgoal_sys.visualization.EpisodeRecording`), each publish also adds the object
    cloud as one recording frame, so the offline replay shows the cloud of its time.
    """

    def __init__(self, meshcat: Meshcat, *, with_goal: bool = False, num_grasp_points: int = 1,
                 style: OverlayStyle | None = None, recording=None) -> None:
        """Declares the ports and the publish events.

        Args:
            meshcat: Where to draw.
            with_goal: Declare the ``goal_cloud_W`` input.
            num_grasp_points: K, the number of manipulation points on ``p_grasp_W``.
            style: Colours, sizes, prefix, period (default :class:`OverlayStyle`).
            recording: Optional episode recording to add object-cloud frames to.
        """
        super().__init__()
        if not isinstance(num_grasp_points, int) or num_grasp_points < 1:
            raise OverlayInputError(f"MeshcatOverlay: num_grasp_points expected an int >= 1, "
                                    f"got {num_grasp_points!r}")
        self._meshcat = meshcat
        self._style = style or OverlayStyle()
        self._with_goal = bool(with_goal)
        self._num_grasp_points = num_grasp_points
        self._last_sent: dict[str, bytes] = {}
        self._object_sequence = None if recording is None else recording.add_sequence(
            "object_cloud", replaces_path=self._style.path("object_cloud"))
        empty = AbstractValue.Make(np.zeros((0, 3), np.float32))
        self._cloud_ports = {
            "object_cloud": self.DeclareAbstractInputPort("object_cloud_W", empty.Clone()),
            "context_cloud": self.DeclareAbstractInputPort("context_cloud_W", empty.Clone()),
        }
        if self._with_goal:
            self._cloud_ports["goal_cloud"] = self.DeclareAbstractInputPort("goal_cloud_W", empty.Clone())
        self._grasp_port = self.DeclareVectorInputPort("p_grasp_W", 3 * num_grasp_points)
        self.DeclareInitializationPublishEvent(self.Draw)
        self.DeclarePeriodicPublishEvent(self._style.publish_period_s, self._style.publish_period_s, self.Draw)
        self.DeclareForcedPublishEvent(self.Draw)
        for index in range(num_grasp_points):
            meshcat.SetObject(self._grasp_path(index), Sphere(self._style.grasp_radius_m),
                              Rgba(*self._style.grasp_rgba))

    @property
    def style(self) -> OverlayStyle:
        """The drawing style."""
        return self._style

    def _grasp_path(self, index: int) -> str:
        return self._style.path(f"manipulation_point/{index}")

    def _cloud_style(self, name: str) -> tuple[float, Rgba]:
        style = self._style
        if name == "goal_cloud":
            return style.goal_point_size_m, Rgba(*style.goal_rgba)
        rgba = style.object_rgba if name == "object_cloud" else style.context_rgba
        return style.cloud_point_size_m, Rgba(*rgba)

    def _send_cloud(self, name: str, points_W: np.ndarray) -> None:
        key = points_W.tobytes()
        if self._last_sent.get(name) == key:
            return
        point_size, rgba = self._cloud_style(name)
        self._meshcat.SetObject(self._style.path(name), point_cloud(points_W), point_size, rgba)
        self._last_sent[name] = key

    def Draw(self, context) -> EventStatus:
        """Sends the clouds (when changed) and the manipulation point poses.

        Raises:
            OverlayInputError: If an input cloud or point is malformed.
        """
        time_s = context.get_time()
        for name, port in self._cloud_ports.items():
            points_W = validate_cloud(port.get_name(), port.Eval(context))
            self._send_cloud(name, points_W)
            if name == "object_cloud" and self._object_sequence is not None:
                size, rgba = self._cloud_style(name)
                self._object_sequence.add_cloud(time_s, points_W, point_size_m=size, rgba=rgba)
        grasp = np.asarray(self._grasp_port.Eval(context), float).reshape(-1, 3)
        if not np.all(np.isfinite(grasp)):
            raise OverlayInputError(f"p_grasp_W: expected finite coordinates, got {grasp.tolist()}")
        for index, p_W in enumerate(grasp):
            self._meshcat.SetTransform(self._grasp_path(index), RigidTransform(p_W), time_s)
        return EventStatus.Succeeded()


class PointOnBody(LeafSystem):
    """World position of a point fixed to a body: ``p_W = X_WB * p_B``.

    .. pydrake_system::

        name: PointOnBody
        input_ports:
        - body_poses
        output_ports:
        - p_W

    ``body_poses`` is the plant's body-poses output; ``p_W`` is a (3,) vector, metres.
    """

    def __init__(self, *, body_index, p_B: np.ndarray) -> None:
        """Declares the ports.

        Args:
            body_index: The body's BodyIndex in the plant.
            p_B: (3,) the point in the body frame, metres.
        """
        super().__init__()
        p_B = np.asarray(p_B, float)
        if p_B.shape != (3,) or not np.all(np.isfinite(p_B)):
            raise OverlayInputError(f"PointOnBody: p_B expected 3 finite values, got {p_B.tolist()}")
        self._body_index = int(body_index)
        self._p_B = p_B.copy()
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorOutputPort("p_W", 3, self.CalcPoint)

    def CalcPoint(self, context, output: BasicVector) -> None:
        """Writes ``X_WB * p_B`` (3,)."""
        X_WB = self.get_input_port(0).Eval(context)[self._body_index]
        output.SetFromVector(X_WB.multiply(self._p_B))


class TissueRecorder(LeafSystem):
    """Adds the deformable tissue's surface to a recording, one frame per period.

    .. pydrake_system::

        name: TissueRecorder
        input_ports:
        - deformable_configuration

    ``deformable_configuration`` is the plant's deformable-body configuration output; the
    recorder reads the ``(3 V,)`` vertex positions of ``geometry_id`` and sends the surface
    triangles (only the vertices they use) as frame ``k`` of the recording's ``tissue``
    sequence at initialization and every ``period_s``.
    """

    def __init__(self, recording, *, geometry_id, triangles: np.ndarray, num_vertices: int,
                 period_s: float, rgba: Rgba) -> None:
        """Declares the input and the publish events.

        Args:
            recording: The :class:`defgoal_sys.visualization.EpisodeRecording` to add to.
            geometry_id: The deformable geometry's id.
            triangles: (F, 3) surface triangles indexing the V mesh vertices.
            num_vertices: V, the mesh's vertex count.
            period_s: Seconds between frames.
            rgba: Surface colour.
        """
        super().__init__()
        _check_positive("TissueRecorder.period_s", period_s)
        triangles = np.asarray(triangles)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.shape[0] == 0 \
                or not np.issubdtype(triangles.dtype, np.integer):
            raise OverlayInputError(f"TissueRecorder: triangles expected a non-empty (F, 3) integer array, "
                                    f"got shape {triangles.shape} dtype {triangles.dtype}")
        if triangles.min() < 0 or triangles.max() >= num_vertices:
            raise OverlayInputError(f"TissueRecorder: triangle indices expected in [0, {num_vertices}), "
                                    f"got [{triangles.min()}, {triangles.max()}]")
        self._used_vertices, compact = np.unique(triangles, return_inverse=True)
        self._triangles = compact.reshape(-1, 3).astype(np.int32)
        self._num_vertices = int(num_vertices)
        self._geometry_id = geometry_id
        self._rgba = rgba
        self._sequence = recording.add_sequence("tissue", replaces_path=recording.deformables_path)
        self._frames_W: list[np.ndarray] = []
        self.DeclareAbstractInputPort("deformable_configuration", AbstractValue.Make(GeometryConfigurationVector()))
        self.DeclareInitializationPublishEvent(self.Record)
        self.DeclarePeriodicPublishEvent(period_s, period_s, self.Record)

    @property
    def num_surface_vertices(self) -> int:
        """Vertices sent per frame."""
        return int(self._used_vertices.shape[0])

    @property
    def surface_vertex_indices(self) -> np.ndarray:
        """(S,) indices of the sent vertices into the tissue mesh's V vertices."""
        return self._used_vertices.copy()

    @property
    def frames_W(self) -> list[np.ndarray]:
        """The recorded surfaces, one (S, 3) float64 array per frame (world, m)."""
        return [frame.copy() for frame in self._frames_W]

    def Record(self, context) -> EventStatus:
        """Adds the current surface as the next frame."""
        flat = np.asarray(self.get_input_port(0).Eval(context).value(self._geometry_id), float)
        if flat.shape != (3 * self._num_vertices,):
            raise OverlayInputError(f"TissueRecorder: expected {3 * self._num_vertices} vertex coordinates, "
                                    f"got {flat.shape}")
        vertices_W = flat.reshape(-1, 3)[self._used_vertices]
        index = self._sequence.add_mesh(context.get_time(), vertices_W, self._triangles, rgba=self._rgba)
        if index is not None:
            del self._frames_W[index:]
            self._frames_W.append(vertices_W)
        return EventStatus.Succeeded()
