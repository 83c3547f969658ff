"""Tests for the Baxter URDF generator and its Drake loading helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import Role, SceneGraphConfig
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DifferentialInverseKinematicsStatus,
    DoDifferentialInverseKinematics,
)
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from defgoal_sys.scene.baxter import (
    BAXTER_JOINT_NAMES,
    BAXTER_URDF_PATH,
    AddBaxter,
    BaxterError,
    MakeBaxterIkPlant,
    baxter_urdf_text,
    right_arm_velocity_limits,
    write_baxter_urdf,
)

# --- Independent reference kinematics (Baxter's published joint table), written for this test.
# Per arm joint: (xyz (m), rpy (rad), lower, upper); child = Trans(xyz) Rot(rpy) RotZ(q).
_H = math.pi / 2
_ARM_TABLE = (
    ((0.055695, 0.0, 0.011038), (0.0, 0.0, 0.0), -1.70168, 1.70168),
    ((0.069, 0.0, 0.27035), (-_H, 0.0, 0.0), -2.147, 1.047),
    ((0.102, 0.0, 0.0), (_H, 0.0, _H), -3.05418, 3.05418),
    ((0.069, 0.0, 0.26242), (-_H, -_H, 0.0), -0.05, 2.618),
    ((0.10359, 0.0, 0.0), (_H, 0.0, _H), -3.059, 3.059),
    ((0.01, 0.0, 0.2707), (-_H, -_H, 0.0), -1.5708, 2.094),
    ((0.115975, 0.0, 0.0), (_H, 0.0, _H), -3.059, 3.059),
)
_MOUNTS = {"right": ((0.024645, -0.219645, 0.118588), -math.pi / 4),
           "left": ((0.024645, 0.219645, 0.118588), math.pi / 4)}
_HAND_Z_M = 0.11355
_TOOL_LENGTH_M = 0.30
_SUFFIXES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
_EFFORTS_NM = (60.0, 60.0, 60.0, 60.0, 20.0, 20.0, 20.0)
_LINK_MASSES_KG = {"upper_shoulder": 5.70, "lower_shoulder": 3.23, "upper_elbow": 4.31,
                   "lower_elbow": 2.07, "upper_forearm": 2.25, "lower_forearm": 1.61,
                   "wrist": 0.35, "hand": 0.19}


def _homogeneous(xyz, rpy=(0.0, 0.0, 0.0), q: float = 0.0) -> np.ndarray:
    """4x4 of Trans(xyz) RotZ(yaw) RotY(pitch) RotX(roll) RotZ(q), from elementary rotations."""
    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    transform = np.eye(4)
    transform[:3, :3] = rz(rpy[2]) @ ry(rpy[1]) @ rx(rpy[0]) @ rz(q)
    transform[:3, 3] = xyz
    return transform


def _reference_hand(side: str, q_arm: np.ndarray, table=_ARM_TABLE) -> np.ndarray:
    """T_torso_hand (4x4) for the seven joint values ``q_arm`` (7,) of one arm."""
    mount_xyz, mount_yaw = _MOUNTS[side]
    transform = _homogeneous(mount_xyz, (0.0, 0.0, mount_yaw))
    for (xyz, rpy, _, _), q_i in zip(table, q_arm):
        transform = transform @ _homogeneous(xyz, rpy, q_i)
    return transform @ _homogeneous((0.0, 0.0, _HAND_Z_M))


def _random_arm_configurations(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    bounds = np.array([(lower, upper) for _, _, lower, upper in _ARM_TABLE])
    return rng.uniform(bounds[:, 0], bounds[:, 1], size=(count, 7))


def _pose_errors(X_drake: RigidTransform, expected: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation angle error rad) between a Drake pose and a 4x4."""
    position = float(np.linalg.norm(X_drake.translation() - expected[:3, 3]))
    relative = X_drake.rotation().matrix().T @ expected[:3, :3]
    cosine = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    # arccos is ill-conditioned near 1: use the skew part for small angles.
    sine = 0.5 * np.linalg.norm([relative[2, 1] - relative[1, 2], relative[0, 2] - relative[2, 0],
                                 relative[1, 0] - relative[0, 1]])
    return position, float(math.atan2(sine, cosine))


