"""Per-task scene sampling and layout, chosen by ``scenario.task``.

The kidney retraction (:mod:`defgoal_sys.tasks.retraction`) and the hand-conditioned
retraction (:mod:`defgoal_sys.tasks.hand_retraction`) share the diagram, the
demonstrator and the success metric; they differ in what is sampled, where the tissue
lies and what the contextual object is (kidney or hand).
"""

from __future__ import annotations

from defgoal_sys.scenario import Scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params

RETRACTION_TASKS = ("retraction", "hand_retraction")


def _check(scenario: Scenario) -> str:
    if scenario.task not in RETRACTION_TASKS:
        raise ValueError(f"scenario.task: expected one of {RETRACTION_TASKS}, got {scenario.task!r}")
    return scenario.task


def sample_task_params(scenario: Scenario, seed: int):
    """The scene parameters of ``seed`` for the scenario's task."""
    if _check(scenario) == "hand_retraction":
        return sample_hand_retraction_params(scenario, seed)
    return sample_retraction_params(scenario, seed)


def make_task_layout(scenario: Scenario, params):
    """The poses and meshes of a sampled scene for the scenario's task."""
    if _check(scenario) == "hand_retraction":
        return make_hand_retraction_layout(scenario, params)
    return make_retraction_layout(scenario, params)
