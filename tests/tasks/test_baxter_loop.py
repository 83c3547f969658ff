"""The retraction loop with the Baxter in place of the PSM (scenario key ``robot``).

Same systems, same diagram: only the robot block differs. Checks the Baxter's joint
limits, that only its right arm moves, and that the trained servo drives the tissue
toward the demonstrated goal.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from defgoal_sys.episode import make_demonstration_diagram
from defgoal_sys.episode import run_learned_retraction, run_scripted_retraction
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.scenario import ScenarioError, load_scenario
from defgoal_sys.scene.baxter import BAXTER_JOINT_NAMES, BAXTER_LEFT_ARM_JOINT_NAMES, MakeBaxterIkPlant
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist
from defgoal_sys.tasks.retraction import sample_retraction_params

BAXTER_COARSE = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6, "robot": "baxter"}


def _baxter_limits() -> tuple[np.ndarray, np.ndarray]:
    plant, _ = MakeBaxterIkPlant(RigidTransform())
    return plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()


def test_scenario_picks_the_robot_and_rejects_unknown_ones(tmp_path):
    scenario = load_scenario(task="retraction", overrides=BAXTER_COARSE)
    params = sample_retraction_params(scenario, 2)
    task = make_demonstration_diagram(scenario, params, mesh_dir=tmp_path)
    assert task.station.robot.name == "baxter" and task.station.arms[0].q0.shape == (len(BAXTER_JOINT_NAMES),)
    assert task.station.plant.GetModelInstanceName(task.station.robot.model_instance) == "baxter"
    assert not task.station.plant.HasModelInstanceNamed("psm")
    assert task.diagram.GetOutputPort("robot_state").size() == 2 * len(BAXTER_JOINT_NAMES)
    with pytest.raises(ScenarioError, match="scenario key 'robot' = 'ur5': expected one of"):
        load_scenario(task="retraction", overrides={"robot": "ur5"})
    with pytest.raises(ScenarioError, match="baxter.max_joint_speed_rad_s"):
        load_scenario(task="retraction", overrides={"baxter.max_joint_speed_rad_s": 0.0})


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_trained_loop_drives_the_baxter_toward_the_goal_within_limits():
    scenario = load_scenario(task="retraction", overrides={**BAXTER_COARSE, "servo.max_steps": 12})
    scripted, demo, _ = run_scripted_retraction(scenario, 5)
    assert not scripted.diverged and scripted.success_percentage > 90.0
    pipelines = load_pipelines("retraction", CHECKPOINT_DIR)
    result, artifacts, _ = run_learned_retraction(
        scenario, 5, goal_predictor=pipelines["goal"], servo=pipelines["action"],
        grasp_selector=pipelines["grasp_point"], oracle_goal_W=demo.final_object_cloud)
    assert not result.diverged, result.reason
    errors = artifacts.policy_status[:, 3]
    errors = errors[np.isfinite(errors) & (errors > 0)]
    assert len(errors) >= 3 and errors[-1] < 0.7 * errors[0]
    joints = artifacts.joint_positions
    assert joints.shape[1] == len(BAXTER_JOINT_NAMES)
    lower, upper = _baxter_limits()
    assert np.all(joints >= lower - 0.02) and np.all(joints <= upper + 0.02)
    # The left arm holds still (zero velocity limits in the IK); the right arm moved.
    left = [BAXTER_JOINT_NAMES.index(name) for name in BAXTER_LEFT_ARM_JOINT_NAMES]
    right = list(range(7))
    assert np.abs(joints[:, left] - joints[0, left]).max() < 0.02
    assert np.abs(joints[:, right] - joints[0, right]).max() > 0.05
