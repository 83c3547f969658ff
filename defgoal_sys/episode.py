"""Runs one episode of a task diagram and reports an :class:`EpisodeResult`.

The runner advances the simulator one control period at a time, watches for divergence
(solver failure, NaN, exploding velocities) and for the policy's termination, then lets
the scene settle and measures success on the full tissue mesh and on the camera cloud
(the station's ``success_fn``: the wrapping task's coverage on the mesh only).
A diverged simulation ends the episode with ``diverged: true`` and a reason; it never
escapes as a traceback.
"""

import contextlib
import dataclasses
import json
import logging
import math
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from pydrake.systems.framework import DiagramBuilder, EventStatus

from defgoal_sys.control.compass_refinement import CompassSearchRefinedServo
from defgoal_sys.control.end_pose import EndPoseRegressor, EndPoseStage, load_end_pose_regressor
from defgoal_sys.control.jacobian_refinement import JacobianRefinedServo
from defgoal_sys.diagram import AddLearnedPolicy, AddScriptedDemonstrator, MakeTaskDiagram, TaskDiagram
from defgoal_sys.models import ModelCallError
from defgoal_sys.scenario import HandRetractionTask, Scenario, WrappingTask
from defgoal_sys.station import AddStation, InitializeStation, StationClouds
from defgoal_sys.tasks.registry import task_info
from defgoal_sys.tasks.retraction import RetractionParams
from defgoal_sys.tasks.scenes import DemonstratorPlan, make_task_layout, plan_demonstration, sample_task_params

LOGGER = logging.getLogger(__name__)

# Divergence thresholds.
MAX_VERTEX_SPEED_M_S = 5.0
MAX_VERTEX_DISPLACEMENT_M = 1.0


@dataclasses.dataclass
class EpisodeResult:
    """What one episode measured (the CLI's ``--json`` line).

    Attributes:
        task: Task name.
        policy: Policy name (``scripted``, ``learned``, ``zenoh``).
        seed: Scene seed.
        success_percentage: Share of final tissue mesh vertices beyond the target plane (%);
            wrapping: the coverage percentage.
        success_percentage_cloud: The same on the final camera cloud (%); wrapping: NaN.
        sim_time_s: Simulated seconds.
        wall_time_s: Wall-clock seconds of the whole episode (build included).
        n_tetrahedra: Tissue tetrahedra.
        diverged: Whether the simulation diverged.
        reason: Why the episode ended (``success``, ``step_budget``, ``diverged: ...``).
        steps: Control steps taken.
        build_time_s: Wall seconds to build the diagram.
        sim_wall_time_s: Wall seconds spent advancing the simulator.
    """

    task: str
    policy: str
    seed: int
    success_percentage: float
    success_percentage_cloud: float
    sim_time_s: float
    wall_time_s: float
    n_tetrahedra: int
    diverged: bool
    reason: str
    steps: int
    build_time_s: float = 0.0
    sim_wall_time_s: float = 0.0
    extra: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> str:
        """One JSON object (NaN written as null)."""
        data = dataclasses.asdict(self)
        extra = data.pop("extra")
        data.update(extra)
        return json.dumps(_json_safe(data), sort_keys=False)


def _json_safe(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


@dataclasses.dataclass
class EpisodeArtifacts:
    """Clouds and states an episode leaves behind (demonstration data).

    Attributes:
        initial_object_cloud: (N, 3) float32 tissue cloud at t = 0 (world, m).
        context_cloud: (M, 3) float32 unoccluded kidney cloud at t = 0 (world, m).
        final_object_cloud: (K, 3) float32 tissue cloud at the end.
        waypoint_clouds: Tissue clouds recorded along the way.
        final_vertices_W: (V, 3) final tissue mesh vertices.
        grasp_point_W: (3,) manipulation point.
        tool_tip_trajectory_W: (S, 3) commanded tool-tip positions per control step.
        recorded_tool_poses_W: (R, 4, 4) measured tool-tip poses at the recorded clouds
            (``waypoint_clouds[i]`` was taken at ``recorded_tool_poses_W[i]``).
        goal_cloud_W: (K, 3) the goal the policy servoed to (learned policies), else empty.
        joint_positions: (S, nq) measured robot joint positions per control step (PSM 7, Baxter 15;
            several arms: concatenated in arm order).
        policy_status: (S, D) the policy's ``status`` output per control step.
        arm_grasp_points_W: Several arms only: arm name -> (3,) its manipulation point.
        arm_tool_tip_trajectories_W: Several arms only: arm name -> (S, 3) its commanded
            tool-tip positions per control step.
        arm_recorded_tool_poses_W: Several arms only: (R, A, 4, 4) every arm's measured
            tool-tip pose at the recorded clouds (arm order of the task's arms).
    """

    initial_object_cloud: np.ndarray
    context_cloud: np.ndarray
    final_object_cloud: np.ndarray
    waypoint_clouds: list[np.ndarray]
    final_vertices_W: np.ndarray
    grasp_point_W: np.ndarray
    tool_tip_trajectory_W: np.ndarray
    recorded_tool_poses_W: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    goal_cloud_W: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.float32))
    joint_positions: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 7)))
    policy_status: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    arm_grasp_points_W: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    arm_tool_tip_trajectories_W: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    arm_recorded_tool_poses_W: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0, 4, 4)))


class Divergence(RuntimeError):
    """The simulation left its valid regime."""


