"""On-policy correction records for DeformerNet: the shipped loop run to the demonstrated
shape of a training scene, every control step recorded, and the demonstrator's tool pose
as the expert's answer.

A random-action record (:func:`defgoal_sys.data.demonstrations.run_servo_demonstration`)
only holds states a random tool path reaches. The closed loop visits others: where
DeformerNet stalls short of the goal, where the refinement stage searches round it. A
correction record runs the loop on a training scene and stores what it saw, in the servo
record format that :mod:`defgoal_sys.data.servo_pairs` turns into pairs (current = cloud
``i``, goal = cloud ``j``, action = the tool motion ``i -> j``):

1. the scripted demonstrator runs the seed's scene; its final camera cloud is the goal
   (the oracle goal: the seed is a training seed, never a validation or test one);
2. the learned loop of the scenario (its DeformerNet, dense grasp predictor and, where
   the scenario switches it on, the refinement stage; checkpoints from
   ``models/checkpoints``, or the folder ``--set correction.checkpoints=DIR`` names)
   servos to that goal, recording the object cloud and the tool poses at every control
   step (waypoints ``0 .. T-2``; ``T-2`` is the loop's settled final shape);
3. the last waypoint ``T-1`` is the goal itself, at the **expert pose**: where the
   demonstrator's deformation took the material point the loop grasped (its grasp plus
   the displacement of the nearest rest-mesh vertices in the demonstrator's final mesh,
   inverse-distance weighted; at the demonstrator's own grasp this is its final tool
   position to 0.2-0.6 mm), with the demonstrator's final tool rotation. So every pair
   ``(i, T-1)`` is a state the loop reached, the demonstrated goal, and the motion that
   takes the grasped point to where the demonstration put it.

The record's task is ``servo_correction`` (``train servo --extra-data`` reads it like a
``servo`` record); ``scene_params["servo_data"]`` is ``"on_policy"``, and ``extras`` hold
``recorded_tool_poses_W`` (``(T, 4, 4)``, or ``(T, A, 4, 4)`` with several arms), the grasp
point(s), the goal cloud ``goal_cloud_W`` ``(K, 3)`` and the loop's final mesh vertices,
all world metres.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from defgoal_sys.data.record import DemoRecord
from defgoal_sys.episode import run_learned_episode, run_scripted_episode
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.scenario import load_scenario
from defgoal_sys.tasks.scenes import make_task_layout

CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "models" / "checkpoints"
ON_POLICY = "on_policy"
CORRECTION_TASK = "servo_correction"
EXPERT_NEIGHBOURS = 4
# ``--set correction.checkpoints=DIR``: the loop's checkpoints (default the shipped ones), so
# that a second round can run the servo trained on the first round's records.
CHECKPOINTS_OVERRIDE = "correction.checkpoints"


class CorrectionError(RuntimeError):
    """A seed gave no usable correction record (the collector logs it as failed)."""


@functools.lru_cache(maxsize=4)
def _pipelines(task_name: str, checkpoint_dir: str) -> dict[str, object]:
    """The task's pipelines from ``checkpoint_dir``, loaded once per worker process."""
    return load_pipelines(task_name, checkpoint_dir)


def expert_tool_positions(grasp_points_W: np.ndarray, rest_vertices_W: np.ndarray,
                          final_vertices_W: np.ndarray, neighbours: int = EXPERT_NEIGHBOURS) -> np.ndarray:
    """Where a demonstrated deformation takes grasped material points.

    Args:
        grasp_points_W: ``(A, 3)`` grasped points on the undeformed tissue, m.
        rest_vertices_W: ``(V, 3)`` the tissue mesh at rest, m.
        final_vertices_W: ``(V, 3)`` the same vertices at the end of the demonstration, m.
        neighbours: Rest vertices whose displacements are averaged (inverse distance).

    Returns:
        ``(A, 3)`` each grasped point plus the weighted displacement of its nearest rest
        vertices, m.
    """
    grasps = np.asarray(grasp_points_W, float).reshape(-1, 3)
    rest, final = np.asarray(rest_vertices_W, float), np.asarray(final_vertices_W, float)
    if rest.shape != final.shape or rest.ndim != 2 or rest.shape[1] != 3:
        raise ValueError(f"vertices: expected two equal (V, 3) arrays, got {rest.shape} and {final.shape}")
    distances = np.linalg.norm(rest[None] - grasps[:, None], axis=2)
    nearest = np.argsort(distances, axis=1)[:, :neighbours]
    weights = 1.0 / (np.take_along_axis(distances, nearest, axis=1) + 1e-4)
    weights /= weights.sum(axis=1, keepdims=True)
    return grasps + np.einsum("ak,akd->ad", weights, final[nearest] - rest[nearest])


