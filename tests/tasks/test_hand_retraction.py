"""Hand-conditioned retraction: the clearance-plane rule, the scene and its demonstrator.

Real Drake simulations on a coarse mesh; the rule is checked against numbers computed here
from the hand's own (numpy) kinematics.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from defgoal_sys.data.demo_functions import resolve_demo_function
from defgoal_sys.episode import run_scripted_retraction
from defgoal_sys.ops.reference import chamfer_distance_naive
from defgoal_sys.scenario import ScenarioError, load_scenario
from defgoal_sys.scene.hand import hand_direction_W, hand_keypoints_W
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist
from defgoal_sys.tasks.hand_retraction import (
    GOAL_REACHED_MEAN_NN_M,
    make_hand_retraction_layout,
    sample_hand_retraction_params,
)
from defgoal_sys.tasks.registry import TASK_NAMES
from defgoal_sys.tasks.retraction import success_percentage

COARSE = {"tissue.divisions": [6, 5, 1]}


def _fixed(yaw_deg: float, lateral: float) -> dict:
    return {**COARSE, "task.hand_scene.yaw_deg": {"min": yaw_deg, "max": yaw_deg},
            "task.hand_scene.lateral_fraction": {"min": lateral, "max": lateral},
            "tissue.yaw_deg": {"min": 0.0, "max": 0.0}}


def _local(points_W: np.ndarray, layout) -> np.ndarray:
    return (points_W - layout.X_WT.translation()) @ layout.X_WT.rotation().matrix()


def _distance_to_hand(points_W: np.ndarray, params, layout) -> np.ndarray:
    """Distance (m) of each point to the palm box or the nearest finger bone segment."""
    shape = params.hand_shape
    keypoints = hand_keypoints_W(shape, params.hand_pose, layout.X_W_palm)
    chains = [["thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"]] + [
        [f"{finger}_mcp", f"{finger}_pip", f"{finger}_dip", f"{finger}_tip"]
        for finger in ("index", "middle", "ring", "little")]
    best = np.full(len(points_W), np.inf)
    for chain in chains:
        for start, end in zip(chain[:-1], chain[1:]):
            a, b = keypoints[start], keypoints[end]
            s = np.clip((points_W - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(points_W - (a + s[:, None] * (b - a)), axis=1))
    X = layout.X_W_palm
    local = (points_W - X.translation()) @ X.rotation().matrix()
    lower = np.array([0.0, shape.palm_side_y_m[0], -0.5 * shape.palm_thickness_m])
    upper = np.array([shape.palm_length_m, shape.palm_side_y_m[1], 0.5 * shape.palm_thickness_m])
    outside = np.linalg.norm(np.maximum(0.0, np.maximum(lower - local, local - upper)), axis=1)
    return np.minimum(best, outside)


def test_clearance_plane_follows_the_hand():
    scenario = load_scenario(task="hand_retraction", overrides=COARSE)
    for seed in range(6):
        params = sample_hand_retraction_params(scenario, seed)
        layout = make_hand_retraction_layout(scenario, params)
        tip = hand_keypoints_W(params.hand_shape, params.hand_pose, layout.X_W_palm)["middle_tip"]
        direction = hand_direction_W(params.hand_shape, layout.X_W_palm)
        np.testing.assert_allclose(layout.plane_normal_W, direction, atol=1e-12)
        np.testing.assert_allclose(layout.hand_tip_W, tip, atol=1e-12)
        # The hand points at the flap: from its fingertip the flap lies ahead.
        centre = layout.tissue_mesh_W.vertices.mean(axis=0)
        assert (centre - tip) @ direction > 0
        # The plane is at most clear_depth_m in front of the fingertip, and the anchored
        # strip (which cannot move) lies beyond it by the margin.
        depth = (layout.plane_point_W - tip) @ direction
        assert depth <= scenario.task.hand_scene.clear_depth_m + 1e-9
        anchored = _local(layout.tissue_mesh_W.vertices, layout)[:, 1] <= -0.5 * params.tissue_size_m[1] + 0.01 + 1e-9
        beyond = (layout.tissue_mesh_W.vertices[anchored] - layout.plane_point_W) @ direction
        assert beyond.min() >= scenario.task.hand_scene.anchor_margin_m - 1e-9
        # Before retraction part of the flap is in front of the hand (the task is not done).
        assert success_percentage(layout.tissue_mesh_W.vertices, layout) < 99.0
        # The fingertip lies beyond the free edge by the sampled gap (flat-pose target).
        assert _local(tip[None], layout)[0, 1] > 0.5 * params.tissue_size_m[1]


def test_hand_heading_decides_which_side_is_lifted():
    """Documented rule: a hand turned toward tissue +x (yaw > 0) grasps the -x corner and
    lifts the flap's -x side higher; turned the other way, the +x side."""
    lifted = {}
    for yaw in (-20.0, 20.0):
        scenario = load_scenario(task="hand_retraction", overrides=_fixed(yaw, 0.0))
        result, artifacts, params = run_scripted_retraction(scenario, 1)
        assert not result.diverged and result.success_percentage >= 99.0, result.reason
        layout = make_hand_retraction_layout(scenario, params)
        final = _local(artifacts.final_vertices_W, layout)
        grasp_x = _local(artifacts.grasp_point_W[None], layout)[0, 0]
        lifted[yaw] = (final[final[:, 0] < 0, 2].mean() - final[final[:, 0] > 0, 2].mean(), grasp_x)
    assert lifted[20.0][1] < 0 < lifted[-20.0][1]
    assert lifted[20.0][0] > 0.002 and lifted[-20.0][0] < lifted[20.0][0] - 0.004


