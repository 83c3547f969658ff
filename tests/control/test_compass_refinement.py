"""The compass-search refinement stage on a cloud that is a known function of the tool
position (every point moves by ``J_true @ p``): from where the learned servo stops, it
drives the tool to the position whose cloud is the goal, and it ends at its best probe."""

import numpy as np
import pytest

from defgoal_sys.control.compass_refinement import CompassSearchRefinedServo
from defgoal_sys.nets.constant_action import ConstantActionPolicy
from defgoal_sys.ops.chamfer import mean_nn_distance_m

J_TRUE = np.array([[0.6, 0.1, 0.0], [0.0, 0.5, 0.2], [0.05, 0.0, 0.7]])
P_GOAL = np.array([0.007, -0.009, 0.011])  # the tool position whose cloud is the goal (m)


def _episode(servo_step: np.ndarray, steps: int = 80, **options) -> tuple[CompassSearchRefinedServo, list, np.ndarray]:
    """Runs the stage from the tool at 0 (each step applied exactly). Returns the stage, the
    goal distances (m) measured before each step, and the final tool position."""
    base = np.random.default_rng(0).uniform(-0.03, 0.03, (300, 3))
    goal = base + J_TRUE @ P_GOAL
    stage = CompassSearchRefinedServo(ConstantActionPolicy(servo_step[None]), min_travel_m=0.0, **options)
    p, distances = np.zeros(3), []
    for _ in range(steps):
        current = base + J_TRUE @ p
        distances.append(mean_nn_distance_m(current, goal))
        delta_p, delta_R = stage.predict(current, goal, p[None])
        assert delta_p.shape == (1, 3) and np.allclose(delta_R, np.eye(3)[None])
        if stage.finished and not np.any(delta_p):
            break
        p = p + delta_p[0]
    return stage, distances, p


def test_search_takes_over_when_the_servo_step_is_small_and_finds_the_goal_position():
    stage, distances, p = _episode(np.array([0.0003, 0.0, -0.0002]), switch_step_m=0.0004, initial_step_m=0.004,
                                   min_step_m=0.0005)
    assert stage.refining and stage.finished and stage.accepted_probes >= 3
    assert distances[0] > 0.004
    # It ends where its best probe was, within a probe length of the goal position.
    np.testing.assert_allclose(p, stage.base_p_W[0])
    assert np.max(np.abs(p - P_GOAL)) <= 0.001, p
    assert stage.base_distance_m < 0.25 * distances[0], (stage.base_distance_m, distances[0])


def test_a_large_servo_step_is_passed_through_unchanged():
    stage = CompassSearchRefinedServo(ConstantActionPolicy(np.array([[0.0, 0.0, 0.004]])), switch_step_m=0.0015)
    delta_p, _ = stage.predict(np.zeros((10, 3)), np.ones((10, 3)) * 0.001, np.zeros((1, 3)))
    np.testing.assert_allclose(delta_p, [[0.0, 0.0, 0.004]])
    assert not stage.refining and stage.refined_steps == 0


@pytest.mark.parametrize("goal_offset_m, travel_m, searches", [
    (0.001, 0.02, True),    # near the goal after a large motion: search
    (0.001, 0.005, False),  # the servo has hardly moved the tool (an untrained servo): no search
    (0.1, 0.02, False),     # the goal is far: a local search is no use
])
def test_the_search_starts_only_near_the_goal_after_a_large_motion(goal_offset_m, travel_m, searches):
    stage = CompassSearchRefinedServo(ConstantActionPolicy(np.zeros((1, 3))), switch_step_m=0.0015,
                                      switch_distance_m=0.018, min_travel_m=0.01)
    cloud = np.random.default_rng(3).uniform(-0.03, 0.03, (200, 3))
    goal = cloud + [0.0, 0.0, goal_offset_m]
    stage.predict(cloud, goal, np.zeros((1, 3)))  # the first call fixes the start position
    delta_p, _ = stage.predict(cloud, goal, np.array([[0.0, 0.0, travel_m]]))
    assert stage.refining is searches
    assert bool(np.any(delta_p)) is searches


def test_without_accepting_better_probes_it_stays_where_the_servo_stopped():
    """An improvement threshold no probe can meet: the check above fails when the search
    does not move the base."""
    stage, distances, p = _episode(np.zeros(3), switch_step_m=0.0004, initial_step_m=0.004, min_step_m=0.0005,
                                      improvement_m=1.0)
    assert stage.finished and stage.accepted_probes == 0
    np.testing.assert_allclose(p, 0.0, atol=1e-12)
    assert stage.base_distance_m == pytest.approx(distances[0])


def test_options_and_arms_are_checked():
    with pytest.raises(ValueError, match="min_step_m <= initial_step_m"):
        CompassSearchRefinedServo(ConstantActionPolicy(np.zeros((1, 3))), initial_step_m=0.001, min_step_m=0.002)
    with pytest.raises(ValueError, match="switch_step_m: expected a length > 0"):
        CompassSearchRefinedServo(ConstantActionPolicy(np.zeros((1, 3))), switch_step_m=0.0)
    with pytest.raises(ValueError, match="expected 1 arm"):
        CompassSearchRefinedServo(ConstantActionPolicy(np.zeros((2, 3)))).predict(
            np.zeros((10, 3)), np.zeros((10, 3)), np.zeros((2, 3)))


def test_two_arms_search_both_tool_positions():
    """Two tool tips, each carrying its half of the cloud: the search moves each arm on its
    own and ends with both at their goal positions."""
    halves = np.random.default_rng(5).uniform(-0.03, 0.03, (2, 150, 3))
    p_goal = np.array([[0.006, -0.004, 0.008], [-0.005, 0.007, 0.004]])
    goal = np.concatenate([halves[0] + p_goal[0], halves[1] + p_goal[1]])
    stage = CompassSearchRefinedServo(ConstantActionPolicy(np.zeros((2, 3))), switch_step_m=0.0004,
                                      min_travel_m=0.0, initial_step_m=0.004, min_step_m=0.0005, num_arms=2)
    assert stage.num_arms == 2
    p = np.zeros((2, 3))
    for _ in range(200):
        current = np.concatenate([halves[0] + p[0], halves[1] + p[1]])
        delta_p, delta_R = stage.predict(current, goal, p)
        assert delta_p.shape == (2, 3) and delta_R.shape == (2, 3, 3)
        if stage.finished and not np.any(delta_p):
            break
        p = p + delta_p
    assert stage.finished
    assert np.max(np.abs(p - p_goal)) <= 0.001, p
