"""Assembles a task's Drake diagram: plant + scene graph, sensors, policy, differential IK.

This is the one place the loop is wired::

    plant (robot, kidney, FEM tissue) --> cameras --> CloudExtractor --> policy systems
        ^                                                                    | X_WE_desired
        |  desired robot state (SAP implicit PD)                             v
        +---- StateInterpolator <-- DifferentialInverseKinematicsIntegrator

The robot is the dVRK PSM or the Baxter (scenario key ``robot``; see
:mod:`defgoal_sys.scene.robots`). The policy is either the scripted demonstrator or the
learned systems (goal predictor, grasp selector, shape servo); both produce
``X_WE_desired`` for the robot's tool tip.
"""

import dataclasses
from pathlib import Path

import numpy as np
from pydrake.common import Parallelism
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Rgba, Role, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsIntegrator,
    DifferentialInverseKinematicsParameters,
)
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import StateInterpolatorWithDiscreteDerivative

from defgoal_sys.constants import LABEL_CONTEXT_OTHER, LABEL_HAND, LABEL_KIDNEY, LABEL_ROBOT, LABEL_TISSUE
from defgoal_sys.scenario import Scenario
from defgoal_sys.scene.builder import (
    AddBase,
    AddCamera,
    AddRigidMeshOrgan,
    AddTissue,
    RelabelModelPerception,
    TissueHandles,
    compliant_properties,
)
from defgoal_sys.scene.mesh_io import write_obj, write_tet_vtk
from defgoal_sys.scene.robots import AddTaskRobot, IkError, TaskRobot
from defgoal_sys.systems.cloud_extractor import CameraModel, CloudExtractor
from defgoal_sys.systems.frame_pose import FramePose
from defgoal_sys.systems.goal_predictor import GoalPredictor
from defgoal_sys.systems.shape_servo import ShapeServo
from defgoal_sys.systems.scripted_demonstrator import ScriptedDemonstrator
from defgoal_sys.tasks.retraction import (
    RetractionLayout,
    RetractionParams,
    farthest_point_from_plane,
    retraction_waypoints,
    success_percentage,
    top_surface_vertices,
)
from defgoal_sys.tasks.scenes import make_task_layout

TISSUE_RGBA = Rgba(0.93, 0.78, 0.45, 1.0)
KIDNEY_RGBA = Rgba(0.55, 0.12, 0.12, 1.0)
BASE_SIZE_M = (0.40, 0.40, 0.04)


@dataclasses.dataclass
class TaskDiagram:
    """A built episode diagram and the handles an episode runner needs.

    Attributes:
        diagram: The root diagram (named ``<task>_diagram``).
        plant: The MultibodyPlant.
        scene_graph: Its SceneGraph.
        tissue: Tissue handles (body, geometry, reference vertices).
        robot: The robot (PSM or Baxter) in ``plant``, with its IK plant.
        layout: The task layout (kidney or hand, tissue, plane, hinge).
        cameras: Camera models in port order.
        cloud_extractor: The CloudExtractor system.
        policy: The system writing ``X_WE_desired``.
        q0: Initial robot joint positions (nq,): 7 for the PSM, 15 for the Baxter.
        grasp_point_W: (3,) the manipulation point the jaw holds.
        meshcat: The Meshcat instance, if visualised.
        hand: The hand's :class:`defgoal_sys.scene.hand.HandHandles` (hand retraction).
    """

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: object
    tissue: TissueHandles
    robot: TaskRobot
    layout: RetractionLayout
    cameras: list[CameraModel]
    cloud_extractor: CloudExtractor
    policy: object
    q0: np.ndarray
    grasp_point_W: np.ndarray
    meshcat: Meshcat | None = None
    hand: object | None = None


def _write_meshes(layout: RetractionLayout, mesh_dir: Path) -> dict[str, Path]:
    mesh_dir.mkdir(parents=True, exist_ok=True)
    paths = {"tissue_vtk": write_tet_vtk(mesh_dir / "tissue.vtk", layout.tissue_mesh_W.vertices,
                                         layout.tissue_mesh_W.tets)}
    kidney = getattr(layout, "kidney_mesh", None)
    if kidney is not None:
        paths["kidney_vtk"] = write_tet_vtk(mesh_dir / "kidney.vtk", kidney.vertices, kidney.tets)
        paths["kidney_obj"] = write_obj(mesh_dir / "kidney.obj", kidney.vertices, kidney.surface_triangles)
    return {key: Path(value) for key, value in paths.items()}