def test_demonstration_record_has_the_hand_as_context():
    record = resolve_demo_function("hand_retraction")(3, overrides=COARSE)
    assert record.task == "hand_retraction" and "hand_retraction" in TASK_NAMES
    assert record.success and record.success_percentage >= 99.0
    scenario = load_scenario(task="hand_retraction", overrides=COARSE)
    params = sample_hand_retraction_params(scenario, 3)
    layout = make_hand_retraction_layout(scenario, params)
    # Every context point is on the hand: inside the palm box or on a finger (within 15 mm
    # of the bone polyline through its keypoints), and none is on the flap.
    context = np.asarray(record.context_cloud, float)
    assert len(context) > 200
    assert _distance_to_hand(context, params, layout).max() < 0.015
    tissue = np.asarray(record.initial_object_cloud, float)
    to_tissue = np.linalg.norm(context[:, None, :] - tissue[None, ::4], axis=2).min(axis=1)
    assert np.median(to_tissue) > 0.01
    assert record.scene_params["hand_pose"]["curl"] == params.hand_pose.curl


def test_bad_hand_scene_values_are_rejected():
    with pytest.raises(ScenarioError, match="hand_scene.curl.max"):
        load_scenario(task="hand_retraction", overrides={"task.hand_scene.curl": {"min": 0.0, "max": 1.5}})
    with pytest.raises(ScenarioError, match="hand_scene.clear_depth_m"):
        load_scenario(task="hand_retraction", overrides={"task.hand_scene.clear_depth_m": -0.01})


@pytest.mark.skipif(not shipped_checkpoints_exist("hand_retraction", CHECKPOINT_DIR),
                    reason="the hand task's DefGoalNet checkpoint is not in models/checkpoints")
def test_sim_cli_runs_the_learned_hand_pipeline_and_reports_the_goal_distance(tmp_path):
    clouds = tmp_path / "clouds"
    command = [sys.executable, "-m", "defgoal_sys.sim", "hand_retraction", "--seed", "2", "--json", "--no-progress",
               "--set", "tissue.divisions=[6,5,1]", "--set", "servo.max_steps=4", "--save-clouds", str(clouds)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert completed.returncode == 0, completed.stderr[-2000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert result["task"] == "hand_retraction" and result["policy"] == "learned" and not result["diverged"]
    assert result["steps"] <= 4
    for key in ("goal_chamfer_m2", "goal_mean_nn_mm", "final_to_reference_mean_nn_mm"):
        assert np.isfinite(result[key]) and result[key] > 0
    # The distances, recomputed here: the demonstrated goal of the scene from a scripted run
    # in this process, the CLI's saved goal and final clouds, a dense-matrix Chamfer.
    reference = run_scripted_retraction(load_scenario(task="hand_retraction", overrides=COARSE), 2)[1]
    reference_W = torch.from_numpy(reference.final_object_cloud)[None].double()

    def mean_nn_mm(name: str) -> float:
        saved = torch.from_numpy(np.load(clouds / f"{name}.npy"))[None].double()
        return 1e3 * float(chamfer_distance_naive(saved, reference_W)[1][0])

    final_mm = mean_nn_mm("final")
    assert result["final_to_reference_mean_nn_mm"] == pytest.approx(final_mm, rel=1e-4)
    assert result["goal_mean_nn_mm"] == pytest.approx(mean_nn_mm("goal"), rel=1e-4)
    # Reached below 6 mm (the documented threshold).
    assert GOAL_REACHED_MEAN_NN_M == 0.006 and result["goal_reached"] is (final_mm < 6.0)


@pytest.mark.skipif(not shipped_checkpoints_exist("hand_retraction", CHECKPOINT_DIR),
                    reason="the hand task's DefGoalNet checkpoint is not in models/checkpoints")
def test_the_shipped_goal_model_reads_the_hand():
    """On six held-out scenes (test-split seeds; the demonstrator's records as ``collect``
    writes them), the shipped DefGoalNet's goal is closer to the demonstrated shape with the
    scene's own hand than with the next scene's hand (tissue cloud kept, hand cloud swapped).
    A context-blind model (the mean goal, a model that ignores its context encoder) gives the
    same goal both ways and fails. On the 100 test scenes the shipped model's median mean NN
    distance is 4.2 mm with its own hand and 7.3 mm with another's, closer on 87 of them
    (docs/results.md#hand-conditioned-retraction)."""
    from defgoal_sys.constants import TEST_SEED_OFFSET
    from defgoal_sys.data.demonstrations import run_hand_retraction_demonstration
    from defgoal_sys.nets.processor import GoalPredictorPipeline, downsample_cloud
    from defgoal_sys.ops.chamfer import mean_nn_distance_m

    pipeline = GoalPredictorPipeline.from_checkpoint(CHECKPOINT_DIR / "hand_retraction_defgoalnet.pt")
    records = [run_hand_retraction_demonstration(TEST_SEED_OFFSET + index) for index in range(6)]

    own, other = [], []
    for index, record in enumerate(records):
        reference = downsample_cloud(record.final_object_cloud, pipeline.num_points)
        swapped = records[(index + 1) % len(records)].context_cloud
        own.append(1e3 * mean_nn_distance_m(pipeline.predict(record.initial_object_cloud, record.context_cloud), reference))
        other.append(1e3 * mean_nn_distance_m(pipeline.predict(record.initial_object_cloud, swapped), reference))
    assert sum(a < b for a, b in zip(own, other)) >= 5, (own, other)
    assert np.median(own) < 0.8 * np.median(other), (own, other)
