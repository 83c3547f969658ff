"""The demonstration functions behind ``python -m defgoal_sys.collect``: one record per seed.

Each ``run_*`` function has the signature of :data:`defgoal_sys.data.demo_functions.DemoFunction`
(``fn(seed, *, scenario_path=None, overrides=None) -> DemoRecord``) and is registered there
under its task name. They run a whole episode (:mod:`defgoal_sys.episode`) on the scene of
the task's rules (:mod:`defgoal_sys.tasks`) and pack its clouds and scene parameters into a
:class:`~defgoal_sys.data.record.DemoRecord`:

* scripted demonstrations (DefGoalNet and dense-predictor data):
  :func:`run_retraction_demonstration`, :func:`run_hand_retraction_demonstration`,
  :func:`run_wrapping_demonstration`;
* random-action episodes (DeformerNet data, task ``servo``):
  :func:`run_servo_demonstration` (one arm; a wrapping scenario runs the bimanual one),
  :func:`run_wrapping_servo_demonstration`.

Every ``run_*`` function takes ``seed`` (the scene seed; the random-action episodes draw
their paths from it too), ``scenario_path`` (a scenario YAML; default
``diagrams/<task>.yaml``, the task named in its docstring) and ``overrides`` (dotted
scenario keys -> values), and raises ``RuntimeError`` when the simulation diverged (the
collector logs the seed as failed).

Clouds are ``(N, 3)`` float32, world frame, metres; tool poses ``4 x 4`` world-frame
transforms.
"""

from __future__ import annotations

import json

import numpy as np

from defgoal_sys.data.record import DemoRecord
from defgoal_sys.episode import (
    make_scripted_diagram,
    path_status_fn,
    run_random_action_episode,
    run_scripted_retraction,
    run_scripted_wrapping,
    scripted_status_fn,
)
from defgoal_sys.scenario import Scenario, WrappingTask, load_scenario, scenario_to_yaml
from defgoal_sys.tasks.retraction import (
    farthest_point_from_plane,
    random_servo_waypoints,
    top_surface_vertices,
)
from defgoal_sys.tasks.scenes import (
    WALK_WHOLE_PATH_PERCENTAGE,
    DemonstratorPlan,
    make_task_layout,
    sample_task_params,
)
from defgoal_sys.tasks.wrapping import make_wrapping_layout, random_wrapping_waypoints, sample_wrapping_params


def run_retraction_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """The scripted demonstrator's record of one kidney scene (task ``retraction``).

    The record holds the initial and final tissue clouds, the kidney's unoccluded
    (context) cloud, clouds along the way, the scene parameters and the demonstrator's
    success percentage (full-mesh vertices).
    """
    scenario = load_scenario(scenario_path, task="retraction", overrides=overrides)
    return retraction_demonstration_record(scenario, seed)


def run_hand_retraction_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """:func:`run_retraction_demonstration` on a hand scene (task ``hand_retraction``,
    default scenario ``diagrams/hand_retraction.yaml``): the context cloud is the hand's
    partial view."""
    scenario = load_scenario(scenario_path, task="hand_retraction", overrides=overrides)
    return retraction_demonstration_record(scenario, seed)


def retraction_demonstration_record(scenario: Scenario, seed: int) -> DemoRecord:
    """The scripted demonstrator's record of one scene of the scenario's task.

    Shared by the kidney and the hand-conditioned retraction (same demonstrator, same
    record layout; the context cloud is the kidney's or the hand's).

    Args:
        scenario: A retraction-task scenario.
        seed: Scene seed.

    Returns:
        A :class:`defgoal_sys.data.record.DemoRecord` of task ``scenario.task_name``.

    Raises:
        RuntimeError: If the simulation diverged or the final tissue cloud is empty.
    """
    result, artifacts, params = run_scripted_retraction(scenario, seed)
    scene = _scripted_scene_params(
        scenario, seed, result, artifacts, params,
        hidden_why="the tissue is hidden from every camera at the end, e.g. behind the robot")
    threshold = scenario.demonstrator.success_threshold_percentage
    return DemoRecord(
        task=scenario.task_name, seed=int(seed),
        initial_object_cloud=artifacts.initial_object_cloud,
        context_cloud=artifacts.context_cloud,
        final_object_cloud=artifacts.final_object_cloud,
        waypoint_clouds=tuple(artifacts.waypoint_clouds),
        success_percentage=float(result.success_percentage),
        success=bool(result.success_percentage >= threshold),
        scene_params=scene,
        extras={"final_vertices_W": artifacts.final_vertices_W.astype(np.float32),
                "grasp_point_W": artifacts.grasp_point_W.astype(np.float32),
                "tool_tip_trajectory_W": artifacts.tool_tip_trajectory_W.astype(np.float32)})