@contextlib.contextmanager
def episode_workdir(prefix: str = "defgoal_episode_") -> Iterator[Path]:
    """A temporary directory for an episode's generated meshes, removed afterwards."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def check_tissue_state(task: TaskDiagram, plant_context) -> float:
    """The tissue's fastest vertex speed (m/s); raises :class:`Divergence` on NaN,
    exploding speeds or runaway vertices."""
    tissue = task.station.tissue
    model = task.station.plant.deformable_model()
    positions = model.GetPositions(plant_context, tissue.body_id)
    velocities = model.GetVelocities(plant_context, tissue.body_id)
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))):
        raise Divergence("non-finite tissue state")
    speed = float(np.max(np.linalg.norm(velocities, axis=0)))
    if speed > MAX_VERTEX_SPEED_M_S:
        raise Divergence(f"tissue vertex speed {speed:.2f} m/s > {MAX_VERTEX_SPEED_M_S} m/s")
    displacement = np.linalg.norm(positions.T - tissue.reference_vertices_W, axis=1).max()
    if displacement > MAX_VERTEX_DISPLACEMENT_M:
        raise Divergence(f"tissue vertex moved {displacement:.2f} m from its rest position")
    return speed


class TissueSpeedMonitor:
    """Simulator monitor: the tissue's fastest vertex after every plant step.

    :func:`check_tissue_state` reads the state at control-period boundaries only; a
    spike that builds and decays inside one period passes it. This records what it
    misses and never stops the simulation.

    Attributes:
        max_speed_m_s: The fastest vertex speed seen at any plant step (m/s).
        steps_over_bound: Plant steps whose fastest vertex exceeded
            :data:`MAX_VERTEX_SPEED_M_S`.
        steps: Plant steps seen.
    """

    def __init__(self, task: TaskDiagram):
        self._plant = task.station.plant
        self._model = task.station.plant.deformable_model()
        self._body_id = task.station.tissue.body_id
        self.max_speed_m_s = 0.0
        self.steps_over_bound = 0
        self.steps = 0

    def __call__(self, root_context) -> EventStatus:
        plant_context = self._plant.GetMyContextFromRoot(root_context)
        velocities = self._model.GetVelocities(plant_context, self._body_id)
        speed = float(np.max(np.linalg.norm(velocities, axis=0)))  # NaN is left to the boundary check
        self.steps += 1
        if speed > self.max_speed_m_s:
            self.max_speed_m_s = speed
        if speed > MAX_VERTEX_SPEED_M_S:
            self.steps_over_bound += 1
        return EventStatus.Succeeded()


def tissue_vertices(task: TaskDiagram, context) -> np.ndarray:
    """(V, 3) current tissue mesh vertices in world, metres."""
    station = task.station
    plant_context = station.plant.GetMyContextFromRoot(context)
    return station.plant.deformable_model().GetPositions(plant_context, station.tissue.body_id).T.copy()


def _clouds(task: TaskDiagram, context) -> tuple[np.ndarray, np.ndarray]:
    return StationClouds(task.station, context)


def run_episode(task: TaskDiagram, *, seed: int, policy_name: str, max_steps: int,
                control_period_s: float, settle_time_s: float, status_fn,
                record_every: int = 10, progress=None) -> tuple[EpisodeResult, EpisodeArtifacts]:
    """Simulates a built task diagram until its policy is done, then settles.

    Args:
        task: The built diagram.
        seed: Scene seed (reported).
        policy_name: Reported policy name.
        max_steps: Control-step budget.
        control_period_s: Control period.
        settle_time_s: Time to hold after termination before measuring.
        status_fn: ``f(context) -> (steps, done, reason)`` reading the policy's state.
        record_every: Record a tissue cloud every this many steps.
        progress: Optional callable ``f(step, max_steps)``.

    Returns:
        ``(result, artifacts)``.
    """
    start = time.perf_counter()
    simulator = Simulator(task.diagram)
    speed_monitor = TissueSpeedMonitor(task)
    simulator.set_monitor(speed_monitor)
    context = simulator.get_mutable_context()
    station = task.station
    InitializeStation(station, context)
    simulator.Initialize()
    plant = station.plant
    initial_cloud, context_cloud = _clouds(task, context)
    waypoint_clouds = [initial_cloud]
    tool_poses = [_tool_pose(task, context)]
    arm_tool_poses = [_arm_tool_poses(task, context)]
    trajectory = []
    reason, diverged, steps = "step_budget", False, 0
    max_speed = 0.0  # the fastest tissue vertex at any control-period boundary (m/s)
    sim_start = time.perf_counter()
    arms = station.arms
    arm_ports = [task.policy.GetOutputPort(arm.pose_command_name) for arm in arms]
    instances = [arm.robot.model_instance for arm in arms]
    arm_trajectories = [[] for _ in arm_ports]
    status_port = task.policy.GetOutputPort("status")
    joints, statuses = [], []
    policy_context = task.policy.GetMyContextFromRoot(context)
    try:
        for step in range(max_steps + 1):
            simulator.AdvanceTo(context.get_time() + control_period_s)
            max_speed = max(max_speed, check_tissue_state(task, plant.GetMyContextFromRoot(context)))
            for port, arm_trajectory in zip(arm_ports, arm_trajectories):
                arm_trajectory.append(port.Eval(policy_context).translation().copy())
            trajectory.append(arm_trajectories[0][-1])
            plant_context = plant.GetMyContextFromRoot(context)
            joints.append(np.concatenate([plant.GetPositions(plant_context, instance) for instance in instances]))
            statuses.append(np.array(status_port.Eval(policy_context), float))
            steps, done, why = status_fn(context)
            if progress is not None:
                progress(step, max_steps)
            if (step + 1) % record_every == 0:
                waypoint_clouds.append(_clouds(task, context)[0])
                tool_poses.append(_tool_pose(task, context))
                arm_tool_poses.append(_arm_tool_poses(task, context))
            if done:
                reason = why
                break
        end_time = context.get_time() + settle_time_s
        while context.get_time() < end_time - 1e-9:
            simulator.AdvanceTo(min(end_time, context.get_time() + control_period_s))
            max_speed = max(max_speed, check_tissue_state(task, plant.GetMyContextFromRoot(context)))
    except Divergence as error:
        diverged, reason = True, f"diverged: {error}"
    except ModelCallError as error:  # A remote policy failed: the episode ends, the physics was fine.
        reason = f"policy_error: {type(error).__name__}: {error}"
    except RuntimeError as error:  # Drake's SAP solver reports non-convergence this way.
        diverged, reason = True, f"diverged: solver failure ({str(error).splitlines()[0][:200]})"
    sim_wall = time.perf_counter() - sim_start
    vertices = tissue_vertices(task, context)
    if diverged or reason.startswith("policy_error"):
        final_cloud = np.zeros((0, 3), np.float32)
        mesh_success = float("nan")
        cloud_success = float("nan")
    else:
        final_cloud = _clouds(task, context)[0]
        mesh_success = float(station.success_fn(vertices))
        cloud_success = float(station.success_fn(final_cloud)) if station.success_on_cloud else float("nan")
    waypoint_clouds.append(final_cloud)
    tool_poses.append(_tool_pose(task, context))
    arm_tool_poses.append(_arm_tool_poses(task, context))
    result = EpisodeResult(
        task=task.diagram.get_name().removesuffix("_diagram"), policy=policy_name, seed=int(seed), success_percentage=mesh_success,
        success_percentage_cloud=cloud_success, sim_time_s=float(context.get_time()),
        wall_time_s=0.0, n_tetrahedra=station.tissue.num_tetrahedra, diverged=diverged, reason=reason,
        steps=int(steps), sim_wall_time_s=sim_wall)
    if task.policy.HasOutputPort("held_steps"):  # ShapeServo: periods held while the tissue settled
        result.extra["held_steps"] = int(task.policy.GetOutputPort("held_steps").Eval(policy_context)[0])
    result.wall_time_s = time.perf_counter() - start
    # How close the run came to the divergence bound (the speed that tripped it is in ``reason``).
    result.extra["max_tissue_vertex_speed_m_s"] = max_speed
    # ... and at every plant step, between the checks (recorded, not acted on).
    result.extra["max_tissue_vertex_speed_any_step_m_s"] = speed_monitor.max_speed_m_s
    result.extra["plant_steps_over_speed_bound"] = speed_monitor.steps_over_bound
    joint_count = sum(arm.q0.size for arm in arms)
    artifacts = EpisodeArtifacts(
        initial_object_cloud=initial_cloud, context_cloud=context_cloud, final_object_cloud=final_cloud,
        waypoint_clouds=waypoint_clouds, final_vertices_W=vertices, grasp_point_W=arms[0].grasp_point_W.copy(),
        tool_tip_trajectory_W=np.array(trajectory).reshape(-1, 3),
        recorded_tool_poses_W=np.array(tool_poses),
        joint_positions=np.array(joints).reshape(len(joints), joint_count),
        policy_status=np.array(statuses))
    if len(arms) > 1:
        artifacts.arm_grasp_points_W = {arm.name: arm.grasp_point_W.copy() for arm in arms}
        artifacts.arm_tool_tip_trajectories_W = {
            arm.name: np.array(arm_trajectory).reshape(-1, 3) for arm, arm_trajectory in zip(arms, arm_trajectories)}
        artifacts.arm_recorded_tool_poses_W = np.array(arm_tool_poses)
    return result, artifacts


def _tool_pose(task: TaskDiagram, context) -> np.ndarray:
    """(4, 4) measured tool-tip pose in world."""
    plant_context = task.station.plant.GetMyContextFromRoot(context)
    return task.station.robot.tool_tip_frame.CalcPoseInWorld(plant_context).GetAsMatrix4()


def _arm_tool_poses(task: TaskDiagram, context) -> np.ndarray:
    """(A, 4, 4) every arm's measured tool-tip pose in world (the single-arm tasks: A = 1)."""
    plant_context = task.station.plant.GetMyContextFromRoot(context)
    return np.array([arm.robot.tool_tip_frame.CalcPoseInWorld(plant_context).GetAsMatrix4()
                     for arm in task.station.arms])


