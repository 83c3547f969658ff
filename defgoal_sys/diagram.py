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

The tissue-wrapping task (:func:`MakeWrappingDiagram`) has two PSMs, ``psm_left`` and
``psm_right``: each has its own grasp constraint, differential IK integrator
(``differential_ik_<arm>``) and desired-state interpolator (``desired_state_<arm>``),
and the policy writes one ``X_WE_desired_<arm>`` per arm. :func:`MakeTaskDiagram` picks
the builder by ``scenario.task``.
"""

import dataclasses
from collections.abc import Callable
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

from defgoal_sys.constants import (
    LABEL_CONTEXT_OTHER,
    LABEL_CYLINDER,
    LABEL_HAND,
    LABEL_KIDNEY,
    LABEL_ROBOT,
    LABEL_TISSUE,
)
from defgoal_sys.scenario import Scenario
from defgoal_sys.scene.builder import (
    AddBase,
    AddCamera,
    AddRigidCylinder,
    AddRigidMeshOrgan,
    AddTissue,
    RelabelModelPerception,
    TissueHandles,
    compliant_properties,
)
from defgoal_sys.scene.mesh_io import write_obj, write_tet_vtk
from defgoal_sys.scene.robots import AddTaskRobot, AddTaskRobots, IkError, TaskRobot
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
CYLINDER_RGBA = Rgba(0.75, 0.78, 0.85, 1.0)
BASE_SIZE_M = (0.40, 0.40, 0.04)


@dataclasses.dataclass
class ArmHandles:
    """One arm of a task diagram: its robot, initial state and the names of its systems.

    Attributes:
        name: The arm's name (``""`` for the single-arm tasks, else e.g. ``"left"``).
        robot: The :class:`defgoal_sys.scene.robots.TaskRobot`.
        q0: (nq,) initial joint positions.
        grasp_point_W: (3,) the manipulation point its jaw holds.
        X_W_tip0: Initial tool-tip pose.
        X_B_tip: Tool tip in its jaw body's frame.
        ik_name: Its DifferentialInverseKinematicsIntegrator's system name.
        interpolator_name: Its desired-state interpolator's system name.
        policy_port_name: The policy output port commanding it (``X_WE_desired[_<name>]``).
        grasped_vertex_count: Tissue vertices its grasp constraint holds (0 = no grasp, or
            not counted: the single-arm tasks).
    """

    name: str
    robot: TaskRobot
    q0: np.ndarray
    grasp_point_W: np.ndarray
    X_W_tip0: RigidTransform
    X_B_tip: RigidTransform
    ik_name: str = "differential_ik"
    interpolator_name: str = "desired_state"
    policy_port_name: str = "X_WE_desired"
    grasped_vertex_count: int = 0


@dataclasses.dataclass
class TaskDiagram:
    """A built episode diagram and the handles an episode runner needs.

    Attributes:
        diagram: The root diagram (named ``<task>_diagram``).
        plant: The MultibodyPlant.
        scene_graph: Its SceneGraph.
        tissue: Tissue handles (body, geometry, reference vertices).
        robot: The robot (PSM or Baxter) in ``plant``, with its IK plant (wrapping: the
            first arm's).
        layout: The task layout (kidney or hand, tissue, plane, hinge; wrapping: a
            :class:`defgoal_sys.tasks.wrapping.WrappingLayout`).
        cameras: Camera models in port order.
        cloud_extractor: The CloudExtractor system.
        policy: The system writing ``X_WE_desired``.
        q0: Initial robot joint positions (nq,): 7 for the PSM, 15 for the Baxter.
        grasp_point_W: (3,) the manipulation point the jaw holds.
        meshcat: The Meshcat instance, if visualised.
        hand: The hand's :class:`defgoal_sys.scene.hand.HandHandles` (hand retraction).
        arms: Every arm (the single-arm tasks: one, the same as ``robot``/``q0``/
            ``grasp_point_W``; wrapping: left then right, ``robot`` etc. being the first).
        success_fn: ``f(vertices_W (V, 3)) -> %`` on the final tissue mesh; ``None`` =
            the retraction success percentage (target plane of ``layout``).
        cloud_success_fn: ``f(cloud_W (N, 3)) -> %`` on the final camera cloud, used with
            ``success_fn``; ``None`` there = not defined (NaN).
    """

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: object
    tissue: TissueHandles
    robot: TaskRobot
    layout: object
    cameras: list[CameraModel]
    cloud_extractor: CloudExtractor
    policy: object
    q0: np.ndarray
    grasp_point_W: np.ndarray
    meshcat: Meshcat | None = None
    hand: object | None = None
    arms: list[ArmHandles] = dataclasses.field(default_factory=list)
    success_fn: Callable[[np.ndarray], float] | None = None
    cloud_success_fn: Callable[[np.ndarray], float] | None = None


def _write_meshes(layout: RetractionLayout, mesh_dir: Path) -> dict[str, Path]:
    mesh_dir.mkdir(parents=True, exist_ok=True)
    paths = {"tissue_vtk": write_tet_vtk(mesh_dir / "tissue.vtk", layout.tissue_mesh_W.vertices,
                                         layout.tissue_mesh_W.tets)}
    kidney = getattr(layout, "kidney_mesh", None)
    if kidney is not None:
        paths["kidney_vtk"] = write_tet_vtk(mesh_dir / "kidney.vtk", kidney.vertices, kidney.tets)
        paths["kidney_obj"] = write_obj(mesh_dir / "kidney.obj", kidney.vertices, kidney.surface_triangles)
    return {key: Path(value) for key, value in paths.items()}


def gravity_vector(scenario: Scenario) -> np.ndarray:
    """(3,) gravity in world, m/s^2: ``gravity_m_s2``, or zero when ``gravity_enabled`` is false."""
    if not scenario.gravity_enabled:
        return np.zeros(3)
    return np.asarray(scenario.gravity_m_s2, float)


def _add_plant(builder: DiagramBuilder, scenario: Scenario):
    """Adds the task's MultibodyPlant + SceneGraph (time step, contact approximation, gravity)."""
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=scenario.time_step_s,
        discrete_contact_approximation=scenario.discrete_contact_approximation), builder)
    plant.mutable_gravity_field().set_gravity_vector(gravity_vector(scenario))
    return plant, scene_graph