def _scripted_scene_params(scenario: Scenario, seed: int, result, artifacts, params, *, hidden_why: str,
                           **extra: object) -> dict:
    """The ``scene_params`` of a scripted demonstration, once it is known to hold a goal.

    Args:
        scenario: The episode's scenario.
        seed: Scene seed.
        result: The episode's :class:`defgoal_sys.episode.EpisodeResult`.
        artifacts: Its :class:`defgoal_sys.episode.EpisodeArtifacts`.
        params: The scene parameters (``to_dict()``).
        hidden_why: Why the final cloud may be empty, for the error message.
        **extra: Further entries, stored after ``tissue_divisions``.

    Returns:
        The scene parameters, then ``n_tetrahedra``, ``tissue_divisions``, ``extra``,
        ``scenario_yaml`` and ``episode`` (the result's JSON object).

    Raises:
        RuntimeError: If the simulation diverged or the final tissue cloud is empty.
    """
    if result.diverged:
        raise RuntimeError(f"seed {seed}: {result.reason}")
    if len(artifacts.final_object_cloud) == 0:
        raise RuntimeError(f"seed {seed}: the final tissue cloud is empty ({hidden_why}): no goal to record")
    scene = params.to_dict()
    scene.update({"n_tetrahedra": result.n_tetrahedra, "tissue_divisions": list(scenario.tissue.divisions),
                  **extra, "scenario_yaml": scenario_to_yaml(scenario), "episode": json.loads(result.to_json())})
    return scene


def run_servo_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """One random-action episode for DeformerNet: a random tool path, clouds recorded.

    The record's ``waypoint_clouds[i]`` was taken with the tool tip at
    ``extras["recorded_tool_poses_W"][i]`` (4 x 4, world); any pair ``i < j`` is a
    training sample (current = cloud i, goal = cloud j, action = the tool motion i -> j).

    The scenario is one of a retraction task (default ``diagrams/retraction.yaml``;
    ``diagrams/hand_retraction.yaml`` for the hand task); ``diagrams/wrapping.yaml`` runs
    the bimanual episode of :func:`run_wrapping_servo_demonstration` instead. The record's
    task is ``servo``.
    """
    # Any retraction-task scenario: the kidney scene by default, or e.g.
    # diagrams/hand_retraction.yaml for the hand task's servo data.
    scenario = load_scenario(scenario_path, task="retraction", overrides=overrides)
    if isinstance(scenario.task, WrappingTask):  # diagrams/wrapping.yaml: both arms, random bimanual paths.
        return wrapping_servo_record(scenario, seed)
    params = sample_task_params(scenario, seed)
    layout = make_task_layout(scenario, params)
    rng = np.random.default_rng([int(seed), 7001])
    top = layout.tissue_mesh_W.vertices[top_surface_vertices(layout, scenario.tissue.divisions)]
    p_grasp = farthest_point_from_plane(top, layout, band_m=float(rng.uniform(0.005, 0.02)))
    demo = scenario.demonstrator
    waypoints = random_servo_waypoints(layout, p_grasp, rng, step_m=demo.step_m, max_steps=demo.max_steps,
                                       drift_m=demo.servo_drift_m, lift_m=demo.servo_lift_m)
    plan = DemonstratorPlan(grasp_points_W=np.asarray(p_grasp, float)[None], waypoints_W=np.asarray(waypoints)[None],
                            success_threshold_percentage=WALK_WHOLE_PATH_PERCENTAGE)
    _, result, artifacts, keep = run_random_action_episode(
        lambda workdir: make_scripted_diagram(scenario, layout, plan, mesh_dir=workdir),
        seed=seed, num_waypoints=len(waypoints), control_period_s=demo.control_period_s,
        status_fn_of=scripted_status_fn)
    clouds = [artifacts.waypoint_clouds[index] for index in keep]
    poses = artifacts.recorded_tool_poses_W[keep]
    return DemoRecord(
        task="servo", seed=int(seed),
        initial_object_cloud=artifacts.initial_object_cloud, context_cloud=artifacts.context_cloud,
        final_object_cloud=artifacts.final_object_cloud, waypoint_clouds=tuple(clouds),
        success_percentage=float(result.success_percentage), success=True,
        scene_params={**params.to_dict(), "n_tetrahedra": result.n_tetrahedra},
        extras={"recorded_tool_poses_W": poses.astype(np.float32),
                "grasp_point_W": artifacts.grasp_point_W.astype(np.float32),
                "final_vertices_W": artifacts.final_vertices_W.astype(np.float32)})