def run_correction_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """One on-policy correction record of a training seed (see the module docstring).

    Args:
        seed: Training scene seed.
        scenario_path: Scenario YAML (default ``diagrams/retraction.yaml``; e.g.
            ``diagrams/hand_retraction.yaml`` or ``diagrams/wrapping.yaml``).
        overrides: Dotted scenario overrides (``--set``); ``correction.checkpoints``
            (not a scenario key) names the folder of the loop's checkpoints.

    Returns:
        The ``servo_correction`` record.

    Raises:
        CorrectionError: If the demonstrator or the loop diverged, or the object was out
            of view at the end or in all but one control step.
    """
    overrides = dict(overrides or {})
    checkpoint_dir = Path(overrides.pop(CHECKPOINTS_OVERRIDE, CHECKPOINT_DIR))
    if not checkpoint_dir.is_dir():
        raise CorrectionError(f"{CHECKPOINTS_OVERRIDE}: expected a folder of checkpoints, got {checkpoint_dir}")
    scenario = load_scenario(scenario_path, task="retraction", overrides=overrides)
    _, demonstration, params = run_scripted_episode(scenario, seed)
    goal = demonstration.final_object_cloud
    if len(goal) == 0:
        raise CorrectionError(f"seed {seed}: the demonstrator diverged (no goal)")
    rest_vertices = make_task_layout(scenario, params).tissue_mesh_W.vertices
    pipelines = _pipelines(scenario.task_name, str(checkpoint_dir.resolve()))
    result, artifacts, _ = run_learned_episode(
        scenario, seed, goal_predictor=pipelines["goal"], servo=pipelines["action"],
        grasp_selector=pipelines["grasp_point"], policy_name="on_policy", oracle_goal_W=goal,
        reference_goal_W=goal, record_every=1)
    if result.diverged:
        raise CorrectionError(f"seed {seed}: the loop {result.reason}")
    keep = [index for index, cloud in enumerate(artifacts.waypoint_clouds) if len(cloud)]
    if len(keep) < 2 or len(artifacts.final_object_cloud) == 0:
        raise CorrectionError(f"seed {seed}: expected the object in view at the end and in >= 2 control steps, "
                              f"got {len(keep)} steps ({result.reason})")
    several = len(artifacts.arm_grasp_points_W) > 1
    poses = (artifacts.arm_recorded_tool_poses_W if several else artifacts.recorded_tool_poses_W[:, None])[keep]
    grasps = (np.array(list(artifacts.arm_grasp_points_W.values())) if several
              else artifacts.grasp_point_W.reshape(1, 3))
    demonstrated = (demonstration.arm_recorded_tool_poses_W[-1] if several
                    else demonstration.recorded_tool_poses_W[-1][None])
    expert = np.array(demonstrated, float)
    expert[:, :3, 3] = expert_tool_positions(grasps, rest_vertices, demonstration.final_vertices_W)
    poses = np.concatenate([poses, expert[None]])
    if not several:
        poses = poses[:, 0]
    extras = {"recorded_tool_poses_W": poses.astype(np.float32),
              "expert_tool_positions_W": expert[:, :3, 3].astype(np.float32),
              "goal_cloud_W": np.asarray(goal, np.float32),
              "final_vertices_W": artifacts.final_vertices_W.astype(np.float32)}
    scene = {**params.to_dict(), "n_tetrahedra": result.n_tetrahedra, "servo_data": ON_POLICY,
             "final_to_goal_mean_nn_mm": result.extra.get("final_to_goal_mean_nn_mm"),
             "steps": result.steps, "reason": result.reason}
    if several:
        scene["arm_names"] = list(result.extra["arm_names"])
        extras["grasp_points_W"] = grasps.astype(np.float32)
    else:
        extras["grasp_point_W"] = artifacts.grasp_point_W.astype(np.float32)
    return DemoRecord(
        task=CORRECTION_TASK, seed=int(seed),
        initial_object_cloud=artifacts.initial_object_cloud, context_cloud=artifacts.context_cloud,
        final_object_cloud=artifacts.final_object_cloud,
        waypoint_clouds=(*(artifacts.waypoint_clouds[i] for i in keep), np.asarray(goal, np.float32)),
        success_percentage=float(result.success_percentage), success=True, scene_params=scene, extras=extras)