@pytest.fixture(scope="module")
def ik_plant():
    plant, handles = MakeBaxterIkPlant(RigidTransform())
    return plant, handles, plant.CreateDefaultContext()


def _full_q(right: np.ndarray, left: np.ndarray, jaw: float = 0.0) -> np.ndarray:
    return np.concatenate([right, [jaw], left])


# --- Asset and generator. ---------------------------------------------------------------
def test_committed_urdf_equals_generator_output(tmp_path: Path) -> None:
    assert BAXTER_URDF_PATH.read_text() == baxter_urdf_text()
    written = write_baxter_urdf(tmp_path / "baxter.urdf")
    assert written.read_text() == BAXTER_URDF_PATH.read_text()


def test_urdf_primitives_only_no_collision_and_all_transmissions() -> None:
    text = baxter_urdf_text()
    assert "<collision" not in text and "<mesh" not in text
    assert "constraint" in text  # the comment explaining why there is no collision geometry
    for joint in BAXTER_JOINT_NAMES:
        assert f'<joint name="{joint}">' in text  # inside its <transmission>
    assert text.count("<transmission ") == 15
    with pytest.raises(BaxterError, match="robot_name: expected a non-empty XML-safe name"):
        baxter_urdf_text("bad name")


# --- Kinematics. --------------------------------------------------------------------------
def test_right_arm_forward_kinematics_matches_reference(ik_plant) -> None:
    plant, handles, context = ik_plant
    worst = np.zeros(4)  # hand position, hand angle, tip position, tip angle
    left = _random_arm_configurations(1, seed=99)[0]
    for index, q_arm in enumerate(_random_arm_configurations(50, seed=7)):
        plant.SetPositions(context, _full_q(q_arm, left, jaw=0.02 * index))
        hand = _reference_hand("right", q_arm)
        tip = hand @ _homogeneous((0.0, 0.0, _TOOL_LENGTH_M))
        errors = (*_pose_errors(plant.CalcRelativeTransform(
                      context, handles.torso_frame, handles.right_hand_frame), hand),
                  *_pose_errors(plant.CalcRelativeTransform(
                      context, handles.torso_frame, handles.tool_tip_frame), tip))
        worst = np.maximum(worst, errors)
    assert worst[0] <= 1e-6 and worst[2] <= 1e-6, worst
    assert worst[1] <= 1e-6 and worst[3] <= 1e-6, worst


def test_left_arm_forward_kinematics_matches_reference(ik_plant) -> None:
    plant, handles, context = ik_plant
    right = _random_arm_configurations(1, seed=98)[0]
    worst = np.zeros(2)
    for q_arm in _random_arm_configurations(50, seed=8):
        plant.SetPositions(context, _full_q(right, q_arm))
        X_torso_hand = plant.CalcRelativeTransform(context, handles.torso_frame,
                                                   handles.left_hand_frame)
        worst = np.maximum(worst, _pose_errors(X_torso_hand, _reference_hand("left", q_arm)))
    assert worst[0] <= 1e-6 and worst[1] <= 1e-6, worst


def test_reference_kinematics_is_not_trivially_satisfied(ik_plant) -> None:
    """Guard for the tests above: one perturbed table entry, or the arms swapped, is seen."""
    plant, handles, context = ik_plant
    q_arm = _random_arm_configurations(1, seed=3)[0]
    plant.SetPositions(context, _full_q(q_arm, q_arm))
    hand = plant.CalcRelativeTransform(context, handles.torso_frame, handles.right_hand_frame)
    perturbed = list(_ARM_TABLE)
    perturbed[5] = ((0.011, 0.0, 0.2707), (-_H, -_H, 0.0), -1.5708, 2.094)
    assert _pose_errors(hand, _reference_hand("right", q_arm, perturbed))[0] > 5e-4
    assert _pose_errors(hand, _reference_hand("left", q_arm))[0] > 0.1
    plant.SetPositions(context, _full_q(q_arm + 1e-3, q_arm))
    moved = plant.CalcRelativeTransform(context, handles.torso_frame, handles.right_hand_frame)
    assert not moved.IsNearlyEqualTo(hand, 1e-4)


