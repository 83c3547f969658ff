"""Per-task scene sampling and layout, chosen by ``scenario.task``.

The kidney retraction (:mod:`defgoal_sys.tasks.retraction`) and the hand-conditioned
retraction (:mod:`defgoal_sys.tasks.hand_retraction`) share the diagram, the
demonstrator and the success metric; they differ in what is sampled, where the tissue
lies and what the contextual object is (kidney or hand). The tissue wrapping
(:mod:`defgoal_sys.tasks.wrapping`) has its own layout (a cylinder, two arms) and metric
(coverage).
"""

from __future__ import annotations

from defgoal_sys.scenario import Scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params
from defgoal_sys.tasks.wrapping import make_wrapping_layout, sample_wrapping_params

RETRACTION_TASKS = ("retraction", "hand_retraction")
SCENE_TASKS = RETRACTION_TASKS + ("wrapping",)


def _check(scenario: Scenario) -> str:
    if scenario.task not in SCENE_TASKS:
        raise ValueError(f"scenario.task: expected one of {SCENE_TASKS}, got {scenario.task!r}")
    return scenario.task


def sample_task_params(scenario: Scenario, seed: int):
    """The scene parameters of ``seed`` for the scenario's task."""
    task = _check(scenario)
    if task == "hand_retraction":
        return sample_hand_retraction_params(scenario, seed)
    if task == "wrapping":
        return sample_wrapping_params(scenario, seed)
    return sample_retraction_params(scenario, seed)


def make_task_layout(scenario: Scenario, params):
    """The poses and meshes of a sampled scene for the scenario's task."""
    task = _check(scenario)
    if task == "hand_retraction":
        return make_hand_retraction_layout(scenario, params)
    if task == "wrapping":
        return make_wrapping_layout(scenario, params)
    return make_retraction_layout(scenario, params)
