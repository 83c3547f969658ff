"""GoalPredictor: DefGoalNet as a Drake system (goal cloud from object + context clouds)."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem


class GoalPredictor(LeafSystem):
    """Predicts the goal cloud once at the start of the episode (optionally re-plans).

    .. pydrake_system::

        name: GoalPredictor
        input_ports:
        - object_cloud_W
        - context_cloud_W
        output_ports:
        - goal_cloud_W

    The goal is computed in an initialization event (and, if ``replan_period_s`` is set,
    in a periodic event) and held in abstract state, so downstream systems read a fixed
    goal between updates. The predictor is built or loaded outside and passed in: any
    object with ``predict(current_W (N, 3) float32, context_W (M, 3) float32) -> (K, 3)``
    (e.g. :class:`defgoal_sys.nets.processor.GoalPredictorPipeline`, which runs the
    network in eval mode under ``no_grad``, or a Zenoh goal client). Inputs are copied
    before prediction, never edited in place.
    """

    def __init__(self, predictor, *, replan_period_s: float | None = None, fixed_goal_W: np.ndarray | None = None) -> None:
        """Declares ports, state and events.

        Args:
            predictor: Object with ``predict(current_W, context_W)``.
            replan_period_s: Optional period for re-predicting the goal.
            fixed_goal_W: Optional (K, 3) goal to use instead of predicting (the oracle).
        """
        super().__init__()
        self._predictor = predictor
        self._fixed_goal = None if fixed_goal_W is None else np.array(fixed_goal_W, np.float32)
        empty = AbstractValue.Make(np.zeros((0, 3), np.float32))
        self.DeclareAbstractInputPort("object_cloud_W", empty.Clone())
        self.DeclareAbstractInputPort("context_cloud_W", empty.Clone())
        self._goal_index = self.DeclareAbstractState(empty.Clone())
        self.DeclareStateOutputPort("goal_cloud_W", self._goal_index)
        self.DeclareInitializationUnrestrictedUpdateEvent(self.UpdateGoal)
        if replan_period_s is not None:
            self.DeclarePeriodicUnrestrictedUpdateEvent(period_sec=replan_period_s, offset_sec=replan_period_s,
                                                        update=self.UpdateGoal)
        self.num_predictions = 0

    def UpdateGoal(self, context, state) -> EventStatus:
        """Predicts the goal from the current inputs and stores it."""
        if self._fixed_goal is not None:
            goal = self._fixed_goal
        else:
            current = np.array(self.get_input_port(0).Eval(context), np.float32, copy=True)
            context_cloud = np.array(self.get_input_port(1).Eval(context), np.float32, copy=True)
            goal = np.asarray(self._predictor.predict(current, context_cloud), np.float32)
            self.num_predictions += 1
        state.get_mutable_abstract_state(int(self._goal_index)).set_value(goal)
        return EventStatus.Succeeded()