def test_tool_tip_and_jaw_geometry(ik_plant) -> None:
    """tool_tip = hand + 0.30 m along hand z, same axes; the jaw turns its finger about x."""
    plant, handles, context = ik_plant
    jaw_frame = plant.GetBodyByName("right_tool_jaw_link").body_frame()
    q_arm = _random_arm_configurations(1, seed=5)[0]
    for jaw in (-0.2, 0.0, 0.6, 1.2):
        plant.SetPositions(context, _full_q(q_arm, np.zeros(7), jaw=jaw))
        X_hand_tip = plant.CalcRelativeTransform(context, handles.right_hand_frame,
                                                 handles.tool_tip_frame)
        assert X_hand_tip.IsNearlyEqualTo(RigidTransform([0.0, 0.0, _TOOL_LENGTH_M]), 1e-12)
        X_tip_jaw = plant.CalcRelativeTransform(context, handles.tool_tip_frame, jaw_frame)
        assert np.linalg.norm(X_tip_jaw.translation()) < 1e-12
        assert X_tip_jaw.rotation().IsNearlyEqualTo(RotationMatrix.MakeXRotation(jaw), 1e-12)


# --- Model content. -----------------------------------------------------------------------
def test_joint_names_limits_efforts_and_order(ik_plant) -> None:
    plant, handles, _ = ik_plant
    assert plant.num_positions() == 15 and plant.num_actuators() == 15
    assert plant.GetModelInstanceName(handles.model_instance) == "baxter"
    assert handles.right_arm_joint_names == tuple(f"right_{s}" for s in _SUFFIXES)
    assert handles.left_arm_joint_names == tuple(f"left_{s}" for s in _SUFFIXES)
    assert handles.jaw_joint.name() == "right_tool_jaw"
    assert BAXTER_JOINT_NAMES == (handles.right_arm_joint_names + ("right_tool_jaw",)
                                  + handles.left_arm_joint_names)
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices()]
    assert [a.joint().name() for a in actuators] == list(BAXTER_JOINT_NAMES)
    for side in ("right", "left"):
        for suffix, (_, _, lower, upper), effort in zip(_SUFFIXES, _ARM_TABLE, _EFFORTS_NM):
            joint = plant.GetJointByName(f"{side}_{suffix}", handles.model_instance)
            assert joint.type_name() == "revolute"
            np.testing.assert_allclose(joint.revolute_axis(), [0, 0, 1])
            np.testing.assert_allclose(joint.position_lower_limits(), [lower])
            np.testing.assert_allclose(joint.position_upper_limits(), [upper])
            assert BAXTER_JOINT_NAMES[joint.position_start()] == joint.name()
            actuator = plant.GetJointActuatorByName(f"{side}_{suffix}_actuator")
            assert actuator.effort_limit() == effort
    jaw_actuator = plant.GetJointActuatorByName("right_tool_jaw_actuator")
    assert 0.0 < jaw_actuator.effort_limit() <= 2.0
    assert handles.jaw_joint.position_lower_limits()[0] <= 0.0 < \
        handles.jaw_joint.position_upper_limits()[0]


def test_masses_and_inertias(ik_plant) -> None:
    plant, handles, context = ik_plant
    for side in ("right", "left"):
        for link, mass in _LINK_MASSES_KG.items():
            body = plant.GetBodyByName(f"{side}_{link}", handles.model_instance)
            assert body.default_mass() == pytest.approx(mass, abs=1e-12), body.name()
            moments = np.linalg.eigvalsh(body.default_rotational_inertia().CopyToFullMatrix3())
            assert np.all(moments > 0.0), body.name()
            assert moments[0] + moments[1] >= moments[2] * (1 - 1e-12), body.name()
            assert body.default_spatial_inertia().IsPhysicallyValid(), body.name()
    for name in ("right_tool_shaft", "right_tool_jaw_link"):
        body = plant.GetBodyByName(name)
        assert 0.0 < body.default_mass() < 0.5
        assert body.default_spatial_inertia().IsPhysicallyValid()
    assert plant.GetBodyByName("tool_tip").default_mass() == 0.0
    arms = 2 * sum(_LINK_MASSES_KG.values())
    assert arms < plant.CalcTotalMass(context) < arms + 0.5  # + tool, torso massless


