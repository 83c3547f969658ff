"""Hand-conditioned retraction (paper Sec. V-C): where the hand is decides the goal.

A thin tissue flap lies flat on a base, anchored along one edge; a human (right) hand
rests on the base beyond the flap's free edge, its fingers pointing at the flap. The hand's
partial-view cloud is DefGoalNet's contextual cloud.

Frames (metres): ``W`` world, base top ``z = 0``; ``T`` tissue (x along the anchored edge,
y from the anchored edge ``y_T = -Ly/2`` to the free edge ``y_T = +Ly/2``, bottom on the
base), a yaw about world z plus an offset.

**The rule** (documented, what the demonstrator follows): the surgeon's hand needs the
space in front of its fingertips cleared. Let ``d`` be the hand's pointing direction in
the base plane (wrist -> middle MCP, :func:`defgoal_sys.scene.hand.hand_direction_W`) and
``p_tip`` its middle fingertip. The **clearance plane** has normal ``d`` and passes through
``p_tip + c d`` (``c`` = ``task.hand_scene.clear_depth_m``), pulled back if needed so the anchored
strip lies beyond it by ``task.hand_scene.anchor_margin_m`` (the anchored tissue cannot move).
The tissue is retracted until every tissue point lies beyond that plane (the flap is
turned back over its anchored edge, away from the hand). So the hand's lateral position,
heading and distance all change the goal: which part of the free edge is grasped (the point
farthest behind the plane), and how far the flap is turned (until it clears the plane).

Success percentage = share of tissue points beyond the clearance plane (as in the kidney
retraction, with the plane set by the hand instead of the kidney). A learned episode also
reports the mean nearest-neighbour distance of the final tissue cloud to the demonstrated
goal; it counts as reaching the goal below :data:`GOAL_REACHED_MEAN_NN_M`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from defgoal_sys.scenario import Scenario
from defgoal_sys.scene.hand import (
    HandPose,
    HandShape,
    MakeHandRestingPose,
    hand_direction_W,
    hand_keypoints_W,
    sample_hand_shape,
)
from defgoal_sys.scene.mesh_io import TetMesh
from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh

# A learned episode reaches the demonstrated goal when the final tissue cloud's mean
# nearest-neighbour distance to it is below this (metres).
GOAL_REACHED_MEAN_NN_M = 0.006
_SEED_TAG = 20240905


@dataclasses.dataclass(frozen=True)
class HandRetractionParams:
    """The sampled configuration of one hand-conditioned retraction scene.

    Attributes:
        seed: The episode seed.
        tissue_size_m: Tissue layer (Lx, Ly, Lz), metres.
        tissue_yaw_rad: Tissue yaw about world z.
        tissue_xy_m: Tissue centre in the base plane.
        hand_shape: The hand's sizes.
        hand_pose: Its articulation (curl, spread, thumb abduction).
        hand_lateral_m: Fingertip position along the free edge (tissue x), from its middle.
        hand_gap_m: Fingertip distance beyond the free edge.
        hand_yaw_rad: Hand heading relative to pointing straight at the anchored edge.
    """

    seed: int
    tissue_size_m: tuple[float, float, float]
    tissue_yaw_rad: float
    tissue_xy_m: tuple[float, float]
    hand_shape: HandShape
    hand_pose: HandPose
    hand_lateral_m: float
    hand_gap_m: float
    hand_yaw_rad: float

    def to_dict(self) -> dict:
        """JSON-serialisable form (for datasets and episode results)."""
        out = dataclasses.asdict(self)
        out["hand_shape"] = dataclasses.asdict(self.hand_shape)
        out["hand_pose"] = dataclasses.asdict(self.hand_pose)
        return out


def sample_hand_retraction_params(scenario: Scenario, seed: int) -> HandRetractionParams:
    """Draws one scene from the scenario's ``hand_scene`` and ``tissue`` distributions.

    Args:
        scenario: The hand-retraction scenario.
        seed: Episode seed; the same seed gives the same scene.

    Returns:
        The parameters.
    """
    rng = np.random.default_rng([int(seed), _SEED_TAG])
    h = scenario.task.hand_scene
    t = scenario.tissue
    length = h.tissue_length_m.sample(rng)
    size = (length, t.width_m.sample(rng), t.thickness_m.sample(rng))
    pose = HandPose(curl=h.curl.sample(rng), spread=h.spread.sample(rng),
                    thumb_abduction=h.thumb_abduction.sample(rng))
    return HandRetractionParams(
        seed=int(seed), tissue_size_m=size, tissue_yaw_rad=math.radians(t.yaw_deg.sample(rng)),
        tissue_xy_m=(h.offset_x_m.sample(rng), h.offset_y_m.sample(rng)),
        hand_shape=sample_hand_shape(rng), hand_pose=pose,
        hand_lateral_m=length * h.lateral_fraction.sample(rng), hand_gap_m=h.gap_m.sample(rng),
        hand_yaw_rad=math.radians(h.yaw_deg.sample(rng)))


@dataclasses.dataclass(frozen=True)
class HandRetractionLayout:
    """Poses and meshes derived from :class:`HandRetractionParams`.

    Has the attributes the retraction diagram and demonstrator read (tissue mesh, plane,
    hinge, anchor), with the clearance plane as the target plane.

    Attributes:
        X_WT: Tissue mesh frame pose.
        tissue_mesh_W: The flat tissue layer, vertices in world.
        X_W_palm: The hand's palm pose.
        hand_shape: Its sizes.
        hand_pose: Its articulation.
        hand_tip_W: (3,) middle fingertip.
        hand_direction_W: (3,) unit pointing direction in the base plane.
        plane_point_W: A point of the clearance plane.
        plane_normal_W: Its unit normal (= the hand's direction; "beyond" = positive side).
        hinge_point_W: A point on the anchored edge's hinge line.
        hinge_axis_W: Unit direction of the hinge line (tissue x).
        anchor_point_W: A point of the anchor's wall-boundary plane.
        anchor_normal_W: Outward normal of that plane (vertices behind it are fixed).
    """

    X_WT: RigidTransform
    tissue_mesh_W: TetMesh
    X_W_palm: RigidTransform
    hand_shape: HandShape
    hand_pose: HandPose
    hand_tip_W: np.ndarray
    hand_direction_W: np.ndarray
    plane_point_W: np.ndarray
    plane_normal_W: np.ndarray
    hinge_point_W: np.ndarray
    hinge_axis_W: np.ndarray
    anchor_point_W: np.ndarray
    anchor_normal_W: np.ndarray


def clearance_plane(tip_W: np.ndarray, direction_W: np.ndarray, anchored_W: np.ndarray, *,
                    clear_depth_m: float, anchor_margin_m: float) -> np.ndarray:
    """The clearance plane's point (normal = ``direction_W``), see the module docstring.

    Args:
        tip_W: (3,) middle fingertip.
        direction_W: (3,) unit pointing direction (horizontal).
        anchored_W: (K, 3) the anchored tissue vertices.
        clear_depth_m: Depth cleared in front of the fingertip.
        anchor_margin_m: The anchored strip stays beyond the plane by at least this.

    Returns:
        (3,) a point of the plane, at base height.
    """
    depth = clear_depth_m
    nearest_anchored = float(np.min((anchored_W - tip_W) @ direction_W))
    depth = min(depth, nearest_anchored - anchor_margin_m)
    point = tip_W + depth * direction_W
    return np.array([point[0], point[1], 0.0])


def make_hand_retraction_layout(scenario: Scenario, params: HandRetractionParams) -> HandRetractionLayout:
    """Poses the flat tissue and the hand, and derives the clearance plane.

    Args:
        scenario: The scenario (mesh resolution, anchoring, rule constants).
        params: The sampled scene.

    Returns:
        The layout.
    """
    length, width, thickness = params.tissue_size_m
    t = scenario.tissue
    X_WT = RigidTransform(RollPitchYaw(0.0, 0.0, params.tissue_yaw_rad),
                          [params.tissue_xy_m[0], params.tissue_xy_m[1], 0.0])
    nx, ny, nz = (int(d) for d in t.divisions)
    mesh_T = make_tissue_layer_mesh([length, width, thickness], [nx, ny, nz],
                                    z_offset_fn=lambda x, y: np.full_like(x, t.drape_clearance_m))
    R_WT = X_WT.rotation().matrix()
    vertices_W = mesh_T.vertices @ R_WT.T + X_WT.translation()
    # The hand: fingertip beyond the free edge, pointing at the anchored edge (tissue -y),
    # turned by the sampled yaw.
    heading = params.tissue_yaw_rad - 0.5 * math.pi + params.hand_yaw_rad
    pointing = np.array([math.cos(heading), math.sin(heading), 0.0])
    tip_target_W = X_WT.multiply(np.array([params.hand_lateral_m, 0.5 * width + params.hand_gap_m, 0.0]))
    X_flat = MakeHandRestingPose(params.hand_shape, params.hand_pose, p_W_xy=[0.0, 0.0], yaw_rad=heading)
    tip_flat = hand_keypoints_W(params.hand_shape, params.hand_pose, X_flat)["middle_tip"]
    wrist_xy = tip_target_W[:2] - tip_flat[:2]
    X_W_palm = MakeHandRestingPose(params.hand_shape, params.hand_pose, p_W_xy=wrist_xy, yaw_rad=heading)
    tip_W = hand_keypoints_W(params.hand_shape, params.hand_pose, X_W_palm)["middle_tip"]
    direction_W = hand_direction_W(params.hand_shape, X_W_palm)
    anchored = vertices_W[(mesh_T.vertices[:, 1] <= -0.5 * width + t.anchor_width_m + 1e-9)]
    h = scenario.task.hand_scene
    plane_point = clearance_plane(tip_W, direction_W, anchored, clear_depth_m=h.clear_depth_m,
                                  anchor_margin_m=h.anchor_margin_m)
    return HandRetractionLayout(
        X_WT=X_WT, tissue_mesh_W=TetMesh(vertices_W, mesh_T.tets), X_W_palm=X_W_palm,
        hand_shape=params.hand_shape, hand_pose=params.hand_pose, hand_tip_W=tip_W,
        hand_direction_W=direction_W, plane_point_W=plane_point, plane_normal_W=direction_W,
        hinge_point_W=X_WT.multiply(np.array([0.0, -0.5 * width, 0.5 * thickness])),
        hinge_axis_W=R_WT[:, 0].copy(),
        anchor_point_W=X_WT.multiply(np.array([0.0, -0.5 * width + t.anchor_width_m, 0.0])),
        anchor_normal_W=R_WT[:, 1].copy())


def side_lift_m(points_W: np.ndarray, layout: HandRetractionLayout) -> float:
    """Mean height of the points' -x half minus their +x half, tissue frame, metres: how much
    more a goal lifts the flap's -x side (the rule lifts the side the hand turns towards).

    Args:
        points_W: ``(N, 3)`` points, world frame, metres.
        layout: The scene's layout (its tissue pose ``X_WT``).

    Returns:
        The difference in metres; NaN if either half holds no point.
    """
    local = (np.asarray(points_W, float).reshape(-1, 3) - layout.X_WT.translation()) @ layout.X_WT.rotation().matrix()
    left, right = local[local[:, 0] < 0, 2], local[local[:, 0] > 0, 2]
    if len(left) == 0 or len(right) == 0:
        return float("nan")
    return float(left.mean() - right.mean())