def run_wrapping_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """The bimanual scripted demonstrator's record of one scene (task ``wrapping``).

    Initial, final and waypoint tissue clouds, the cylinder's partial-view (context) cloud,
    the scene parameters, ``success_percentage`` = the final coverage percentage and
    ``success`` = coverage >= ``task.wrapping.success_threshold_percentage``; ``extras`` hold
    each arm's manipulation point and tool-tip path (arm order in
    ``scene_params["arm_names"]``).

    Raises:
        RuntimeError: Also if the final tissue cloud is empty.
    """
    scenario = load_scenario(scenario_path, task="wrapping", overrides=overrides)
    result, artifacts, params = run_scripted_wrapping(scenario, seed)
    arm_names = list(artifacts.arm_tool_tip_trajectories_W)
    scene = _scripted_scene_params(scenario, seed, result, artifacts, params,
                                   hidden_why="hidden from every camera", arm_names=arm_names)
    return DemoRecord(
        task="wrapping", seed=int(seed),
        initial_object_cloud=artifacts.initial_object_cloud,
        context_cloud=artifacts.context_cloud,
        final_object_cloud=artifacts.final_object_cloud,
        waypoint_clouds=tuple(artifacts.waypoint_clouds),
        success_percentage=float(result.success_percentage),
        success=bool(result.success_percentage >= scenario.task.wrapping.success_threshold_percentage),
        scene_params=scene,
        extras={"final_vertices_W": artifacts.final_vertices_W.astype(np.float32),
                "grasp_points_W": np.array([artifacts.arm_grasp_points_W[name] for name in arm_names], np.float32),
                "tool_tip_trajectories_W": np.array(
                    [artifacts.arm_tool_tip_trajectories_W[name] for name in arm_names], np.float32)})


def run_wrapping_servo_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict | None = None
) -> DemoRecord:
    """One bimanual random-action episode for DeformerNet: random paths, clouds recorded.

    Both arms grasp their edges (the demonstrator's grasp points) and follow
    :func:`defgoal_sys.tasks.wrapping.random_wrapping_waypoints`. The record's
    ``waypoint_clouds[i]`` was taken with the arms' tool tips at
    ``extras["recorded_tool_poses_W"][i]`` (``(T, A, 4, 4)``, world, arm order in
    ``scene_params["arm_names"]``); any pair ``i < j`` is a training sample
    (:func:`defgoal_sys.data.servo_pairs.servo_pairs_from_record`, ``A = 2``). Default
    scenario ``diagrams/wrapping.yaml``; the record's task is ``servo``.

    Raises:
        ValueError: If the scenario is not a wrapping one.
    """
    scenario = load_scenario(scenario_path, task="wrapping", overrides=overrides)
    if not isinstance(scenario.task, WrappingTask):
        raise ValueError(f"wrapping servo data: expected a wrapping scenario, got task {scenario.task_name!r}")
    return wrapping_servo_record(scenario, seed)


def wrapping_servo_record(scenario: Scenario, seed: int) -> DemoRecord:
    """The bimanual random-action record of one seed (see :func:`run_wrapping_servo_demonstration`)."""
    params = sample_wrapping_params(scenario, seed)
    layout = make_wrapping_layout(scenario, params)
    rng = np.random.default_rng([int(seed), 7002])
    waypoints = random_wrapping_waypoints(layout, scenario, layout.edge_grasp_points_W, rng)
    demo = scenario.demonstrator
    plan = DemonstratorPlan(grasp_points_W=np.asarray(layout.edge_grasp_points_W, float), waypoints_W=waypoints,
                            success_threshold_percentage=WALK_WHOLE_PATH_PERCENTAGE)
    task, result, artifacts, keep = run_random_action_episode(
        lambda workdir: make_scripted_diagram(scenario, layout, plan, mesh_dir=workdir),
        seed=seed, num_waypoints=waypoints.shape[1], control_period_s=demo.control_period_s,
        status_fn_of=path_status_fn)
    clouds = [artifacts.waypoint_clouds[index] for index in keep]
    poses = artifacts.arm_recorded_tool_poses_W[keep]
    arm_names = [arm.name for arm in task.station.arms]
    return DemoRecord(
        task="servo", seed=int(seed),
        initial_object_cloud=artifacts.initial_object_cloud, context_cloud=artifacts.context_cloud,
        final_object_cloud=artifacts.final_object_cloud, waypoint_clouds=tuple(clouds),
        success_percentage=float(result.success_percentage), success=True,
        scene_params={**params.to_dict(), "n_tetrahedra": result.n_tetrahedra, "arm_names": arm_names},
        extras={"recorded_tool_poses_W": poses.astype(np.float32),
                "grasp_points_W": np.array([arm.grasp_point_W for arm in task.station.arms], np.float32),
                "final_vertices_W": artifacts.final_vertices_W.astype(np.float32)})
