"""``python -m defgoal_sys.sim``: ``--goal PATH``, ``--save-clouds DIR`` and ``final_to_goal_mean_nn_mm``.

Bad arguments are refused in-process before anything is simulated; two real coarse-mesh
retraction episodes (scripted, then learned towards the scripted episode's final cloud)
run once per module and are shared by the asserts.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.sim import CHECKPOINT_DIR, main, shipped_checkpoints_exist

REPO = Path(__file__).resolve().parents[1]
COARSE_CLI = ["--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6"]
CLOUDS = ("initial.npy", "context.npy", "final.npy")
# A goal away from any real shape: 200 points in a 3 cm blob 5 cm above the scene's origin.
SYNTHETIC_GOAL = (np.array([0.0, 0.0, 0.05]) + 0.03 * np.random.default_rng(0).standard_normal((200, 3))
                  ).astype(np.float32)

BAD_GOALS = [
    ("missing.npy", None, "expected an existing file, got none"),
    ("goal.txt", lambda p: np.savetxt(p, SYNTHETIC_GOAL), "expected a file ending in '.npy'"),
    ("text.npy", lambda p: p.write_text("0 0 0\n"), "not an .npy file"),
    ("objects.npy", lambda p: np.save(p, np.array([None, 1], dtype=object), allow_pickle=True),
     "not a readable .npy file"),
    ("float64.npy", lambda p: np.save(p, SYNTHETIC_GOAL.astype(np.float64)), "expected dtype float32, got float64"),
    ("ints.npy", lambda p: np.save(p, np.zeros((4, 3), np.int32)), "expected a float array"),
    ("flat.npy", lambda p: np.save(p, SYNTHETIC_GOAL[:, :2].copy()), "expected shape (N, 3), got (200, 2)"),
    ("empty.npy", lambda p: np.save(p, np.zeros((0, 3), np.float32)), "expected at least one point"),
    ("nan.npy", lambda p: np.save(p, np.array([[0, 0, 0], [np.nan, 0, 0]], np.float32)),
     "expected finite coordinates"),
    ("inf.npy", lambda p: np.save(p, np.array([[0, 0, np.inf]], np.float32)), "expected finite coordinates"),
    ("folder.npy", lambda p: p.mkdir(), "expected a regular file"),
]


def _mean_nn_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance (mm), brute force in float64."""
    distances = np.linalg.norm(a[:, None, :].astype(np.float64) - b[None, :, :], axis=2)
    return 1e3 * 0.5 * (distances.min(axis=1).mean() + distances.min(axis=0).mean())


