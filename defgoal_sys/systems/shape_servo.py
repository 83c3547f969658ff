"""ShapeServo: DeformerNet as a Drake system (closed-loop tool-tip pose commands)."""

from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryConfigurationVector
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
        - tissue_configuration (only with settle_speed_m_s > 0)
        output_ports:
        - X_WE_desired (several arms: X_WE_desired_<arm> each)
        - status
        - held_steps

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

    **Settling** (``settle_speed_m_s`` > 0; DeformerNet's servo is quasi-static): each period
    the fastest vertex speed of the tissue is measured from ``tissue_configuration`` (the
    plant's deformable configuration, sampled every ``settle_sample_period_s``, the plant's
    time step: the vertices' displacement over the last sample period, m/s). While it is
    above ``settle_speed_m_s`` the tools hold their measured poses (kept out of the keep-out
    region) and the policy is not asked; the period counts toward ``max_steps`` and the
    stall rule but never as a small step. ``held_steps`` counts those periods.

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
                 arm_names: Sequence[str] | None = None, keep_out=None,
                 settle_speed_m_s: float = 0.0, tissue_geometry_id=None,
                 settle_sample_period_s: float | None = None) -> None:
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
            settle_speed_m_s: Hold the tools while the tissue's fastest vertex moves faster
                than this (m/s; 0 disables, and then there is no ``tissue_configuration`` port).
            tissue_geometry_id: The tissue's ``GeometryId`` in ``tissue_configuration``
                (needed with ``settle_speed_m_s``).
            settle_sample_period_s: How often the tissue's vertices are sampled for that
                speed (s; the plant's time step; default a tenth of the control period).

        Raises:
            ValueError: If ``arm_names`` is empty, repeats a name or holds a non-string, or
                ``settle_speed_m_s`` is negative or set without ``tissue_geometry_id``, or
                ``settle_sample_period_s`` is not positive.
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
        self._control_period = float(control_period_s)
        self._settle_speed = float(settle_speed_m_s)
        if not self._settle_speed >= 0.0:
            raise ValueError(f"ShapeServo: settle_speed_m_s: expected >= 0, got {settle_speed_m_s}")
        if self._settle_speed > 0.0 and tissue_geometry_id is None:
            raise ValueError("ShapeServo: settle_speed_m_s > 0 needs tissue_geometry_id")
        self._tissue_geometry_id = tissue_geometry_id
        self._sample_period = (self._control_period / 10.0 if settle_sample_period_s is None
                               else float(settle_sample_period_s))
        if not self._sample_period > 0.0:
            raise ValueError(f"ShapeServo: settle_sample_period_s: expected > 0, got {settle_sample_period_s}")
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
        # Settling: the tissue's vertices at the last sample (m; empty before the first) and
        # the number of periods held.
        self._tissue_port = None
        if self._settle_speed > 0.0:
            self._tissue_port = self.DeclareAbstractInputPort(
                "tissue_configuration", AbstractValue.Make(GeometryConfigurationVector()))
        self._previous_vertices_index = self.DeclareAbstractState(AbstractValue.Make(np.zeros((0, 3))))
        self._held_index = self.DeclareDiscreteState(1)
        for suffix, command_index in zip(suffixes, self._command_indices):
            self.DeclareStateOutputPort(f"X_WE_desired{suffix}", command_index)
        self.DeclareStateOutputPort("status", self._status_index)
        self.DeclareStateOutputPort("held_steps", self._held_index)
        self.DeclareInitializationUnrestrictedUpdateEvent(self.Initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_sec=control_period_s, offset_sec=control_period_s,
                                                    update=self.UpdateCommand)
        if self._tissue_port is not None:
            # At a time both fire, UpdateCommand reads the sample taken one sample period before.
            self.DeclarePeriodicUnrestrictedUpdateEvent(period_sec=self._sample_period, offset_sec=0.0,
                                                        update=self.SampleTissue)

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

    def _tissue_vertices(self, context) -> np.ndarray:
        return np.asarray(self._tissue_port.Eval(context).value(self._tissue_geometry_id), float).reshape(-1, 3)

    def SampleTissue(self, context, state) -> EventStatus:
        """Remembers the tissue's vertices (m) for the speed measured at the next period."""
        state.get_mutable_abstract_state(int(self._previous_vertices_index)).set_value(self._tissue_vertices(context))
        return EventStatus.Succeeded()

    def _tissue_speed(self, context) -> float:
        """The tissue's fastest vertex speed over the last sample period (m/s; 0 before the
        first sample or without settling)."""
        if self._tissue_port is None:
            return 0.0
        vertices = self._tissue_vertices(context)
        previous = context.get_abstract_state(int(self._previous_vertices_index)).get_value()
        if previous.shape != vertices.shape:
            return 0.0
        return float(np.linalg.norm(vertices - previous, axis=1).max(initial=0.0)) / self._sample_period

    def UpdateCommand(self, context, state) -> EventStatus:
        """One replanning step."""
        steps, done, reason, _ = context.get_discrete_state(self._status_index).value()
        held = context.get_discrete_state(self._held_index).value()[0]
        tissue_speed = self._tissue_speed(context)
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
            elif self._settle_speed > 0.0 and tissue_speed > self._settle_speed:
                # Not settled: hold where the tools are (quasi-static servoing).
                for arm, (X_WE, command_index) in enumerate(zip(poses, self._command_indices)):
                    command = self._bounded(X_WE, np.zeros(3), np.eye(3), arm)
                    state.get_mutable_abstract_state(int(command_index)).set_value(command)
                steps += 1.0
                held += 1.0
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
        state.get_mutable_discrete_state(int(self._held_index)).set_value([held])
        state.get_mutable_discrete_state(int(self._progress_index)).set_value([best, best_step, smallest, first])
        return EventStatus.Succeeded()