# --- AddBaxter and control. ---------------------------------------------------------------
X_W_TORSO = RigidTransform(RollPitchYaw(0.0, 0.0, 0.4), [0.2, -0.1, 0.9])
Q_RIGHT = np.array([0.3, -0.5, 0.2, 1.2, -0.3, 0.9, 0.4])
Q_LEFT = np.array([-0.3, -0.4, -0.2, 1.0, 0.3, 0.8, -0.4])


def _build_sim(q_desired: np.ndarray, **gains):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"),
        SceneGraphConfig(), builder,
    )
    handles = AddBaxter(plant, X_W_torso=X_W_TORSO, **gains)
    plant.Finalize()
    source = builder.AddSystem(ConstantVectorSource(np.concatenate([q_desired, np.zeros(15)])))
    builder.Connect(source.get_output_port(),
                    plant.get_desired_state_input_port(handles.model_instance))
    return builder.Build(), plant, scene_graph, handles


def _simulate(diagram, plant, handles, q_initial: np.ndarray, duration_s: float):
    simulator = Simulator(diagram)
    plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(plant_context, handles.model_instance, q_initial)
    simulator.AdvanceTo(duration_s)
    return plant_context


def test_pd_holds_configuration_under_gravity() -> None:
    q_desired = _full_q(Q_RIGHT, Q_LEFT, jaw=0.5)
    diagram, plant, scene_graph, handles = _build_sim(q_desired)
    context = _simulate(diagram, plant, handles, q_desired, duration_s=1.0)
    X_W_torso = plant.CalcRelativeTransform(context, plant.world_frame(), handles.torso_frame)
    assert X_W_torso.IsNearlyEqualTo(X_W_TORSO, 1e-12)
    q = plant.GetPositions(context, handles.model_instance)
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(q - q_desired)) < 5e-3  # rad, gravity sag at steady state (~2.3e-3)
    assert np.max(np.abs(q - q_desired)) > 1e-5  # gravity does act (no feed-forward)
    assert np.max(np.abs(plant.GetVelocities(context, handles.model_instance))) < 0.01
    ik, ik_handles = MakeBaxterIkPlant(X_W_TORSO)
    ik_context = ik.CreateDefaultContext()
    ik.SetPositions(ik_context, q_desired)
    p_goal = ik.CalcRelativeTransform(ik_context, ik.world_frame(), ik_handles.tool_tip_frame)
    p_now = plant.CalcRelativeTransform(context, plant.world_frame(), handles.tool_tip_frame)
    assert np.linalg.norm(p_now.translation() - p_goal.translation()) < 5e-3  # m
    robot_geometries = [
        geometry for body in plant.GetBodyIndices(handles.model_instance)
        for geometry in plant.GetCollisionGeometriesForBody(plant.get_body(body))
    ]
    assert robot_geometries == []
    inspector = scene_graph.model_inspector()
    assert inspector.NumGeometriesWithRole(Role.kProximity) == 0
    assert inspector.NumGeometriesWithRole(Role.kIllustration) > 30


def test_pd_reaches_configuration_from_zero_and_gains_matter() -> None:
    q_desired = _full_q(Q_RIGHT, Q_LEFT, jaw=0.5)
    diagram, plant, _, handles = _build_sim(q_desired)
    context = _simulate(diagram, plant, handles, np.zeros(15), duration_s=2.0)
    error_default = np.abs(plant.GetPositions(context, handles.model_instance) - q_desired)
    assert np.max(error_default) < 5e-3  # rad
    weak = {"right_s1": 2000.0, "left_s1": 2000.0}
    diagram, plant, _, handles = _build_sim(q_desired, kp=weak)
    context = _simulate(diagram, plant, handles, q_desired, duration_s=1.5)
    error_weak = np.abs(plant.GetPositions(context, handles.model_instance) - q_desired)
    s1 = BAXTER_JOINT_NAMES.index("right_s1")
    assert error_weak[s1] > 5.0 * error_default[s1] > 0.0