def _add_cameras_and_extractor(builder: DiagramBuilder, scene_graph, scenario: Scenario,
                               context_labels: tuple[int, ...]) -> tuple[list[CameraModel], CloudExtractor]:
    """Adds the scenario's cameras and the label-segmenting CloudExtractor fed by them."""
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
    return cameras, extractor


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
                          X_W_tip0: RigidTransform, X_W_body0: RigidTransform, radius_m: float) -> int:
    """Fixes the tissue vertices within ``radius_m`` of the tool tip to the jaw's body.

    The reference tissue mesh is at its world pose, and the jaw body at its initial pose
    ``X_W_body0`` (the episode starts with the jaw closed on the manipulation point).
    On a coarse mesh the radius grows, if needed, to reach the nearest vertex, so the
    jaw always holds some tissue.

    Returns:
        The number of tissue vertices held.
    """
    distances = np.linalg.norm(tissue.reference_vertices_W - X_W_tip0.translation(), axis=1)
    nearest = float(np.min(distances))
    radius_m = max(radius_m, 1.05 * nearest + 1e-4)
    body = robot.tool_tip_frame.body()
    X_B_tip = X_W_body0.inverse() @ X_W_tip0
    plant.mutable_deformable_model().AddFixedConstraint(
        tissue.body_id, body, X_W_body0.inverse(), Sphere(radius_m), X_B_tip)
    return int(np.count_nonzero(distances <= radius_m))


