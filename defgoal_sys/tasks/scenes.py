"""Per-task scene sampling and layout, chosen by ``scenario.task``.

The kidney retraction (:mod:`defgoal_sys.tasks.retraction`) and the hand-conditioned
retraction (:mod:`defgoal_sys.tasks.hand_retraction`) share the diagram, the
demonstrator and the success metric; they differ in what is sampled, where the tissue
lies and what the contextual object is (kidney or hand). The tissue wrapping
(:mod:`defgoal_sys.tasks.wrapping`) has its own layout (a cylinder, two arms) and metric
(coverage). Every task of :data:`defgoal_sys.tasks.registry.TASK_NAMES` has an entry in
:data:`SCENE_RULES`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from defgoal_sys.scenario import Scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params
from defgoal_sys.tasks.registry import TASK_NAMES
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params
from defgoal_sys.tasks.wrapping import make_wrapping_layout, sample_wrapping_params


@dataclasses.dataclass(frozen=True)
class SceneRules:
    """How one task samples and lays out a scene.

    Attributes:
        sample_params: ``(scenario, seed) -> params``, the scene parameters of a seed.
        make_layout: ``(scenario, params) -> layout``, the poses (metres, world frame)
            and meshes of a sampled scene.
    """

    sample_params: Callable[[Scenario, int], Any]
    make_layout: Callable[[Scenario, Any], Any]


SCENE_RULES: dict[str, SceneRules] = {
    "retraction": SceneRules(sample_retraction_params, make_retraction_layout),
    "hand_retraction": SceneRules(sample_hand_retraction_params, make_hand_retraction_layout),
    "wrapping": SceneRules(sample_wrapping_params, make_wrapping_layout),
}


def _rules(scenario: Scenario) -> SceneRules:
    if scenario.task not in SCENE_RULES:
        raise ValueError(f"scenario.task: expected one of {TASK_NAMES}, got {scenario.task!r}")
    return SCENE_RULES[scenario.task]


def sample_task_params(scenario: Scenario, seed: int):
    """The scene parameters of ``seed`` for the scenario's task."""
    return _rules(scenario).sample_params(scenario, seed)


def make_task_layout(scenario: Scenario, params):
    """The poses and meshes of a sampled scene for the scenario's task."""
    return _rules(scenario).make_layout(scenario, params)