def scripted_status_fn(task: TaskDiagram):
    """Reads the scripted demonstrator's ``status`` port as ``(steps, done, reason)``."""
    port = task.policy.GetOutputPort("status")
    threshold = task.policy.success_threshold_percentage

    def status(context):
        steps, done, success, overshoot = port.Eval(task.policy.GetMyContextFromRoot(context))
        reason = "success" if (success >= threshold or overshoot > 0) else "step_budget"
        return int(steps), bool(done), reason

    return status


def make_scripted_diagram(scenario: Scenario, layout, plan: DemonstratorPlan, *, mesh_dir: Path,
                          meshcat: Meshcat | None = None) -> TaskDiagram:
    """The diagram of a scripted episode: the station grasping at ``plan.grasp_points_W``,
    the demonstrator walking ``plan`` (one waypoint per ``demonstrator.control_period_s``).

    Args:
        scenario: The scenario.
        layout: The scene's layout.
        plan: The demonstrator's grasps and paths (world, metres).
        mesh_dir: Directory for the generated meshes.
        meshcat: Optional live visualisation.
    """
    period_s = scenario.demonstrator.control_period_s
    return MakeTaskDiagram(scenario, layout, mesh_dir=mesh_dir, grasp_points_W=plan.grasp_points_W,
                           add_policy=lambda builder, station: AddScriptedDemonstrator(
                               builder, station, plan, control_period_s=period_s),
                           meshcat=meshcat)


