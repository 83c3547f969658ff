"""Per-task scene rules: sampling, layout, the demonstrator's plan and the success measure.

The kidney retraction (:mod:`defgoal_sys.tasks.retraction`) and the hand-conditioned
retraction (:mod:`defgoal_sys.tasks.hand_retraction`) share the diagram, the
demonstrator and the success metric; they differ in what is sampled, where the tissue
lies and what the contextual object is (kidney or hand). The tissue wrapping
(:mod:`defgoal_sys.tasks.wrapping`) has its own layout (a cylinder, two arms) and metric
(coverage). Every task of :data:`defgoal_sys.tasks.registry.TASK_NAMES` has an entry in
:data:`SCENE_RULES`, picked by the scenario's task name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from defgoal_sys.scenario import Scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params
from defgoal_sys.tasks.registry import TASK_NAMES
from defgoal_sys.tasks.retraction import (
    farthest_point_from_plane,
    make_retraction_layout,
    retraction_waypoints,
    sample_retraction_params,
    success_percentage,
    top_surface_vertices,
)
from defgoal_sys.tasks.wrapping import (
    make_wrapping_layout,
    sample_wrapping_params,
    wrapping_coverage,
    wrapping_waypoints,
)

# A success threshold no scene reaches: the demonstrator walks its whole path (the
# wrapping edges over the top, the random-action paths); success is measured afterwards.
WALK_WHOLE_PATH_PERCENTAGE = 101.0


@dataclasses.dataclass(frozen=True)
class DemonstratorPlan:
    """The scripted demonstrator's episode: where each arm grasps and the path it walks.

    Attributes:
        grasp_points_W: (A, 3) manipulation points, world frame, metres, one per arm.
        waypoints_W: (A, K, 3) tool-tip paths, world frame, metres, one per arm, each
            starting at its grasp point; one waypoint per control period.
        success_threshold_percentage: The demonstrator stops once the task's success
            reaches this (%); :data:`WALK_WHOLE_PATH_PERCENTAGE` walks the whole path.
        overshoot_steps: Waypoints it keeps going after first reaching the threshold.
    """

    grasp_points_W: np.ndarray
    waypoints_W: np.ndarray
    success_threshold_percentage: float
    overshoot_steps: int = 0


@dataclasses.dataclass(frozen=True)
class SceneRules:
    """How one task samples and lays out a scene, demonstrates it and measures success.

    Attributes:
        sample_params: ``(scenario, seed) -> params``, the scene parameters of a seed.
        make_layout: ``(scenario, params) -> layout``, the poses (metres, world frame)
            and meshes of a sampled scene.
        plan_demonstration: ``(scenario, layout) -> DemonstratorPlan``, the scripted
            demonstrator's grasps and paths.
        success_percentage: ``(scenario, layout, points_W (N, 3)) -> %``, the task's
            success on tissue points, world frame, metres.
        success_on_cloud: Whether ``success_percentage`` also measures a camera cloud
            (the retraction plane: yes; the wrapping coverage needs the mesh surface).
    """

    sample_params: Callable[[Scenario, int], Any]
    make_layout: Callable[[Scenario, Any], Any]
    plan_demonstration: Callable[[Scenario, Any], DemonstratorPlan]
    success_percentage: Callable[[Scenario, Any, np.ndarray], float]
    success_on_cloud: bool


def _plan_retraction(scenario: Scenario, layout) -> DemonstratorPlan:
    """The retraction demonstrator (kidney or hand): grasp the top-surface point farthest
    from the target plane, sweep it about the anchored edge until success."""
    demo = scenario.demonstrator
    top = layout.tissue_mesh_W.vertices[top_surface_vertices(layout, scenario.tissue.divisions)]
    grasp_W = np.asarray(farthest_point_from_plane(top, layout), float)
    path_W = retraction_waypoints(layout, grasp_W, step_m=demo.step_m, sweep_deg=demo.sweep_deg,
                                  radius_scale=demo.radius_scale, max_steps=demo.max_steps)
    return DemonstratorPlan(grasp_points_W=grasp_W[None], waypoints_W=np.asarray(path_W, float)[None],
                            success_threshold_percentage=demo.success_threshold_percentage,
                            overshoot_steps=demo.overshoot_steps)


def _plan_wrapping(scenario: Scenario, layout) -> DemonstratorPlan:
    """The wrapping demonstrator: both far-edge middles carried over the tube, whole paths."""
    grasps_W = np.asarray(layout.edge_grasp_points_W, float)
    return DemonstratorPlan(grasp_points_W=grasps_W, waypoints_W=wrapping_waypoints(layout, scenario, grasps_W),
                            success_threshold_percentage=WALK_WHOLE_PATH_PERCENTAGE)


def _retraction_success(scenario: Scenario, layout, points_W: np.ndarray) -> float:
    return success_percentage(points_W, layout)


SCENE_RULES: dict[str, SceneRules] = {
    "retraction": SceneRules(sample_retraction_params, make_retraction_layout, _plan_retraction,
                             _retraction_success, success_on_cloud=True),
    "hand_retraction": SceneRules(sample_hand_retraction_params, make_hand_retraction_layout, _plan_retraction,
                                  _retraction_success, success_on_cloud=True),
    "wrapping": SceneRules(sample_wrapping_params, make_wrapping_layout, _plan_wrapping,
                           lambda scenario, layout, points_W: wrapping_coverage(points_W, layout, scenario),
                           success_on_cloud=False),
}


def scene_rules(scenario: Scenario) -> SceneRules:
    """The scene rules of the scenario's task.

    Raises:
        ValueError: If the task is not one of :data:`defgoal_sys.tasks.registry.TASK_NAMES`.
    """
    if scenario.task_name not in SCENE_RULES:
        raise ValueError(f"scenario.task: expected one of {TASK_NAMES}, got {scenario.task_name!r}")
    return SCENE_RULES[scenario.task_name]


def sample_task_params(scenario: Scenario, seed: int):
    """The scene parameters of ``seed`` for the scenario's task."""
    return scene_rules(scenario).sample_params(scenario, seed)


def make_task_layout(scenario: Scenario, params):
    """The poses and meshes of a sampled scene for the scenario's task."""
    return scene_rules(scenario).make_layout(scenario, params)


def plan_demonstration(scenario: Scenario, layout) -> DemonstratorPlan:
    """The scripted demonstrator's grasps and paths on ``layout`` (the scenario's task)."""
    return scene_rules(scenario).plan_demonstration(scenario, layout)
