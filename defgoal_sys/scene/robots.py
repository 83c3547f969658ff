"""The task robot, picked by the scenario key ``robot``: the dVRK PSM or the Baxter.

Both robots end in a ``tool_tip`` frame, so the rest of the diagram (grasp constraint,
tool-pose sensing, shape servo, differential IK) is the same for either. What differs is
gathered here:

* placement: the PSM's remote centre of motion (``psm.rcm_xyz_m``), the Baxter's torso
  (``baxter.torso_xyz_m``);
* the IK plant (a continuous plant holding only the robot, positions in the same order as
  the robot's positions in the simulation plant);
* the joint velocity limits for differential IK: 1.5 rad/s (m/s for the insertion) on
  every PSM joint; ``baxter.max_joint_speed_rad_s`` on the Baxter's right arm and 0 on its
  left arm and jaw (they hold still);
* the initial configuration (:meth:`TaskRobot.solve_configuration`): the tool tip at a
  point, joints near a nominal posture (PSM: insertion mid-range; Baxter: the right arm's
  ready pose with the tool shaft pointing down within ``baxter.tool_down_tolerance_deg``);
* where the tool waits during the sensing pass (out of the cameras' view).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, ModelInstanceIndex
from pydrake.solvers import Solve

from defgoal_sys.constants import ROBOT_NAMES
from defgoal_sys.scenario import WrappingTask
from defgoal_sys.scene.baxter import (
    BAXTER_RIGHT_ARM_JOINT_NAMES,
    AddBaxter,
    MakeBaxterIkPlant,
    right_arm_velocity_limits,
)
from defgoal_sys.scene.psm import AddPsm, MakePsmIkPlant

PSM_JOINT_SPEED_LIMIT = 1.5  # rad/s (m/s for the insertion), every PSM joint
# Baxter's right-arm ready posture (s0 s1 e0 e1 w0 w1 w2, rad): elbow bent, wrist level.
BAXTER_READY_POSTURE = (0.0, -0.55, 0.0, 1.28, 0.0, 0.26, 0.0)
PSM_PARK_BELOW_RCM_M = 0.03


class IkError(RuntimeError):
    """No robot configuration reaches the requested tool-tip position."""


@dataclasses.dataclass
class TaskRobot:
    """The task's robot in a simulation plant, and what differential IK needs of it.

    Attributes:
        name: ``"psm"`` or ``"baxter"``.
        model_instance: Its model instance in the simulation plant.
        tool_tip_frame: Its ``tool_tip`` frame in the simulation plant.
        ik_plant: Finalized continuous plant holding only the robot (same position order).
        ik_tool_tip_frame: ``tool_tip`` in ``ik_plant``.
        velocity_limits: ``(lower, upper)`` joint velocity limits for differential IK.
        nominal_q: ``(nq,)`` posture the initial configuration stays close to.
        park_tip_W: ``(3,)`` tool-tip position while the scene is sensed (out of view).
        grasp_radius_m: Tissue within this radius of the tip is held by the jaw.
        tool_down_tolerance_deg: Largest angle between the tool shaft and world ``-z`` in
            the initial configuration; ``None`` = unconstrained (the PSM's RCM sets it).
    """

    name: str
    model_instance: ModelInstanceIndex
    tool_tip_frame: Frame
    ik_plant: MultibodyPlant
    ik_tool_tip_frame: Frame
    velocity_limits: tuple[np.ndarray, np.ndarray]
    nominal_q: np.ndarray
    park_tip_W: np.ndarray
    grasp_radius_m: float
    tool_down_tolerance_deg: float | None = None

    def solve_configuration(self, p_W: np.ndarray, *, tolerance_m: float = 1e-4) -> np.ndarray:
        """Joint positions placing the tool tip at ``p_W``, close to :attr:`nominal_q`.

        Args:
            p_W: (3,) target tool-tip position, world frame.
            tolerance_m: Allowed position error per axis.

        Returns:
            (nq,) joint positions within the limits.

        Raises:
            IkError: If no solution is found.
        """
        plant = self.ik_plant
        ik = InverseKinematics(plant)
        q = ik.q()
        p_W = np.asarray(p_W, float)
        ik.AddPositionConstraint(self.ik_tool_tip_frame, np.zeros(3), plant.world_frame(),
                                 p_W - tolerance_m, p_W + tolerance_m)
        if self.tool_down_tolerance_deg is not None:
            ik.AddAngleBetweenVectorsConstraint(self.ik_tool_tip_frame, [0.0, 0.0, 1.0], plant.world_frame(),
                                                [0.0, 0.0, -1.0], 0.0, np.radians(self.tool_down_tolerance_deg))
        ik.prog().AddQuadraticErrorCost(np.eye(len(q)), self.nominal_q, q)
        ik.prog().SetInitialGuess(q, self.nominal_q)
        result = Solve(ik.prog())
        if not result.is_success():
            raise IkError(f"{self.name}: cannot reach tool-tip position {np.round(p_W, 4).tolist()} m")
        return result.GetSolution(q)


def _pose(xyz_m, rpy_deg) -> RigidTransform:
    return RigidTransform(RotationMatrix(RollPitchYaw(np.radians(rpy_deg))), np.asarray(xyz_m, float))


def _add_psm(plant: MultibodyPlant, config, *, model_name: str = "psm", rcm_xyz_m=None,
             rcm_rpy_deg=None) -> TaskRobot:
    X_W_rcm = _pose(config.rcm_xyz_m if rcm_xyz_m is None else rcm_xyz_m,
                    config.rcm_rpy_deg if rcm_rpy_deg is None else rcm_rpy_deg)
    handles = AddPsm(plant, X_W_rcm=X_W_rcm, model_name=model_name, kp=config.kp or None, kd=config.kd or None)
    ik_plant, ik_handles = MakePsmIkPlant(X_W_rcm)
    lower, upper = ik_plant.GetPositionLowerLimits(), ik_plant.GetPositionUpperLimits()
    nominal = np.clip(np.zeros(ik_plant.num_positions()), lower, upper)
    insertion = ik_plant.GetJointByName("outer_insertion", ik_handles.model_instance).position_start()
    nominal[insertion] = 0.5 * (lower[insertion] + upper[insertion])
    speed = np.full(ik_plant.num_velocities(), PSM_JOINT_SPEED_LIMIT)
    return TaskRobot(
        name=model_name, model_instance=handles.model_instance, tool_tip_frame=handles.tool_tip_frame,
        ik_plant=ik_plant, ik_tool_tip_frame=ik_handles.tool_tip_frame, velocity_limits=(-speed, speed),
        nominal_q=nominal, park_tip_W=X_W_rcm.translation() - np.array([0.0, 0.0, PSM_PARK_BELOW_RCM_M]),
        grasp_radius_m=config.grasp_radius_m)


def _add_baxter(plant: MultibodyPlant, config) -> TaskRobot:
    X_W_torso = _pose(config.torso_xyz_m, config.torso_rpy_deg)
    handles = AddBaxter(plant, X_W_torso=X_W_torso, model_name="baxter", kp=config.kp or None,
                        kd=config.kd or None)
    ik_plant, ik_handles = MakeBaxterIkPlant(X_W_torso)
    nominal = np.zeros(ik_plant.num_positions())
    for name, angle in zip(BAXTER_RIGHT_ARM_JOINT_NAMES, BAXTER_READY_POSTURE):
        nominal[ik_plant.GetJointByName(name, ik_handles.model_instance).position_start()] = angle
    nominal = np.clip(nominal, ik_plant.GetPositionLowerLimits(), ik_plant.GetPositionUpperLimits())
    return TaskRobot(
        name="baxter", model_instance=handles.model_instance, tool_tip_frame=handles.tool_tip_frame,
        ik_plant=ik_plant, ik_tool_tip_frame=ik_handles.tool_tip_frame,
        velocity_limits=right_arm_velocity_limits(ik_plant, ik_handles, config.max_joint_speed_rad_s),
        nominal_q=nominal, park_tip_W=np.asarray(config.park_xyz_m, float), grasp_radius_m=config.grasp_radius_m,
        tool_down_tolerance_deg=config.tool_down_tolerance_deg)


def AddTaskRobot(plant: MultibodyPlant, scenario) -> TaskRobot:  # pylint: disable=invalid-name
    """Adds the scenario's robot (``scenario.robot``) to a plant that is not finalized.

    Args:
        plant: The simulation plant (SAP, so the robot's PD controllers act).
        scenario: The :class:`defgoal_sys.scenario.Scenario`; its ``psm`` or ``baxter``
            block places and tunes the robot.

    Returns:
        The :class:`TaskRobot`.

    Raises:
        ValueError: If ``scenario.robot`` is not one of :data:`ROBOT_NAMES`.
    """
    if scenario.robot == "psm":
        return _add_psm(plant, scenario.psm)
    if scenario.robot == "baxter":
        return _add_baxter(plant, scenario.baxter)
    raise ValueError(f"scenario.robot: expected one of {ROBOT_NAMES}, got {scenario.robot!r}")


def task_arm_names(scenario) -> list[str]:
    """The names of the scenario's arms, in order: ``[""]`` (one unnamed arm) for the
    single-arm tasks, the ``task.wrapping.arms`` names for the wrapping task."""
    if not isinstance(scenario.task, WrappingTask):
        return [""]
    return [arm.name for arm in scenario.task.wrapping.arms]


def AddTaskRobots(plant: MultibodyPlant, scenario) -> list[TaskRobot]:  # pylint: disable=invalid-name
    """Adds every robot arm of the scenario's task to a plant that is not finalized.

    The single-arm tasks get ``[AddTaskRobot(plant, scenario)]``. The wrapping task gets
    one PSM per ``scenario.task.wrapping.arms`` entry, model instance ``psm_<name>`` at that
    entry's remote centre of motion, with the ``psm`` block's gains and grasp radius.

    Args:
        plant: The simulation plant.
        scenario: The :class:`defgoal_sys.scenario.Scenario`.

    Returns:
        The arms, in the scenario's order.

    Raises:
        ValueError: If the wrapping task names a robot other than ``psm``.
    """
    if not isinstance(scenario.task, WrappingTask):
        return [AddTaskRobot(plant, scenario)]
    if scenario.robot != "psm":
        raise ValueError(f"scenario.robot: the wrapping task expects 'psm' (two dVRK PSMs), got {scenario.robot!r}")
    return [_add_psm(plant, scenario.psm, model_name=f"psm_{arm.name}", rcm_xyz_m=arm.rcm_xyz_m,
                     rcm_rpy_deg=arm.rcm_rpy_deg) for arm in scenario.task.wrapping.arms]