def make_demonstration_diagram(scenario: Scenario, params, *, mesh_dir: Path,
                               meshcat: Meshcat | None = None) -> TaskDiagram:
    """The scripted demonstrator's diagram of the scene of ``params``: its layout, its
    task's plan (:func:`defgoal_sys.tasks.scenes.plan_demonstration`), then
    :func:`make_scripted_diagram`."""
    layout = make_task_layout(scenario, params)
    return make_scripted_diagram(scenario, layout, plan_demonstration(scenario, layout), mesh_dir=mesh_dir,
                                 meshcat=meshcat)


def run_scripted_retraction(scenario: Scenario, seed: int, *, meshcat: Meshcat | None = None,
                            progress=None) -> tuple[EpisodeResult, EpisodeArtifacts, RetractionParams]:
    """Samples a retraction scene, builds it with the scripted demonstrator and runs it.

    Args:
        scenario: The retraction scenario (kidney or hand).
        seed: Scene seed.
        meshcat: Optional live visualisation.
        progress: Optional ``f(step, max_steps)``.

    Returns:
        ``(result, artifacts, params)``.
    """
    params = sample_task_params(scenario, seed)
    result, artifacts, _ = _run_scripted(scenario, seed, params, scripted_status_fn, meshcat=meshcat,
                                         progress=progress)
    return result, artifacts, params


def _run_scripted(scenario: Scenario, seed: int, params, make_status_fn, *,
                  meshcat: Meshcat | None, progress) -> tuple[EpisodeResult, EpisodeArtifacts, TaskDiagram]:
    """Lays out the scene of ``params``, plans the demonstration and runs it to the end.

    Returns:
        ``(result, artifacts, task)`` with ``build_time_s`` and ``wall_time_s`` (from
        the layout on) filled in.
    """
    start = time.perf_counter()
    with episode_workdir() as workdir:
        task = make_demonstration_diagram(scenario, params, mesh_dir=workdir, meshcat=meshcat)
        build_time = time.perf_counter() - start
        demo = scenario.demonstrator
        result, artifacts = run_episode(
            task, seed=seed, policy_name="scripted", max_steps=task.policy.num_waypoints + 2,
            control_period_s=demo.control_period_s, settle_time_s=demo.settle_time_s,
            status_fn=make_status_fn(task), progress=progress)
    result.build_time_s = build_time
    result.wall_time_s = time.perf_counter() - start
    return result, artifacts, task


def path_status_fn(task: TaskDiagram):
    """Reads a scripted demonstrator that walks its whole path: ``(steps, done, "path_end")``."""
    port = task.policy.GetOutputPort("status")

    def status(context):
        steps, done, _, _ = port.Eval(task.policy.GetMyContextFromRoot(context))
        return int(steps), bool(done), "path_end"

    return status


def run_random_action_episode(make_task, *, seed: int, num_waypoints: int, control_period_s: float,
                              status_fn_of) -> tuple[TaskDiagram, EpisodeResult, EpisodeArtifacts, list[int]]:
    """Runs one random-action episode (DeformerNet training data), recording every 4th step.

    Args:
        make_task: ``f(workdir) -> TaskDiagram`` whose scripted policy walks the random path.
        seed: Scene seed.
        num_waypoints: Waypoints of the path (the step budget is two more).
        control_period_s: Control period of the path, s.
        status_fn_of: ``f(task) -> status_fn`` (e.g. :func:`scripted_status_fn`).

    Returns:
        ``(task, result, artifacts, keep)``: ``keep`` indexes the recorded clouds that are
        not empty.

    Raises:
        RuntimeError: If the simulation diverged (the collector logs the seed as failed).
    """
    with episode_workdir() as workdir:
        task = make_task(workdir)
        result, artifacts = run_episode(
            task, seed=seed, policy_name="random", max_steps=num_waypoints + 2,
            control_period_s=control_period_s, settle_time_s=0.1, status_fn=status_fn_of(task),
            record_every=4)
    if result.diverged:
        raise RuntimeError(f"seed {seed}: {result.reason}")
    return task, result, artifacts, [index for index, cloud in enumerate(artifacts.waypoint_clouds) if len(cloud)]


