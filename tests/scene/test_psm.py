"""Tests for the dVRK PSM URDF generator and its Drake loading helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import Role, SceneGraphConfig
from pydrake.geometry import Box as DrakeBox
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from defgoal_sys.scene.psm import (
    PSM_JOINT_NAMES,
    PSM_URDF_PATH,
    AddPsm,
    MakePsmIkPlant,
    PsmError,
    psm_urdf_text,
    write_psm_urdf,
)

# --- Independent modified-DH reference (the dVRK's published kinematics), written for this test.
# (alpha, a, d, theta_offset, is_prismatic) per joint, base to tip.
_DH_TABLE = (
    (math.pi / 2, 0.0, 0.0, math.pi / 2, False),
    (-math.pi / 2, 0.0, 0.0, -math.pi / 2, False),
    (math.pi / 2, 0.0, -0.4318, 0.0, True),
    (0.0, 0.0, 0.4162, 0.0, False),
    (-math.pi / 2, 0.0, 0.0, -math.pi / 2, False),
    (-math.pi / 2, 0.0091, 0.0, -math.pi / 2, False),
)
_LIMITS = {
    "outer_yaw": (-1.59, 1.59),
    "outer_pitch": (-0.925, 0.925),
    "outer_insertion": (0.0, 0.24),
    "outer_roll": (-4.54, 4.54),
    "outer_wrist_pitch": (-1.40, 1.40),
    "outer_wrist_yaw": (-1.40, 1.40),
    "jaw": (-0.70, 1.40),
}


def _modified_dh_step(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)`` as one closed-form 4x4 matrix."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -sa * d],
        [st * sa, ct * sa, ca, ca * d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _reference_frames(q: np.ndarray) -> list[np.ndarray]:
    """``T_0i`` (4x4) for i = 1..6 given the six arm joint values ``q`` (6,)."""
    transform = np.eye(4)
    frames = []
    for (alpha, a, d, offset, prismatic), q_i in zip(_DH_TABLE, q):
        theta = offset if prismatic else q_i + offset
        length = q_i + d if prismatic else d
        transform = transform @ _modified_dh_step(alpha, a, theta, length)
        frames.append(transform)
    return frames


def _random_arm_configurations(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    bounds = np.array([_LIMITS[name] for name in PSM_JOINT_NAMES[:6]])
    return rng.uniform(bounds[:, 0], bounds[:, 1], size=(count, 6))


@pytest.fixture(scope="module")
def ik_plant():
    plant, handles = MakePsmIkPlant(RigidTransform())
    return plant, handles, plant.CreateDefaultContext()


def _set_arm(plant, context, q_arm: np.ndarray, jaw: float = 0.0) -> None:
    plant.SetPositions(context, np.concatenate([q_arm, [jaw]]))


# --- Asset and generator. ---------------------------------------------------------------
def test_committed_urdf_equals_generator_output(tmp_path: Path) -> None:
    assert PSM_URDF_PATH.read_text() == psm_urdf_text()
    written = write_psm_urdf(tmp_path / "psm.urdf")
    assert written.read_text() == PSM_URDF_PATH.read_text()


def test_urdf_has_no_collision_geometry_and_all_transmissions() -> None:
    text = psm_urdf_text()
    assert "<collision" not in text
    assert "constraint" in text  # the comment explaining why
    for joint in PSM_JOINT_NAMES:
        assert f'<joint name="{joint}">' in text  # inside its <transmission>


# --- Kinematics. --------------------------------------------------------------------------
def test_dh_matches_drake_forward_kinematics(ik_plant) -> None:
    plant, handles, context = ik_plant
    configurations = _random_arm_configurations(50, seed=7)
    worst_position, worst_angle = 0.0, 0.0
    for q_arm in configurations:
        _set_arm(plant, context, q_arm, jaw=0.3)
        X_rcm_tip = plant.CalcRelativeTransform(context, handles.rcm_frame,
                                                handles.tool_tip_frame)
        expected = _reference_frames(q_arm)[-1]
        worst_position = max(worst_position,
                             float(np.linalg.norm(X_rcm_tip.translation() - expected[:3, 3])))
        relative = X_rcm_tip.rotation().matrix().T @ expected[:3, :3]
        cosine = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
        worst_angle = max(worst_angle, float(np.arccos(cosine)))
    assert worst_position <= 1e-6
    assert worst_angle <= 1e-6


def test_reference_dh_is_not_trivially_satisfied(ik_plant) -> None:
    """Guard for the test above: a perturbed DH parameter is detected."""
    plant, handles, context = ik_plant
    q_arm = _random_arm_configurations(1, seed=3)[0]
    _set_arm(plant, context, q_arm)
    tip = plant.CalcRelativeTransform(context, handles.rcm_frame, handles.tool_tip_frame)
    perturbed = list(_DH_TABLE)
    perturbed[5] = (-math.pi / 2, 0.0092, 0.0, -math.pi / 2, False)
    transform = np.eye(4)
    for (alpha, a, d, offset, prismatic), q_i in zip(perturbed, q_arm):
        theta = offset if prismatic else q_i + offset
        transform = transform @ _modified_dh_step(alpha, a, theta, q_i + d if prismatic else d)
    assert np.linalg.norm(tip.translation() - transform[:3, 3]) > 5e-5


def test_remote_centre_of_motion(ik_plant) -> None:
    """Joints 1-3 meet at the rcm origin; the shaft line passes through it for any q."""
    plant, handles, context = ik_plant
    body_frame = {name: plant.GetBodyByName(name).body_frame()
                  for name in ("yaw_link", "pitch_link", "insertion_link", "roll_link")}
    for q_arm in _random_arm_configurations(30, seed=11):
        _set_arm(plant, context, q_arm)
        poses = {name: plant.CalcRelativeTransform(context, handles.rcm_frame, frame)
                 for name, frame in body_frame.items()}
        assert np.linalg.norm(poses["yaw_link"].translation()) < 1e-12
        assert np.linalg.norm(poses["pitch_link"].translation()) < 1e-12
        base = poses["insertion_link"].translation()
        direction = poses["insertion_link"].rotation().col(2)
        # Distance from the rcm origin to the shaft line (base + s * direction).
        distance = np.linalg.norm(base - np.dot(base, direction) * direction)
        assert distance < 1e-9
        wrist = poses["roll_link"].translation()
        assert np.dot(wrist, direction) == pytest.approx(q_arm[2] - 0.4318 + 0.4162, abs=1e-12)
        assert np.linalg.norm(np.cross(wrist, direction)) < 1e-9


def test_zero_configuration_axes_as_documented(ik_plant) -> None:
    plant, handles, context = ik_plant
    insertion = plant.GetBodyByName("insertion_link").body_frame()
    _set_arm(plant, context, np.zeros(6))
    shaft = plant.CalcRelativeTransform(context, handles.rcm_frame, insertion).rotation().col(2)
    np.testing.assert_allclose(shaft, [0.0, 0.0, -1.0], atol=1e-12)
    tip = plant.CalcRelativeTransform(context, handles.rcm_frame, handles.tool_tip_frame)
    np.testing.assert_allclose(tip.translation(), [0.0, 0.0, 0.0065], atol=1e-12)
    np.testing.assert_allclose(tip.rotation().matrix(),
                               [[-1, 0, 0], [0, 0, -1], [0, -1, 0]], atol=1e-12)
    for q_arm, sign_axis in (([0.2, 0, 0.1, 0, 0, 0], (0, +1)), ([0, 0.2, 0.1, 0, 0, 0], (1, -1))):
        _set_arm(plant, context, np.array(q_arm))
        position = plant.CalcRelativeTransform(context, handles.rcm_frame,
                                               handles.tool_tip_frame).translation()
        axis, sign = sign_axis
        assert sign * position[axis] > 0.01


def test_jaw_rotates_moving_finger_about_tool_tip_z(ik_plant) -> None:
    plant, handles, context = ik_plant
    jaw_frame = plant.GetBodyByName("jaw_link").body_frame()
    for jaw in (-0.5, 0.0, 0.7, 1.3):
        _set_arm(plant, context, _random_arm_configurations(1, seed=5)[0], jaw=jaw)
        X_tip_jaw = plant.CalcRelativeTransform(context, handles.tool_tip_frame, jaw_frame)
        assert np.linalg.norm(X_tip_jaw.translation()) < 1e-12
        expected = RotationMatrix.MakeZRotation(jaw)
        assert X_tip_jaw.rotation().IsNearlyEqualTo(expected, 1e-12)


# --- Model content. -----------------------------------------------------------------------
def test_joint_names_types_limits_and_actuators(ik_plant) -> None:
    plant, handles, _ = ik_plant
    assert plant.num_positions() == 7 and plant.num_actuators() == 7
    assert plant.GetModelInstanceName(handles.model_instance) == "psm"
    for index, name in enumerate(PSM_JOINT_NAMES):
        joint = plant.GetJointByName(name, handles.model_instance)
        assert joint.position_start() == index
        expected_type = "prismatic" if name == "outer_insertion" else "revolute"
        assert joint.type_name() == expected_type
        np.testing.assert_allclose(joint.position_lower_limits(), [_LIMITS[name][0]])
        np.testing.assert_allclose(joint.position_upper_limits(), [_LIMITS[name][1]])
        np.testing.assert_allclose(joint.revolute_axis() if expected_type == "revolute"
                                   else joint.translation_axis(), [0, 0, 1])
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices()]
    assert sorted(a.joint().name() for a in actuators) == sorted(PSM_JOINT_NAMES)
    assert all(a.effort_limit() > 0 and math.isfinite(a.effort_limit()) for a in actuators)
    assert handles.arm_joint_names == PSM_JOINT_NAMES[:6]
    assert handles.jaw_joint.name() == "jaw"


def test_masses_and_inertias_are_plausible(ik_plant) -> None:
    plant, handles, context = ik_plant
    arm_links = ("yaw_link", "pitch_link", "insertion_link")
    instrument_links = ("roll_link", "wrist_pitch_link", "wrist_yaw_link", "jaw_link")
    for name in arm_links + instrument_links:
        body = plant.GetBodyByName(name, handles.model_instance)
        mass = body.default_mass()
        low, high = (0.2, 1.2) if name in arm_links else (0.005, 0.1)
        assert low <= mass <= high, name
        inertia = body.default_rotational_inertia()
        moments = np.linalg.eigvalsh(inertia.CopyToFullMatrix3())
        assert np.all(moments > 0.0), name
        assert moments[0] + moments[1] >= moments[2] * (1 - 1e-12), name  # triangle inequality
        assert body.default_spatial_inertia().IsPhysicallyValid(), name
    assert plant.GetBodyByName("tool_tip").default_mass() == 0.0
    assert 2.0 < plant.CalcTotalMass(context) < 3.0


# --- AddPsm and control. ------------------------------------------------------------------
def _build_sim(X_W_rcm: RigidTransform, q_desired: np.ndarray, **gains):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"),
        SceneGraphConfig(), builder,
    )
    table = plant.AddRigidBody("table", SpatialInertia(1.0, np.zeros(3),
                                                       UnitInertia.SolidBox(1, 1, 0.1)))
    plant.RegisterCollisionGeometry(table, RigidTransform(), DrakeBox(1, 1, 0.1), "table",
                                    CoulombFriction(0.5, 0.5))
    plant.WeldFrames(plant.world_frame(), table.body_frame(), RigidTransform([0, 0, -0.2]))
    handles = AddPsm(plant, X_W_rcm=X_W_rcm, **gains)
    plant.Finalize()
    source = builder.AddSystem(ConstantVectorSource(np.concatenate([q_desired, np.zeros(7)])))
    builder.Connect(source.get_output_port(),
                    plant.get_desired_state_input_port(handles.model_instance))
    diagram = builder.Build()
    return diagram, plant, scene_graph, handles


def _simulate(diagram, plant, handles, q_initial: np.ndarray, duration_s: float):
    simulator = Simulator(diagram)
    plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(plant_context, handles.model_instance, q_initial)
    simulator.AdvanceTo(duration_s)
    return plant_context


X_W_RCM = RigidTransform(RollPitchYaw(0.3, -0.2, 0.5), [0.1, -0.05, 0.25])


def test_add_psm_welds_rcm_and_holds_configuration_under_gravity() -> None:
    q_desired = np.array([0.9, -0.6, 0.15, 1.0, 0.8, -0.9, 0.5])
    diagram, plant, scene_graph, handles = _build_sim(X_W_RCM, q_desired)
    context = _simulate(diagram, plant, handles, np.zeros(7), duration_s=1.5)
    X_W_rcm = plant.CalcRelativeTransform(context, plant.world_frame(), handles.rcm_frame)
    assert X_W_rcm.IsNearlyEqualTo(X_W_RCM, 1e-12)
    q = plant.GetPositions(context, handles.model_instance)
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(q - q_desired)) < 0.01  # rad / m, steady state against gravity
    assert np.max(np.abs(plant.GetVelocities(context, handles.model_instance))) < 0.05
    # Tool tip within a few millimetres of the commanded pose (kinematic reference).
    ik, ik_handles = MakePsmIkPlant(X_W_RCM)
    ik_context = ik.CreateDefaultContext()
    ik.SetPositions(ik_context, q_desired)
    p_goal = ik.CalcRelativeTransform(ik_context, ik.world_frame(), ik_handles.tool_tip_frame)
    p_now = plant.CalcRelativeTransform(context, plant.world_frame(), handles.tool_tip_frame)
    assert np.linalg.norm(p_now.translation() - p_goal.translation()) < 3e-3
    # No robot collision geometry was registered (only the table has any).
    inspector = scene_graph.model_inspector()
    robot_geometries = [
        geometry for body in plant.GetBodyIndices(handles.model_instance)
        for geometry in plant.GetCollisionGeometriesForBody(plant.get_body(body))
    ]
    assert robot_geometries == []
    assert inspector.NumGeometriesWithRole(Role.kProximity) == 1
    assert inspector.NumGeometriesWithRole(Role.kIllustration) > 5


def test_position_control_respects_joint_limits() -> None:
    beyond = np.array([2.0, 1.2, 0.35, 5.0, 1.6, -1.6, -1.0])
    diagram, plant, _, handles = _build_sim(RigidTransform([0, 0, 0.3]), beyond)
    context = _simulate(diagram, plant, handles, np.zeros(7), duration_s=1.5)
    q = plant.GetPositions(context, handles.model_instance)
    lower = np.array([_LIMITS[name][0] for name in PSM_JOINT_NAMES])
    upper = np.array([_LIMITS[name][1] for name in PSM_JOINT_NAMES])
    assert np.all(q >= lower - 2e-3) and np.all(q <= upper + 2e-3)
    # It did push to the limits it was commanded past.
    at_limit = np.where(beyond > upper, upper, lower)
    assert np.max(np.abs(q - at_limit)) < 0.02


def test_weaker_gains_give_larger_gravity_sag() -> None:
    """The kp argument reaches the actuators (a sag scales roughly with 1/kp)."""
    q_desired = np.array([0.9, -0.6, 0.15, 0.0, 0.0, 0.0, 0.0])
    sags = []
    for kp in (None, {"outer_yaw": 200.0}):
        diagram, plant, _, handles = _build_sim(X_W_RCM, q_desired, kp=kp)
        context = _simulate(diagram, plant, handles, q_desired, duration_s=1.5)
        sags.append(abs(plant.GetPositions(context, handles.model_instance)[0] - 0.9))
    assert sags[1] > 5.0 * sags[0] > 0.0


def test_two_psms_and_argument_errors() -> None:
    plant = MultibodyPlant(time_step=0.01)
    first = AddPsm(plant, X_W_rcm=RigidTransform([0.1, 0, 0]))
    second = AddPsm(plant, X_W_rcm=RigidTransform([-0.1, 0, 0]), model_name="psm2")
    assert first.model_instance != second.model_instance
    with pytest.raises(PsmError, match="existing 'psm'"):
        AddPsm(plant, X_W_rcm=RigidTransform())
    with pytest.raises(PsmError, match="RigidTransform"):
        AddPsm(plant, X_W_rcm=np.eye(4), model_name="psm3")
    with pytest.raises(PsmError, match="kp: expected keys"):
        AddPsm(plant, X_W_rcm=RigidTransform(), model_name="psm3", kp={"elbow": 1.0})
    with pytest.raises(PsmError, match="kd: expected finite gains >= 0"):
        AddPsm(plant, X_W_rcm=RigidTransform(), model_name="psm3", kd=-1.0)
    with pytest.raises(PsmError, match="existing URDF"):
        AddPsm(plant, X_W_rcm=RigidTransform(), model_name="psm3", urdf_path="/nonexistent.urdf")
    plant.Finalize()
    with pytest.raises(PsmError, match="not finalized"):
        AddPsm(plant, X_W_rcm=RigidTransform(), model_name="psm3")
    assert issubclass(PsmError, ValueError)
    assert plant.num_positions() == 14
