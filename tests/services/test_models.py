"""Which checkpoint each service loads, and the hand task's shared servo/grasp models."""

import shutil
from pathlib import Path

import pytest

from defgoal_sys.services.models import CHECKPOINT_SUFFIXES, ModelLoadError, checkpoint_path, load_pipelines
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist

SHIPPED = ("retraction_deformernet.pt", "retraction_dense_predictor.pt")


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    for name in SHIPPED:
        shutil.copy(CHECKPOINT_DIR / name, tmp_path / name)
    return tmp_path


def test_hand_task_shares_servo_and_grasp_but_needs_its_own_goal(folder: Path) -> None:
    assert checkpoint_path("hand_retraction", "action", folder) == folder / "retraction_deformernet.pt"
    assert checkpoint_path("hand_retraction", "grasp_point", folder) == folder / "retraction_dense_predictor.pt"
    assert checkpoint_path("hand_retraction", "goal", folder) == folder / "hand_retraction_defgoalnet.pt"
    assert not shipped_checkpoints_exist("hand_retraction", folder)
    with pytest.raises(ModelLoadError, match="hand_retraction/goal: expected a checkpoint at"):
        load_pipelines("hand_retraction", folder)
    pipelines = load_pipelines("hand_retraction", folder, services=("action", "grasp_point"))
    assert set(pipelines) == {"action", "grasp_point"}


def test_own_checkpoint_wins_and_other_tasks_never_fall_back(folder: Path) -> None:
    own = folder / f"hand_retraction_{CHECKPOINT_SUFFIXES['action']}.pt"
    shutil.copy(folder / "retraction_deformernet.pt", own)
    assert checkpoint_path("hand_retraction", "action", folder) == own
    assert checkpoint_path("wrapping", "action", folder) == folder / "wrapping_deformernet.pt"
    shutil.copy(CHECKPOINT_DIR / "retraction_defgoalnet.pt", folder / "hand_retraction_defgoalnet.pt")
    assert shipped_checkpoints_exist("hand_retraction", folder)