@pytest.mark.parametrize(("name", "make", "message"), BAD_GOALS, ids=[case[0] for case in BAD_GOALS])
def test_bad_goal_file_exits_2_naming_it(tmp_path, capsys, name, make, message):
    path = tmp_path / name
    if make is not None:
        make(path)
    clouds = tmp_path / "clouds"
    # --policy zenoh: any later check would try the network; the goal file is refused first.
    assert main(["retraction", "--policy", "zenoh", "--goal", str(path), "--save-clouds", str(clouds),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--goal {path}: " in err and message in err, err
    assert not clouds.exists(), "nothing is created before the arguments are valid"


def test_bad_arguments_fail_without_traceback(tmp_path, capsys):
    regular = tmp_path / "clouds.txt"
    regular.write_text("not a folder")
    assert main(["retraction", "--policy", "scripted", "--save-clouds", str(regular), "--no-progress"]) == 2
    assert f"--save-clouds {regular}: expected a folder, got an existing file" in capsys.readouterr().err
    assert main(["wrapping", "--goal", "orcale", "--no-progress"]) == 2
    assert "--goal orcale: expected a file ending in '.npy'" in capsys.readouterr().err
    empty = tmp_path / "checkpoints"
    empty.mkdir()
    assert main(["wrapping", "--checkpoints", str(empty), "--no-progress"]) == 2  # the end-pose file is read there
    assert str(empty / "wrapping_end_pose.npz") in capsys.readouterr().err
    # The real command line: exit status 2, one message, no traceback.
    completed = subprocess.run([sys.executable, "-m", "defgoal_sys.sim", "retraction", "--goal",
                                str(tmp_path / "absent.npy"), "--no-progress"],
                               cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert completed.returncode == 2 and completed.stdout == ""
    assert f"--goal {tmp_path / 'absent.npy'}: expected an existing file" in completed.stderr
    assert "Traceback" not in completed.stderr


def _sim(*arguments: str) -> dict:
    """Runs ``python -m defgoal_sys.sim ARGUMENTS --json`` on the coarse mesh -> its JSON line."""
    command = [sys.executable, "-m", "defgoal_sys.sim", *arguments, "--json", "--no-progress", *COARSE_CLI]
    completed = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    """A scripted seed-7 retraction measured against :data:`SYNTHETIC_GOAL` -> ``(json, clouds dir, goal)``."""
    root = tmp_path_factory.mktemp("scripted")
    goal = root / "synthetic_goal.npy"
    np.save(goal, SYNTHETIC_GOAL)
    result = _sim("retraction", "--policy", "scripted", "--seed", "7", "--goal", str(goal),
                  "--save-clouds", str(root / "new" / "clouds"))
    return result, root / "new" / "clouds", goal


def test_scripted_episode_saves_its_clouds(scripted):
    result, clouds, _ = scripted
    assert result["policy"] == "scripted" and not result["diverged"], result["reason"]
    assert result["clouds_dir"] == str(clouds)
    for name in CLOUDS:
        cloud = np.load(clouds / name, allow_pickle=False)
        assert cloud.dtype == np.float32 and cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 0, name
        assert np.isfinite(cloud).all(), name
    initial, final = np.load(clouds / "initial.npy"), np.load(clouds / "final.npy")
    # Retraction lifts the tissue: its final cloud sits higher than the initial one.
    assert final[:, 2].mean() > initial[:, 2].mean() + 0.005


def test_scripted_episode_measures_a_goal_file(scripted):
    result, clouds, goal = scripted
    assert result["goal_source"] == "file" and result["goal_file"] == str(goal)
    np.testing.assert_array_equal(np.load(clouds / "goal.npy"), SYNTHETIC_GOAL)
    expected = _mean_nn_mm(np.load(clouds / "final.npy"), SYNTHETIC_GOAL)
    assert result["final_to_goal_mean_nn_mm"] == pytest.approx(expected, rel=1e-4)


@pytest.mark.skipif(not shipped_checkpoints_exist("retraction", CHECKPOINT_DIR),
                    reason="trained checkpoints are not in models/checkpoints")
def test_learned_episode_servos_to_a_goal_file(scripted, tmp_path):
    _, scripted_clouds, _ = scripted
    goal = scripted_clouds / "final.npy"
    result = _sim("retraction", "--policy", "learned", "--seed", "7", "--goal", str(goal),
                  "--save-clouds", str(tmp_path), "--set", "servo.max_steps=4", "--set", "servo.settle_time_s=0.1")
    assert result["policy"] == "learned" and not result["diverged"], result["reason"]
    assert result["goal_source"] == "file" and result["goal_file"] == str(goal)
    saved_goal = np.load(tmp_path / "goal.npy", allow_pickle=False)
    assert saved_goal.dtype == np.float32
    np.testing.assert_array_equal(saved_goal, np.load(goal))
    for name in CLOUDS:
        cloud = np.load(tmp_path / name, allow_pickle=False)
        assert cloud.dtype == np.float32 and cloud.shape[1:] == (3,) and len(cloud) > 0, name
    expected = _mean_nn_mm(np.load(tmp_path / "final.npy"), saved_goal)
    assert result["final_to_goal_mean_nn_mm"] == pytest.approx(expected, rel=1e-4)
    assert 0.0 < result["final_to_goal_mean_nn_mm"] < 100.0
