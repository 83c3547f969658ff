"""On-policy correction records: the shipped loop run in Drake to a training scene's
demonstrated shape, every control step recorded in the servo record format, then the goal
at the demonstrator's pose."""

import numpy as np
import pytest

from defgoal_sys.constants import BATCH_MANIPULATION_POINT, BATCH_TRANSLATION
from defgoal_sys.data.corrections import (
    CORRECTION_TASK,
    ON_POLICY,
    CorrectionError,
    expert_tool_positions,
    run_correction_demonstration,
)
from defgoal_sys.data.demo_functions import resolve_demo_function
from defgoal_sys import episode
from defgoal_sys.data.servo_pairs import servo_pairs_from_record
from defgoal_sys.episode import run_scripted_retraction
from defgoal_sys.ops.chamfer import mean_nn_distance_m
from defgoal_sys.scenario import load_scenario
from defgoal_sys.tasks.scenes import make_task_layout

COARSE = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6, "servo.max_steps": 12}


@pytest.fixture(scope="module")
def record():
    return run_correction_demonstration(3, overrides=COARSE)


def test_the_record_holds_every_control_step_of_the_loop_then_the_goal(record) -> None:
    assert resolve_demo_function("servo_correction") is run_correction_demonstration
    assert record.task == CORRECTION_TASK and record.scene_params["servo_data"] == ON_POLICY
    poses = record.extras["recorded_tool_poses_W"]
    # The initial cloud, one per control step the loop ran, the final (settled) cloud and the goal.
    assert poses.shape == (record.num_waypoints, 4, 4)
    assert record.num_waypoints >= record.scene_params["steps"] + 2 >= 4
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1], (len(poses), 1)), atol=1e-6)
    # The tool moved: a constant record would teach nothing.
    assert np.linalg.norm(poses[-2, :3, 3] - poses[0, :3, 3]) > 0.01
    # The goal is the demonstrator's final cloud of the same seed, the last waypoint; the
    # one before it is the loop's final shape, measured against it.
    scenario = load_scenario(task="retraction", overrides=COARSE)
    _, demonstrated, params = run_scripted_retraction(scenario, 3)
    np.testing.assert_array_equal(record.extras["goal_cloud_W"], demonstrated.final_object_cloud)
    np.testing.assert_array_equal(record.waypoint_clouds[-1], demonstrated.final_object_cloud)
    np.testing.assert_array_equal(record.waypoint_clouds[-2], record.final_object_cloud)
    final_mm = 1e3 * mean_nn_distance_m(record.final_object_cloud, record.extras["goal_cloud_W"])
    assert final_mm == pytest.approx(record.scene_params["final_to_goal_mean_nn_mm"], rel=1e-4)
    start_mm = 1e3 * mean_nn_distance_m(record.waypoint_clouds[0], record.extras["goal_cloud_W"])
    assert final_mm < 0.5 * start_mm
    # The goal's pose: where the demonstration took the grasped material point, with the
    # demonstrator's final tool rotation.
    np.testing.assert_allclose(poses[-1, :3, 3], record.extras["expert_tool_positions_W"][0])
    np.testing.assert_allclose(poses[-1, :3, :3], demonstrated.recorded_tool_poses_W[-1][:3, :3], atol=1e-6)
    rest = make_task_layout(scenario, params).tissue_mesh_W.vertices
    at_its_grasp = expert_tool_positions(demonstrated.grasp_point_W[None], rest, demonstrated.final_vertices_W)
    assert np.linalg.norm(at_its_grasp[0] - demonstrated.recorded_tool_poses_W[-1][:3, 3]) < 1e-3


def test_expert_positions_follow_the_mesh_displacement() -> None:
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 5, 5]], float)
    lifted = rest + [0, 0, 0.2]
    np.testing.assert_allclose(expert_tool_positions(np.array([[0.5, 0.5, 0]]), rest, lifted), [[0.5, 0.5, 0.2]])
    # A vertex grasp takes its own displacement (4 nearest, inverse distance: the 1e-4 m
    # softening leaves the others a weight of about 1e-4).
    moved = rest.copy()
    moved[0] += [0.3, 0, 0]
    np.testing.assert_allclose(expert_tool_positions(rest[:1], rest, moved), [[0.3, 0, 0]], atol=1e-4)
    with pytest.raises(ValueError, match="two equal"):
        expert_tool_positions(rest[:1], rest, moved[:4])


def test_its_pairs_are_labelled_with_where_the_tool_went(record) -> None:
    arrays = servo_pairs_from_record(record, num_points=64, max_pairs=None, both_directions=False)
    count = record.num_waypoints
    assert len(arrays[BATCH_TRANSLATION]) == count * (count - 1) // 2
    positions = record.extras["recorded_tool_poses_W"][:, :3, 3]
    # The pair (0, last): current = the first cloud, goal = the demonstrated shape, label =
    # the motion to the expert position.
    np.testing.assert_allclose(arrays[BATCH_TRANSLATION][count - 2, 0], positions[-1] - positions[0], atol=1e-6)
    np.testing.assert_allclose(arrays[BATCH_MANIPULATION_POINT][count - 2, 0], positions[0], atol=1e-6)


def test_a_diverged_demonstrator_is_a_failed_seed(monkeypatch: pytest.MonkeyPatch) -> None:
    # Any tissue motion counts as a divergence: the demonstrator leaves no goal, and the
    # seed raises (the collector logs it as failed) instead of writing a record.
    monkeypatch.setattr(episode, "MAX_VERTEX_SPEED_M_S", 1e-9)
    with pytest.raises(CorrectionError, match="seed 3: the demonstrator diverged"):
        run_correction_demonstration(3, overrides=COARSE)


def test_the_loop_checkpoints_can_be_named(tmp_path) -> None:
    with pytest.raises(CorrectionError, match="correction.checkpoints: expected a folder of checkpoints"):
        run_correction_demonstration(3, overrides={**COARSE, "correction.checkpoints": str(tmp_path / "none")})
