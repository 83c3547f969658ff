"""Small generated datasets for tests and benchmarks of the networks (no simulator).

Each generator is a deterministic function of its seed (``numpy.random.Generator``) and
returns dicts keyed by the :mod:`defgoal_sys.constants` batch keys, world frame, metres,
float32, already downsampled to ``num_points`` (FPS of 4x as many surface samples).

* :func:`make_fold_dataset` (DefGoalNet): a box-like tissue layer (10-16 x 7-11 x 2 cm)
  lies at a random place on a table; the context is a blob (sphere cloud, 2 cm radius)
  beside one of its four side faces; the goal is the layer folded up by 90 degrees about
  the bottom edge on the blob's side. The goal is a deterministic function of
  (current, context), and the four-way choice makes the mean goal a poor answer.
* :func:`make_servo_dataset` (DeformerNet): the goal is the current box moved rigidly
  about its manipulation point (translation up to 2 cm per axis, rotation up to pi/8 per
  axis); labels are that translation (m) and rotation.
* :func:`make_grasp_dataset` (dense predictor): the goal is the box with the region
  around one random top corner lifted by 6 cm (Gaussian fall-off, 6 cm radius); the grasp
  point is the current point nearest that corner.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from defgoal_sys.constants import (
    BATCH_CONTEXT,
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_TRANSLATION,
)
from defgoal_sys.nets.processor import downsample_cloud

THICKNESS_M = 0.02
_OVERSAMPLE = 4
LIFT_M = 0.06
LIFT_RADIUS_M = 0.06


def box_surface_points(size_m: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform samples on the surface of an axis-aligned box centred at the origin.

    Args:
        size_m: ``(3,)`` side lengths, metres.
        count: Number of samples.
        rng: Random generator.

    Returns:
        ``(count, 3)`` float64 points, metres.
    """
    half = np.asarray(size_m, dtype=np.float64) / 2.0
    areas = np.array([size_m[1] * size_m[2], size_m[0] * size_m[2], size_m[0] * size_m[1]])
    axis = rng.choice(3, size=count, p=areas / areas.sum())
    points = rng.uniform(-half, half, size=(count, 3))
    sign = rng.choice([-1.0, 1.0], size=count)
    points[np.arange(count), axis] = sign * half[axis]
    return points


def _sphere_points(centre: np.ndarray, radius: float, count: int, rng: np.random.Generator) -> np.ndarray:
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return centre + radius * directions


