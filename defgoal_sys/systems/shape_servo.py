"""ShapeServo: DeformerNet as a Drake system (closed-loop tool-tip pose commands)."""

from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.framework import EventStatus, LeafSystem

from defgoal_sys.ops.chamfer import mean_nn_distance_m

# Termination codes in the status output.
RUNNING = 0.0
DONE_SMALL_STEP = 1.0
DONE_SHAPE_REACHED = 2.0
DONE_STEP_BUDGET = 3.0
DONE_STALLED = 4.0
DONE_OVERSHOOT = 5.0
DONE_OBJECT_NOT_VISIBLE = 6.0
REASONS = {RUNNING: "running", DONE_SMALL_STEP: "small_step", DONE_SHAPE_REACHED: "shape_reached",
           DONE_STEP_BUDGET: "step_budget", DONE_STALLED: "stalled", DONE_OVERSHOOT: "overshoot",
           DONE_OBJECT_NOT_VISIBLE: "object_not_visible"}


class ShapeServo(LeafSystem):
    """Replans a bounded tool-tip step toward the goal shape every control period.

    .. pydrake_system::

        name: ShapeServo
        input_ports:
        - object_cloud_W
        - goal_cloud_W
        - X_WE_measured (several arms: X_WE_measured_<arm> each)
        output_ports:
        - X_WE_desired (several arms: X_WE_desired_<arm> each)
        - status

    Each period the policy (``predict(current_W, goal_W, p_manip_W (A, 3)) ->
    (delta_p_W (A, 3) m, delta_R_W (A, 3, 3))``, e.g.
    :class:`defgoal_sys.nets.deformernet.ServoPipeline` or a Zenoh action client) gets the
    current cloud, the goal and the manipulation point (the grasped point moves with the
    tool tip, so it is the measured tool-tip position), and the command becomes the
    measured pose moved by the predicted delta, clipped to ``max_step_m`` /
    ``max_rotation_rad`` (and, with ``keep_out``, moved out of a keep-out region). It terminates when every predicted translation component is at
    most ``small_step_m`` (6 mm in the DeformerNet paper; not while the policy's ``searching``
    attribute is true: a refinement stage's probes), when the mean nearest-neighbour distance to the
    goal is below ``shape_tolerance_m``, when that distance has not improved by
    ``stall_tolerance_m`` for ``stall_steps`` steps, when it has risen more than
    ``overshoot_tolerance_m`` above the best distance seen after that best had come
    ``overshoot_tolerance_m`` below the first distance (the tool approached the goal shape
    and went past it), or after ``max_steps``, or at once when the object cloud is empty (the object hidden from
    every camera, reason ``object_not_visible``); then it holds the pose, or, with ``return_to_best``,
    goes back to the measured tool pose at which the goal distance was smallest.
    ``status`` = ``[steps, done (0/1), reason code, goal mean-NN distance (m)]``.

    **Several arms** (``arm_names``, e.g. ``("left", "right")`` for the wrapping PSMs): the
    ports are per arm, ``X_WE_measured_<arm>`` and ``X_WE_desired_<arm>`` (in arm order,
    then ``status``); the policy gets the ``(A, 3)`` measured tool-tip positions and must
    return ``(A, 3)`` translations and ``(A, 3, 3)`` rotations; each arm's step is bounded
    on its own; the small-step rule needs every arm's translation to be small; the other
    rules (goal distance, stall, overshoot, budget) are the same, and ``return_to_best``
    sends every arm back to its pose at the best goal distance.
    """

    def __init__(self, policy, *, control_period_s: float, max_step_m: float = 0.01,
                 max_rotation_rad: float = 0.05, small_step_m: float = 0.006,
                 shape_tolerance_m: float = 0.002, max_steps: int = 100, min_steps: int = 3,
                 stall_steps: int = 0, stall_tolerance_m: float = 0.001, overshoot_tolerance_m: float = 0.0,
                 return_to_best: bool = False, use_rotation: bool = False,
                 arm_names: Sequence[str] | None = None, keep_out=None) -> None:
        """Declares ports, state and the periodic update.

        Args:
            policy: Object with ``predict(current_W, goal_W, p_manip_W)``.
            control_period_s: Replanning period.
            max_step_m: Bound on the commanded translation per period.
            max_rotation_rad: Bound on the commanded rotation per period.
            small_step_m: Terminate when every predicted |translation| component is below.
            shape_tolerance_m: Terminate when the goal mean-NN distance is below.
            max_steps: Step budget.
            min_steps: Steps before the small-step test applies.
            stall_steps: Terminate after this many steps without an improvement of the
                goal distance by ``stall_tolerance_m`` (0 disables).
            stall_tolerance_m: Improvement that counts as progress.
            overshoot_tolerance_m: Terminate (after ``min_steps``) when the goal distance
                exceeds its best value by more than this (0 disables).
            return_to_best: On termination, command the tool pose of the best goal
                distance instead of holding the last one.
            use_rotation: Apply the predicted rotation (else hold the orientation).
            arm_names: Names of the arms for per-arm ports (``X_WE_measured_<arm>``,
                ``X_WE_desired_<arm>``); ``None`` = one arm, ports without a suffix.
            keep_out: Optional region the commanded tool-tip positions are kept out of:
                an object with ``project(p_W, arm) -> p_W`` (``arm`` the arm's index; e.g.
                :class:`~defgoal_sys.systems.keep_out.CylinderKeepOut`, the wrapping tube),
                applied to every arm's bounded command; a command it moves more than
                ``max_step_m`` from a tool already inside it is cut to that bound.

        Raises:
            ValueError: If ``arm_names`` is empty, repeats a name or holds a non-string.
        """
        super().__init__()
        if arm_names is None:
            self._arm_names, suffixes = (), [""]
        else:
            names = list(arm_names)
            if not names or len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
                raise ValueError(f"ShapeServo: arm_names: expected distinct non-empty names, got {names!r}")
            self._arm_names, suffixes = tuple(names), [f"_{name}" for name in names]
        self._num_arms = len(suffixes)
        self._policy = policy
        self._max_step = float(max_step_m)
        self._max_rotation = float(max_rotation_rad)
        self._small_step = float(small_step_m)
        self._tolerance = float(shape_tolerance_m)
        self._max_steps = int(max_steps)
        self._min_steps = int(min_steps)
        self._use_rotation = bool(use_rotation)
        self._stall_steps = int(stall_steps)
        self._stall_tolerance = float(stall_tolerance_m)
        self._overshoot_tolerance = float(overshoot_tolerance_m)
        self._return_to_best = bool(return_to_best)
        self._keep_out = keep_out
        empty = AbstractValue.Make(np.zeros((0, 3), np.float32))
        self.DeclareAbstractInputPort("object_cloud_W", empty.Clone())
        self.DeclareAbstractInputPort("goal_cloud_W", empty.Clone())
        self._measured_ports = [
            self.DeclareAbstractInputPort(f"X_WE_measured{suffix}", AbstractValue.Make(RigidTransform()))
            for suffix in suffixes]
        self._command_indices = [self.DeclareAbstractState(AbstractValue.Make(RigidTransform())) for _ in suffixes]
        self._status_index = self.DeclareDiscreteState(4)
        # [best goal distance by stall_tolerance_m steps (m), step at which it was reached,
        #  smallest goal distance seen (m), first goal distance measured (m)].
        self._progress_index = self.DeclareDiscreteState(np.array([np.inf, 0.0, np.inf, np.nan]))
        # Measured tool pose(s) at the smallest goal distance.
        self._best_pose_indices = [self.DeclareAbstractState(AbstractValue.Make(RigidTransform())) for _ in suffixes]
        for suffix, command_index in zip(suffixes, self._command_indices):
            self.DeclareStateOutputPort(f"X_WE_desired{suffix}", command_index)
        self.DeclareStateOutputPort("status", self._status_index)
        self.DeclareInitializationUnrestrictedUpdateEvent(self.Initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_sec=control_period_s, offset_sec=control_period_s,
                                                    update=self.UpdateCommand)

    @property
    def num_arms(self) -> int:
        """Number of arms commanded (1 without ``arm_names``)."""
        return self._num_arms

    @property
    def arm_names(self) -> tuple[str, ...]:
        """The arms' names (empty for the single-arm ports)."""
        return self._arm_names

    def _measured(self, context) -> list[RigidTransform]:
        return [RigidTransform(port.Eval(context)) for port in self._measured_ports]

    def Initialize(self, context, state) -> EventStatus:
        """Starts by holding the measured pose(s)."""
        for X_WE, command_index, best_index in zip(self._measured(context), self._command_indices,
                                                   self._best_pose_indices):
            state.get_mutable_abstract_state(int(command_index)).set_value(X_WE)
            state.get_mutable_abstract_state(int(best_index)).set_value(RigidTransform(X_WE))
        return EventStatus.Succeeded()

    def _policy_step(self, current: np.ndarray, goal: np.ndarray,
                     poses: list[RigidTransform]) -> tuple[np.ndarray, np.ndarray]:
        """The policy's ``(A, 3)`` translations and ``(A, 3, 3)`` rotations, shape-checked."""
        p_manip = np.array([X_WE.translation() for X_WE in poses], np.float32)
        delta_p, delta_R = self._policy.predict(current, goal, p_manip)
        delta_p, delta_R = np.asarray(delta_p, float), np.asarray(delta_R, float)
        if self._num_arms > 1 and (delta_p.shape != (self._num_arms, 3) or delta_R.shape != (self._num_arms, 3, 3)):
            raise ValueError(
                f"ShapeServo: expected the policy to return delta_p_W ({self._num_arms}, 3) and delta_R_W "
                f"({self._num_arms}, 3, 3) for arms {list(self._arm_names)}, got {delta_p.shape} and {delta_R.shape}")
        return delta_p, delta_R

    def _bounded(self, X_WE: RigidTransform, delta_p: np.ndarray, delta_R: np.ndarray, arm: int) -> RigidTransform:
        step = np.asarray(delta_p, float)
        norm = np.linalg.norm(step)
        if norm > self._max_step:
            step = step * (self._max_step / norm)
        rotation = X_WE.rotation()
        if self._use_rotation:
            angle_axis = RotationMatrix(delta_R).ToAngleAxis()
            angle = min(angle_axis.angle(), self._max_rotation)
            rotation = RotationMatrix(type(angle_axis)(angle, angle_axis.axis())) @ rotation
        target = X_WE.translation() + step
        if self._keep_out is not None:
            target = self._keep_out.project(target, arm)
            # A tool already inside the region (lagging, or pushed in) goes back out at the step bound.
            here = X_WE.translation()
            jump = target - here
            inside = np.linalg.norm(self._keep_out.project(here, arm) - here) > 1e-6
            if inside and np.linalg.norm(jump) > self._max_step:
                target = here + jump * (self._max_step / np.linalg.norm(jump))
        return RigidTransform(rotation, target)

    def UpdateCommand(self, context, state) -> EventStatus:
        """One replanning step."""
        steps, done, reason, _ = context.get_discrete_state(self._status_index).value()
        current = np.array(self.get_input_port(0).Eval(context), np.float32, copy=True)
        goal = np.array(self.get_input_port(1).Eval(context), np.float32, copy=True)
        poses = self._measured(context)
        error = mean_nn_distance_m(current, goal) if len(current) and len(goal) else float("nan")
        best, best_step, smallest, first = context.get_discrete_state(self._progress_index).value()
        if np.isnan(first) and np.isfinite(error):
            first = error
        if np.isfinite(error) and error < best - self._stall_tolerance:
            best, best_step = error, steps
        if not done and np.isfinite(error) and error < smallest:
            smallest = error
            for X_WE, best_index in zip(poses, self._best_pose_indices):
                state.get_mutable_abstract_state(int(best_index)).set_value(RigidTransform(X_WE))
        was_done = bool(done)
        if not done:
            if not len(current):
                done, reason = 1.0, DONE_OBJECT_NOT_VISIBLE
            elif error < self._tolerance:
                done, reason = 1.0, DONE_SHAPE_REACHED
            elif self._stall_steps > 0 and steps - best_step >= self._stall_steps:
                done, reason = 1.0, DONE_STALLED
            elif (self._overshoot_tolerance > 0 and steps >= self._min_steps
                  and smallest < first - self._overshoot_tolerance
                  and error > smallest + self._overshoot_tolerance):
                done, reason = 1.0, DONE_OVERSHOOT
            elif steps >= self._max_steps:
                done, reason = 1.0, DONE_STEP_BUDGET
            else:
                delta_p, delta_R = self._policy_step(current, goal, poses)
                delta_p, delta_R = delta_p[: self._num_arms], delta_R[: self._num_arms]
                # A refinement stage mid-search (its ``searching`` true) takes short steps on purpose.
                searching = bool(getattr(self._policy, "searching", False))
                if steps >= self._min_steps and not searching and np.all(np.abs(delta_p) <= self._small_step):
                    done, reason = 1.0, DONE_SMALL_STEP
                else:
                    for arm, (X_WE, command_index) in enumerate(zip(poses, self._command_indices)):
                        command = self._bounded(X_WE, delta_p[arm], delta_R[arm], arm)
                        state.get_mutable_abstract_state(int(command_index)).set_value(command)
                    steps += 1.0
        if done and not was_done and self._return_to_best and reason != DONE_SHAPE_REACHED:
            for command_index, best_index in zip(self._command_indices, self._best_pose_indices):
                state.get_mutable_abstract_state(int(command_index)).set_value(
                    RigidTransform(context.get_abstract_state(int(best_index)).get_value()))
        state.get_mutable_discrete_state(int(self._status_index)).set_value([steps, done, reason, error])
        state.get_mutable_discrete_state(int(self._progress_index)).set_value([best, best_step, smallest, first])
        return EventStatus.Succeeded()
