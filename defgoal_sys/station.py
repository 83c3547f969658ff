"""The station: every task's plant, sensors and per-arm differential IK, in one builder.

:func:`AddStation` adds, for any task and any number of arms (after manipulation's
``MakeHardwareStation``)::

    plant (base, context object, FEM tissue, arms) --> cameras --> CloudExtractor
        ^
        |  desired robot state (SAP implicit PD), per arm
        +---- StateInterpolator <-- DifferentialInverseKinematicsIntegrator <-- (policy)

The context object is the kidney (task ``retraction``), the hand (``hand_retraction``)
or the rigid cylinder (``wrapping``), picked by the layout's type. Each arm's jaw holds
the tissue at its grasp point through a fixed constraint, or (no grasp points: the
sensing pass) nothing, its tool parked out of the cameras' view. The policy (scripted
demonstrator or learned servo) is added and connected outside, to each arm's
:meth:`StationArm.pose_command_input` (see :mod:`defgoal_sys.diagram`).

Single-arm tasks have one arm named ``""``, with systems ``differential_ik`` and
``desired_state``; the wrapping task has ``left`` and ``right`` (model instances
``psm_<arm>``, systems ``differential_ik_<arm>`` and ``desired_state_<arm>``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydrake.common import Parallelism
from pydrake.geometry import Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsIntegrator,
    DifferentialInverseKinematicsParameters,
)
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder, InputPort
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
from defgoal_sys.scene.hand import AddHand, HandHandles, SetHandPose
from defgoal_sys.scene.mesh_io import write_obj, write_tet_vtk
from defgoal_sys.scene.robots import AddTaskRobots, TaskRobot, task_arm_names
from defgoal_sys.systems.cloud_extractor import CameraModel, CloudExtractor
from defgoal_sys.tasks.hand_retraction import HandRetractionLayout
from defgoal_sys.tasks.retraction import RetractionLayout
from defgoal_sys.tasks.scenes import scene_rules
from defgoal_sys.tasks.wrapping import WrappingLayout

TISSUE_RGBA = Rgba(0.93, 0.78, 0.45, 1.0)
KIDNEY_RGBA = Rgba(0.55, 0.12, 0.12, 1.0)
CYLINDER_RGBA = Rgba(0.75, 0.78, 0.85, 1.0)
BASE_SIZE_M = (0.40, 0.40, 0.04)
# Tool-tip translational speed limit of the differential IK, m/s.
IK_TIP_SPEED_LIMIT_M_S = 0.2


@dataclasses.dataclass
class StationArm:
    """One arm of a station: its robot, initial state, jaw and differential IK.

    Attributes:
        name: The arm's name (``""`` for the single-arm tasks, else e.g. ``"left"``).
        robot: The :class:`defgoal_sys.scene.robots.TaskRobot`.
        q0: (nq,) initial joint positions (rad, m).
        grasp_point_W: (3,) the manipulation point its jaw holds, world frame, metres
            (nothing held: where its parked tool tip waits).
        X_W_tip0: Initial tool-tip pose in world.
        X_B_tip: Tool tip in its jaw body's frame.
        ik: Its DifferentialInverseKinematicsIntegrator (input ``X_AE_desired``).
        interpolator: Its desired-state interpolator, feeding the plant's PD controllers.
        grasped_vertex_count: Tissue vertices its grasp constraint holds (0: none).
    """

    name: str
    robot: TaskRobot
    q0: np.ndarray
    grasp_point_W: np.ndarray
    X_W_tip0: RigidTransform
    X_B_tip: RigidTransform
    ik: DifferentialInverseKinematicsIntegrator
    interpolator: StateInterpolatorWithDiscreteDerivative
    grasped_vertex_count: int

    @property
    def port_suffix(self) -> str:
        """``""`` for an unnamed arm, else ``_<name>`` (as in ``X_WE_desired_left``)."""
        return f"_{self.name}" if self.name else ""

    @property
    def pose_command_name(self) -> str:
        """The name of the policy output commanding this arm: ``X_WE_desired[_<name>]``."""
        return f"X_WE_desired{self.port_suffix}"

    def pose_command_input(self) -> InputPort:
        """The input its policy drives: the desired tool-tip pose in world."""
        return self.ik.GetInputPort("X_AE_desired")


@dataclasses.dataclass
class Station:
    """What :func:`AddStation` added.

    Attributes:
        scenario: The scenario it was built from.
        plant: The MultibodyPlant (finalized).
        scene_graph: Its SceneGraph.
        tissue: Tissue handles (body, geometry, reference vertices).
        layout: The task layout (kidney, hand or cylinder; tissue; plane, hinge).
        arms: Every arm, in the scenario's order.
        cameras: Camera models in port order.
        cloud_extractor: The CloudExtractor (outputs ``object_cloud_W``, ``context_cloud_W``).
        hand: The hand's :class:`defgoal_sys.scene.hand.HandHandles` (hand retraction), else None.
        success_fn: ``f(points_W (N, 3)) -> %``, the task's success on tissue points
            (world, metres): the retraction plane's share, or the wrapping coverage.
        success_on_cloud: Whether ``success_fn`` also measures the camera cloud (the
            wrapping coverage needs the mesh surface: no).
    """

    scenario: Scenario
    plant: MultibodyPlant
    scene_graph: object
    tissue: TissueHandles
    layout: object
    arms: list[StationArm]
    cameras: list[CameraModel]
    cloud_extractor: CloudExtractor
    hand: HandHandles | None
    success_fn: Callable[[np.ndarray], float]
    success_on_cloud: bool

    @property
    def robot(self) -> TaskRobot:
        """The first arm's robot (the only one of the single-arm tasks)."""
        return self.arms[0].robot