def _add_context_object(plant: MultibodyPlant, layout, paths: dict[str, Path], rigid_properties):
    """Adds the task's contextual object: the kidney (rigid, in contact) or the hand.

    Returns:
        ``(context_labels, hand_handles or None)``.
    """
    if getattr(layout, "kidney_mesh", None) is not None:
        AddRigidMeshOrgan(plant, name="kidney", X_WO=layout.X_WK, contact_mesh_path=paths["kidney_vtk"],
                          display_mesh_path=paths["kidney_obj"], properties=rigid_properties,
                          rgba=KIDNEY_RGBA, label=LABEL_KIDNEY)
        return (LABEL_KIDNEY,), None
    from defgoal_sys.scene.hand import AddHand

    hand = AddHand(plant, shape=layout.hand_shape, X_W_palm=layout.X_W_palm, label=LABEL_HAND)
    return (LABEL_HAND,), hand


def _add_grasp_constraint(plant: MultibodyPlant, tissue: TissueHandles, robot: TaskRobot,
                          X_W_tip0: RigidTransform, X_W_body0: RigidTransform, radius_m: float) -> None:
    """Fixes the tissue vertices within ``radius_m`` of the tool tip to the jaw's body.

    The reference tissue mesh is at its world pose, and the jaw body at its initial pose
    ``X_W_body0`` (the episode starts with the jaw closed on the manipulation point).
    On a coarse mesh the radius grows, if needed, to reach the nearest vertex, so the
    jaw always holds some tissue.
    """
    nearest = float(np.min(np.linalg.norm(tissue.reference_vertices_W - X_W_tip0.translation(), axis=1)))
    radius_m = max(radius_m, 1.05 * nearest + 1e-4)
    body = robot.tool_tip_frame.body()
    X_B_tip = X_W_body0.inverse() @ X_W_tip0
    plant.mutable_deformable_model().AddFixedConstraint(
        tissue.body_id, body, X_W_body0.inverse(), Sphere(radius_m), X_B_tip)


def _add_ik(builder: DiagramBuilder, robot: TaskRobot, plant: MultibodyPlant, time_step_s: float,
            q0: np.ndarray):
    ik_plant = robot.ik_plant
    parameters = DifferentialInverseKinematicsParameters(ik_plant.num_positions(), ik_plant.num_velocities())
    parameters.set_joint_position_limits((ik_plant.GetPositionLowerLimits(), ik_plant.GetPositionUpperLimits()))
    parameters.set_joint_velocity_limits(robot.velocity_limits)
    parameters.set_nominal_joint_position(q0)
    parameters.set_end_effector_translational_velocity_limits([-0.2] * 3, [0.2] * 3)
    ik = builder.AddNamedSystem("differential_ik", DifferentialInverseKinematicsIntegrator(
        ik_plant, robot.ik_tool_tip_frame, time_step_s, parameters))
    interpolator = builder.AddNamedSystem(
        "desired_state", StateInterpolatorWithDiscreteDerivative(
            ik_plant.num_positions(), time_step_s, suppress_initial_transient=True))
    builder.Connect(ik.get_output_port(), interpolator.get_input_port())
    builder.Connect(interpolator.get_output_port(), plant.get_desired_state_input_port(robot.model_instance))
    return ik, interpolator


