"""What the control loop asks of its learned models, wherever they run.

The goal, action and grasp-point models are called through these interfaces: the local
pipelines (:mod:`defgoal_sys.nets.pipelines` builds them from checkpoints), the goal
baselines, and the Zenoh clients of :mod:`defgoal_sys.services.client` all fit them. The
Drake systems (:mod:`defgoal_sys.systems`) and the episode runner
(:mod:`defgoal_sys.episode`) depend on this module only, never on a transport.

Clouds are ``(N, 3)`` float32 arrays in metres, world frame (suffix ``_W``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class ModelCallError(RuntimeError):
    """A model could not answer a call for a reason other than its inputs.

    E.g. a remote model whose service is unavailable, timed out or answered with an
    error. An episode whose policy raises it ends with reason ``policy_error`` (the
    simulation itself was fine). Bad inputs raise ``ValueError`` instead.
    """


class GoalModel(Protocol):
    """DefGoalNet pipeline: ``predict(current_W (N, 3), context_W (M, 3)) -> goal_W (512, 3)``."""

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray: ...


class ActionModel(Protocol):
    """DeformerNet pipeline: ``predict(current_W (N, 3), goal_W (K, 3), p_manip_W (A, 3))
    -> (delta_p_W (A, 3) m, delta_R_W (A, 3, 3))``, float32 or float64 outputs."""

    def predict(
        self, current_W: np.ndarray, goal_W: np.ndarray, p_manip_W: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]: ...


class GraspModel(Protocol):
    """Dense predictor pipeline: ``predict(current_W (N, 3), goal_W (K, 3)) -> p_grasp_W (A, 3)``
    (float32 or float64)."""

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray) -> np.ndarray: ...