def gravity_vector(scenario: Scenario) -> np.ndarray:
    """(3,) gravity in world, m/s^2: ``gravity_m_s2``, or zero when ``gravity_enabled`` is false."""
    if not scenario.gravity_enabled:
        return np.zeros(3)
    return np.asarray(scenario.gravity_m_s2, float)


def _write_meshes(layout, mesh_dir: Path) -> dict[str, Path]:
    mesh_dir.mkdir(parents=True, exist_ok=True)
    paths = {"tissue_vtk": write_tet_vtk(mesh_dir / "tissue.vtk", layout.tissue_mesh_W.vertices,
                                         layout.tissue_mesh_W.tets)}
    if isinstance(layout, RetractionLayout):
        kidney = layout.kidney_mesh
        paths["kidney_vtk"] = write_tet_vtk(mesh_dir / "kidney.vtk", kidney.vertices, kidney.tets)
        paths["kidney_obj"] = write_obj(mesh_dir / "kidney.obj", kidney.vertices, kidney.surface_triangles)
    return {key: Path(value) for key, value in paths.items()}


def _add_context_object(plant: MultibodyPlant, scenario: Scenario, layout, paths: dict[str, Path],
                        base_properties) -> tuple[tuple[int, ...], HandHandles | None]:
    """Adds the task's contextual object: the kidney (rigid, in contact), the hand, or the
    rigid cylinder (compliant hydroelastic: Drake's deformable-rigid contact needs it).

    Returns:
        ``(context render labels, hand handles or None)``.

    Raises:
        TypeError: If ``layout`` is none of the task layouts.
    """
    if isinstance(layout, RetractionLayout):
        AddRigidMeshOrgan(plant, name="kidney", X_WO=layout.X_WK, contact_mesh_path=paths["kidney_vtk"],
                          display_mesh_path=paths["kidney_obj"], properties=base_properties,
                          rgba=KIDNEY_RGBA, label=LABEL_KIDNEY)
        return (LABEL_KIDNEY,), None
    if isinstance(layout, HandRetractionLayout):
        return (LABEL_HAND,), AddHand(plant, shape=layout.hand_shape, X_W_palm=layout.X_W_palm, label=LABEL_HAND)
    if isinstance(layout, WrappingLayout):
        w = scenario.task.wrapping
        cylinder_properties = compliant_properties(
            hydroelastic_modulus_pa=w.hydroelastic_modulus_pa, dissipation_s_m=w.hunt_crossley_dissipation_s_m,
            friction=w.friction, margin_m=w.margin_m, resolution_hint_m=w.resolution_hint_m) \
            if scenario.contact else None
        AddRigidCylinder(plant, name="cylinder", X_WC=layout.X_WC, radius_m=layout.cylinder_radius_m,
                         length_m=layout.cylinder_length_m, properties=cylinder_properties, rgba=CYLINDER_RGBA,
                         label=LABEL_CYLINDER)
        return (LABEL_CYLINDER,), None
    raise TypeError(f"AddStation: expected a retraction, hand-retraction or wrapping layout, "
                    f"got {type(layout).__name__}")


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
            q0: np.ndarray, suffix: str) -> tuple[DifferentialInverseKinematicsIntegrator,
                                                 StateInterpolatorWithDiscreteDerivative]:
    """Adds one arm's differential IK and the interpolator feeding its desired state."""
    ik_plant = robot.ik_plant
    parameters = DifferentialInverseKinematicsParameters(ik_plant.num_positions(), ik_plant.num_velocities())
    parameters.set_joint_position_limits((ik_plant.GetPositionLowerLimits(), ik_plant.GetPositionUpperLimits()))
    parameters.set_joint_velocity_limits(robot.velocity_limits)
    parameters.set_nominal_joint_position(q0)
    parameters.set_end_effector_translational_velocity_limits([-IK_TIP_SPEED_LIMIT_M_S] * 3,
                                                              [IK_TIP_SPEED_LIMIT_M_S] * 3)
    ik = builder.AddNamedSystem(f"differential_ik{suffix}", DifferentialInverseKinematicsIntegrator(
        ik_plant, robot.ik_tool_tip_frame, time_step_s, parameters))
    interpolator = builder.AddNamedSystem(
        f"desired_state{suffix}", StateInterpolatorWithDiscreteDerivative(
            ik_plant.num_positions(), time_step_s, suppress_initial_transient=True))
    builder.Connect(ik.get_output_port(), interpolator.get_input_port())
    builder.Connect(interpolator.get_output_port(), plant.get_desired_state_input_port(robot.model_instance))
    return ik, interpolator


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