# --- Differential IK of the right arm. ----------------------------------------------------
def test_differential_ik_moves_only_the_right_arm(ik_plant) -> None:
    plant, handles, context = ik_plant
    q0 = _full_q(Q_RIGHT, Q_LEFT, jaw=0.3)
    plant.SetPositions(context, q0)
    X_W_tip = plant.CalcRelativeTransform(context, plant.world_frame(), handles.tool_tip_frame)
    X_W_goal = RigidTransform(X_W_tip.rotation(), X_W_tip.translation() + [0.0, 0.0, 0.03])
    parameters = DifferentialInverseKinematicsParameters(15, 15)
    parameters.set_time_step(0.01)
    parameters.set_nominal_joint_position(q0)
    parameters.set_joint_velocity_limits(right_arm_velocity_limits(plant, handles, 1.0))
    q = q0.copy()
    for _ in range(100):
        plant.SetPositions(context, q)
        X_W_now = plant.CalcRelativeTransform(context, plant.world_frame(), handles.tool_tip_frame)
        rotation_error = (X_W_goal.rotation() @ X_W_now.rotation().inverse()).ToAngleAxis()
        velocity = 10.0 * np.concatenate([  # spatial velocity [w, v] in the world frame
            rotation_error.angle() * rotation_error.axis(),
            X_W_goal.translation() - X_W_now.translation()])
        result = DoDifferentialInverseKinematics(plant, context, velocity,
                                                 handles.tool_tip_frame, parameters)
        assert result.status == DifferentialInverseKinematicsStatus.kSolutionFound
        q = q + 0.01 * result.joint_velocities
    plant.SetPositions(context, q)
    X_W_end = plant.CalcRelativeTransform(context, plant.world_frame(), handles.tool_tip_frame)
    assert np.linalg.norm(X_W_end.translation() - X_W_goal.translation()) < 1e-3
    right = [BAXTER_JOINT_NAMES.index(name) for name in handles.right_arm_joint_names]
    held = [index for index in range(15) if index not in right]
    np.testing.assert_array_equal(q[held], q0[held])
    assert np.max(np.abs(q[right] - q0[right])) > 1e-3


def test_velocity_limits_helper_errors() -> None:
    plant = MultibodyPlant(time_step=0.01)
    handles = AddBaxter(plant, X_W_torso=RigidTransform())
    with pytest.raises(BaxterError, match="expected a finalized plant"):
        right_arm_velocity_limits(plant, handles)
    plant.Finalize()
    lower, upper = right_arm_velocity_limits(plant, handles, 2.0)
    assert np.count_nonzero(upper) == 7 and np.all(upper[:7] == 2.0) and np.all(lower == -upper)
    with pytest.raises(BaxterError, match="max_speed_rad_per_s: expected a finite value > 0"):
        right_arm_velocity_limits(plant, handles, float("nan"))


def test_two_baxters_and_argument_errors() -> None:
    plant = MultibodyPlant(time_step=0.01)
    first = AddBaxter(plant, X_W_torso=RigidTransform([1.0, 0, 0]))
    second = AddBaxter(plant, X_W_torso=RigidTransform([-1.0, 0, 0]), model_name="baxter2")
    assert first.model_instance != second.model_instance
    with pytest.raises(BaxterError, match="existing 'baxter'"):
        AddBaxter(plant, X_W_torso=RigidTransform())
    with pytest.raises(BaxterError, match="RigidTransform"):
        AddBaxter(plant, X_W_torso=np.eye(4), model_name="b3")
    with pytest.raises(BaxterError, match="model_name: expected a non-empty XML-safe name"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="")
    with pytest.raises(BaxterError, match="kp: expected keys"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="b3", kp={"right_elbow": 1.0})
    with pytest.raises(BaxterError, match="kd: expected finite gains >= 0"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="b3", kd=-1.0)
    with pytest.raises(BaxterError, match="kp: expected a number"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="b3", kp="stiff")
    with pytest.raises(BaxterError, match="existing URDF"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="b3",
                  urdf_path="/nonexistent.urdf")
    plant.Finalize()
    with pytest.raises(BaxterError, match="not finalized"):
        AddBaxter(plant, X_W_torso=RigidTransform(), model_name="b3")
    assert issubclass(BaxterError, ValueError)
    assert plant.num_positions() == 30
