"""The learned closed loop (goal and grasp planned, then ShapeServo -> diff IK) in Drake."""

import dataclasses

import numpy as np
import pytest

from defgoal_sys.episode import run_learned_retraction, run_scripted_retraction
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.constant_action import ConstantActionPolicy
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.scenario import load_scenario
from defgoal_sys.scene.psm import PSM_JOINT_LIMITS, PSM_JOINT_NAMES
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist

COARSE = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6}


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


class NearestToCentroidGrasp:
    """A grasp selector that ignores the goal: the current cloud's point nearest its centroid."""

    def predict(self, current_W, goal_W, mode=None):
        """``(1, 3)`` float32 grasp point, metres."""
        index = np.argmin(np.linalg.norm(current_W - current_W.mean(axis=0), axis=1))
        return current_W[index][None].astype(np.float32)


@pytest.fixture(scope="module")
def oracle_scene():
    """(scenario, seed, demonstrated final cloud, shipped pipelines) on the coarse mesh."""
    scenario = load_scenario(task="retraction", overrides={**COARSE, "servo.max_steps": 30})
    seed = 5
    _, demo, _ = run_scripted_retraction(scenario, seed)
    return scenario, seed, demo.final_object_cloud, load_pipelines("retraction", CHECKPOINT_DIR)


def _final_to_goal_mm(oracle_scene, servo=None, grasp_selector=None, refine=False):
    scenario, seed, goal, pipelines = oracle_scene
    scenario = dataclasses.replace(scenario, servo=dataclasses.replace(scenario.servo, refine=refine))
    result, artifacts, _ = run_learned_retraction(
        scenario, seed, goal_predictor=pipelines["goal"], servo=servo or pipelines["action"],
        grasp_selector=grasp_selector or pipelines["grasp_point"], oracle_goal_W=goal)
    assert not result.diverged, result.reason
    lower, upper = _limits()
    assert np.all(artifacts.joint_positions >= lower - 0.02)
    assert np.all(artifacts.joint_positions <= upper + 0.02)
    return result.extra["final_to_goal_mean_nn_mm"]


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_trained_servo_ends_closer_to_the_goal_than_a_constant_push(oracle_scene):
    """Same scene, goal and grasp, the refinement stage off; the constant policy is the
    training labels' mean action (forward pairs), stored in the checkpoint. Measured: 3.0 mm
    against 13.2 mm (the servo without its linear centroid map ended at 34.9 mm)."""
    _, _, extra = load_checkpoint(CHECKPOINT_DIR / "retraction_deformernet.pt", "deformernet")
    constant = ConstantActionPolicy.from_checkpoint_extra(extra)
    learned_mm = _final_to_goal_mm(oracle_scene)
    constant_mm = _final_to_goal_mm(oracle_scene, servo=constant)
    assert learned_mm <= 0.8 * constant_mm, (learned_mm, constant_mm)


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_dense_predictor_grasp_beats_the_point_nearest_the_centroid(oracle_scene):
    """The learned loop (refinement off: the servo alone) with the dense predictor's grasp against the same
    loop grasping the point nearest the cloud's centroid."""
    learned_mm = _final_to_goal_mm(oracle_scene)
    centroid_mm = _final_to_goal_mm(oracle_scene, grasp_selector=NearestToCentroidGrasp())
    assert learned_mm <= 0.8 * centroid_mm, (learned_mm, centroid_mm)


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_compass_refinement_ends_closer_to_the_goal_than_the_servo_alone(oracle_scene):
    """The shipped loop (diagrams/retraction.yaml: DeformerNet, then the compass search on
    the goal distance) against DeformerNet alone, same scene, goal and grasp. Measured on this
    coarse scene: 2.77 mm against 3.00 mm (13 probes); a search that never accepts a probe
    ends where the servo alone stopped."""
    scenario = oracle_scene[0]
    assert scenario.servo.refine and scenario.servo.refine_method == "compass_search"
    alone_mm = _final_to_goal_mm(oracle_scene)
    refined_mm = _final_to_goal_mm(oracle_scene, refine=True)
    assert refined_mm <= 0.95 * alone_mm, (refined_mm, alone_mm)