def _add_ik(builder: DiagramBuilder, robot: TaskRobot, plant: MultibodyPlant, time_step_s: float,
            q0: np.ndarray, *, ik_name: str = "differential_ik", interpolator_name: str = "desired_state"):
    ik_plant = robot.ik_plant
    parameters = DifferentialInverseKinematicsParameters(ik_plant.num_positions(), ik_plant.num_velocities())
    parameters.set_joint_position_limits((ik_plant.GetPositionLowerLimits(), ik_plant.GetPositionUpperLimits()))
    parameters.set_joint_velocity_limits(robot.velocity_limits)
    parameters.set_nominal_joint_position(q0)
    parameters.set_end_effector_translational_velocity_limits([-0.2] * 3, [0.2] * 3)
    ik = builder.AddNamedSystem(ik_name, DifferentialInverseKinematicsIntegrator(
        ik_plant, robot.ik_tool_tip_frame, time_step_s, parameters))
    interpolator = builder.AddNamedSystem(
        interpolator_name, StateInterpolatorWithDiscreteDerivative(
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
    plant, scene_graph = _add_plant(builder, scenario)
    k = scenario.kidney
    rigid_properties = compliant_properties(
        hydroelastic_modulus_pa=k.hydroelastic_modulus_pa, dissipation_s_m=k.hunt_crossley_dissipation_s_m,
        friction=k.friction, margin_m=k.margin_m) if scenario.contact else None
    AddBase(plant, size_m=BASE_SIZE_M, label=LABEL_CONTEXT_OTHER, properties=rigid_properties)
    context_labels, hand = _add_context_object(plant, layout, paths, rigid_properties)
    tissue = AddTissue(plant, name="tissue", mesh_path=paths["tissue_vtk"],
                       vertices_W=layout.tissue_mesh_W.vertices, num_tetrahedra=layout.tissue_mesh_W.num_tets,
                       tissue=scenario.tissue, label=LABEL_TISSUE, rgba=TISSUE_RGBA, friction=k.friction)
    if scenario.tissue.anchor == "wall":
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

    cameras, extractor = _add_cameras_and_extractor(builder, scene_graph, scenario, context_labels)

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
    arm = ArmHandles(name="", robot=robot, q0=q0, grasp_point_W=grasp_point_W, X_W_tip0=X_W_tip0,
                     X_B_tip=X_W_body0.inverse() @ X_W_tip0)
    return TaskDiagram(diagram=diagram, plant=plant, scene_graph=scene_graph, tissue=tissue, robot=robot,
                       layout=layout, cameras=cameras, cloud_extractor=extractor, policy=policy,
                       q0=q0, grasp_point_W=grasp_point_W, meshcat=meshcat, hand=hand, arms=[arm])


def MakeWrappingDiagram(scenario: Scenario, params, *, mesh_dir: Path, meshcat: Meshcat | None = None,
                        waypoints_W: np.ndarray | None = None, grasp_points_W: np.ndarray | None = None,
                        policy_builder=None, attach_grasp: bool = True) -> TaskDiagram:
    """Builds the episode diagram of the bimanual tissue-wrapping task.

    Plant: the base, the rigid cylinder (compliant hydroelastic, render label
    :data:`defgoal_sys.constants.LABEL_CYLINDER`: the context cloud), the FEM tissue (no
    anchor) and one PSM per ``scenario.wrapping.arms`` entry (``psm_<arm>``), each started
    by IK with its jaw on its far-edge grasp point and holding it through its own fixed
    constraint. Each arm has its own differential IK (``differential_ik_<arm>``) fed by the
    demonstrator's ``X_WE_desired_<arm>``. Exported outputs: ``object_cloud_W``,
    ``context_cloud_W``, ``tissue_vertices_W``, and per arm ``robot_state_<arm>`` and
    ``X_WE_desired_<arm>``. The policy is the scripted demonstrator, or the learned
    systems added by ``policy_builder`` (:func:`LearnedPolicyBuilder`: goal predictor ->
    bimanual ShapeServo writing both arms' ``X_WE_desired_<arm>``).

    Args:
        scenario: A wrapping scenario.
        params: :class:`defgoal_sys.tasks.wrapping.WrappingParams`.
        mesh_dir: Directory for this episode's generated meshes.
        meshcat: Optional Meshcat to visualise in.
        waypoints_W: Optional (2, K, 3) arm paths instead of the demonstrator's involutes.
        grasp_points_W: Optional (A, 3) manipulation points, one per arm in
            ``wrapping.arms`` order (e.g. the dense predictor's); ``None`` = the far-edge
            middles of the layout.
        policy_builder: Optional ``f(builder, handles_dict) -> system`` adding a learned
            policy with one ``X_WE_desired_<arm>`` output per arm and a ``status`` output;
            ``None`` = scripted. ``handles_dict["arms"]`` lists the :class:`ArmHandles`.
        attach_grasp: ``False`` builds the sensing pass: no grasp constraints, the tools
            parked below their RCMs and held there by the scripted policy.

    Returns:
        The :class:`TaskDiagram` (``success_fn`` = the coverage percentage).

    Raises:
        ValueError: If ``grasp_points_W`` is not (number of arms, 3) and finite.
    """
    from defgoal_sys.tasks.wrapping import make_wrapping_layout, wrapping_coverage, wrapping_waypoints

    layout = make_wrapping_layout(scenario, params)
    paths = _write_meshes(layout, Path(mesh_dir))
    builder = DiagramBuilder()
    plant, scene_graph = _add_plant(builder, scenario)
    k, w = scenario.kidney, scenario.wrapping
    base_properties = compliant_properties(
        hydroelastic_modulus_pa=k.hydroelastic_modulus_pa, dissipation_s_m=k.hunt_crossley_dissipation_s_m,
        friction=k.friction, margin_m=k.margin_m) if scenario.contact else None
    AddBase(plant, size_m=BASE_SIZE_M, label=LABEL_CONTEXT_OTHER, properties=base_properties)
    cylinder_properties = compliant_properties(
        hydroelastic_modulus_pa=w.hydroelastic_modulus_pa, dissipation_s_m=w.hunt_crossley_dissipation_s_m,
        friction=w.friction, margin_m=w.margin_m, resolution_hint_m=w.resolution_hint_m) if scenario.contact else None
    AddRigidCylinder(plant, name="cylinder", X_WC=layout.X_WC, radius_m=layout.cylinder_radius_m,
                     length_m=layout.cylinder_length_m, properties=cylinder_properties, rgba=CYLINDER_RGBA,
                     label=LABEL_CYLINDER)
    tissue = AddTissue(plant, name="tissue", mesh_path=paths["tissue_vtk"],
                       vertices_W=layout.tissue_mesh_W.vertices, num_tetrahedra=layout.tissue_mesh_W.num_tets,
                       tissue=scenario.tissue, label=LABEL_TISSUE, rgba=TISSUE_RGBA, friction=k.friction)
    if grasp_points_W is None:
        grasp_points_W = layout.edge_grasp_points_W
    grasp_points_W = np.asarray(grasp_points_W, float)
    if grasp_points_W.shape != (len(w.arms), 3) or not np.all(np.isfinite(grasp_points_W)):
        raise ValueError(f"MakeWrappingDiagram: grasp_points_W: expected finite ({len(w.arms)}, 3) points, one per "
                         f"arm {[arm.name for arm in w.arms]}, got shape {grasp_points_W.shape}")
    arms = []
    for robot, arm_config, grasp_point_W in zip(AddTaskRobots(plant, scenario), w.arms, grasp_points_W):
        # Without a grasp (the sensing pass) the tools wait out of view.
        q0 = robot.solve_configuration(grasp_point_W if attach_grasp else robot.park_tip_W)
        ik_context = robot.ik_plant.CreateDefaultContext()
        robot.ik_plant.SetPositions(ik_context, q0)
        X_W_tip0 = robot.ik_tool_tip_frame.CalcPoseInWorld(ik_context)
        X_W_body0 = robot.ik_tool_tip_frame.body().EvalPoseInWorld(ik_context)
        held = _add_grasp_constraint(plant, tissue, robot, X_W_tip0, X_W_body0, robot.grasp_radius_m) \
            if attach_grasp else 0
        name = arm_config.name
        arms.append(ArmHandles(name=name, robot=robot, q0=q0, grasp_point_W=np.asarray(grasp_point_W, float),
                               X_W_tip0=X_W_tip0, X_B_tip=X_W_body0.inverse() @ X_W_tip0,
                               ik_name=f"differential_ik_{name}", interpolator_name=f"desired_state_{name}",
                               policy_port_name=f"X_WE_desired_{name}", grasped_vertex_count=held))
    if scenario.fem_threads > 1:
        plant.mutable_deformable_model()._set_parallelism(Parallelism(scenario.fem_threads))
    plant.Finalize()
    for arm in arms:
        RelabelModelPerception(plant, scene_graph, arm.robot.model_instance, LABEL_ROBOT)
    cameras, extractor = _add_cameras_and_extractor(builder, scene_graph, scenario, (LABEL_CYLINDER,))
    iks = [_add_ik(builder, arm.robot, plant, scenario.time_step_s, arm.q0, ik_name=arm.ik_name,
                   interpolator_name=arm.interpolator_name)[0] for arm in arms]
    handles = {"plant": plant, "scene_graph": scene_graph, "tissue": tissue, "robot": arms[0].robot,
               "robots": [arm.robot for arm in arms], "layout": layout, "cloud_extractor": extractor,
               "grasp_point_W": arms[0].grasp_point_W, "grasp_points_W": [arm.grasp_point_W for arm in arms],
               "X_W_tip0": arms[0].X_W_tip0, "X_B_tip": arms[0].X_B_tip, "scenario": scenario, "arms": arms}
    if policy_builder is None:
        if not attach_grasp:
            waypoints_W = np.array([arm.X_W_tip0.translation()[None, :] for arm in arms])
        elif waypoints_W is None:
            waypoints_W = wrapping_waypoints(layout, scenario, np.array([arm.grasp_point_W for arm in arms]))
        demo = scenario.demonstrator
        # Threshold above 100 %: the demonstrator walks its whole path (edges over the top);
        # success is the coverage measured after the settle time.
        policy = builder.AddNamedSystem("scripted_demonstrator", ScriptedDemonstrator(
            waypoints_W=np.asarray(waypoints_W, float), R_WE=[arm.X_W_tip0.rotation() for arm in arms],
            geometry_id=tissue.geometry_id, success_fn=lambda vertices: wrapping_coverage(vertices, layout, scenario),
            success_threshold_percentage=101.0, control_period_s=demo.control_period_s, overshoot_steps=0,
            arm_names=[arm.name for arm in arms]))
        builder.Connect(plant.get_deformable_body_configuration_output_port(), policy.get_input_port(0))
    else:
        policy = policy_builder(builder, handles)
        waypoints_W = None
    for arm, ik in zip(arms, iks):
        builder.Connect(policy.GetOutputPort(arm.policy_port_name), ik.GetInputPort("X_AE_desired"))
    if meshcat is not None:
        from defgoal_sys.visualization import AddMeshcatInspection  # MeshCat-only dependency

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat,
                                       MeshcatVisualizerParams(role=Role.kIllustration))
        AddMeshcatInspection(builder, meshcat, handles, tissue_rgba=TISSUE_RGBA, grasp_held=attach_grasp,
                             target_path_W=None if waypoints_W is None else np.asarray(waypoints_W, float))
    builder.ExportOutput(extractor.GetOutputPort("object_cloud_W"), "object_cloud_W")
    builder.ExportOutput(extractor.GetOutputPort("context_cloud_W"), "context_cloud_W")
    builder.ExportOutput(plant.get_deformable_body_configuration_output_port(), "tissue_vertices_W")
    for arm in arms:
        builder.ExportOutput(plant.get_state_output_port(arm.robot.model_instance), f"robot_state_{arm.name}")
        builder.ExportOutput(policy.GetOutputPort(arm.policy_port_name), arm.policy_port_name)
    diagram = builder.Build()
    diagram.set_name(f"{scenario.task}_diagram")
    return TaskDiagram(diagram=diagram, plant=plant, scene_graph=scene_graph, tissue=tissue, robot=arms[0].robot,
                       layout=layout, cameras=cameras, cloud_extractor=extractor, policy=policy, q0=arms[0].q0,
                       grasp_point_W=arms[0].grasp_point_W, meshcat=meshcat, arms=arms,
                       success_fn=lambda vertices: wrapping_coverage(vertices, layout, scenario))


def MakeTaskDiagram(scenario: Scenario, params, *, mesh_dir: Path, meshcat: Meshcat | None = None,
                    **kwargs) -> TaskDiagram:
    """The episode diagram of ``scenario.task``: :func:`MakeWrappingDiagram` for ``wrapping``,
    else :func:`MakeRetractionDiagram` (keyword arguments are passed on).
    """
    if scenario.task == "wrapping":
        return MakeWrappingDiagram(scenario, params, mesh_dir=mesh_dir, meshcat=meshcat, **kwargs)
    return MakeRetractionDiagram(scenario, params, mesh_dir=mesh_dir, meshcat=meshcat, **kwargs)


def LearnedPolicyBuilder(*, goal_predictor, servo, servo_config, fixed_goal_W: np.ndarray | None = None,
                         keep_out=None):
    """A ``policy_builder`` wiring GoalPredictor (DefGoalNet) into ShapeServo (DeformerNet).

    With several arms (``handles["arms"]``, the wrapping diagram) the servo is the
    bimanual :class:`ShapeServo` (``arm_names`` from the arms): one
    ``tool_tip_pose_<arm>`` system feeds each ``X_WE_measured_<arm>``, and each
    ``X_WE_desired_<arm>`` drives that arm's differential IK.

    Args:
        goal_predictor: Object with ``predict(current_W, context_W)`` (pipeline or client).
        servo: Object with ``predict(current_W, goal_W, p_manip_W)`` (pipeline or client).
        servo_config: The scenario's :class:`defgoal_sys.scenario.ServoConfig`.
        fixed_goal_W: Optional (K, 3) goal replacing the prediction (``--goal oracle``).
        keep_out: Optional keep-out region for the commanded tool tips
            (:class:`~defgoal_sys.systems.keep_out.CylinderKeepOut`; see ShapeServo).

    Returns:
        ``f(builder, handles) -> ShapeServo``.

    Raises:
        ValueError: (when building) If ``servo`` has a ``num_arms`` other than the task's
            number of arms.
    """

    def build(builder: DiagramBuilder, handles: dict):
        arms = handles.get("arms") or []
        num_arms = max(1, len(arms))
        servo_arms = getattr(servo, "num_arms", None)
        if isinstance(servo_arms, int) and servo_arms != num_arms:
            raise ValueError(f"LearnedPolicyBuilder: expected a {num_arms}-arm servo policy for arms "
                             f"{[arm.name for arm in arms] or ['(one arm)']}, got a {servo_arms}-arm one")
        plant = handles["plant"]
        extractor = handles["cloud_extractor"]
        if len(arms) > 1:  # Per arm: (system name, jaw body, X_BF, servo input port).
            measured = [(f"tool_tip_pose_{arm.name}", arm.robot.tool_tip_frame.body(), arm.X_B_tip,
                         f"X_WE_measured_{arm.name}") for arm in arms]
        else:
            measured = [("tool_tip_pose", handles["robot"].tool_tip_frame.body(), handles["X_B_tip"], "X_WE_measured")]
        tool_poses = []
        for name, body, X_BF, _ in measured:
            tool_pose = builder.AddNamedSystem(name, FramePose(body_index=body.index(), X_BF=X_BF))
            builder.Connect(plant.get_body_poses_output_port(), tool_pose.get_input_port(0))
            tool_poses.append(tool_pose)
        predictor = builder.AddNamedSystem("goal_predictor", GoalPredictor(
            goal_predictor, fixed_goal_W=fixed_goal_W))
        builder.Connect(extractor.GetOutputPort("object_cloud_W"), predictor.GetInputPort("object_cloud_W"))
        builder.Connect(extractor.GetOutputPort("context_cloud_W"), predictor.GetInputPort("context_cloud_W"))
        shape_servo = builder.AddNamedSystem("shape_servo", ShapeServo(
            servo, control_period_s=servo_config.control_period_s, max_step_m=servo_config.max_step_m,
            small_step_m=servo_config.small_step_m, shape_tolerance_m=servo_config.shape_tolerance_m,
            max_steps=servo_config.max_steps, min_steps=servo_config.min_steps,
            stall_steps=servo_config.stall_steps, stall_tolerance_m=servo_config.stall_tolerance_m,
            overshoot_tolerance_m=servo_config.overshoot_tolerance_m, return_to_best=servo_config.return_to_best,
            arm_names=[arm.name for arm in arms] if len(arms) > 1 else None, keep_out=keep_out))
        builder.Connect(extractor.GetOutputPort("object_cloud_W"), shape_servo.GetInputPort("object_cloud_W"))
        builder.Connect(predictor.GetOutputPort("goal_cloud_W"), shape_servo.GetInputPort("goal_cloud_W"))
        for tool_pose, (_, _, _, port_name) in zip(tool_poses, measured):
            builder.Connect(tool_pose.get_output_port(0), shape_servo.GetInputPort(port_name))
        return shape_servo

    return build


def InitializeTaskContext(task: TaskDiagram, context) -> None:
    """Sets the robot and the IK integrator to ``q0`` (and poses and locks the hand, if any).

    Args:
        task: The built task diagram.
        context: The root context.
    """
    plant_context = task.plant.GetMyMutableContextFromRoot(context)
    arms = task.arms or [ArmHandles(name="", robot=task.robot, q0=task.q0, grasp_point_W=task.grasp_point_W,
                                    X_W_tip0=RigidTransform(), X_B_tip=RigidTransform())]
    for arm in arms:
        task.plant.SetPositions(plant_context, arm.robot.model_instance, arm.q0)
    if task.hand is not None:
        from defgoal_sys.scene.hand import SetHandPose

        SetHandPose(task.plant, plant_context, task.hand, task.layout.hand_pose)
    for arm in arms:
        ik = task.diagram.GetSubsystemByName(arm.ik_name)
        ik.SetPositions(ik.GetMyMutableContextFromRoot(context), arm.q0)
        interpolator = task.diagram.GetSubsystemByName(arm.interpolator_name)
        interpolator.set_initial_position(interpolator.GetMyMutableContextFromRoot(context), arm.q0)