def MakeRetractionDiagram(scenario: Scenario, params: RetractionParams, *, mesh_dir: Path,
                          grasp_point_W: np.ndarray | None = None, meshcat: Meshcat | None = None,
                          policy_builder=None, attach_grasp: bool = True,
                          demonstrator_waypoints_W: np.ndarray | None = None) -> TaskDiagram:
    """Builds the episode diagram of a retraction task (kidney or hand-conditioned).

    Args:
        scenario: The scenario.
        params: The sampled scene (:class:`RetractionParams` or
            :class:`defgoal_sys.tasks.hand_retraction.HandRetractionParams`).
        mesh_dir: Directory for this episode's generated meshes.
        grasp_point_W: (3,) manipulation point; ``None`` = the demonstrator's rule (the
            tissue point farthest from the target plane).
        meshcat: Optional Meshcat to visualise in.
        policy_builder: Optional ``f(builder, handles_dict) -> system`` adding a learned
            policy whose ``X_WE_desired`` output drives the IK; ``None`` = scripted.
        attach_grasp: ``False`` builds the sensing pass: no grasp constraint, the tool
            parked below its RCM, the scripted policy holding it there (used to render
            the initial clouds from which the goal and the grasp point are predicted).
        demonstrator_waypoints_W: Optional (K, 3) path for the scripted policy instead of
            the retraction rule (random-action data); it then runs to the path's end.

    Returns:
        The :class:`TaskDiagram`.
    """
    layout = make_task_layout(scenario, params)
    paths = _write_meshes(layout, Path(mesh_dir))
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=scenario.time_step_s,
        discrete_contact_approximation=scenario.discrete_contact_approximation), builder)
    plant.mutable_gravity_field().set_gravity_vector(np.asarray(scenario.gravity_m_s2, float))
    k = scenario.kidney
    rigid_properties = compliant_properties(
        hydroelastic_modulus_pa=k.hydroelastic_modulus_pa, dissipation_s_m=k.hunt_crossley_dissipation_s_m,
        friction=k.friction, margin_m=k.margin_m) if scenario.contact else None
    AddBase(plant, size_m=BASE_SIZE_M, label=LABEL_CONTEXT_OTHER, properties=rigid_properties)
    context_labels, hand = _add_context_object(plant, layout, paths, rigid_properties)
    tissue = AddTissue(plant, name="tissue", mesh_path=paths["tissue_vtk"],
                       vertices_W=layout.tissue_mesh_W.vertices, num_tetrahedra=layout.tissue_mesh_W.num_tets,
                       tissue=scenario.tissue, label=LABEL_TISSUE, rgba=TISSUE_RGBA, friction=k.friction)
    plant.mutable_deformable_model().SetWallBoundaryCondition(
        tissue.body_id, layout.anchor_point_W, layout.anchor_normal_W)
    robot = AddTaskRobot(plant, scenario)
    if grasp_point_W is None:
        top = layout.tissue_mesh_W.vertices[top_surface_vertices(layout, scenario.tissue.divisions)]
        grasp_point_W = farthest_point_from_plane(top, layout)
    grasp_point_W = np.asarray(grasp_point_W, float)
    # Without a grasp (the sensing pass) the tool waits out of view.
    p_W_tip_start = grasp_point_W if attach_grasp else robot.park_tip_W
    q0 = robot.solve_configuration(p_W_tip_start)
    ik_context = robot.ik_plant.CreateDefaultContext()
    robot.ik_plant.SetPositions(ik_context, q0)
    X_W_tip0 = robot.ik_tool_tip_frame.CalcPoseInWorld(ik_context)
    X_W_body0 = robot.ik_tool_tip_frame.body().EvalPoseInWorld(ik_context)
    if attach_grasp:
        _add_grasp_constraint(plant, tissue, robot, X_W_tip0, X_W_body0, robot.grasp_radius_m)
    if scenario.fem_threads > 1:
        # Drake marks this setter internal; it parallelises the FEM assembly and solve.
        plant.mutable_deformable_model()._set_parallelism(Parallelism(scenario.fem_threads))
    plant.Finalize()
    RelabelModelPerception(plant, scene_graph, robot.model_instance, LABEL_ROBOT)

    cameras = []
    sensors = []
    for camera in scenario.cameras:
        sensor, model = AddCamera(builder, scene_graph, camera)
        sensors.append(sensor)
        cameras.append(model)
    extractor = builder.AddNamedSystem("cloud_extractor", CloudExtractor(
        cameras, object_labels=(LABEL_TISSUE,), context_labels=context_labels,
        max_points=scenario.cloud_max_points))
    for sensor, model in zip(sensors, cameras):
        builder.Connect(sensor.depth_image_32F_output_port(), extractor.GetInputPort(f"depth_image_{model.name}"))
        builder.Connect(sensor.label_image_output_port(), extractor.GetInputPort(f"label_image_{model.name}"))

    ik, _ = _add_ik(builder, robot, plant, scenario.time_step_s, q0)
    handles = {"plant": plant, "scene_graph": scene_graph, "tissue": tissue, "robot": robot,
               "layout": layout, "cloud_extractor": extractor, "grasp_point_W": grasp_point_W,
               "X_W_tip0": X_W_tip0, "X_B_tip": X_W_body0.inverse() @ X_W_tip0, "scenario": scenario}
    if policy_builder is None:
        demo = scenario.demonstrator
        threshold = demo.success_threshold_percentage
        if demonstrator_waypoints_W is not None:
            waypoints, threshold = np.asarray(demonstrator_waypoints_W, float), 101.0
        elif attach_grasp:
            waypoints = retraction_waypoints(layout, grasp_point_W, step_m=demo.step_m, sweep_deg=demo.sweep_deg,
                                             radius_scale=demo.radius_scale, max_steps=demo.max_steps)
        else:
            waypoints = X_W_tip0.translation()[None, :]
        policy = builder.AddNamedSystem("scripted_demonstrator", ScriptedDemonstrator(
            waypoints_W=waypoints, R_WE=X_W_tip0.rotation(), geometry_id=tissue.geometry_id,
            success_fn=lambda vertices: success_percentage(vertices, layout),
            success_threshold_percentage=threshold,
            control_period_s=demo.control_period_s, overshoot_steps=demo.overshoot_steps))
        builder.Connect(plant.get_deformable_body_configuration_output_port(), policy.get_input_port(0))
    else:
        policy = policy_builder(builder, handles)
    builder.Connect(policy.GetOutputPort("X_WE_desired"), ik.GetInputPort("X_AE_desired"))
    if meshcat is not None:
        from defgoal_sys.visualization import AddMeshcatInspection  # MeshCat-only dependency

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat,
                                       MeshcatVisualizerParams(role=Role.kIllustration))
        AddMeshcatInspection(builder, meshcat, handles, tissue_rgba=TISSUE_RGBA, grasp_held=attach_grasp,
                             target_path_W=waypoints if policy_builder is None else None)
    # The episode's observable signals, for runners, loggers and other diagrams.
    builder.ExportOutput(extractor.GetOutputPort("object_cloud_W"), "object_cloud_W")
    builder.ExportOutput(extractor.GetOutputPort("context_cloud_W"), "context_cloud_W")
    builder.ExportOutput(plant.get_deformable_body_configuration_output_port(), "tissue_vertices_W")
    builder.ExportOutput(plant.get_state_output_port(robot.model_instance), "robot_state")
    diagram = builder.Build()
    diagram.set_name(f"{scenario.task}_diagram")
    return TaskDiagram(diagram=diagram, plant=plant, scene_graph=scene_graph, tissue=tissue, robot=robot,
                       layout=layout, cameras=cameras, cloud_extractor=extractor, policy=policy,
                       q0=q0, grasp_point_W=grasp_point_W, meshcat=meshcat, hand=hand)