def AddStation(builder: DiagramBuilder, scenario: Scenario, layout, *, mesh_dir: Path,
               grasp_points_W: np.ndarray | None = None) -> Station:
    """Adds a task's station to ``builder``: plant, tissue, arms, cameras, per-arm IK.

    Plant: the base, the context object (kidney, hand or cylinder), the FEM tissue (its
    anchored edge held by a wall boundary condition in the retraction tasks when
    ``tissue.anchor`` is ``wall``) and one robot per arm (:func:`AddTaskRobots`), each
    started by IK with its tool tip on its grasp point and its jaw holding the tissue
    there. Nothing is connected to the arms' :meth:`StationArm.pose_command_input`.

    Args:
        builder: The diagram builder.
        scenario: The scenario.
        layout: The scene's layout (:func:`defgoal_sys.tasks.scenes.make_task_layout`).
        mesh_dir: Directory for this episode's generated meshes.
        grasp_points_W: (A, 3) manipulation points, world frame, metres, one per arm in
            the scenario's order; ``None`` builds the sensing pass: no grasp constraints,
            the tools parked out of the cameras' view.

    Returns:
        The :class:`Station`.

    Raises:
        ValueError: If ``grasp_points_W`` is not (number of arms, 3) and finite.
        defgoal_sys.scene.robots.IkError: If an arm cannot reach its grasp point.
    """
    names = task_arm_names(scenario)
    if grasp_points_W is not None:
        grasp_points_W = np.asarray(grasp_points_W, float)
        if grasp_points_W.shape != (len(names), 3) or not np.all(np.isfinite(grasp_points_W)):
            raise ValueError(f"AddStation: grasp_points_W: expected finite ({len(names)}, 3) points, one per "
                             f"arm {names}, got shape {grasp_points_W.shape}")
    paths = _write_meshes(layout, Path(mesh_dir))
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=scenario.time_step_s,
        discrete_contact_approximation=scenario.discrete_contact_approximation), builder)
    plant.mutable_gravity_field().set_gravity_vector(gravity_vector(scenario))
    k = scenario.rigid_contact
    base_properties = compliant_properties(
        hydroelastic_modulus_pa=k.hydroelastic_modulus_pa, dissipation_s_m=k.hunt_crossley_dissipation_s_m,
        friction=k.friction, margin_m=k.margin_m) if scenario.contact else None
    AddBase(plant, size_m=BASE_SIZE_M, label=LABEL_CONTEXT_OTHER, properties=base_properties)
    context_labels, hand = _add_context_object(plant, scenario, layout, paths, base_properties)
    tissue = AddTissue(plant, name="tissue", mesh_path=paths["tissue_vtk"],
                       vertices_W=layout.tissue_mesh_W.vertices, num_tetrahedra=layout.tissue_mesh_W.num_tets,
                       tissue=scenario.tissue, label=LABEL_TISSUE, rgba=TISSUE_RGBA, friction=k.friction)
    if scenario.tissue.anchor == "wall" and not isinstance(layout, WrappingLayout):
        plant.mutable_deformable_model().SetWallBoundaryCondition(
            tissue.body_id, layout.anchor_point_W, layout.anchor_normal_W)
    arms = []
    for index, (name, robot) in enumerate(zip(names, AddTaskRobots(plant, scenario))):
        # Without a grasp (the sensing pass) the tool waits out of view.
        p_W_tip0 = robot.park_tip_W if grasp_points_W is None else grasp_points_W[index]
        q0 = robot.solve_configuration(p_W_tip0)
        ik_context = robot.ik_plant.CreateDefaultContext()
        robot.ik_plant.SetPositions(ik_context, q0)
        X_W_tip0 = robot.ik_tool_tip_frame.CalcPoseInWorld(ik_context)
        X_W_body0 = robot.ik_tool_tip_frame.body().EvalPoseInWorld(ik_context)
        held = 0 if grasp_points_W is None else _add_grasp_constraint(
            plant, tissue, robot, X_W_tip0, X_W_body0, robot.grasp_radius_m)
        arms.append(dict(name=name, robot=robot, q0=q0, grasp_point_W=np.asarray(p_W_tip0, float),
                         X_W_tip0=X_W_tip0, X_B_tip=X_W_body0.inverse() @ X_W_tip0, grasped_vertex_count=held))
    if scenario.fem_threads > 1:
        # Drake marks this setter internal; it parallelises the FEM assembly and solve.
        plant.mutable_deformable_model()._set_parallelism(Parallelism(scenario.fem_threads))
    plant.Finalize()
    for arm in arms:
        RelabelModelPerception(plant, scene_graph, arm["robot"].model_instance, LABEL_ROBOT)
    cameras, extractor = _add_cameras_and_extractor(builder, scene_graph, scenario, context_labels)
    station_arms = []
    for arm in arms:
        suffix = f"_{arm['name']}" if arm["name"] else ""
        ik, interpolator = _add_ik(builder, arm["robot"], plant, scenario.time_step_s, arm["q0"], suffix)
        station_arms.append(StationArm(ik=ik, interpolator=interpolator, **arm))
    rules = scene_rules(scenario)
    return Station(scenario=scenario, plant=plant, scene_graph=scene_graph, tissue=tissue, layout=layout,
                   arms=station_arms, cameras=cameras, cloud_extractor=extractor, hand=hand,
                   success_fn=lambda points_W: rules.success_percentage(scenario, layout, points_W),
                   success_on_cloud=rules.success_on_cloud)


