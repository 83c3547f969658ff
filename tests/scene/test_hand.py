"""Tests for the parametric hand: URDF, Drake kinematics vs the numpy FK, sizes, locking,
rendering and input validation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import Box, Capsule, Role, SceneGraph, SceneGraphConfig, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    DiscreteContactSolver,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from defgoal_sys.scene.hand import (
    HAND_DENSITY_KG_M3,
    HAND_FINGERTIP_KEYPOINTS,
    HAND_FINGERS,
    HAND_JOINT_LIMITS,
    HAND_JOINT_NAMES,
    HAND_KEYPOINT_FRAMES,
    HAND_LONG_FINGERS,
    HAND_MCP_KEYPOINTS,
    HAND_SAMPLE_RANGES,
    AddHand,
    HandError,
    HandHandles,
    HandPose,
    HandShape,
    MakeHandRestingPose,
    SetHandPose,
    hand_direction_W,
    hand_joint_positions,
    hand_keypoints_W,
    hand_urdf_text,
    link_masses_kg,
    main,
    sample_hand_shape,
)

HAND_LABEL = 77
BASE_LABEL = 40


def _random_pose(rng: np.random.Generator) -> HandPose:
    return HandPose(*(float(value) for value in rng.uniform(0.0, 1.0, size=3)))


def _random_placement(rng: np.random.Generator) -> RigidTransform:
    return RigidTransform(RollPitchYaw(*rng.uniform(-math.pi, math.pi, size=3)),
                          rng.uniform(-0.5, 0.5, size=3))


def _hand_plant(shape: HandShape, X_W_palm: RigidTransform, time_step: float = 0.0,
                base: bool = False):
    """(builder, plant, scene_graph, handles) with one hand; plant finalized."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, discrete_contact_approximation="sap"),
        SceneGraphConfig(), builder)
    if base:
        from defgoal_sys.scene.builder import AddBase

        AddBase(plant, size_m=(0.8, 0.8, 0.05), label=BASE_LABEL, properties=None)
    handles = AddHand(plant, shape=shape, X_W_palm=X_W_palm, label=HAND_LABEL)
    plant.Finalize()
    return builder, plant, scene_graph, handles


def _drake_keypoints_W(plant, context, handles: HandHandles) -> dict[str, np.ndarray]:
    return {name: frame.CalcPoseInWorld(context).translation()
            for name, frame in handles.keypoint_frames.items()}


