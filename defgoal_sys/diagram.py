"""An episode's diagram: the station, a policy connected to it, and the optional MeshCat view.

This is the one place the loop is wired::

    station (plant, cameras, CloudExtractor, per-arm differential IK)
        | clouds, tool poses                                    ^ X_WE_desired[_<arm>]
        v                                                       |
        +----------------------> policy ------------------------+

The station (:func:`defgoal_sys.station.AddStation`) is the same for every task and
number of arms. The policy is the scripted demonstrator (:func:`AddScriptedDemonstrator`,
walking a :class:`defgoal_sys.tasks.scenes.DemonstratorPlan`) or the learned servo
(:func:`AddLearnedPolicy`: DeformerNet servoing to a goal cloud planned beforehand), each
writing one ``X_WE_desired[_<arm>]`` per arm. :func:`MakeTaskDiagram` builds the whole.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from defgoal_sys.scenario import Scenario, ServoConfig
from defgoal_sys.station import TISSUE_RGBA, AddStation, ExportStationOutputs, Station
from defgoal_sys.systems.frame_pose import FramePose
from defgoal_sys.systems.scripted_demonstrator import ScriptedDemonstrator
from defgoal_sys.systems.shape_servo import ShapeServo
from defgoal_sys.tasks.scenes import WALK_WHOLE_PATH_PERCENTAGE, DemonstratorPlan

# The name of the system holding the learned policy's goal cloud (MeshCat draws it).
GOAL_SOURCE_NAME = "goal"


@dataclasses.dataclass
class TaskDiagram:
    """A built episode diagram: the station inside it and the policy driving it.

    Attributes:
        diagram: The root diagram (named ``<task>_diagram``), exporting the station's
            outputs (:func:`defgoal_sys.station.ExportStationOutputs`) and the policy's
            ``X_WE_desired[_<arm>]``.
        station: The :class:`defgoal_sys.station.Station`.
        policy: The system writing ``X_WE_desired[_<arm>]`` and ``status``.
    """

    diagram: Diagram
    station: Station
    policy: LeafSystem


def hold_plan(station: Station) -> DemonstratorPlan:
    """A demonstrator plan holding every tool tip at its initial position (no success stop)."""
    tips_W = np.array([arm.X_W_tip0.translation() for arm in station.arms])
    return DemonstratorPlan(grasp_points_W=tips_W, waypoints_W=tips_W[:, None, :],
                            success_threshold_percentage=WALK_WHOLE_PATH_PERCENTAGE)


def AddScriptedDemonstrator(builder: DiagramBuilder, station: Station, plan: DemonstratorPlan, *,
                            control_period_s: float) -> ScriptedDemonstrator:
    """Adds the scripted demonstrator walking ``plan`` and connects it to the station's arms.

    Args:
        builder: The builder holding ``station``.
        station: The station.
        plan: The per-arm paths (``(A, K, 3)`` world metres), stop threshold and overshoot.
        control_period_s: One waypoint per this many seconds.

    Returns:
        The :class:`ScriptedDemonstrator` (``scripted_demonstrator``), fed the tissue
        configuration, its ``X_WE_desired[_<arm>]`` driving each arm's IK.
    """
    arms = station.arms
    waypoints_W = np.asarray(plan.waypoints_W, float)
    single = len(arms) == 1 and not arms[0].name
    policy = builder.AddNamedSystem("scripted_demonstrator", ScriptedDemonstrator(
        waypoints_W=waypoints_W[0] if single else waypoints_W,
        R_WE=arms[0].X_W_tip0.rotation() if single else [arm.X_W_tip0.rotation() for arm in arms],
        geometry_id=station.tissue.geometry_id, success_fn=station.success_fn,
        success_threshold_percentage=plan.success_threshold_percentage, control_period_s=control_period_s,
        overshoot_steps=plan.overshoot_steps, arm_names=None if single else [arm.name for arm in arms]))
    builder.Connect(station.plant.get_deformable_body_configuration_output_port(), policy.get_input_port(0))
    for arm in arms:
        builder.Connect(policy.GetOutputPort(arm.pose_command_name), arm.pose_command_input())
    return policy


def AddLearnedPolicy(builder: DiagramBuilder, station: Station, *, servo, servo_config: ServoConfig,
                     goal_W: np.ndarray, keep_out=None) -> ShapeServo:
    """Adds the learned servo (DeformerNet) toward a fixed goal cloud, connected to the station.

    The goal (planned before the episode, :func:`defgoal_sys.episode.plan_goal_and_grasp`)
    is a constant source named :data:`GOAL_SOURCE_NAME`. One ``tool_tip_pose[_<arm>]``
    system per arm feeds the servo's ``X_WE_measured[_<arm>]``, and each
    ``X_WE_desired[_<arm>]`` drives that arm's differential IK; with several arms the
    servo is the bimanual :class:`ShapeServo`.

    Args:
        builder: The builder holding ``station``.
        station: The station.
        servo: Object with ``predict(current_W, goal_W, p_manip_W)`` (pipeline or client).
        servo_config: The scenario's :class:`defgoal_sys.scenario.ServoConfig`.
        goal_W: (K, 3) goal cloud, world frame, metres.
        keep_out: Optional keep-out region for the commanded tool tips
            (:class:`~defgoal_sys.systems.keep_out.CylinderKeepOut`; see ShapeServo).

    Returns:
        The :class:`ShapeServo` (``shape_servo``).

    Raises:
        ValueError: If ``servo`` has a ``num_arms`` other than the station's.
    """
    arms = station.arms
    servo_arms = getattr(servo, "num_arms", None)
    if isinstance(servo_arms, int) and servo_arms != len(arms):
        raise ValueError(f"AddLearnedPolicy: expected a {len(arms)}-arm servo policy for arms "
                         f"{[arm.name for arm in arms] if len(arms) > 1 else ['(one arm)']}, "
                         f"got a {servo_arms}-arm one")
    plant, extractor = station.plant, station.cloud_extractor
    goal = builder.AddNamedSystem(GOAL_SOURCE_NAME, ConstantValueSource(
        AbstractValue.Make(np.array(goal_W, np.float32))))
    c = servo_config
    shape_servo = builder.AddNamedSystem("shape_servo", ShapeServo(
        servo, control_period_s=c.control_period_s, max_step_m=c.max_step_m, small_step_m=c.small_step_m,
        shape_tolerance_m=c.shape_tolerance_m, max_steps=c.max_steps, min_steps=c.min_steps,
        stall_steps=c.stall_steps, stall_tolerance_m=c.stall_tolerance_m,
        overshoot_tolerance_m=c.overshoot_tolerance_m, return_to_best=c.return_to_best,
        arm_names=[arm.name for arm in arms] if len(arms) > 1 else None, keep_out=keep_out,
        settle_speed_m_s=c.settle_speed_m_s, tissue_geometry_id=station.tissue.geometry_id,
        settle_sample_period_s=plant.time_step()))
    builder.Connect(extractor.GetOutputPort("object_cloud_W"), shape_servo.GetInputPort("object_cloud_W"))
    if c.settle_speed_m_s > 0:
        builder.Connect(plant.get_deformable_body_configuration_output_port(),
                        shape_servo.GetInputPort("tissue_configuration"))
    builder.Connect(goal.get_output_port(0), shape_servo.GetInputPort("goal_cloud_W"))
    for arm in arms:
        tool_pose = builder.AddNamedSystem(f"tool_tip_pose{arm.port_suffix}", FramePose(
            body_index=arm.robot.tool_tip_frame.body().index(), X_BF=arm.X_B_tip))
        builder.Connect(plant.get_body_poses_output_port(), tool_pose.get_input_port(0))
        builder.Connect(tool_pose.get_output_port(0), shape_servo.GetInputPort(f"X_WE_measured{arm.port_suffix}"))
        builder.Connect(shape_servo.GetOutputPort(arm.pose_command_name), arm.pose_command_input())
    return shape_servo


def MakeTaskDiagram(scenario: Scenario, layout, *, mesh_dir: Path, grasp_points_W: np.ndarray | None,
                    add_policy: Callable[[DiagramBuilder, Station], LeafSystem],
                    meshcat: Meshcat | None = None) -> TaskDiagram:
    """Builds an episode's diagram: the station, the policy ``add_policy`` adds, MeshCat.

    Args:
        scenario: The scenario.
        layout: The scene's layout (:func:`defgoal_sys.tasks.scenes.make_task_layout`).
        mesh_dir: Directory for this episode's generated meshes.
        grasp_points_W: (A, 3) manipulation points (world, metres), one per arm; ``None``:
            nothing held, the tools parked (see :func:`defgoal_sys.station.AddStation`).
        add_policy: ``f(builder, station) -> policy`` adding the policy and connecting it
            to the station's arms (e.g. :func:`AddScriptedDemonstrator`,
            :func:`AddLearnedPolicy`).
        meshcat: Optional Meshcat to visualise in: the scene, the clouds, the goal (a
            learned policy's) and the demonstrator's paths.

    Returns:
        The :class:`TaskDiagram`.
    """
    builder = DiagramBuilder()
    station = AddStation(builder, scenario, layout, mesh_dir=mesh_dir, grasp_points_W=grasp_points_W)
    policy = add_policy(builder, station)
    if meshcat is not None:
        from defgoal_sys.visualization import AddMeshcatInspection  # MeshCat-only dependency

        MeshcatVisualizer.AddToBuilder(builder, station.scene_graph, meshcat,
                                       MeshcatVisualizerParams(role=Role.kIllustration))
        goal = builder.GetSubsystemByName(GOAL_SOURCE_NAME) if builder.HasSubsystemNamed(GOAL_SOURCE_NAME) else None
        AddMeshcatInspection(builder, meshcat, station, tissue_rgba=TISSUE_RGBA,
                             goal_cloud_port=None if goal is None else goal.get_output_port(0),
                             target_path_W=policy.waypoints_W if isinstance(policy, ScriptedDemonstrator) else None)
    ExportStationOutputs(builder, station)
    for arm in station.arms:
        builder.ExportOutput(policy.GetOutputPort(arm.pose_command_name), arm.pose_command_name)
    diagram = builder.Build()
    diagram.set_name(f"{scenario.task_name}_diagram")
    return TaskDiagram(diagram=diagram, station=station, policy=policy)