def run_scripted_wrapping(scenario: Scenario, seed: int, *, meshcat: Meshcat | None = None,
                          progress=None) -> tuple[EpisodeResult, EpisodeArtifacts, object]:
    """Samples a wrapping scene and runs the bimanual scripted demonstrator on it.

    ``result.success_percentage`` is the final coverage percentage (also in
    ``result.extra["coverage_percentage"]``); ``success_percentage_cloud`` is NaN (the
    coverage is measured on the mesh surface, not on a cloud).

    Args:
        scenario: The wrapping scenario.
        seed: Scene seed.
        meshcat: Optional live visualisation.
        progress: Optional ``f(step, max_steps)``.

    Returns:
        ``(result, artifacts, params)`` (:class:`defgoal_sys.tasks.wrapping.WrappingParams`).
    """
    from defgoal_sys.tasks.wrapping import sample_wrapping_params

    params = sample_wrapping_params(scenario, seed)
    result, artifacts, task = _run_scripted(scenario, seed, params, path_status_fn, meshcat=meshcat,
                                            progress=progress)
    result.extra["coverage_percentage"] = result.success_percentage
    result.extra["arm_names"] = [arm.name for arm in task.station.arms]
    return result, artifacts, params


def servo_status_fn(task: TaskDiagram):
    """Reads the ShapeServo's ``status`` port as ``(steps, done, reason)``."""
    from defgoal_sys.systems.shape_servo import REASONS

    port = task.policy.GetOutputPort("status")

    def status(context):
        steps, done, reason, _ = port.Eval(task.policy.GetMyContextFromRoot(context))
        return int(steps), bool(done), REASONS.get(float(reason), "running")

    return status


def sense_initial_clouds(scenario: Scenario, layout, mesh_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Renders the scene before anything moves -> ``(object, context)`` clouds.

    The sensing pass: the station of ``layout`` with nothing grasped and every tool parked
    out of the cameras' view (:func:`defgoal_sys.station.AddStation` without grasp
    points), evaluated at ``t = 0``; no policy, no simulation.

    Returns:
        ``(object_cloud_W (N, 3), context_cloud_W (M, 3))``, float32 world metres.
    """
    builder = DiagramBuilder()
    station = AddStation(builder, scenario, layout, mesh_dir=mesh_dir)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    InitializeStation(station, context)
    return StationClouds(station, context)


def plan_goal_and_grasp(goal_predictor, grasp_selector, object_cloud_W: np.ndarray, context_cloud_W: np.ndarray,
                        *, fixed_goal_W: np.ndarray | None = None, num_arms: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Plans the learned episode on the initial clouds: the goal (DefGoalNet), then the
    manipulation points (the dense predictor, its default argmax mode).

    Both models get float32 copies of the clouds, never the caller's arrays.

    Args:
        goal_predictor: DefGoalNet pipeline or client (``predict(current, context)``).
        grasp_selector: Dense-predictor pipeline or client (``predict(current, goal)``).
        object_cloud_W: (N, 3) initial tissue cloud, world metres.
        context_cloud_W: (M, 3) initial context cloud, world metres.
        fixed_goal_W: Optional oracle goal (skips the prediction).
        num_arms: Manipulation points to select (wrapping: 2).

    Returns:
        ``(goal_cloud_W (K, 3) float32, p_grasp_W (num_arms, 3))``, world metres.

    Raises:
        ValueError: If the selector returns another number of points than ``num_arms``.
    """
    current = np.array(object_cloud_W, np.float32, copy=True)
    if fixed_goal_W is not None:
        goal = np.array(fixed_goal_W, np.float32)
    else:
        goal = np.asarray(goal_predictor.predict(current.copy(), np.array(context_cloud_W, np.float32, copy=True)),
                          np.float32)
    points = np.asarray(grasp_selector.predict(current, goal.copy()), float)
    if points.size != 3 * num_arms:
        raise ValueError(f"plan_goal_and_grasp: expected {num_arms} manipulation point(s), shape ({num_arms}, 3), "
                         f"from the grasp selector, got shape {points.shape}")
    return goal, points.reshape(num_arms, 3)


def _report_distance(result: EpisodeResult, name: str, cloud_W: np.ndarray, target_W: np.ndarray) -> None:
    """Adds ``<name>_chamfer_m2`` (m^2) and ``<name>_mean_nn_mm`` (mm, the symmetric mean
    nearest-neighbour distance) of ``cloud_W`` against ``target_W`` (both ``(N, 3)`` world
    metres) to ``result.extra``; NaN (null in the JSON) when ``cloud_W`` is empty."""
    if not len(cloud_W):
        result.extra[f"{name}_chamfer_m2"] = float("nan")
        result.extra[f"{name}_mean_nn_mm"] = float("nan")
        return
    import torch

    from defgoal_sys.ops.chamfer import chamfer_distance

    distance = chamfer_distance(torch.from_numpy(np.array(cloud_W, np.float32))[None],
                                torch.from_numpy(np.array(target_W, np.float32))[None])
    result.extra[f"{name}_chamfer_m2"] = float(distance.sum_sq_m2[0])
    result.extra[f"{name}_mean_nn_mm"] = 1e3 * float(distance.mean_nn_m[0])


def report_final_to_goal(result: EpisodeResult, final_cloud_W: np.ndarray, goal_W: np.ndarray) -> None:
    """Adds ``final_to_goal_chamfer_m2`` (m^2) and ``final_to_goal_mean_nn_mm`` (mm, the
    symmetric mean nearest-neighbour distance) to ``result.extra``: the final camera cloud
    against the goal, both ``(N, 3)`` world metres. Both keys are always set; NaN (null in
    the JSON) when the final cloud is empty (diverged, or hidden from the camera)."""
    _report_distance(result, "final_to_goal", final_cloud_W, goal_W)