# --- URDF and model content. -----------------------------------------------------------------
def test_urdf_parses_with_expected_links_joints_and_no_collision() -> None:
    text = hand_urdf_text()
    assert "<collision" not in text and "<mesh" not in text and "<transmission" not in text
    assert "never touches" in text  # the comment explaining the missing collision geometry
    plant = MultibodyPlant(time_step=0.0)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    (instance,) = Parser(plant).AddModelsFromString(text, "urdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("palm", instance))
    plant.Finalize()
    assert plant.num_bodies() == 1 + 27  # world + palm, palm_centre, 5 x 5 finger links
    assert plant.num_joints() == 20 + 6 + 1  # revolute, URDF fixed, the palm weld
    assert plant.num_positions() == plant.num_velocities() == 20 == len(HAND_JOINT_NAMES)
    assert plant.num_actuators() == 0
    revolute = [plant.get_joint(index) for index in plant.GetJointIndices(instance)
                if plant.get_joint(index).type_name() == "revolute"]
    assert sorted(joint.name() for joint in revolute) == sorted(HAND_JOINT_NAMES)
    for joint in revolute:
        assert HAND_JOINT_NAMES[joint.position_start()] == joint.name()  # position order
        lower, upper = HAND_JOINT_LIMITS[joint.name()]
        np.testing.assert_allclose(joint.position_lower_limits(), [lower])
        np.testing.assert_allclose(joint.position_upper_limits(), [upper])
    inspector = scene_graph.model_inspector()
    assert inspector.NumGeometriesWithRole(Role.kProximity) == 0
    assert inspector.NumGeometriesWithRole(Role.kIllustration) == 21  # palm + 5 x 4
    assert inspector.NumGeometriesWithRole(Role.kPerception) == 21


def test_joint_limits_are_anatomical() -> None:
    for finger in HAND_LONG_FINGERS:
        mcp_upper = HAND_JOINT_LIMITS[f"{finger}_mcp_flexion"][1]
        assert mcp_upper == pytest.approx(math.radians(90), abs=0.1)
        assert math.radians(100) <= HAND_JOINT_LIMITS[f"{finger}_pip"][1] <= math.radians(115)
        assert math.radians(70) <= HAND_JOINT_LIMITS[f"{finger}_dip"][1] <= math.radians(90)
        assert HAND_JOINT_LIMITS[f"{finger}_mcp_flexion"][0] < 0.0  # some hyperextension
        low, high = HAND_JOINT_LIMITS[f"{finger}_mcp_abduction"]
        assert -0.5 < low < 0.0 < high < 0.5
    assert HAND_JOINT_LIMITS["thumb_ip"][1] <= math.radians(90)


def test_every_link_mass_positive_inertia_valid_and_hand_mass_plausible() -> None:
    shape = HandShape()
    plant = MultibodyPlant(time_step=0.0)
    (instance,) = Parser(plant).AddModelsFromString(hand_urdf_text(shape), "urdf")
    plant.Finalize()
    masses = link_masses_kg(shape)
    massless = {"palm_centre", *HAND_FINGERTIP_KEYPOINTS}
    for body_index in plant.GetBodyIndices(instance):
        body = plant.get_body(body_index)
        if body.name() in massless:
            assert body.default_mass() == 0.0, body.name()
            continue
        assert body.default_mass() > 0.0, body.name()
        assert body.default_mass() == pytest.approx(masses[body.name()], rel=1e-12)
        inertia = body.default_spatial_inertia()
        assert inertia.IsPhysicallyValid(), body.name()
        moments = np.linalg.eigvalsh(body.default_rotational_inertia().CopyToFullMatrix3())
        assert np.all(moments > 0.0) and moments[0] + moments[1] >= moments[2] * (1 - 1e-12)
    total = plant.CalcTotalMass(plant.CreateDefaultContext())
    assert 0.3 < total < 0.5, total  # adult hand ~0.4 kg
    assert total == pytest.approx(sum(masses.values()), rel=1e-12)
    assert plant.GetBodyByName("palm").default_mass() > 0.4 * total


def test_capsule_inertia_matches_drake_solid_capsule() -> None:
    """Independent check of the URDF inertia formula: Drake's own uniform solid capsule."""
    shape = HandShape()
    plant = MultibodyPlant(time_step=0.0)
    Parser(plant).AddModelsFromString(hand_urdf_text(shape), "urdf")
    plant.Finalize()
    radius = shape.segment_radii("middle")[0]
    length = shape.segment_lengths("middle")[0]
    # Capsule along the link's +x from x = 0 to the PIP; Drake's SolidCapsule is along z.
    expected = SpatialInertia.SolidCapsuleWithDensity(
        HAND_DENSITY_KG_M3, radius, length, [1.0, 0.0, 0.0])
    body = plant.GetBodyByName("middle_proximal")
    actual = body.default_spatial_inertia()
    assert actual.get_mass() == pytest.approx(expected.get_mass(), rel=1e-12)
    np.testing.assert_allclose(actual.get_com(), [0.5 * length, 0.0, 0.0], atol=1e-15)
    about_com = actual.Shift(actual.get_com())
    np.testing.assert_allclose(about_com.CalcRotationalInertia().CopyToFullMatrix3(),
                               expected.CalcRotationalInertia().CopyToFullMatrix3(),
                               rtol=1e-9, atol=1e-15)


# --- Kinematics: Drake vs the independent numpy FK. ---------------------------------------------
def test_drake_keypoint_frames_match_numpy_forward_kinematics() -> None:
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(4):
        shape = sample_hand_shape(rng)
        X_W_palm = _random_placement(rng)
        _, plant, _, handles = _hand_plant(shape, X_W_palm)
        context = plant.CreateDefaultContext()
        poses = [HandPose(), HandPose(1.0, 1.0, 1.0)] + [_random_pose(rng) for _ in range(4)]
        for pose in poses:
            SetHandPose(plant, context, handles, pose)
            expected = hand_keypoints_W(shape, pose, X_W_palm)
            actual = _drake_keypoints_W(plant, context, handles)
            assert set(actual) == set(expected) == set(HAND_KEYPOINT_FRAMES)
            assert set(HAND_FINGERTIP_KEYPOINTS + HAND_MCP_KEYPOINTS) <= set(expected)
            worst = max(worst, max(float(np.linalg.norm(actual[name] - expected[name]))
                                   for name in expected))
    assert worst <= 1e-6, worst


def test_every_pose_parameter_moves_its_keypoints() -> None:
    """Guard for the FK comparison: each parameter changes the keypoints it should."""
    shape, X = HandShape(), RigidTransform()
    flat = hand_keypoints_W(shape, HandPose(), X)

    def moved(pose: HandPose) -> set[str]:
        points = hand_keypoints_W(shape, pose, X)
        return {name for name in points if np.linalg.norm(points[name] - flat[name]) > 1e-4}

    tips = {f"{finger}_tip" for finger in HAND_LONG_FINGERS}
    assert tips | {"thumb_tip"} <= moved(HandPose(curl=0.5))
    assert {"index_tip", "ring_tip", "little_tip"} <= moved(HandPose(spread=0.5))
    assert "middle_tip" not in moved(HandPose(spread=0.5))  # the middle finger is the axis
    assert moved(HandPose(thumb_abduction=0.5)) == {"thumb_mcp", "thumb_ip", "thumb_tip"}
    for name in ("wrist", "palm_centre", "thumb_cmc", *(f"{f}_mcp" for f in HAND_LONG_FINGERS)):
        assert name not in moved(HandPose(1.0, 1.0, 1.0))  # palm-fixed


def test_joint_rule_flat_is_zero_and_extremes_within_limits() -> None:
    shape = HandShape()
    assert all(angle == 0.0 for angle in hand_joint_positions(shape, HandPose()).values())
    for pose in (HandPose(1.0, 1.0, 1.0), HandPose(1.0, 0.0, 0.0), HandPose(0.0, 1.0, 1.0)):
        angles = hand_joint_positions(shape, pose)
        assert tuple(angles) == HAND_JOINT_NAMES
        for name, angle in angles.items():
            lower, upper = HAND_JOINT_LIMITS[name]
            assert lower <= angle <= upper, (name, angle)
    fist = hand_joint_positions(shape, HandPose(curl=1.0))
    half = hand_joint_positions(shape, HandPose(curl=0.5))
    assert all(fist[name] == pytest.approx(2.0 * half[name]) for name in HAND_JOINT_NAMES)


# --- Sizes. -----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flat_hand_length_and_breadth_match_shape(seed: int) -> None:
    shape = HandShape() if seed == 0 else sample_hand_shape(np.random.default_rng(seed))
    X_W_palm = _random_placement(np.random.default_rng(100 + seed))
    points = hand_keypoints_W(shape, HandPose(), X_W_palm)
    y_W = X_W_palm.rotation().matrix()[:, 1]
    length = np.linalg.norm(points["middle_tip"] - points["wrist"])
    assert length == pytest.approx(shape.hand_length_m, abs=2e-3)
    # Breadth across the metacarpal heads: MCP centre span + the two outer finger radii.
    breadth = (float(np.dot(points["index_mcp"] - points["little_mcp"], y_W))
               + shape.segment_radii("index")[0] + shape.segment_radii("little")[0])
    assert breadth == pytest.approx(shape.hand_breadth_m, abs=2e-3)
    # Anatomical order of the fingertips along the hand axis; thumb shortest reach.
    x_W = X_W_palm.rotation().matrix()[:, 0]
    reach = {f: float(np.dot(points[f"{f}_tip"] - points["wrist"], x_W)) for f in HAND_FINGERS}
    assert reach["middle"] > reach["ring"] > reach["index"] > reach["little"] > reach["thumb"]
    assert 0.005 < reach["middle"] - reach["index"] < 0.02
    assert 0.025 < reach["middle"] - reach["little"] < 0.05
    # Middle finger (MCP to tip) ~55% of the hand length, palm ~45%.
    finger = np.linalg.norm(points["middle_tip"] - points["middle_mcp"])
    assert finger / shape.hand_length_m == pytest.approx(0.555, abs=0.01)
    # The thumb sits radially (+y) of the index.
    assert float(np.dot(points["thumb_tip"] - points["index_tip"], y_W)) > 0.02


def test_fist_brings_fingertips_to_the_palm() -> None:
    shape = HandShape()
    X = RigidTransform()
    flat = hand_keypoints_W(shape, HandPose(), X)
    fist = hand_keypoints_W(shape, HandPose(curl=1.0), X)
    palmar_z = -0.5 * shape.palm_thickness_m
    for finger in HAND_LONG_FINGERS:
        tip = fist[f"{finger}_tip"]
        assert np.linalg.norm(flat[f"{finger}_tip"] - flat["palm_centre"]) > 0.09
        assert np.linalg.norm(tip - fist["palm_centre"]) < 0.05
        assert 0.0 < tip[0] < shape.palm_length_m  # over the palm
        # Fingertip axis within 2 cm of the palmar surface, on the palmar side.
        assert palmar_z - 0.02 < tip[2] < palmar_z
    assert np.linalg.norm(fist["thumb_tip"] - fist["palm_centre"]) < 0.09
    assert fist["thumb_tip"][2] < palmar_z  # the thumb folds in front of the palm


# --- Placement helpers. --------------------------------------------------------------------
def test_hand_direction_is_the_projected_wrist_to_middle_mcp() -> None:
    shape = HandShape()
    for yaw in (0.0, 0.7, -2.5):
        X = RigidTransform(RotationMatrix.MakeZRotation(yaw), [0.1, -0.2, 0.02])
        np.testing.assert_allclose(hand_direction_W(shape, X), [math.cos(yaw), math.sin(yaw), 0],
                                   atol=1e-12)
    X = RigidTransform(RollPitchYaw(0.4, -0.6, 1.1), [0.0, 0.0, 0.1])
    _, plant, _, handles = _hand_plant(shape, X)
    context = plant.CreateDefaultContext()
    SetHandPose(plant, context, handles, HandPose(0.8, 0.9, 0.3))
    points = _drake_keypoints_W(plant, context, handles)
    direction = points["middle_mcp"] - points["wrist"]
    direction[2] = 0.0
    np.testing.assert_allclose(hand_direction_W(shape, X), direction / np.linalg.norm(direction),
                               atol=1e-9)
    tilted = hand_direction_W(shape, X, plane_normal_W=[0.0, 1.0, 1.0])
    assert abs(float(np.dot(tilted, [0.0, 1.0, 1.0]))) < 1e-12
    assert np.linalg.norm(tilted) == pytest.approx(1.0)


def _lowest_visual_z(plant, scene_graph, context, handles) -> float:
    """Lowest world z of the hand's visual solids, from Drake's geometry poses and shapes."""
    inspector = scene_graph.model_inspector()
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    lowest = math.inf
    for body_index in plant.GetBodyIndices(handles.model_instance):
        for geometry_id in plant.GetVisualGeometriesForBody(plant.get_body(body_index)):
            X_WG = query.GetPoseInWorld(geometry_id)
            R, p = X_WG.rotation().matrix(), X_WG.translation()
            shape = inspector.GetShape(geometry_id)
            if isinstance(shape, Box):
                half = 0.5 * np.array([shape.width(), shape.depth(), shape.height()])
                z = p[2] - float(np.abs(R[2, :]) @ half)
            elif isinstance(shape, Capsule):
                z = p[2] - 0.5 * shape.length() * abs(R[2, 2]) - shape.radius()
            else:
                assert isinstance(shape, Sphere)
                z = p[2] - shape.radius()
            lowest = min(lowest, z)
    return lowest


@pytest.mark.parametrize("palm_up", [False, True])
def test_resting_pose_puts_the_lowest_surface_on_the_base(palm_up: bool) -> None:
    shape = sample_hand_shape(np.random.default_rng(5))
    for pose in (HandPose(), HandPose(curl=1.0, spread=0.3, thumb_abduction=0.6)):
        X = MakeHandRestingPose(shape, pose, p_W_xy=[0.05, -0.1], yaw_rad=0.9,
                                palm_up=palm_up, base_z_m=0.01)
        np.testing.assert_allclose(X.translation()[:2], [0.05, -0.1])
        np.testing.assert_allclose(hand_direction_W(shape, X), [math.cos(0.9), math.sin(0.9), 0],
                                   atol=1e-12)
        z_P_W = X.rotation().matrix()[:, 2]
        assert z_P_W[2] == pytest.approx(-1.0 if palm_up else 1.0)
        builder, plant, scene_graph, handles = _hand_plant(shape, X)
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        SetHandPose(plant, plant.GetMyMutableContextFromRoot(context), handles, pose)
        lowest = _lowest_visual_z(plant, scene_graph, context, handles)
        assert lowest == pytest.approx(0.01, abs=1e-9)
    flat = MakeHandRestingPose(shape, HandPose(), p_W_xy=[0, 0], yaw_rad=0.0, palm_up=palm_up)
    # A flat hand lies on its palm box (palm down: the thenar at most flush with it).
    assert flat.translation()[2] == pytest.approx(0.5 * shape.palm_thickness_m, abs=1e-12)


# --- Locking under gravity (SAP). ------------------------------------------------------------
def _simulate_hand(pose: HandPose, lock: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q set, q after 0.5 s, v after) for a palm-down hand, SAP dt 0.02 s, gravity on."""
    shape = HandShape()
    X = MakeHandRestingPose(shape, pose, p_W_xy=[0.0, 0.0], yaw_rad=0.3)
    builder, plant, _, handles = _hand_plant(shape, X, time_step=0.02)
    assert plant.time_step() == 0.02
    assert plant.get_discrete_contact_solver() == DiscreteContactSolver.kSap
    np.testing.assert_allclose(plant.gravity_field().gravity_vector(), [0, 0, -9.81])
    simulator = Simulator(builder.Build())
    context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    if lock:
        angles = SetHandPose(plant, context, handles, pose)
        assert all(handles.joints[name].is_locked(context) for name in HAND_JOINT_NAMES)
    else:
        angles = hand_joint_positions(shape, pose)
        for name, angle in angles.items():
            handles.joints[name].set_angle(context, angle)
    q_set = np.array([angles[name] for name in HAND_JOINT_NAMES])
    np.testing.assert_array_equal(plant.GetPositions(context, handles.model_instance), q_set)
    simulator.AdvanceTo(0.5)
    return (q_set, plant.GetPositions(context, handles.model_instance),
            plant.GetVelocities(context, handles.model_instance))


def test_locked_joints_stay_put_under_gravity_in_sap() -> None:
    pose = HandPose(curl=0.4, spread=0.6, thumb_abduction=0.5)
    q_set, q, v = _simulate_hand(pose, lock=True)
    assert np.max(np.abs(q - q_set)) <= 1e-6
    assert np.max(np.abs(v)) <= 1e-6


def test_unlocked_joints_fall_under_gravity() -> None:
    """Guard for the test above: without the locks gravity does move the fingers."""
    q_set, q, _ = _simulate_hand(HandPose(curl=0.4, spread=0.6, thumb_abduction=0.5), lock=False)
    assert np.max(np.abs(q - q_set)) > 0.05


# --- Rendering. ------------------------------------------------------------------------------
def _hand_label_pixels(shape: HandShape, pose: HandPose, palm_up: bool) -> tuple[int, int, set]:
    """(hand pixels, base pixels, labels seen) of a top-down label image of a resting hand."""
    from defgoal_sys.scenario import aimed_camera
    from defgoal_sys.scene.builder import AddCamera

    X = MakeHandRestingPose(shape, pose, p_W_xy=[-0.09, 0.0], yaw_rad=0.0, palm_up=palm_up)
    builder, plant, scene_graph, handles = _hand_plant(shape, X, time_step=0.02, base=True)
    camera = aimed_camera("top", [0.0, 0.0, 0.45], [0.0, 0.0, 0.0], width=160, height=120,
                          fov_y_deg=45.0, depth_range_m=[0.05, 1.0])
    sensor, _ = AddCamera(builder, scene_graph, camera)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    SetHandPose(plant, plant.GetMyMutableContextFromRoot(context), handles, pose)
    inspector = scene_graph.model_inspector()
    for body_index in plant.GetBodyIndices(handles.model_instance):
        for geometry_id in plant.GetVisualGeometriesForBody(plant.get_body(body_index)):
            label = inspector.GetPerceptionProperties(geometry_id).GetProperty("label", "id")
            assert int(label) == HAND_LABEL
    labels = sensor.label_image_output_port().Eval(sensor.GetMyContextFromRoot(context)).data
    return (int(np.count_nonzero(labels == HAND_LABEL)),
            int(np.count_nonzero(labels == BASE_LABEL)), set(np.unique(labels).tolist()))


@pytest.mark.parametrize("palm_up", [False, True])
def test_label_image_shows_the_hand_and_a_fist_covers_less(palm_up: bool) -> None:
    shape = HandShape()
    flat, base, seen = _hand_label_pixels(shape, HandPose(), palm_up)
    fist, _, _ = _hand_label_pixels(shape, HandPose(curl=1.0), palm_up)
    assert seen == {HAND_LABEL, BASE_LABEL}  # the base fills the rest of the view
    # Flat hand ~0.185 x 0.083 m seen from 0.45 m: ~600 px of the 19,200.
    assert 300 < flat < 2000 and base > 10 * flat
    assert fist < 0.85 * flat, (flat, fist)


# --- Sampling, CLI, bad input. ---------------------------------------------------------------
def test_sample_hand_shape_is_seeded_and_within_adult_ranges() -> None:
    shapes = [sample_hand_shape(np.random.default_rng(seed)) for seed in range(50)]
    assert sample_hand_shape(np.random.default_rng(3)) == shapes[3]
    for field, (lower, upper) in HAND_SAMPLE_RANGES.items():
        values = np.array([getattr(shape, field) for shape in shapes])
        assert np.all((values >= lower) & (values <= upper)), field
        assert values.max() - values.min() > 0.5 * (upper - lower), field
    for shape in shapes[:10]:
        assert 0.3 < sum(link_masses_kg(shape).values()) < 0.55
        assert "<robot name=\"hand\"" in hand_urdf_text(shape)


def test_cli_writes_the_default_urdf(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sub" / "hand.urdf"
    assert main([str(out)]) == 0
    assert json.loads(capsys.readouterr().out) == {"written": str(out)}
    assert out.read_text() == hand_urdf_text()
    with pytest.raises(SystemExit) as usage:  # argparse: no output path
        main([])
    assert usage.value.code == 2


@pytest.mark.parametrize("field, value, message", [
    ("curl", 1.5, r"HandPose.curl: expected a finite value in \[0.0, 1.0\], got 1.5"),
    ("curl", -0.1, r"HandPose.curl: expected a finite value in \[0.0, 1.0\], got -0.1"),
    ("spread", float("nan"), r"HandPose.spread: expected a finite value in \[0.0, 1.0\], got nan"),
    ("thumb_abduction", float("inf"),
     r"HandPose.thumb_abduction: expected a finite value .* got inf"),
    ("curl", "half", r"HandPose.curl: expected a number in \[0.0, 1.0\], got str 'half'"),
    ("curl", True, r"HandPose.curl: expected a number"),
])
def test_bad_pose_raises_naming_the_field(field: str, value, message: str) -> None:
    with pytest.raises(HandError, match=message):
        HandPose(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("hand_length_m", -0.18,
     r"HandShape.hand_length_m: expected a finite value in \[0.12, 0.26\] m, got -0.18"),
    ("hand_breadth_m", 0.0, r"HandShape.hand_breadth_m: expected .* got 0.0"),
    ("palm_thickness_m", -0.027, r"HandShape.palm_thickness_m: expected .* got -0.027"),
    ("finger_radius_m", float("nan"), r"HandShape.finger_radius_m: expected .* got nan"),
    ("hand_length_m", 1.8,
     r"HandShape.hand_length_m: expected a finite value in \[0.12, 0.26\] m, got 1.8"),
])
def test_bad_shape_raises_naming_the_field(field: str, value, message: str) -> None:
    with pytest.raises(HandError, match=message):
        HandShape(**{field: value})


def test_bad_arguments_to_the_drake_helpers() -> None:
    assert issubclass(HandError, ValueError)
    shape = HandShape()
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.02), builder)
    with pytest.raises(HandError, match="X_W_palm: expected a pydrake RigidTransform, got ndarray"):
        AddHand(plant, shape=shape, X_W_palm=np.eye(4), label=HAND_LABEL)
    with pytest.raises(HandError, match="X_W_palm: expected a finite pose"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform([np.nan, 0.0, 0.0]), label=HAND_LABEL)
    with pytest.raises(HandError,
                       match=r"label: expected an int render label in \[1, 32763\], got 0"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=0)
    with pytest.raises(HandError, match="label: expected an int render label"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=1.5)
    with pytest.raises(HandError, match="shape: expected a HandShape, got dict"):
        AddHand(plant, shape={}, X_W_palm=RigidTransform(), label=HAND_LABEL)
    with pytest.raises(HandError, match="model_name: expected a non-empty XML-safe name"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=HAND_LABEL, model_name="a b")
    handles = AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=HAND_LABEL)
    second = AddHand(plant, shape=shape, X_W_palm=RigidTransform([0.3, 0, 0]), label=HAND_LABEL,
                     model_name="hand2")
    assert second.model_instance != handles.model_instance
    with pytest.raises(HandError, match="existing 'hand'"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=HAND_LABEL)
    with pytest.raises(HandError, match="expected a finalized plant"):
        SetHandPose(plant, None, handles, HandPose())
    plant.Finalize()
    assert plant.num_positions() == 40
    with pytest.raises(HandError, match="not finalized"):
        AddHand(plant, shape=shape, X_W_palm=RigidTransform(), label=HAND_LABEL, model_name="h3")
    with pytest.raises(HandError, match="pose: expected a HandPose, got float"):
        SetHandPose(plant, plant.CreateDefaultContext(), handles, 0.5)
    with pytest.raises(HandError, match="registered with a SceneGraph"):
        AddHand(MultibodyPlant(time_step=0.0), shape=shape, X_W_palm=RigidTransform(),
                label=HAND_LABEL)
    with pytest.raises(HandError, match="not along the plane normal"):
        hand_direction_W(shape, RigidTransform(RotationMatrix.MakeYRotation(math.pi / 2)))
    with pytest.raises(HandError, match="plane_normal_W: expected a finite non-zero"):
        hand_direction_W(shape, RigidTransform(), plane_normal_W=[0.0, 0.0, 0.0])
    with pytest.raises(HandError, match=r"p_W_xy: expected a finite \(2,\) vector"):
        MakeHandRestingPose(shape, HandPose(), p_W_xy=[0.0, 0.0, 0.0], yaw_rad=0.0)
    with pytest.raises(HandError, match="yaw_rad: expected a finite value"):
        MakeHandRestingPose(shape, HandPose(), p_W_xy=[0.0, 0.0], yaw_rad=float("nan"))
    with pytest.raises(HandError, match="rng: expected a numpy Generator"):
        sample_hand_shape(3)
    with pytest.raises(HandError, match="finger: expected one of"):
        shape.segment_lengths("pinky")
    with pytest.raises(HandError, match="model_name: expected a non-empty XML-safe name"):
        hand_urdf_text(shape, "")
