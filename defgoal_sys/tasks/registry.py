"""The tasks, listed once: their names and the facts other packages need about each.

A task's name is ``scenario.task_name`` (the name of its scenario's task block, e.g.
``!RetractionTask``), the ``<task>`` of the service keys, the prefix of its checkpoint
files and the task argument of the command lines. Its scene rules
(parameters, layout, demonstrator waypoints, success metric) are in its own module
(:mod:`~defgoal_sys.tasks.retraction`, :mod:`~defgoal_sys.tasks.hand_retraction`,
:mod:`~defgoal_sys.tasks.wrapping`), picked by name in :mod:`defgoal_sys.tasks.scenes`;
its demonstration functions are in :mod:`defgoal_sys.data.demo_functions`.

This module imports nothing else of the package, so that any module (the services'
key checks included) can read the task list without loading a scene.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    """What the package needs to know about one task besides its scene rules.

    Attributes:
        name: The task name.
        num_arms: Arms its learned policy commands (the action and grasp-point models'
            ``A``): 1, or 2 for the bimanual wrapping.
        shares_policy_with: The task whose action (DeformerNet) and grasp-point (dense
            predictor) checkpoints it uses where it has none of its own, or None. Its goal
            model (DefGoalNet) is always its own.
    """

    name: str
    num_arms: int
    shares_policy_with: str | None = None


_TASKS: dict[str, TaskInfo] = {
    info.name: info
    for info in (
        TaskInfo("retraction", num_arms=1),
        TaskInfo("wrapping", num_arms=2),
        # Same kind of tissue, same tool as the kidney retraction: its servo and grasp
        # models serve unless task-specific checkpoints exist.
        TaskInfo("hand_retraction", num_arms=1, shares_policy_with="retraction"),
    )
}
# Every task name, in the order messages and command lines list them.
TASK_NAMES: tuple[str, ...] = tuple(_TASKS)


def task_info(name: str) -> TaskInfo:
    """The facts of task ``name``.

    Raises:
        ValueError: If ``name`` is not one of :data:`TASK_NAMES`.
    """
    if name not in _TASKS:
        raise ValueError(f"task: expected one of {TASK_NAMES}, got {name!r}")
    return _TASKS[name]