def report_reference(result: EpisodeResult, goal_W: np.ndarray, final_cloud_W: np.ndarray,
                     reference_goal_W: np.ndarray) -> None:
    """Adds the distances to the configuration's demonstrated goal ``reference_goal_W``
    (``(K, 3)`` world metres) to ``result.extra``: ``goal_chamfer_m2`` / ``goal_mean_nn_mm``
    (the goal the loop was given against it) and ``final_to_reference_chamfer_m2`` /
    ``final_to_reference_mean_nn_mm`` (the final camera cloud against it; NaN, null in the
    JSON, when the final cloud is empty). Units as :func:`report_final_to_goal`."""
    _report_distance(result, "goal", goal_W, reference_goal_W)
    _report_distance(result, "final_to_reference", final_cloud_W, reference_goal_W)


def _goal_source(goal_source: str | None, oracle_goal_W: np.ndarray | None) -> str:
    """The reported ``goal_source``: the caller's, else ``oracle`` or ``predicted``."""
    if goal_source is not None:
        return goal_source
    return "oracle" if oracle_goal_W is not None else "predicted"


def _run_learned(scenario: Scenario, seed: int, params, start: float, *, goal_predictor, servo,
                 grasp_selector, policy_name: str, oracle_goal_W: np.ndarray | None, meshcat: Meshcat | None,
                 progress, record_every: int = 10, end_pose_regressor: EndPoseRegressor | None = None,
                 ) -> tuple[EpisodeResult, EpisodeArtifacts, TaskDiagram, np.ndarray, np.ndarray]:
    """Senses the scene, plans goal and grasp, builds the learned episode's diagram and runs
    it (the part every learned task shares).

    Args:
        start: ``time.perf_counter()`` at the episode's start (build time counts from it).
        record_every: Record a cloud and the tool poses every this many control steps
            (:func:`run_episode`).

    Returns:
        ``(result, artifacts, task, goal_W (K, 3), p_grasp_W (A, 3))`` with the initial
        clouds, build and wall times filled in.
    """
    num_arms = task_info(scenario.task_name).num_arms
    layout = make_task_layout(scenario, params)
    with episode_workdir() as workdir:
        object_cloud, context_cloud = sense_initial_clouds(scenario, layout, workdir / "sensing")
        goal, p_grasp = plan_goal_and_grasp(goal_predictor, grasp_selector, object_cloud, context_cloud,
                                            fixed_goal_W=oracle_goal_W, num_arms=num_arms)
        keep_out = keep_out_region(scenario.servo, context_cloud, p_grasp) if scenario.servo.keep_out else None
        end_pose = None
        if scenario.servo.end_pose:
            regressor = end_pose_regressor if end_pose_regressor is not None else load_end_pose_regressor(scenario.servo)
            end_pose = servo = EndPoseStage(servo, regressor, switch_step_m=scenario.servo.end_pose_switch_step_m)
        if scenario.servo.refine:
            servo = refinement_stage(servo, scenario.servo, num_arms)
        task = MakeTaskDiagram(scenario, layout, mesh_dir=workdir / "episode", grasp_points_W=p_grasp,
                               add_policy=lambda builder, station: AddLearnedPolicy(
                                   builder, station, servo=servo, servo_config=scenario.servo, goal_W=goal,
                                   keep_out=keep_out),
                               meshcat=meshcat)
        build_time = time.perf_counter() - start
        result, artifacts = run_episode(
            task, seed=seed, policy_name=policy_name, max_steps=scenario.servo.max_steps + 2,
            control_period_s=scenario.servo.control_period_s, settle_time_s=scenario.servo.settle_time_s,
            status_fn=servo_status_fn(task), progress=progress, record_every=record_every)
    artifacts.initial_object_cloud, artifacts.context_cloud = object_cloud, context_cloud
    if isinstance(servo, (JacobianRefinedServo, CompassSearchRefinedServo)):
        result.extra["refined_steps"] = servo.refined_steps
    if end_pose is not None:
        result.extra["end_pose_switched_at"] = end_pose.switched_at
        result.extra["end_pose_targets_W"] = None if end_pose.targets_W is None else end_pose.targets_W.tolist()
    result.build_time_s = build_time
    result.wall_time_s = time.perf_counter() - start
    return result, artifacts, task, goal, p_grasp


def keep_out_region(config, context_cloud_W: np.ndarray, p_grasp_W: np.ndarray):
    """The keep-out region ``config`` (:class:`~defgoal_sys.scenario.ServoConfig`) asks for:
    the tube fitted to the context cloud ``(M, 3)`` m, with each arm's axial band and floor
    round its grasp ``p_grasp_W`` ``(A, 3)`` m and the over-the-top rule where switched on
    (:class:`~defgoal_sys.systems.keep_out.CylinderKeepOut`)."""
    from defgoal_sys.systems.keep_out import CylinderKeepOut

    region = CylinderKeepOut.FromCloud(context_cloud_W, clearance_m=config.keep_out_clearance_m)
    if config.keep_out_axial_band_m >= 0:
        region = region.WithAxialBand(p_grasp_W, half_width_m=config.keep_out_axial_band_m)
    if config.keep_out_floor_below_grasp_m >= 0:
        region = region.WithFloor(p_grasp_W, below_grasp_m=config.keep_out_floor_below_grasp_m)
    if config.keep_out_over_the_top:
        region = region.WithOverTheTop()
    return region


