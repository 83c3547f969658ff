"""Scenario loading and validation: every bad value names its key, value and expectation."""

import textwrap

import numpy as np
import pytest

from pydrake.systems.sensors import CameraConfig

from defgoal_sys.scenario import (
    DIAGRAMS_DIR,
    TASK_CONFIGS,
    RetractionTask,
    ScenarioError,
    camera_pose,
    load_scenario,
    look_at,
    parse_overrides,
    parse_scenario_tree,
    project_point,
    scenario_to_yaml,
)
from defgoal_sys.tasks.registry import TASK_NAMES, task_info
from defgoal_sys.tasks.scenes import SCENE_RULES


def test_default_retraction_scenario_loads():
    scenario = load_scenario(task="retraction")
    assert isinstance(scenario.task, RetractionTask) and scenario.task_name == "retraction"
    assert scenario.discrete_contact_approximation == "sap"
    assert scenario.tissue.divisions == [10, 8, 2]
    assert 0 < scenario.tissue.poisson_ratio < 0.5
    assert scenario.task.kidney.length_m.min == pytest.approx(0.10)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_every_registered_task_has_a_scenario_and_scene_rules(task):
    scenario = load_scenario(task=task)
    assert scenario.task_name == task and task in SCENE_RULES
    assert task in [kind.name for kind in TASK_CONFIGS]
    assert task_info(task).num_arms in (1, 2)
    assert task_info(task).shares_policy_with in (None, *TASK_NAMES)


def test_an_unregistered_task_is_refused_with_the_list():
    assert set(SCENE_RULES) == set(TASK_NAMES)
    with pytest.raises(ValueError, match=r"task: expected one of \('retraction', 'wrapping', 'hand_retraction'\)"):
        task_info("folding")
    with pytest.raises(ScenarioError, match="'retraction', 'wrapping' or 'hand_retraction'"):
        load_scenario(task="retraction", overrides={"task": "folding"})


@pytest.mark.parametrize(
    ("overrides", "key", "fragment"),
    [
        ({"task.kidney.length_m": {"min": -0.1, "max": 0.12}}, "task.kidney.length_m.min", "positive"),
        ({"tissue.width_m": {"min": 0.12, "max": 0.10}}, "tissue.width_m", "min <= max"),
        ({"tissue.poisson_ratio": 0.5}, "tissue.poisson_ratio", "[0, 0.5)"),
        ({"tissue.poisson_ratio": 0.7}, "tissue.poisson_ratio", "[0, 0.5)"),
        ({"tissue.divisions": [4, 0, 1]}, "tissue.divisions", "integers >= 1"),
        ({"tissue.material_model": "rubber"}, "tissue.material_model", "one of"),
        ({"time_step_s": 0.0}, "time_step_s", "positive"),
        ({"discrete_contact_approximation": "tamsi"}, "discrete_contact_approximation", "one of"),
        ({"cameras": [{"name": "away", "X_PB": {"translation": [0, 0, 0.3]}, "renderer_name": "vtk",
                       "depth": True, "label": True}]},  # looks up, away from the kidney
         "cameras[0]", "sees the scene"),
        ({"cameras": []}, "cameras", "at least one camera"),
        ({"demonstrator.sweep_deg": 400}, "demonstrator.sweep_deg", "(0, 170]"),
        ({"servo.keep_out": True}, "servo.keep_out", "false outside the wrapping task"),
        ({"servo.keep_out_clearance_m": -0.001}, "servo.keep_out_clearance_m", "a distance >= 0"),
        ({"servo.keep_out_axial_band_m": float("nan")}, "servo.keep_out_axial_band_m", "a finite distance"),
        ({"servo.keep_out_floor_below_grasp_m": float("inf")}, "servo.keep_out_floor_below_grasp_m",
         "a finite distance"),
        ({"servo.refine_method": "newton"}, "servo.refine_method", "one of"),
        ({"servo.refine_min_step_m": 0.0}, "servo.refine_min_step_m", "a length > 0"),
        ({"servo.refine_step_m": 0.0019}, "servo.refine_step_m", ">= servo.refine_min_step_m"),
        ({"servo.end_pose_switch_step_m": 0.0}, "servo.end_pose_switch_step_m", "a length > 0"),
        ({"servo.end_pose": True, "servo.end_pose_model": ""}, "servo.end_pose_model", "a regressor file"),
        ({"servo.settle_speed_m_s": -0.1}, "servo.settle_speed_m_s", "a speed >= 0"),
    ],
)
def test_invalid_values_name_key_value_and_expectation(overrides, key, fragment):
    with pytest.raises(ScenarioError) as info:
        load_scenario(task="retraction", overrides=overrides)
    message = str(info.value)
    assert f"'{key}'" in message
    assert fragment in message


def test_unknown_key_is_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(textwrap.dedent("""
        task: !RetractionTask {}
        tissue:
          youngs_modulus_pa: 3.0e4
          stiffnes: 2
    """))
    with pytest.raises(ScenarioError, match="stiffnes"):
        load_scenario(path)