def LearnedPolicyBuilder(*, goal_predictor, servo, servo_config, fixed_goal_W: np.ndarray | None = None):
    """A ``policy_builder`` wiring GoalPredictor (DefGoalNet) into ShapeServo (DeformerNet).

    Args:
        goal_predictor: Object with ``predict(current_W, context_W)`` (pipeline or client).
        servo: Object with ``predict(current_W, goal_W, p_manip_W)`` (pipeline or client).
        servo_config: The scenario's :class:`defgoal_sys.scenario.ServoConfig`.
        fixed_goal_W: Optional (K, 3) goal replacing the prediction (``--goal oracle``).

    Returns:
        ``f(builder, handles) -> ShapeServo``.
    """

    def build(builder: DiagramBuilder, handles: dict):
        plant = handles["plant"]
        extractor = handles["cloud_extractor"]
        body = handles["robot"].tool_tip_frame.body()
        tool_pose = builder.AddNamedSystem("tool_tip_pose", FramePose(
            body_index=body.index(), X_BF=handles["X_B_tip"]))
        builder.Connect(plant.get_body_poses_output_port(), tool_pose.get_input_port(0))
        predictor = builder.AddNamedSystem("goal_predictor", GoalPredictor(
            goal_predictor, fixed_goal_W=fixed_goal_W))
        builder.Connect(extractor.GetOutputPort("object_cloud_W"), predictor.GetInputPort("object_cloud_W"))
        builder.Connect(extractor.GetOutputPort("context_cloud_W"), predictor.GetInputPort("context_cloud_W"))
        shape_servo = builder.AddNamedSystem("shape_servo", ShapeServo(
            servo, control_period_s=servo_config.control_period_s, max_step_m=servo_config.max_step_m,
            small_step_m=servo_config.small_step_m, shape_tolerance_m=servo_config.shape_tolerance_m,
            max_steps=servo_config.max_steps, min_steps=servo_config.min_steps,
            stall_steps=servo_config.stall_steps, stall_tolerance_m=servo_config.stall_tolerance_m,
            overshoot_tolerance_m=servo_config.overshoot_tolerance_m, return_to_best=servo_config.return_to_best))
        builder.Connect(extractor.GetOutputPort("object_cloud_W"), shape_servo.GetInputPort("object_cloud_W"))
        builder.Connect(predictor.GetOutputPort("goal_cloud_W"), shape_servo.GetInputPort("goal_cloud_W"))
        builder.Connect(tool_pose.get_output_port(0), shape_servo.GetInputPort("X_WE_measured"))
        return shape_servo

    return build


def InitializeTaskContext(task: TaskDiagram, context) -> None:
    """Sets the robot and the IK integrator to ``q0`` (and poses and locks the hand, if any).

    Args:
        task: The built task diagram.
        context: The root context.
    """
    plant_context = task.plant.GetMyMutableContextFromRoot(context)
    task.plant.SetPositions(plant_context, task.robot.model_instance, task.q0)
    if task.hand is not None:
        from defgoal_sys.scene.hand import SetHandPose

        SetHandPose(task.plant, plant_context, task.hand, task.layout.hand_pose)
    ik = task.diagram.GetSubsystemByName("differential_ik")
    ik.SetPositions(ik.GetMyMutableContextFromRoot(context), task.q0)
    interpolator = task.diagram.GetSubsystemByName("desired_state")
    interpolator.set_initial_position(interpolator.GetMyMutableContextFromRoot(context), task.q0)
