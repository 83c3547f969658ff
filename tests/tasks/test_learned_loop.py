"""The learned closed loop (GoalPredictor -> GraspSelector -> ShapeServo -> diff IK) in Drake."""

import numpy as np
import pytest

from defgoal_sys.episode import run_learned_retraction, run_scripted_retraction
from defgoal_sys.scenario import load_scenario
from defgoal_sys.scene.psm import PSM_JOINT_LIMITS, PSM_JOINT_NAMES
from defgoal_sys.services.models import load_pipelines
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist

COARSE = {"tissue.divisions": [6, 5, 1], "kidney.resolution": 6}


def _limits():
    lower = np.array([PSM_JOINT_LIMITS[name][0] for name in PSM_JOINT_NAMES])
    upper = np.array([PSM_JOINT_LIMITS[name][1] for name in PSM_JOINT_NAMES])
    return lower, upper


def test_loop_runs_and_respects_joint_limits_with_untrained_networks():
    scenario = load_scenario(task="retraction", overrides={**COARSE, "servo.max_steps": 4})
    pipelines = load_pipelines("retraction", untrained=True)
    result, artifacts, _ = run_learned_retraction(
        scenario, 4, goal_predictor=pipelines["goal"], servo=pipelines["action"],
        grasp_selector=pipelines["grasp_point"])
    assert not result.diverged, result.reason
    assert result.steps <= 4
    assert artifacts.goal_cloud_W.shape == (512, 3)
    assert len(artifacts.joint_positions) >= 1
    lower, upper = _limits()
    tolerance = 0.02  # rad or m: PD tracking overshoot at a limit
    assert np.all(artifacts.joint_positions >= lower - tolerance)
    assert np.all(artifacts.joint_positions <= upper + tolerance)
    # The grasp point lies on the tissue cloud the dense predictor saw.
    distance = np.linalg.norm(artifacts.initial_object_cloud - np.array(result.extra["p_grasp_W"]), axis=1)
    assert distance.min() < 1e-5


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_trained_servo_moves_tissue_toward_the_goal():
    scenario = load_scenario(task="retraction", overrides={**COARSE, "servo.max_steps": 12})
    _, demo, _ = run_scripted_retraction(scenario, 5)
    pipelines = load_pipelines("retraction", CHECKPOINT_DIR)
    result, artifacts, _ = run_learned_retraction(
        scenario, 5, goal_predictor=pipelines["goal"], servo=pipelines["action"],
        grasp_selector=pipelines["grasp_point"], oracle_goal_W=demo.final_object_cloud)
    assert not result.diverged, result.reason
    # Goal distance (mean NN, m) per replanning step; the rows before the first update are 0.
    errors = artifacts.policy_status[:, 3]
    errors = errors[np.isfinite(errors) & (errors > 0)]
    assert len(errors) >= 3
    assert errors[-1] < 0.7 * errors[0]
    lower, upper = _limits()
    assert np.all(artifacts.joint_positions >= lower - 0.02)
    assert np.all(artifacts.joint_positions <= upper + 0.02)