def ExportStationOutputs(builder: DiagramBuilder, station: Station) -> None:
    """Exports the station's observable signals: ``object_cloud_W``, ``context_cloud_W``
    (world-frame clouds, metres), ``tissue_vertices_W`` and per arm ``robot_state[_<arm>]``."""
    extractor, plant = station.cloud_extractor, station.plant
    builder.ExportOutput(extractor.GetOutputPort("object_cloud_W"), "object_cloud_W")
    builder.ExportOutput(extractor.GetOutputPort("context_cloud_W"), "context_cloud_W")
    builder.ExportOutput(plant.get_deformable_body_configuration_output_port(), "tissue_vertices_W")
    for arm in station.arms:
        builder.ExportOutput(plant.get_state_output_port(arm.robot.model_instance), f"robot_state{arm.port_suffix}")


def InitializeStation(station: Station, root_context) -> None:
    """Sets every arm and its IK integrator to ``q0`` (and poses and locks the hand, if any).

    Args:
        station: The station, in the diagram of ``root_context``.
        root_context: The root diagram's context.
    """
    plant_context = station.plant.GetMyMutableContextFromRoot(root_context)
    for arm in station.arms:
        station.plant.SetPositions(plant_context, arm.robot.model_instance, arm.q0)
    if station.hand is not None:
        SetHandPose(station.plant, plant_context, station.hand, station.layout.hand_pose)
    for arm in station.arms:
        arm.ik.SetPositions(arm.ik.GetMyMutableContextFromRoot(root_context), arm.q0)
        arm.interpolator.set_initial_position(arm.interpolator.GetMyMutableContextFromRoot(root_context), arm.q0)


def StationClouds(station: Station, root_context) -> tuple[np.ndarray, np.ndarray]:
    """The current ``(object, context)`` camera clouds, (N, 3) and (M, 3) float32, world metres."""
    extractor_context = station.cloud_extractor.GetMyContextFromRoot(root_context)
    tissue = station.cloud_extractor.GetOutputPort("object_cloud_W").Eval(extractor_context)
    context = station.cloud_extractor.GetOutputPort("context_cloud_W").Eval(extractor_context)
    return np.array(tissue, np.float32), np.array(context, np.float32)