def test_wrong_type_and_missing_file_are_rejected(tmp_path):
    path = tmp_path / "typed.yaml"
    path.write_text("time_step_s: fast\n")
    with pytest.raises(ScenarioError, match="typed.yaml"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(tmp_path / "list.yaml")


def test_overrides_parse_yaml_values():
    parsed = parse_overrides(["tissue.divisions=[4, 3, 1]", "time_step_s=0.01", "task=retraction"])
    assert parsed == {"tissue.divisions": [4, 3, 1], "time_step_s": 0.01, "task": "retraction"}
    with pytest.raises(ScenarioError, match="key=value"):
        parse_overrides(["tissue.divisions"])
    scenario = load_scenario(task="retraction", overrides={key: parsed[key] for key in ("tissue.divisions", "time_step_s")})
    assert scenario.tissue.divisions == [4, 3, 1]
    assert scenario.time_step_s == 0.01


def _shipped_camera(**changes) -> dict:
    """The shipped retraction camera's YAML block (tags kept) with ``changes`` applied."""
    camera = parse_scenario_tree((DIAGRAMS_DIR / "retraction.yaml").read_text())["cameras"][0]
    camera.update(changes)
    return camera


@pytest.mark.parametrize(
    ("camera", "key", "fragment"),
    [
        (_shipped_camera(xyz_m=[0, 0.22, 0.3], target_xyz_m=[0, 0, 0.02]), "cameras[0]", "a Drake CameraConfig"),
        (_shipped_camera(label=False), "cameras[0].depth/label", "both true"),
        (_shipped_camera(renderer_name="gl"), "cameras[0].renderer_name/renderer_class", "renderer_name 'vtk'"),
        (_shipped_camera(z_near=2.0, z_far=1.0), "cameras['overhead']", "a camera config Drake accepts"),
        (_shipped_camera(width=8), "cameras[0].width/height", "at least 16 x 16"),
        (_shipped_camera(X_PB={"base_frame": "psm_tool", "translation": [0, 0, 0.3]}),
         "cameras['overhead'].X_PB.base_frame", "the world frame"),
        (_shipped_camera(X_BD={"translation": [0.01, 0, 0]}), "cameras['overhead'].X_BD", "the identity"),
    ],
)
def test_cameras_are_drake_camera_configs_checked_with_their_key(camera, key, fragment):
    with pytest.raises(ScenarioError) as info:
        load_scenario(task="retraction", overrides={"cameras": [camera]})
    message = str(info.value)
    assert f"'{key}'" in message or f"{key}:" in message, message
    assert fragment in message, message


def test_scenario_cameras_are_drake_configs_with_the_shipped_intrinsics():
    camera = load_scenario(task="hand_retraction").cameras[0]
    assert isinstance(camera, CameraConfig)
    assert (camera.width, camera.height, camera.z_near, camera.z_far) == (320, 240, 0.05, 1.5)
    _, depth = camera.MakeCameras()
    assert depth.core().intrinsics().fov_y() == pytest.approx(1.0471975511965976)  # 60 deg


def test_default_camera_sees_the_kidney_centre():
    scenario = load_scenario(task="retraction")
    camera = scenario.cameras[0]
    pixel, depth = project_point(camera, [0.0, 0.0, 0.01])
    assert depth > 0
    assert 0 <= pixel[0] < camera.width and 0 <= pixel[1] < camera.height


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_task_block_is_a_tagged_union_that_round_trips(task, tmp_path):
    scenario = load_scenario(task=task)
    path = tmp_path / "round_trip.yaml"
    path.write_text(scenario_to_yaml(scenario))
    loaded = load_scenario(path)
    assert loaded.task == scenario.task
    # Drake's CameraConfig compares by identity; its YAML compares by value.
    assert scenario_to_yaml(loaded) == scenario_to_yaml(scenario)


def test_a_task_block_of_another_kind_or_an_old_flat_file_is_refused(tmp_path):
    path = tmp_path / "flat.yaml"
    path.write_text("task: retraction\n")
    with pytest.raises(ScenarioError, match=r"'task' = 'retraction': expected a task block tagged with its kind"):
        load_scenario(path)
    path.write_text("task: !FoldingTask {}\n")
    with pytest.raises(ScenarioError, match="FoldingTask"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match=r"'kidney' = '...': expected the block under its task, 'task: !RetractionTask"):
        load_scenario(task="retraction", overrides={"kidney.resolution": 6})
    with pytest.raises(ScenarioError, match=r"hand_scene.*unknown"):
        load_scenario(task="retraction", overrides={"task.hand_scene.gap_m": {"min": 0.0, "max": 0.01}})


@pytest.mark.parametrize(("task", "target_W"), [("retraction", [0.0, 0.0, 0.02]), ("wrapping", [0.0, 0.0, 0.02]),
                                                ("hand_retraction", [0.0, 0.06, 0.0])])
def test_shipped_cameras_look_at_their_targets_with_the_world_up(task, target_W):
    camera = load_scenario(task=task).cameras[0]
    X_WC = camera_pose(camera)
    expected = look_at(X_WC.translation(), target_W)
    np.testing.assert_allclose(X_WC.rotation().matrix(), expected.rotation().matrix(), atol=1e-12)
    pixel, _ = project_point(camera, target_W)
    np.testing.assert_allclose(pixel, [camera.width / 2, camera.height / 2], atol=1e-6)
