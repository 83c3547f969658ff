"""Which checkpoint each service loads, and the hand task's shared servo/grasp models."""

import shutil
from pathlib import Path

import pytest

from defgoal_sys.nets.pipelines import CHECKPOINT_SUFFIXES, ModelLoadError, checkpoint_path, load_pipelines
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


def _tampered_v1(folder: Path) -> Path:
    """The shipped dense-predictor checkpoint with one weight changed and relabelled schema
    version 1 (no digest), which is how a tampered file would evade the digest check."""
    import torch

    payload = torch.load(folder / "retraction_dense_predictor.pt", map_location="cpu", weights_only=True)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = payload["state_dict"][name] + 0.5
    payload["schema_version"] = 1
    del payload["weights_sha256"]
    torch.save(payload, folder / "retraction_dense_predictor.pt")
    return folder / "retraction_dense_predictor.pt"


def test_unverifiable_checkpoint_is_refused_unless_allowed(
    folder: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = _tampered_v1(folder)
    with pytest.raises(ModelLoadError, match=r"grasp_point: invalid checkpoint .*cannot be verified"):
        load_pipelines("retraction", folder, services=("grasp_point",))
    with caplog.at_level("WARNING"):
        pipelines = load_pipelines("retraction", folder, services=("grasp_point",), allow_unverified=True)
    assert set(pipelines) == {"grasp_point"}
    assert f"{path}: schema version 1 checkpoint has no weights digest; loaded UNVERIFIED" in caplog.text


def test_cli_refuses_unverifiable_checkpoint_and_has_the_flag(folder: Path) -> None:
    import subprocess
    import sys

    from defgoal_sys.services.__main__ import build_parser

    _tampered_v1(folder)
    result = subprocess.run(
        [sys.executable, "-m", "defgoal_sys.services", "grasp_point", "--task", "retraction",
         "--checkpoint-dir", str(folder), "--listen", "tcp/127.0.0.1:0"],
        capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2],
    )
    assert result.returncode == 2, result.stderr
    assert "cannot be verified" in result.stderr and "--allow-unverified" in result.stderr
    assert "Traceback" not in result.stderr
    args = ["grasp_point", "--task", "retraction"]
    assert build_parser().parse_args(args).allow_unverified is False
    assert build_parser().parse_args([*args, "--allow-unverified"]).allow_unverified is True
