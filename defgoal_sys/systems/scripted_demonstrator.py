"""A scripted demonstrator: walks the tool tip(s) along precomputed waypoints until success."""

from collections.abc import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryConfigurationVector
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

# Discrete state layout.
_STEP = 0
_DONE = 1
_SUCCESS = 2
_OVERSHOOT = 3


class ScriptedDemonstrator(LeafSystem):
    """Commands ``X_WE_desired`` along waypoints, one waypoint per control period.

    The task supplies the waypoints (its demonstrator rule) and a success function on the
    deformable object's vertices; the demonstrator stops advancing once success reaches
    the threshold or the waypoints (the step budget) run out, and then holds its pose.

    .. pydrake_system::

        name: ScriptedDemonstrator
        input_ports:
        - deformable_configuration
        output_ports:
        - X_WE_desired (one arm) or X_WE_desired_<arm> (per arm)
        - status

    ``status`` is ``[steps_taken, done (0/1), success_percentage, overshoot_steps_taken]``.

    With ``arm_names`` (several arms stepping together, e.g. ``("left", "right")``) the
    waypoints are ``(A, K, 3)``, ``R_WE`` holds one orientation per arm and the pose output
    of arm ``name`` is ``X_WE_desired_<name>``; without it there is one ``X_WE_desired``.
    """

    def __init__(self, *, waypoints_W: np.ndarray, R_WE: RotationMatrix | Sequence[RotationMatrix], geometry_id,
                 success_fn: Callable[[np.ndarray], float], success_threshold_percentage: float,
                 control_period_s: float, overshoot_steps: int = 0,
                 arm_names: Sequence[str] | None = None) -> None:
        """Declares ports, the discrete state and the periodic update.

        Args:
            waypoints_W: (K, 3) tool-tip positions in world, metres; K >= 1; with
                ``arm_names``, (A, K, 3), one path per arm.
            R_WE: Tool-tip orientation to hold (one per arm with ``arm_names``).
            geometry_id: The deformable geometry whose vertices ``success_fn`` reads.
            success_fn: (V, 3) vertices in world -> success percentage in [0, 100].
            success_threshold_percentage: Stop once success reaches this.
            control_period_s: Period of the waypoint updates.
            overshoot_steps: Waypoints to keep going after success is first reached, so the
                object ends securely past the goal rather than balanced on its edge.
            arm_names: Names of the arms for per-arm pose outputs; ``None`` = one arm.
        """
        super().__init__()
        waypoints_W = np.asarray(waypoints_W, float)
        if arm_names is None:
            if waypoints_W.ndim != 2 or waypoints_W.shape[1] != 3 or waypoints_W.shape[0] < 1:
                raise ValueError(f"ScriptedDemonstrator: waypoints_W must be (K>=1, 3), got {waypoints_W.shape}")
            paths, orientations, port_names = waypoints_W[None], [R_WE], ["X_WE_desired"]
        else:
            arm_names = list(arm_names)
            if (waypoints_W.ndim != 3 or waypoints_W.shape[0] != len(arm_names) or waypoints_W.shape[2] != 3
                    or waypoints_W.shape[1] < 1):
                raise ValueError(f"ScriptedDemonstrator: waypoints_W must be ({len(arm_names)}, K>=1, 3) for arms "
                                 f"{arm_names}, got {waypoints_W.shape}")
            orientations = list(R_WE)
            if len(orientations) != len(arm_names):
                raise ValueError(f"ScriptedDemonstrator: R_WE must hold {len(arm_names)} orientations, "
                                 f"got {len(orientations)}")
            paths, port_names = waypoints_W, [f"X_WE_desired_{name}" for name in arm_names]
        self._paths = paths
        self._waypoints = paths[0]
        self._orientations = orientations
        self._geometry_id = geometry_id
        self._success_fn = success_fn
        self._threshold = float(success_threshold_percentage)
        self._overshoot_steps = int(overshoot_steps)
        self.DeclareAbstractInputPort("deformable_configuration",
                                      AbstractValue.Make(GeometryConfigurationVector()))
        self._state_index = self.DeclareDiscreteState(4)
        for arm, port_name in enumerate(port_names):
            self.DeclareAbstractOutputPort(
                port_name, lambda: AbstractValue.Make(RigidTransform()),
                lambda context, output, arm=arm: self._calc_arm_pose(context, output, arm),
                prerequisites_of_calc={self.xd_ticket()})
        self.pose_output_port_names = tuple(port_names)
        self.DeclareStateOutputPort("status", self._state_index)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=control_period_s, offset_sec=control_period_s,
                                                update=self.UpdateStep)

    @property
    def waypoints_W(self) -> np.ndarray:
        """(A, K, 3) the arms' paths, world frame, metres (A = 1 without ``arm_names``)."""
        return self._paths.copy()

    @property
    def num_waypoints(self) -> int:
        """Number of waypoints (the step budget)."""
        return self._waypoints.shape[0]

    def vertices(self, context) -> np.ndarray:
        """(V, 3) deformable vertices in world, metres, read from the input port."""
        configuration = self.get_input_port(0).Eval(context)
        return np.asarray(configuration.value(self._geometry_id)).reshape(-1, 3)

    @property
    def success_threshold_percentage(self) -> float:
        """The success percentage at which the demonstrator stops advancing."""
        return self._threshold

    def UpdateStep(self, context, discrete_state) -> EventStatus:
        """Advances one waypoint unless done; records the success percentage."""
        step, done, _, overshoot = context.get_discrete_state(self._state_index).value()
        success = float(self._success_fn(self.vertices(context)))
        if not done:
            reached = success >= self._threshold or overshoot > 0
            if step >= self.num_waypoints - 1 or (reached and overshoot >= self._overshoot_steps):
                done = 1.0
            else:
                step += 1.0
                overshoot += 1.0 if reached else 0.0
        discrete_state.get_mutable_vector(self._state_index).SetFromVector([step, done, success, overshoot])
        return EventStatus.Succeeded()

    def _calc_arm_pose(self, context, output, arm: int) -> None:
        step = int(context.get_discrete_state(self._state_index).value()[_STEP])
        step = min(step, self.num_waypoints - 1)
        output.set_value(RigidTransform(self._orientations[arm], self._paths[arm, step]))
