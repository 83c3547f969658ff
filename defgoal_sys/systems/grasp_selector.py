"""GraspSelector: the dense predictor as a Drake system (manipulation point from clouds)."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem


class GraspSelector(LeafSystem):
    """Picks the manipulation point(s) on the object cloud before the servo starts.

    .. pydrake_system::

        name: GraspSelector
        input_ports:
        - object_cloud_W
        - goal_cloud_W
        output_ports:
        - p_grasp_W

    ``p_grasp_W`` is the ``(num_arms * 3,)`` vector of manipulation points (world, m),
    from ``selector.predict(current_W, goal_W, mode=...) -> (num_arms, 3)`` (e.g.
    :class:`defgoal_sys.nets.dense_predictor.GraspPipeline`: the argmax of the per-point
    grasp probability, or a probability-weighted average with ``mode="weighted"``).
    """

    def __init__(self, selector, *, num_arms: int = 1, mode: str = "argmax") -> None:
        """Declares the ports.

        Args:
            selector: Object with ``predict(current_W, goal_W, mode=...)``.
            num_arms: Number of manipulation points.
            mode: ``"argmax"`` or ``"weighted"``.
        """
        super().__init__()
        if mode not in ("argmax", "weighted"):
            raise ValueError(f"GraspSelector: mode must be 'argmax' or 'weighted', got {mode!r}")
        self._selector = selector
        self._num_arms = int(num_arms)
        self._mode = mode
        empty = AbstractValue.Make(np.zeros((0, 3), np.float32))
        self.DeclareAbstractInputPort("object_cloud_W", empty.Clone())
        self.DeclareAbstractInputPort("goal_cloud_W", empty.Clone())
        self.DeclareVectorOutputPort("p_grasp_W", 3 * self._num_arms, self.CalcGraspPoint)

    def CalcGraspPoint(self, context, output: BasicVector) -> None:
        """Runs the selector on the current inputs."""
        current = np.array(self.get_input_port(0).Eval(context), np.float32, copy=True)
        goal = np.array(self.get_input_port(1).Eval(context), np.float32, copy=True)
        if self._mode == "argmax":  # Every selector's default (Zenoh clients offer only it).
            points = np.asarray(self._selector.predict(current, goal), float)
        else:
            points = np.asarray(self._selector.predict(current, goal, mode=self._mode), float)
        if points.size != 3 * self._num_arms:
            raise ValueError(f"GraspSelector: expected {self._num_arms} manipulation point(s), shape "
                             f"({self._num_arms}, 3), from the selector, got shape {points.shape}")
        output.SetFromVector(points.reshape(-1))
