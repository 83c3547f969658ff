"""A final refinement stage beside DeformerNet: a model-free shape servo on the cloud centroid.

DeformerNet does the large motion. Once its goal distance stops falling fast (or its
predicted step is small), :class:`JacobianRefinedServo` steers the object cloud's centroid
``c`` onto the goal's, ``c_g``, with a local deformation Jacobian ``J = dc / dp`` (tool
translation ``p``, metres) estimated online from the steps already taken:

* ``J`` is the least-squares fit of the last ``history`` steps' centroid changes to their
  tool translations, pulled toward the prior ``prior_gain * I`` by a ridge term
  ``ridge`` (so two or three nearly parallel steps still give a usable, well-conditioned
  estimate);
* the step is ``gain * J^-1 (c_g - c)`` (clipped by the servo's own per-period bound).

On a tissue held at one point the shape is close to a function of the tool position
(``docs/servo.md``: moving the tool straight to the demonstrator's final pose reproduces
its shape to 0.1-0.6 mm), so matching the centroid near the goal matches the shape. One
instance serves one episode (it keeps that episode's history); single arm only.
"""

from __future__ import annotations

import numpy as np

from defgoal_sys.ops.chamfer import mean_nn_distance_m


class JacobianRefinedServo:
    """DeformerNet until the goal is near, then centroid servoing with an online Jacobian.

    Args:
        servo: The learned policy, ``predict(current_W, goal_W, p_manip_W (1, 3)) ->
            (delta_p_W (1, 3) m, delta_R_W (1, 3, 3))``.
        switch_distance_m: Refine once the goal mean-NN distance is below this (m) ...
        switch_step_m: ... or DeformerNet's predicted step is shorter than this (m).
        history: Steps the Jacobian is fitted on.
        prior_gain: The prior Jacobian ``prior_gain * I`` (centroid metres per tool metre).
        ridge: Weight of the prior (in squared metres of tool motion).
        gain: Share of the centroid error corrected per step.
    """

    def __init__(self, servo, *, switch_distance_m: float = 0.012, switch_step_m: float = 0.004,
                 history: int = 6, prior_gain: float = 0.4, ridge: float = 1e-5, gain: float = 0.7) -> None:
        self._servo = servo
        self._switch_distance = float(switch_distance_m)
        self._switch_step = float(switch_step_m)
        self._history = int(history)
        self._prior = float(prior_gain) * np.eye(3)
        self._ridge = float(ridge)
        self._gain = float(gain)
        self._points: list[np.ndarray] = []  # tool positions (m) at each call
        self._centroids: list[np.ndarray] = []  # object-cloud centroids (m) at each call
        self.refining = False
        self.refined_steps = 0

    @property
    def num_arms(self) -> int:
        """One arm."""
        return 1

    def jacobian(self) -> np.ndarray:
        """``(3, 3)`` centroid-per-tool-motion estimate from the recorded steps."""
        points = np.asarray(self._points[-(self._history + 1):])
        centroids = np.asarray(self._centroids[-(self._history + 1):])
        moves, shifts = np.diff(points, axis=0), np.diff(centroids, axis=0)
        # min_J |moves J^T - shifts|^2 + ridge |J - prior|^2  (rows: steps)
        lhs = moves.T @ moves + self._ridge * np.eye(3)
        rhs = moves.T @ shifts + self._ridge * self._prior.T
        return np.linalg.solve(lhs, rhs).T

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray,
                p_manip_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step: DeformerNet's, or the centroid correction once refining."""
        p = np.asarray(p_manip_W, np.float64).reshape(-1, 3)
        if len(p) != 1:
            raise ValueError(f"JacobianRefinedServo: expected one arm, got {len(p)}")
        centroid = np.asarray(current_W, np.float64).mean(axis=0)
        self._points.append(p[0].copy())
        self._centroids.append(centroid)
        delta_p, delta_R = self._servo.predict(current_W, goal_W, p_manip_W)
        if not self.refining:
            near = mean_nn_distance_m(current_W, goal_W) < self._switch_distance
            small = float(np.linalg.norm(np.asarray(delta_p)[0])) < self._switch_step
            self.refining = len(self._points) >= 2 and (near or small)
        if not self.refining:
            return delta_p, delta_R
        error = np.asarray(goal_W, np.float64).mean(axis=0) - centroid
        step = self._gain * np.linalg.solve(self.jacobian(), error)
        self.refined_steps += 1
        return step[None], np.eye(3)[None]
