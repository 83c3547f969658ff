"""FramePose: the world pose of a body-fixed frame, from the plant's body poses."""

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem


class FramePose(LeafSystem):
    """Outputs ``X_WF = X_WB * X_BF`` for a frame F fixed to body B.

    .. pydrake_system::

        name: FramePose
        input_ports:
        - body_poses
        output_ports:
        - X_WF
    """

    def __init__(self, *, body_index, X_BF: RigidTransform) -> None:
        """Declares the ports.

        Args:
            body_index: The BodyIndex of B in the plant.
            X_BF: Pose of F in B.
        """
        super().__init__()
        self._body_index = int(body_index)
        self._X_BF = RigidTransform(X_BF)
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort("X_WF", lambda: AbstractValue.Make(RigidTransform()), self.CalcPose)

    def CalcPose(self, context, output) -> None:
        """Composes the body pose with the fixed offset."""
        poses = self.get_input_port(0).Eval(context)
        output.set_value(poses[self._body_index] @ self._X_BF)
