"""The shipped DeformerNets answer the goal they are given.

A network that collapsed to one action (as the first shipped ones did: the same
translation, to 0.01 mm, for every scene and goal) fails every test here. The scenes are
demonstrated ones (``tests/fixtures/servo_scenes``, made by ``make_servo_scenes.py``
beside them): current = the demo's initial cloud, goal = its final cloud, manipulation
point = its grasp point(s). Actions are the network's raw translation (before the servo's
per-step bound), mm.
"""

from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.nets.deformernet import ServoPipeline

CHECKPOINTS = Path(__file__).resolve().parents[2] / "models" / "checkpoints"
SCENES = Path(__file__).resolve().parents[1] / "fixtures" / "servo_scenes"
TASKS = ("retraction", "hand_retraction", "wrapping")
# Length (m) the goal is moved by, per axis.
GOAL_SHIFT_M = 0.03


@pytest.fixture(scope="module", params=TASKS)
def servo(request):
    """(task, pipeline, scenes dict) of one task's shipped DeformerNet."""
    task = request.param
    pipeline = ServoPipeline.from_checkpoint(CHECKPOINTS / f"{task}_deformernet.pt")
    with np.load(SCENES / f"{task}.npz") as data:
        scenes = {key: data[key] for key in data.files}
    return task, pipeline, scenes


def _action_mm(pipeline: ServoPipeline, current: np.ndarray, goal: np.ndarray, grasp: np.ndarray) -> np.ndarray:
    """``(A, 3)`` translation (mm) for one sample."""
    delta_p, _ = pipeline.predict(current, np.ascontiguousarray(goal, np.float32), grasp.astype(np.float64))
    return delta_p * 1000.0


def test_goal_equal_to_current_asks_for_little_motion(servo):
    task, pipeline, scenes = servo
    for current, goal, grasp in zip(scenes["initial"], scenes["final"], scenes["grasp"]):
        still = np.linalg.norm(_action_mm(pipeline, current, current, grasp), axis=-1).mean()
        real = np.linalg.norm(_action_mm(pipeline, current, goal, grasp), axis=-1).mean()
        assert still < 0.3 * real, (task, still, real)


@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_translated_goal_moves_the_action_along_the_translation(servo, axis):
    task, pipeline, scenes = servo
    shift = np.zeros(3, np.float32)
    shift[axis] = GOAL_SHIFT_M
    for current, goal, grasp in zip(scenes["initial"], scenes["final"], scenes["grasp"]):
        base = _action_mm(pipeline, current, goal, grasp)
        moved = _action_mm(pipeline, current, goal + shift, grasp)
        change = (moved - base).mean(axis=0)  # mean over arms, mm
        along = float(change[axis])
        # At least a quarter of the 30 mm shift, and mostly along it.
        assert along > 0.25 * GOAL_SHIFT_M * 1000.0, (task, axis, change)
        assert along > 0.5 * np.linalg.norm(change), (task, axis, change)


def test_other_scenes_goals_give_other_actions(servo):
    task, pipeline, scenes = servo
    current, grasp = scenes["initial"][0], scenes["grasp"][0]
    actions = [_action_mm(pipeline, current, goal, grasp) for goal in scenes["final"]]
    for other in actions[1:]:
        assert np.linalg.norm(other - actions[0], axis=-1).mean() > 3.0, (task, actions)
