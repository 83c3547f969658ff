"""A final refinement stage beside DeformerNet: compass search on the measured goal distance.

DeformerNet does the large motion. When its predicted step becomes small (the servo would
stop there), with the goal already near (within ``switch_distance_m``) and the tool at
least ``min_travel_m`` from where it started (a local search is no use far from the goal,
and probing a layer that has not been lifted presses it into the organ),
:class:`CompassSearchRefinedServo` takes over. It minimises the quantity the loop is judged
on, the mean nearest-neighbour distance ``d(p)`` between the camera cloud and the goal,
over the tool-tip position ``p``, by a compass (pattern) search that needs no model of the
tissue:

* from the best position found so far (the *base*, ``p_b``, distance ``d_b``) it probes
  ``p_b + h u`` along the six axis directions ``u`` in turn, one control period each;
* a probe that lowers the distance by more than ``improvement_m`` becomes the base, and the
  search goes on along the same direction;
* when all six probes fail, ``h`` is halved; below ``min_step_m`` the tool goes back to
  the base and the stage returns zero steps, so :class:`~defgoal_sys.systems.shape_servo.ShapeServo`
  stops by its small-step rule (which it does not apply while :attr:`searching` is true,
  so probes may be shorter than the servo's small-step bound).

On a tissue held at one point the shape is close to a function of the tool position, so
``d(p)`` has a minimum near the demonstrated pose and a search on it can finish what the
learned servo leaves. Each probe is measured after one control period,
so the search sees the tissue a period after a move (at most ``initial_step_m``). One
instance serves one episode (it keeps that episode's search state). With several arms
(``num_arms``) the position searched is all the tool tips together: each probe moves one
arm along one axis (arm 0's six directions, then arm 1's, ...).
"""

from __future__ import annotations

import numpy as np

from defgoal_sys.ops.chamfer import mean_nn_distance_m

# Probe directions in the order they are tried: up and down first (the lift), then across.
DIRECTIONS = np.array([[0, 0, 1], [0, 0, -1], [0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0]], float)


class CompassSearchRefinedServo:
    """DeformerNet until its step is small, then compass search on the goal distance.

    Args:
        servo: The learned policy, ``predict(current_W, goal_W, p_manip_W (1, 3)) ->
            (delta_p_W (1, 3) m, delta_R_W (1, 3, 3))``.
        switch_step_m: Search once every component of DeformerNet's predicted translation
            is at most this (m); the servo's own small-step bound is the natural value.
        switch_distance_m: ... and the goal mean-NN distance is below this (m); else the
            servo's step is passed on (and the servo stops by its small-step rule).
        min_travel_m: ... and the tool is at least this far from its first position (m).
        initial_step_m: First probe length ``h`` (m).
        min_step_m: The search ends when ``h`` falls below this (m).
        improvement_m: A probe counts as better when it lowers the distance by more (m).
        num_arms: Tool tips commanded (the servo's ``(A, 3)`` translations).

    Raises:
        ValueError: On a non-positive length or ``min_step_m > initial_step_m``.
    """

    def __init__(self, servo, *, switch_step_m: float = 0.0015, switch_distance_m: float = 0.018,
                 min_travel_m: float = 0.01, initial_step_m: float = 0.004,
                 min_step_m: float = 0.002, improvement_m: float = 1e-4, num_arms: int = 1) -> None:
        if not (np.isfinite(min_travel_m) and min_travel_m >= 0):
            raise ValueError(f"CompassSearchRefinedServo: min_travel_m: expected >= 0 m, got {min_travel_m}")
        for name, value in (("switch_step_m", switch_step_m), ("switch_distance_m", switch_distance_m),
                            ("initial_step_m", initial_step_m), ("min_step_m", min_step_m)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"CompassSearchRefinedServo: {name}: expected a length > 0 m, got {value}")
        if min_step_m > initial_step_m:
            raise ValueError(f"CompassSearchRefinedServo: expected min_step_m <= initial_step_m, got "
                             f"{min_step_m} > {initial_step_m}")
        if isinstance(num_arms, bool) or not isinstance(num_arms, int) or num_arms < 1:
            raise ValueError(f"CompassSearchRefinedServo: num_arms: expected an int >= 1, got {num_arms!r}")
        if not (np.isfinite(improvement_m) and improvement_m >= 0):
            raise ValueError(f"CompassSearchRefinedServo: improvement_m: expected >= 0 m, got {improvement_m}")
        self._servo = servo
        self._num_arms = num_arms
        # (6 A, A, 3) unit probes: arm a's six directions, the other arms still.
        self._probes = np.zeros((len(DIRECTIONS) * num_arms, num_arms, 3))
        for arm in range(num_arms):
            self._probes[arm * len(DIRECTIONS):(arm + 1) * len(DIRECTIONS), arm] = DIRECTIONS
        self._switch_step = float(switch_step_m)
        self._switch_distance = float(switch_distance_m)
        self._min_travel = float(min_travel_m)
        self._start_p_W: np.ndarray | None = None
        self._initial_step = float(initial_step_m)
        self._min_step = float(min_step_m)
        self._improvement = float(improvement_m)
        self.refining = False
        self.finished = False
        self.refined_steps = 0
        self.accepted_probes = 0
        self.base_p_W: np.ndarray | None = None
        self.base_distance_m = float("inf")
        self._step = self._initial_step
        self._direction = 0
        self._probing: int | None = None

    @property
    def searching(self) -> bool:
        """Whether the search has started and not finished (its probes are short on purpose)."""
        return self.refining and not self.finished

    @property
    def num_arms(self) -> int:
        """Tool tips commanded."""
        return self._num_arms

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray,
                p_manip_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step: DeformerNet's, then the search's (translations in world metres)."""
        p = np.asarray(p_manip_W, np.float64).reshape(-1, 3)
        if len(p) != self._num_arms:
            raise ValueError(f"CompassSearchRefinedServo: expected {self._num_arms} arm(s), got {len(p)}")
        hold = np.repeat(np.eye(3)[None], self._num_arms, axis=0)
        if self.finished:
            return np.zeros((self._num_arms, 3)), hold
        if self._start_p_W is None:
            self._start_p_W = p.copy()
        if not self.refining:
            delta_p, delta_R = self._servo.predict(current_W, goal_W, p_manip_W)
            small = np.max(np.abs(np.asarray(delta_p, float)[: self._num_arms])) <= self._switch_step
            travelled = float(np.linalg.norm(p - self._start_p_W, axis=1).max()) >= self._min_travel
            if not (small and travelled):
                return delta_p, delta_R
            # The goal distance is measured only here and while searching (one mean-NN a step).
            distance = mean_nn_distance_m(current_W, goal_W)
            if distance >= self._switch_distance:
                return delta_p, delta_R
            self.refining = True
            self.base_p_W, self.base_distance_m = p.copy(), distance
        elif self._probing is not None:
            distance = mean_nn_distance_m(current_W, goal_W)
            if distance < self.base_distance_m - self._improvement:
                self.base_p_W, self.base_distance_m = p.copy(), distance
                self.accepted_probes += 1
            else:
                self._direction += 1
        if self._direction >= len(self._probes):
            self._step, self._direction = self._step / 2.0, 0
        if self._step < self._min_step:
            self.finished, self._probing = True, None
            return self.base_p_W - p, hold
        self._probing = self._direction
        self.refined_steps += 1
        target = self.base_p_W + self._step * self._probes[self._direction]
        return target - p, hold