def _random_box(rng: np.random.Generator, num_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tissue box on the table: ``(cloud (N, 3) float32, size (3,), centre (3,))``."""
    size = np.array([rng.uniform(0.10, 0.16), rng.uniform(0.07, 0.11), THICKNESS_M])
    centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), THICKNESS_M / 2.0])
    surface = box_surface_points(size, _OVERSAMPLE * num_points, rng) + centre
    cloud = downsample_cloud(surface.astype(np.float32), num_points)
    return cloud, size, centre


def fold_goal(cloud: np.ndarray, size: np.ndarray, centre: np.ndarray, side: int) -> np.ndarray:
    """Folds a box cloud up by 90 degrees about the bottom edge of one side face.

    Args:
        cloud: ``(N, 3)`` box points, metres.
        size: ``(3,)`` box size, metres.
        centre: ``(3,)`` box centre, metres.
        side: 0 (+x), 1 (-x), 2 (+y) or 3 (-y).

    Returns:
        ``(N, 3)`` float32 folded points.
    """
    axis_index, sign = (
        (0, 1.0) if side == 0 else (0, -1.0) if side == 1 else (1, 1.0) if side == 2 else (1, -1.0)
    )
    hinge = centre.copy()
    hinge[axis_index] += sign * size[axis_index] / 2.0
    hinge[2] = centre[2] - size[2] / 2.0
    rotation_axis = np.zeros(3)
    rotation_axis[1 - axis_index] = 1.0
    # Rotate so that the box swings up towards the hinge side.
    angle = sign * np.pi / 2.0 if axis_index == 0 else -sign * np.pi / 2.0
    rotation = Rotation.from_rotvec(rotation_axis * angle).as_matrix()
    return ((cloud - hinge) @ rotation.T + hinge).astype(np.float32)


def make_fold_dataset(num_samples: int, num_points: int, seed: int) -> dict[str, np.ndarray]:
    """DefGoalNet samples of the fold task (see the module docstring).

    Args:
        num_samples: ``S``.
        num_points: ``N`` per cloud.
        seed: Generator seed.

    Returns:
        ``BATCH_CURRENT``, ``BATCH_CONTEXT``, ``BATCH_GOAL`` -> ``(S, N, 3)`` float32
        arrays, plus ``"side"`` -> ``(S,)`` int64 fold sides.
    """
    rng = np.random.default_rng(seed)
    current, context, goal, sides = [], [], [], []
    for _ in range(num_samples):
        cloud, size, centre = _random_box(rng, num_points)
        side = int(rng.integers(4))
        blob_centre = centre.copy()
        axis_index, sign = (
            (0, 1.0) if side == 0 else (0, -1.0) if side == 1 else (1, 1.0) if side == 2 else (1, -1.0)
        )
        blob_centre[axis_index] += sign * (size[axis_index] / 2.0 + 0.05)
        blob_centre[2] = 0.03
        sphere = _sphere_points(blob_centre, 0.02, _OVERSAMPLE * num_points, rng)
        blob = downsample_cloud(sphere.astype(np.float32), num_points)
        current.append(cloud)
        context.append(blob)
        goal.append(fold_goal(cloud, size, centre, side))
        sides.append(side)
    return {
        BATCH_CURRENT: np.stack(current),
        BATCH_CONTEXT: np.stack(context),
        BATCH_GOAL: np.stack(goal),
        "side": np.asarray(sides, dtype=np.int64),
    }


def make_servo_dataset(
    num_samples: int, num_points: int, seed: int, num_arms: int = 1
) -> dict[str, np.ndarray]:
    """DeformerNet samples: rigid moves of a box about its manipulation point.

    With two arms both arms get the same rigid motion (the box moves as one body); the
    manipulation points are two random surface points.

    Returns:
        ``BATCH_CURRENT``/``BATCH_GOAL`` ``(S, N, 3)``, ``BATCH_MANIPULATION_POINT``
        ``(S, A, 3)``, ``BATCH_TRANSLATION`` ``(S, A, 3)`` metres and ``BATCH_ROTATION``
        ``(S, A, 3, 3)``, all float32.
    """
    rng = np.random.default_rng(seed)
    keys = (BATCH_CURRENT, BATCH_GOAL, BATCH_MANIPULATION_POINT, BATCH_TRANSLATION, BATCH_ROTATION)
    columns: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    for _ in range(num_samples):
        cloud, _, _ = _random_box(rng, num_points)
        manip = cloud[rng.choice(num_points, size=num_arms, replace=False)].astype(np.float64)
        translation = rng.uniform(-0.02, 0.02, size=3)
        rotation = Rotation.from_euler("xyz", rng.uniform(-np.pi / 8, np.pi / 8, size=3)).as_matrix()
        pivot = manip[0]
        goal = (cloud - pivot) @ rotation.T + pivot + translation
        columns[BATCH_CURRENT].append(cloud)
        columns[BATCH_GOAL].append(goal.astype(np.float32))
        columns[BATCH_MANIPULATION_POINT].append(manip.astype(np.float32))
        columns[BATCH_TRANSLATION].append(np.tile(translation, (num_arms, 1)).astype(np.float32))
        columns[BATCH_ROTATION].append(np.tile(rotation, (num_arms, 1, 1)).astype(np.float32))
    return {key: np.stack(values) for key, values in columns.items()}


def make_grasp_dataset(num_samples: int, num_points: int, seed: int) -> dict[str, np.ndarray]:
    """Dense-predictor samples: one top corner region lifted; grasp = that corner.

    Returns:
        ``BATCH_CURRENT``/``BATCH_GOAL`` ``(S, N, 3)`` and ``BATCH_MANIPULATION_POINT``
        ``(S, 1, 3)``, float32 metres.
    """
    rng = np.random.default_rng(seed)
    current, goal, grasp = [], [], []
    for _ in range(num_samples):
        cloud, size, centre = _random_box(rng, num_points)
        signs = rng.choice([-1.0, 1.0], size=2)
        corner = centre + np.array([signs[0] * size[0] / 2, signs[1] * size[1] / 2, size[2] / 2])
        distance = np.linalg.norm(cloud[:, :2] - corner[:2], axis=1)
        lifted = cloud.astype(np.float64).copy()
        lifted[:, 2] += LIFT_M * np.exp(-((distance / LIFT_RADIUS_M) ** 2))
        nearest = cloud[np.argmin(np.linalg.norm(cloud - corner, axis=1))]
        current.append(cloud)
        goal.append(lifted.astype(np.float32))
        grasp.append(nearest[None].astype(np.float32))
    return {
        BATCH_CURRENT: np.stack(current),
        BATCH_GOAL: np.stack(goal),
        BATCH_MANIPULATION_POINT: np.stack(grasp),
    }
