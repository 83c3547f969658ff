"""ShapeServo's termination rules, in a real Drake simulation of a rigidly carried cloud.

The world here is exact: the tool tracks the commanded pose perfectly and the object is a
sparse cloud translated with the tool, so its mean nearest-neighbour distance to the goal
is exactly the tool's distance to the goal offset. The policy is a constant push along +x
that overshoots the goal: the thing under test is the servo's stopping, not a network.
"""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryConfigurationVector, GeometryId
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from defgoal_sys.systems.shape_servo import (
    DONE_OBJECT_NOT_VISIBLE,
    DONE_OVERSHOOT,
    DONE_STALLED,
    REASONS,
    ShapeServo,
)

BASE = np.array([[x, y, 0.0] for x in (0.0, 0.5) for y in (0.0, 0.5)], np.float32)  # 0.5 m apart
GOAL_OFFSET_X = 0.0535


class CarriedCloud(LeafSystem):
    """Measured tool pose = commanded pose; object cloud = BASE moved with the tool."""

    def __init__(self) -> None:
        super().__init__()
        self.DeclareAbstractInputPort("X_WE_desired", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractOutputPort("X_WE_measured", lambda: AbstractValue.Make(RigidTransform()), self.CalcPose)
        self.DeclareAbstractOutputPort("object_cloud_W", lambda: AbstractValue.Make(np.zeros((0, 3), np.float32)),
                                       self.CalcCloud)

    def CalcPose(self, context, output) -> None:
        output.set_value(RigidTransform(self.get_input_port(0).Eval(context)))

    def CalcCloud(self, context, output) -> None:
        output.set_value((BASE + self.get_input_port(0).Eval(context).translation()).astype(np.float32))


class ConstantPush:
    """Always predicts a 1 cm step along +x (it never stops by itself)."""

    def predict(self, current_W, goal_W, p_manip_W):
        return np.array([[0.01, 0.0, 0.0]]), np.eye(3)[None]


class AwayThenPush:
    """Backs off 3 cm along -x first (the goal distance rises), then pushes along +x."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, current_W, goal_W, p_manip_W):
        self.calls += 1
        return np.array([[-0.01 if self.calls <= 3 else 0.01, 0.0, 0.0]]), np.eye(3)[None]


def _run(policy=None, world=None, small_step_m=0.001, **options) -> tuple[float, str]:
    builder = DiagramBuilder()
    servo = builder.AddSystem(ShapeServo(policy or ConstantPush(), control_period_s=0.1, max_step_m=0.01, small_step_m=small_step_m,
                                         shape_tolerance_m=0.002, max_steps=30, min_steps=1, **options))
    world = builder.AddSystem(world or CarriedCloud())
    builder.Connect(servo.GetOutputPort("X_WE_desired"), world.get_input_port(0))
    builder.Connect(world.GetOutputPort("X_WE_measured"), servo.GetInputPort("X_WE_measured"))
    builder.Connect(world.GetOutputPort("object_cloud_W"), servo.GetInputPort("object_cloud_W"))
    goal = builder.AddSystem(_Constant((BASE + [GOAL_OFFSET_X, 0.0, 0.0]).astype(np.float32)))
    builder.Connect(goal.get_output_port(0), servo.GetInputPort("goal_cloud_W"))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(3.5)
    context = servo.GetMyContextFromRoot(simulator.get_context())
    steps, done, reason, _ = servo.GetOutputPort("status").Eval(context)
    assert done == 1.0
    return float(servo.GetOutputPort("X_WE_desired").Eval(context).translation()[0]), REASONS[float(reason)]


class _Constant(LeafSystem):
    def __init__(self, cloud: np.ndarray) -> None:
        super().__init__()
        self._cloud = cloud
        self.DeclareAbstractOutputPort("cloud", lambda: AbstractValue.Make(np.zeros((0, 3), np.float32)),
                                       lambda context, output: output.set_value(self._cloud))


def test_overshoot_stops_and_returns_to_the_best_pose():
    x_final, reason = _run(overshoot_tolerance_m=0.004, return_to_best=True)
    assert reason == REASONS[DONE_OVERSHOOT]
    # Errors 53.5, 43.5, ..., 3.5 mm (x = 5 cm), 6.5, 16.5 mm: stop there, go back to x = 5 cm.
    assert x_final == pytest.approx(0.05, abs=1e-9)


def test_without_return_the_servo_holds_where_it_stopped():
    x_final, reason = _run(overshoot_tolerance_m=0.004)
    assert reason == REASONS[DONE_OVERSHOOT] and x_final == pytest.approx(0.07, abs=1e-9)
    # Overshoot detection off: only the stall rule stops the runaway push, far past the goal.
    x_final, reason = _run(stall_steps=3)
    assert reason == REASONS[DONE_STALLED] and x_final > 0.07


def test_a_rise_before_any_approach_is_not_an_overshoot():
    x_final, reason = _run(AwayThenPush(), overshoot_tolerance_m=0.004, return_to_best=True)
    assert reason == REASONS[DONE_OVERSHOOT] and x_final == pytest.approx(0.05, abs=1e-9)


class HiddenPastX(CarriedCloud):
    """The carried cloud, hidden from the camera (empty) once the tool is past x = 3 cm."""

    def CalcCloud(self, context, output) -> None:
        x = self.get_input_port(0).Eval(context).translation()[0]
        output.set_value(np.zeros((0, 3), np.float32) if x >= 0.03 else
                         (BASE + [x, 0.0, 0.0]).astype(np.float32))


class RefusesEmptyClouds(ConstantPush):
    """The constant push, raising as DeformerNet's input check does on an empty cloud."""

    def predict(self, current_W, goal_W, p_manip_W):
        if not len(current_W):
            raise ValueError("current_W: expected at least 1 point, got 0")
        return super().predict(current_W, goal_W, p_manip_W)


def test_an_object_hidden_from_the_camera_ends_the_servo_without_calling_the_policy():
    x_final, reason = _run(RefusesEmptyClouds(), world=HiddenPastX())
    # Steps to x = 1, 2, 3 cm; at 3 cm the cloud is empty: stop there and hold.
    assert reason == REASONS[DONE_OBJECT_NOT_VISIBLE]
    assert x_final == pytest.approx(0.03, abs=1e-9)


class _PassThrough(LeafSystem):
    """Measured tool pose = commanded pose (one arm of the bimanual world)."""

    def __init__(self) -> None:
        super().__init__()
        self.DeclareAbstractInputPort("X_WE_desired", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractOutputPort("X_WE_measured", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda context, output: output.set_value(
                                           RigidTransform(self.get_input_port(0).Eval(context))))


class TwoArmPush:
    """Left arm: 5 cm along +x (clipped to the 1 cm step); right arm: 3 mm along -y."""

    def __init__(self, arms: int = 2) -> None:
        self.arms = arms
        self.manipulation_points = []

    def predict(self, current_W, goal_W, p_manip_W):
        self.manipulation_points.append(np.array(p_manip_W))
        return np.array([[0.05, 0.0, 0.0], [0.0, -0.003, 0.0]])[: self.arms], np.tile(np.eye(3), (self.arms, 1, 1))


def _run_two_arms(policy, *, duration_s: float = 0.35, **options):
    builder = DiagramBuilder()
    servo = builder.AddSystem(ShapeServo(policy, control_period_s=0.1, max_step_m=0.01, small_step_m=0.001,
                                         shape_tolerance_m=0.002, max_steps=30, min_steps=1,
                                         arm_names=["left", "right"], **options))
    world = builder.AddSystem(CarriedCloud())  # The left arm carries the cloud.
    right = builder.AddSystem(_PassThrough())
    builder.Connect(servo.GetOutputPort("X_WE_desired_left"), world.get_input_port(0))
    builder.Connect(world.GetOutputPort("X_WE_measured"), servo.GetInputPort("X_WE_measured_left"))
    builder.Connect(servo.GetOutputPort("X_WE_desired_right"), right.get_input_port(0))
    builder.Connect(right.GetOutputPort("X_WE_measured"), servo.GetInputPort("X_WE_measured_right"))
    builder.Connect(world.GetOutputPort("object_cloud_W"), servo.GetInputPort("object_cloud_W"))
    goal = builder.AddSystem(_Constant((BASE + [1.0, 0.0, 0.0]).astype(np.float32)))  # Never reached.
    builder.Connect(goal.get_output_port(0), servo.GetInputPort("goal_cloud_W"))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(duration_s)
    context = servo.GetMyContextFromRoot(simulator.get_context())
    return servo, context


def test_two_arms_have_per_arm_ports_and_bounded_steps():
    policy = TwoArmPush()
    servo, context = _run_two_arms(policy)
    assert servo.num_arms == 2 and servo.arm_names == ("left", "right")
    names = [servo.get_output_port(i).get_name() for i in range(servo.num_output_ports())]
    assert names == ["X_WE_desired_left", "X_WE_desired_right", "status", "held_steps"]
    assert [servo.get_input_port(i).get_name() for i in range(servo.num_input_ports())] == [
        "object_cloud_W", "goal_cloud_W", "X_WE_measured_left", "X_WE_measured_right"]
    steps = servo.GetOutputPort("status").Eval(context)[0]
    assert steps == 3.0
    # Each arm's step is bounded on its own: left by max_step_m, right unclipped.
    left = servo.GetOutputPort("X_WE_desired_left").Eval(context).translation()
    right = servo.GetOutputPort("X_WE_desired_right").Eval(context).translation()
    assert np.allclose(left, [0.03, 0.0, 0.0], atol=1e-12) and np.allclose(right, [0.0, -0.009, 0.0], atol=1e-12)
    # The policy saw both measured tool positions, (2, 3), in arm order.
    assert policy.manipulation_points[-1].shape == (2, 3)
    assert np.allclose(policy.manipulation_points[-1], [[0.02, 0.0, 0.0], [0.0, -0.006, 0.0]], atol=1e-6)


def test_two_arms_refuse_a_one_arm_policy_and_bad_names():
    with pytest.raises(ValueError, match=r"expected the policy to return delta_p_W \(2, 3\).*got \(1, 3\)"):
        _run_two_arms(TwoArmPush(arms=1))
    for names in ([], ["left", "left"], ["left", ""]):
        with pytest.raises(ValueError, match="arm_names: expected distinct non-empty names"):
            ShapeServo(ConstantPush(), control_period_s=0.1, arm_names=names)


class PushThenSmall:
    """1 cm along +x for five steps (to x = 5 cm, 3.5 mm short of the goal), then 0.5 mm steps."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, current_W, goal_W, p_manip_W):
        self.calls += 1
        return np.array([[0.01 if self.calls <= 5 else 0.0005, 0.0, 0.0]]), np.eye(3)[None]


def test_a_refinement_search_is_not_stopped_by_the_small_step_rule():
    """The compass search's 4 mm probes are within this servo's 6 mm small-step bound; the
    servo lets them run (``searching``): +z, -z, +y, -y fail, +x reaches 0.5 mm."""
    from defgoal_sys.control.compass_refinement import CompassSearchRefinedServo
    from defgoal_sys.systems.shape_servo import DONE_SHAPE_REACHED

    stage = CompassSearchRefinedServo(PushThenSmall(), switch_step_m=0.006, switch_distance_m=0.1,
                                      min_travel_m=0.01, initial_step_m=0.004, min_step_m=0.001)
    x_final, reason = _run(stage, small_step_m=0.006)
    assert reason == REASONS[DONE_SHAPE_REACHED] and stage.refined_steps == 5
    assert x_final == pytest.approx(0.054, abs=1e-9)


class ShakingTissue(LeafSystem):
    """A tissue configuration whose one vertex moves at 1 m/s along z between ``start_s``
    and ``end_s`` and rests otherwise."""

    def __init__(self, geometry_id, start_s: float, end_s: float) -> None:
        super().__init__()
        self._id, self._start, self._end = geometry_id, start_s, end_s
        self.DeclareAbstractOutputPort("tissue_configuration", lambda: AbstractValue.Make(GeometryConfigurationVector()),
                                       self.CalcConfiguration)

    def CalcConfiguration(self, context, output) -> None:
        t = context.get_time()
        vertices = np.zeros((3, 3))
        vertices[0, 2] = 1.0 * (min(max(t, self._start), self._end) - self._start)
        configuration = GeometryConfigurationVector()
        configuration.set_value(self._id, vertices.reshape(-1))
        output.set_value(configuration)


class CountingPush(ConstantPush):
    def __init__(self) -> None:
        self.call_times: list[float] = []

    def predict(self, current_W, goal_W, p_manip_W):
        self.call_times.append(len(self.call_times))
        return super().predict(current_W, goal_W, p_manip_W)


def _run_settling(settle_speed_m_s: float) -> tuple[list[float], int, CountingPush]:
    """Steps of 1 cm along +x for 1.2 s; the tissue moves from 0.35 to 0.75 s."""
    geometry_id = GeometryId.get_new_id()
    policy = CountingPush()
    builder = DiagramBuilder()
    servo = builder.AddSystem(ShapeServo(policy, control_period_s=0.1, max_step_m=0.01, small_step_m=0.001,
                                         shape_tolerance_m=1e-6, max_steps=30, min_steps=1,
                                         settle_speed_m_s=settle_speed_m_s, tissue_geometry_id=geometry_id,
                                         settle_sample_period_s=0.01))
    world = builder.AddSystem(CarriedCloud())
    builder.Connect(servo.GetOutputPort("X_WE_desired"), world.get_input_port(0))
    builder.Connect(world.GetOutputPort("X_WE_measured"), servo.GetInputPort("X_WE_measured"))
    builder.Connect(world.GetOutputPort("object_cloud_W"), servo.GetInputPort("object_cloud_W"))
    goal = builder.AddSystem(_Constant((BASE + [1.0, 0.0, 0.0]).astype(np.float32)))  # far: never reached
    builder.Connect(goal.get_output_port(0), servo.GetInputPort("goal_cloud_W"))
    if settle_speed_m_s > 0:
        tissue = builder.AddSystem(ShakingTissue(geometry_id, 0.35, 0.75))
        builder.Connect(tissue.get_output_port(0), servo.GetInputPort("tissue_configuration"))
    simulator = Simulator(builder.Build())
    xs = []
    for k in range(1, 13):
        simulator.AdvanceTo(0.1 * k + 0.001)
        context = servo.GetMyContextFromRoot(simulator.get_context())
        xs.append(float(servo.GetOutputPort("X_WE_desired").Eval(context).translation()[0]))
    held = int(servo.GetOutputPort("held_steps").Eval(servo.GetMyContextFromRoot(simulator.get_context()))[0])
    return xs, held, policy


def test_the_tools_hold_while_the_tissue_moves_fast():
    """Settling on: no step and no policy call while the tissue's vertex moves faster than
    the bound (the periods at 0.4-0.7 s), steps again once it rests; the held periods are
    counted."""
    xs, held, policy = _run_settling(0.25)
    steps = np.diff([0.0, *xs])
    np.testing.assert_allclose(steps[:3], 0.01, atol=1e-9)  # 0.1-0.3 s: moving
    np.testing.assert_allclose(steps[3:7], 0.0, atol=1e-9)  # 0.4-0.7 s: the tissue moves, hold
    np.testing.assert_allclose(steps[7:], 0.01, atol=1e-9)  # rested: moving again
    assert held == 4 and len(policy.call_times) == 12 - held
    free, free_held, _ = _run_settling(0.0)  # off: every period steps, no port needed
    np.testing.assert_allclose(np.diff([0.0, *free]), 0.01, atol=1e-9)
    assert free_held == 0
    with pytest.raises(ValueError, match="tissue_geometry_id"):
        ShapeServo(ConstantPush(), control_period_s=0.1, settle_speed_m_s=0.2)
    with pytest.raises(ValueError, match="settle_speed_m_s"):
        ShapeServo(ConstantPush(), control_period_s=0.1, settle_speed_m_s=-1.0)