def refinement_stage(servo, config, num_arms: int = 1):
    """The servo wrapped in the refinement stage ``config.refine_method`` names (``config``:
    :class:`~defgoal_sys.scenario.ServoConfig`); ``centroid_jacobian`` has one arm only, so
    with several arms it leaves the servo unwrapped."""
    if config.refine_method == "compass_search":
        return CompassSearchRefinedServo(servo, switch_step_m=config.small_step_m,
                                         switch_distance_m=config.refine_switch_distance_m,
                                         initial_step_m=config.refine_step_m, min_step_m=config.refine_min_step_m,
                                         num_arms=num_arms)
    if num_arms != 1:
        return servo
    return JacobianRefinedServo(servo, switch_distance_m=config.refine_switch_distance_m, gain=config.refine_gain)


def run_learned_retraction(scenario: Scenario, seed: int, *, goal_predictor, servo, grasp_selector,
                           policy_name: str = "learned", oracle_goal_W: np.ndarray | None = None,
                           goal_source: str | None = None, reference_goal_W: np.ndarray | None = None,
                           meshcat: Meshcat | None = None, progress=None,
                           record_every: int = 10, end_pose_regressor: EndPoseRegressor | None = None,
                           ) -> tuple[EpisodeResult, EpisodeArtifacts, RetractionParams]:
    """The learned pipeline: sense, predict the goal (DefGoalNet), pick the grasp (dense
    predictor), then servo (DeformerNet) through differential IK.

    Args:
        scenario: The retraction scenario.
        seed: Scene seed.
        goal_predictor: ``predict(current_W, context_W) -> goal_W``.
        servo: ``predict(current_W, goal_W, p_manip_W) -> (delta_p_W, delta_R_W)``.
        grasp_selector: ``predict(current_W, goal_W, mode) -> (1, 3)``.
        policy_name: Reported policy name.
        oracle_goal_W: Use this goal instead of the prediction (``--goal oracle`` or
            ``--goal PATH``), (K, 3) world metres.
        goal_source: The reported ``goal_source`` (default: ``oracle`` when
            ``oracle_goal_W`` is given, else ``predicted``).
        reference_goal_W: The demonstrated goal of this configuration, if known: the
            result then reports the goal Chamfer (predicted vs. demonstrated) and the
            final tissue's distance to it (``final_to_reference_*``); for the hand task
            also ``goal_reached`` (final mean NN below
            :data:`defgoal_sys.tasks.hand_retraction.GOAL_REACHED_MEAN_NN_M`).
        meshcat: Optional live visualisation.
        progress: Optional ``f(step, max_steps)``.
        record_every: Record a cloud and the tool poses every this many control steps
            (``artifacts.waypoint_clouds``; 1 for on-policy servo data).
        end_pose_regressor: The end-pose stage's regressor while ``servo.end_pose`` is on
            (default: the file ``servo.end_pose_model`` names, relative to
            ``models/checkpoints``; callers with another checkpoint folder pass
            :func:`~defgoal_sys.control.end_pose.load_end_pose_regressor`'s).

    Returns:
        ``(result, artifacts, params)``.
    """
    start = time.perf_counter()
    params = sample_task_params(scenario, seed)
    result, artifacts, _, goal, p_grasp = _run_learned(
        scenario, seed, params, start, goal_predictor=goal_predictor, servo=servo, grasp_selector=grasp_selector,
        policy_name=policy_name, oracle_goal_W=oracle_goal_W, meshcat=meshcat, progress=progress,
        record_every=record_every, end_pose_regressor=end_pose_regressor)
    result.extra["goal_source"] = _goal_source(goal_source, oracle_goal_W)
    result.extra["p_grasp_W"] = [float(v) for v in p_grasp[0]]
    report_final_to_goal(result, artifacts.final_object_cloud, goal)
    if reference_goal_W is not None:
        report_reference(result, goal, artifacts.final_object_cloud, reference_goal_W)
        if isinstance(scenario.task, HandRetractionTask) and len(artifacts.final_object_cloud):
            from defgoal_sys.tasks.hand_retraction import GOAL_REACHED_MEAN_NN_M

            result.extra["goal_reached"] = bool(
                result.extra["final_to_reference_mean_nn_mm"] < 1e3 * GOAL_REACHED_MEAN_NN_M)
    artifacts.goal_cloud_W = goal
    return result, artifacts, params


