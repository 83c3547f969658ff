"""Label-segmented partial-view point clouds from world-fixed depth + label cameras."""

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageLabel16I

from defgoal_sys.ops.farthest_point_sample import farthest_point_sample_any_start


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """Intrinsics and world pose of one camera.

    Attributes:
        name: Camera name; port names use it.
        info: Drake's pinhole intrinsics.
        X_WC: Pose of the optical frame C (x right, y down, z forward) in world.
    """

    name: str
    info: CameraInfo
    X_WC: RigidTransform


def backproject_labels(depth: np.ndarray, labels: np.ndarray, camera: CameraModel,
                       wanted_labels: tuple[int, ...]) -> np.ndarray:
    """Back-projects the pixels carrying any of ``wanted_labels`` into world points.

    Args:
        depth: (H, W) float32 depth in metres (inf / 0 / NaN = no return).
        labels: (H, W) int render labels.
        camera: The camera's intrinsics and pose.
        wanted_labels: Labels to keep.

    Returns:
        (K, 3) float32 points in world, metres (K may be 0).
    """
    mask = np.isin(labels, wanted_labels) & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(mask)
    d = depth[v, u].astype(np.float64)
    info = camera.info
    p_C = np.stack([(u - info.center_x()) * d / info.focal_x(),
                    (v - info.center_y()) * d / info.focal_y(),
                    d], axis=1)
    X = camera.X_WC
    p_W = p_C @ X.rotation().matrix().T + X.translation()
    return p_W.astype(np.float32)


def downsample_cloud(points: np.ndarray, max_points: int) -> np.ndarray:
    """Farthest-point downsampling to at most ``max_points`` (deterministic).

    Exact FPS from a start point the kernel picks
    (:func:`~defgoal_sys.ops.farthest_point_sample.farthest_point_sample_any_start`): the
    sensor's subsample needs no particular start, and this is ~10x faster than the
    fixed-start kernel on a rendered cloud (3,640 -> 2,048 points); the points come out in
    FPS selection order.

    Args:
        points: (K, 3) float32.
        max_points: Upper bound on the returned size.

    Returns:
        (min(K, max_points), 3) float32.
    """
    if points.shape[0] <= max_points:
        return points
    return points[farthest_point_sample_any_start(points, max_points)]


class CloudExtractor(LeafSystem):
    """Turns depth + label images into the object (tissue) and context clouds.

    .. pydrake_system::

        name: CloudExtractor
        input_ports:
        - depth_image_<camera>  (one per camera)
        - label_image_<camera>  (one per camera)
        output_ports:
        - object_cloud_W
        - context_cloud_W

    Both outputs are ``(K, 3)`` float32 numpy arrays in world frame, metres, merged over
    all cameras and farthest-point downsampled to ``max_points``. The context cloud holds
    only pixels whose label is a context label, so only the unoccluded part of the
    context object is seen (the render resolves occlusion).
    """

    def __init__(self, cameras: list[CameraModel], *, object_labels: tuple[int, ...],
                 context_labels: tuple[int, ...], max_points: int) -> None:
        """Declares one depth and one label input port per camera and the two outputs.

        Args:
            cameras: The cameras, in port order.
            object_labels: Render labels of the deformable object.
            context_labels: Render labels of the context object(s).
            max_points: Downsampling bound per output cloud.
        """
        super().__init__()
        if not cameras:
            raise ValueError("CloudExtractor: expected at least one camera, got none")
        self._cameras = list(cameras)
        self._object_labels = tuple(object_labels)
        self._context_labels = tuple(context_labels)
        self._max_points = int(max_points)
        self._depth_ports = []
        self._label_ports = []
        for camera in self._cameras:
            self._depth_ports.append(self.DeclareAbstractInputPort(
                f"depth_image_{camera.name}", AbstractValue.Make(ImageDepth32F())))
            self._label_ports.append(self.DeclareAbstractInputPort(
                f"label_image_{camera.name}", AbstractValue.Make(ImageLabel16I())))
        empty = AbstractValue.Make(np.zeros((0, 3), np.float32))
        self.DeclareAbstractOutputPort("object_cloud_W", lambda: empty.Clone(), self.CalcObjectCloud)
        self.DeclareAbstractOutputPort("context_cloud_W", lambda: empty.Clone(), self.CalcContextCloud)

    @property
    def max_points(self) -> int:
        """Upper bound on the output clouds' sizes."""
        return self._max_points

    def _raw(self, context, labels: tuple[int, ...]) -> np.ndarray:
        clouds = []
        for camera, depth_port, label_port in zip(self._cameras, self._depth_ports, self._label_ports):
            depth = np.asarray(depth_port.Eval(context).data)[:, :, 0]
            label = np.asarray(label_port.Eval(context).data)[:, :, 0]
            clouds.append(backproject_labels(depth, label, camera, labels))
        return np.concatenate(clouds, axis=0)

    def RawObjectCloud(self, context) -> np.ndarray:
        """The object cloud before downsampling, ``(K, 3)`` float32, world frame, metres."""
        return self._raw(context, self._object_labels)

    def _extract(self, context, labels: tuple[int, ...]) -> np.ndarray:
        return downsample_cloud(self._raw(context, labels), self._max_points)

    def CalcObjectCloud(self, context, output) -> None:
        """Writes the object cloud (K, 3) float32, world frame, metres."""
        output.set_value(self._extract(context, self._object_labels))

    def CalcContextCloud(self, context, output) -> None:
        """Writes the context cloud (K, 3) float32, world frame, metres."""
        output.set_value(self._extract(context, self._context_labels))