def run_learned_wrapping(scenario: Scenario, seed: int, *, goal_predictor, servo, grasp_selector,
                         policy_name: str = "learned", oracle_goal_W: np.ndarray | None = None,
                         goal_source: str | None = None, reference_goal_W: np.ndarray | None = None,
                         meshcat: Meshcat | None = None, progress=None,
                         record_every: int = 10, end_pose_regressor: EndPoseRegressor | None = None,
                         ) -> tuple[EpisodeResult, EpisodeArtifacts, object]:
    """The bimanual learned loop of the wrapping task: sense (both PSMs parked), predict
    the goal (DefGoalNet), pick both manipulation points (2-arm dense predictor), then
    servo both arms (2-arm DeformerNet) through their differential IK.

    ``result.success_percentage`` (and ``extra["coverage_percentage"]``) is the final
    coverage percentage; ``extra`` also holds ``goal_source``, ``arm_names``,
    ``p_grasp_W`` (arm name -> (3,) m), ``tool_angle_range_deg`` (arm name -> the
    least and largest angle of its commanded tool tips round the true tube, 0 over the
    top, :func:`~defgoal_sys.tasks.wrapping.angle_round_tube_deg`), ``passed_under_tube``
    (the arms that went beyond ``UNDER_TUBE_ANGLE_DEG``) and the final cloud's distance to
    the goal (``final_to_goal_*``), with ``reference_goal_W`` also the distances to it
    (``goal_*``, ``final_to_reference_*``, :func:`report_reference`).

    Args:
        scenario: The wrapping scenario.
        seed: Scene seed.
        goal_predictor: ``predict(current_W, context_W) -> goal_W``.
        servo: ``predict(current_W, goal_W, p_manip_W (2, 3)) -> (delta_p_W (2, 3), delta_R_W (2, 3, 3))``.
        grasp_selector: ``predict(current_W, goal_W, mode) -> (2, 3)``.
        policy_name: Reported policy name.
        oracle_goal_W: Use this goal instead of the prediction (``--goal oracle`` or
            ``--goal PATH``), (K, 3) world metres.
        goal_source: The reported ``goal_source`` (default: ``oracle`` when
            ``oracle_goal_W`` is given, else ``predicted``).
        reference_goal_W: The demonstrated goal of this configuration, if known, (K, 3)
            world metres.
        meshcat: Optional live visualisation.
        progress: Optional ``f(step, max_steps)``.
        record_every: Record a cloud and the tool poses every this many control steps
            (``artifacts.waypoint_clouds``; 1 for on-policy servo data).
        end_pose_regressor: The end-pose stage's regressor while ``servo.end_pose`` is on
            (default: the file ``servo.end_pose_model`` names, relative to
            ``models/checkpoints``; callers with another checkpoint folder pass
            :func:`~defgoal_sys.control.end_pose.load_end_pose_regressor`'s).

    Returns:
        ``(result, artifacts, params)`` (:class:`defgoal_sys.tasks.wrapping.WrappingParams`).

    Raises:
        ValueError: If ``scenario`` is not a wrapping one, or a model's arm count is not
            the scenario's (expected vs got).
    """
    from defgoal_sys.tasks.wrapping import UNDER_TUBE_ANGLE_DEG, angle_round_tube_deg, sample_wrapping_params

    if not isinstance(scenario.task, WrappingTask):
        raise ValueError(f"run_learned_wrapping: expected a wrapping scenario, got task {scenario.task_name!r}")
    start = time.perf_counter()
    params = sample_wrapping_params(scenario, seed)
    result, artifacts, task, goal, p_grasp = _run_learned(
        scenario, seed, params, start, goal_predictor=goal_predictor, servo=servo, grasp_selector=grasp_selector,
        policy_name=policy_name, oracle_goal_W=oracle_goal_W, meshcat=meshcat, progress=progress,
        record_every=record_every, end_pose_regressor=end_pose_regressor)
    arm_names = [arm.name for arm in task.station.arms]
    result.extra["coverage_percentage"] = result.success_percentage
    result.extra["arm_names"] = arm_names
    result.extra["goal_source"] = _goal_source(goal_source, oracle_goal_W)
    result.extra["p_grasp_W"] = {name: [float(v) for v in point] for name, point in zip(arm_names, p_grasp)}
    # Where the commanded tool tips went round the (true) tube: a diagnostic of the wrap.
    angles = {name: angle_round_tube_deg(path, task.station.layout)
              for name, path in artifacts.arm_tool_tip_trajectories_W.items()}
    result.extra["tool_angle_range_deg"] = {name: [float(a.min()), float(a.max())] if a.size else None
                                           for name, a in angles.items()}
    result.extra["passed_under_tube"] = [name for name, a in angles.items()
                                         if a.size and float(np.abs(a).max()) > UNDER_TUBE_ANGLE_DEG]
    report_final_to_goal(result, artifacts.final_object_cloud, goal)
    if reference_goal_W is not None:
        report_reference(result, goal, artifacts.final_object_cloud, reference_goal_W)
    artifacts.goal_cloud_W = goal
    return result, artifacts, params


def run_scripted_episode(scenario: Scenario, seed: int, **kwargs) -> tuple[EpisodeResult, EpisodeArtifacts, object]:
    """The scripted episode of the scenario's task: :func:`run_scripted_wrapping` for a
    :class:`~defgoal_sys.scenario.WrappingTask`, else :func:`run_scripted_retraction`
    (keyword arguments passed on)."""
    run = run_scripted_wrapping if isinstance(scenario.task, WrappingTask) else run_scripted_retraction
    return run(scenario, seed, **kwargs)


def run_learned_episode(scenario: Scenario, seed: int, **kwargs) -> tuple[EpisodeResult, EpisodeArtifacts, object]:
    """The learned episode of the scenario's task: :func:`run_learned_wrapping` for a
    :class:`~defgoal_sys.scenario.WrappingTask`, else :func:`run_learned_retraction`
    (keyword arguments passed on)."""
    run = run_learned_wrapping if isinstance(scenario.task, WrappingTask) else run_learned_retraction
    return run(scenario, seed, **kwargs)
