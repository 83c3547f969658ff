"""The end-pose regressor and stage: a fit that recovers tool tips that are a function of
the goal shape, answers that move with the goal, the shipped wrapping file on real demo
goals, the ``.npz`` round trip and its refusals, the stage's switch, and the fit CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.control.end_pose import (
    EndPoseError,
    EndPoseRegressor,
    EndPoseStage,
    end_pose_features,
    end_pose_model_path,
    load_end_pose_regressor,
    main,
)
from defgoal_sys.data.record import DemoRecord
from defgoal_sys.scenario import load_scenario
from tests.train_eval_data import write_records

SHIPPED = end_pose_model_path("wrapping_end_pose.npz")
SERVO_SCENES = Path(__file__).resolve().parents[1] / "fixtures" / "servo_scenes" / "wrapping.npz"
FLAP_OFFSET = np.array([[0.0, 0.004, 0.006], [0.0, -0.004, 0.006]])  # tips above each slice's top (m)


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic two-arm scene: a goal cloud made of two strips, the grasps, and tips at
    each strip's highest point plus a fixed offset (a function of the goal shape)."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-0.02, 0.02, 3)
    grasps = centre + np.array([[0.015, -0.07, 0.0], [-0.015, 0.07, 0.0]])
    strips = []
    for grasp, sign in zip(grasps, (1.0, -1.0)):
        u = rng.uniform(0, 1, 150)
        height = rng.uniform(0.02, 0.05)
        strip = np.c_[grasp[0] + rng.uniform(-0.008, 0.008, 150), centre[1] + sign * 0.03 * (u - 0.5),
                      centre[2] + height * np.sin(np.pi * u)]
        strips.append(strip)
    goal = np.concatenate(strips)
    tips = np.array([strip.max(0) for strip in strips]) * [0, 0, 1] + np.array(
        [[g[0], centre[1], 0.0] for g in grasps]) + FLAP_OFFSET
    return goal, grasps, tips


def _fitted(count: int = 60) -> tuple[EndPoseRegressor, list]:
    scenes = [_scene(seed) for seed in range(count)]
    model = EndPoseRegressor.fit([s[0] for s in scenes], np.stack([s[1] for s in scenes]),
                                 np.stack([s[2] for s in scenes]), ridge=1e-3)
    return model, scenes


def test_fit_recovers_tips_that_follow_the_goal_shape_and_beats_the_mean() -> None:
    model, scenes = _fitted()
    unseen = [_scene(seed) for seed in range(100, 120)]
    errors = np.array([np.linalg.norm(model.predict(g, q) - t, axis=1) for g, q, t in unseen])
    mean_tips = np.mean([s[2] for s in scenes], axis=0)
    mean_errors = np.array([np.linalg.norm(mean_tips - t, axis=1) for _, _, t in unseen])
    assert np.median(errors) < 0.002 and np.median(errors) < 0.2 * np.median(mean_errors)


def test_answers_move_with_the_goal() -> None:
    model, _ = _fitted()
    goal, grasps, _ = _scene(200)
    base = model.predict(goal, grasps)
    for axis in range(3):
        shift = np.zeros(3)
        shift[axis] = 0.03
        moved = model.predict(goal + shift, grasps + shift) - base
        np.testing.assert_allclose(moved, np.broadcast_to(shift, moved.shape), atol=0.004)
    other_goal, _, _ = _scene(201)
    assert np.linalg.norm(model.predict(other_goal, grasps) - base, axis=1).min() > 0.002


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped wrapping_end_pose.npz")
def test_shipped_file_finds_the_demonstrated_tips_and_moves_with_the_goal() -> None:
    from defgoal_sys.scenario import load_scenario
    from defgoal_sys.tasks.scenes import make_task_layout, plan_demonstration, sample_task_params

    model = EndPoseRegressor.load(SHIPPED)
    assert model.num_arms == 2 and len(model.train_seeds) >= 100
    report = json.loads(SHIPPED.with_suffix(".json").read_text())
    # Reported beside the baselines fitted on the same demos (mm, the worse arm).
    assert report["regressor"]["worse_arm_median_mm"] < 0.5 * report["grasps_only_ridge"]["worse_arm_median_mm"]
    assert report["regressor"]["worse_arm_median_mm"] < 0.3 * report["mean_tips"]["worse_arm_median_mm"]
    # Demonstrated scenes of seeds no fit used: their wrapped shape gives the demonstrator's
    # final tool tips (its plan's last waypoints), within 6 mm; the flat layer given as the
    # goal sends the tools more than 15 mm elsewhere.
    scenes = np.load(SERVO_SCENES)
    scenario = load_scenario(task="wrapping")
    for index, seed in enumerate(scenes["seeds"]):
        layout = make_task_layout(scenario, sample_task_params(scenario, int(seed)))
        demonstrated = plan_demonstration(scenario, layout).waypoints_W[:, -1]
        wrapped = model.predict(scenes["final"][index], scenes["grasp"][index])
        flat = model.predict(scenes["initial"][index], scenes["grasp"][index])
        assert np.linalg.norm(wrapped - demonstrated, axis=1).max() < 0.006, (seed, wrapped, demonstrated)
        assert np.linalg.norm(flat - wrapped, axis=1).min() > 0.015, (seed, flat, wrapped)


def test_save_load_round_trip_and_refusals(tmp_path: Path) -> None:
    model, _ = _fitted(20)
    path = model.save(tmp_path / "end_pose.npz")
    loaded = EndPoseRegressor.load(path)
    goal, grasps, _ = _scene(5)
    np.testing.assert_array_equal(loaded.predict(goal, grasps), model.predict(goal, grasps))

    with pytest.raises(EndPoseError, match="not a readable end-pose regressor file"):
        EndPoseRegressor.load(tmp_path / "missing.npz")
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(EndPoseError, match="not a readable"):
        EndPoseRegressor.load(tmp_path / "text.npz")
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    with pytest.raises(EndPoseError, match="missing"):
        EndPoseRegressor.load(tmp_path / "other.npz")
    np.savez(tmp_path / "pickled.npz", meta=np.array([{"format": 1}], dtype=object), feature_mean=np.zeros(1),
             feature_scale=np.ones(1), weights=np.zeros(1), train_seeds=np.zeros(1))
    with pytest.raises(EndPoseError, match="not a readable"):
        EndPoseRegressor.load(tmp_path / "pickled.npz")
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    np.savez(tmp_path / "short.npz", **{**arrays, "weights": arrays["weights"][:-1]})
    with pytest.raises(EndPoseError, match="weights: expected a finite array of shape"):
        EndPoseRegressor.load(tmp_path / "short.npz")


def test_bad_inputs_are_refused() -> None:
    model, _ = _fitted(20)
    goal, grasps, _ = _scene(7)
    with pytest.raises(EndPoseError, match="goal_W: expected a non-empty"):
        model.predict(np.zeros((0, 3)), grasps)
    with pytest.raises(EndPoseError, match="finite"):
        model.predict(np.where(np.arange(len(goal))[:, None] == 3, np.nan, goal), grasps)
    with pytest.raises(EndPoseError, match="expected 2 arm"):
        model.predict(goal, grasps[:1])
    with pytest.raises(EndPoseError, match="at least 2 demos"):
        EndPoseRegressor.fit([goal], grasps[None], grasps[None])
    assert end_pose_features(goal, grasps).shape == (15 + 9 * 2,)


class _ShrinkingServo:
    """A servo whose step shrinks by half each call, from ``first`` (m, per arm)."""

    def __init__(self, first: np.ndarray) -> None:
        self.step = np.asarray(first, float)

    def predict(self, current_W, goal_W, p_manip_W):
        step, self.step = self.step, self.step / 2
        return step.copy(), np.broadcast_to(np.eye(3), (len(step), 3, 3)).copy()


def test_stage_passes_the_servo_on_then_heads_for_the_targets() -> None:
    model, _ = _fitted(20)
    goal, grasps, _ = _scene(9)
    stage = EndPoseStage(_ShrinkingServo(np.full((2, 3), 0.02)), model, switch_step_m=0.006)
    tips = grasps.copy()
    steps = []
    for _ in range(8):
        delta_p, delta_R = stage.predict(goal, goal, tips)
        assert delta_p.shape == (2, 3) and delta_R.shape == (2, 3, 3)
        steps.append(delta_p)
        tips = tips + delta_p
    np.testing.assert_allclose(stage.targets_W, model.predict(goal, grasps))
    # 20, 10 mm passed on; the 5 mm step switches (call 3); from then on it reaches the targets.
    np.testing.assert_allclose(steps[0], 0.02)
    np.testing.assert_allclose(steps[1], 0.01)
    assert stage.switched_at == 3
    np.testing.assert_allclose(tips, stage.targets_W, atol=1e-12)
    with pytest.raises(ValueError, match="switch_step_m"):
        EndPoseStage(_ShrinkingServo(np.zeros((2, 3))), model, switch_step_m=0.0)


def _record(seed: int) -> DemoRecord:
    goal, grasps, tips = _scene(seed)
    path = np.stack([np.linspace(g, t, 5) for g, t in zip(grasps, tips)]).astype(np.float32)
    cloud = goal.astype(np.float32)
    return DemoRecord(task="wrapping", seed=seed, initial_object_cloud=cloud, context_cloud=cloud[:40],
                      final_object_cloud=cloud, waypoint_clouds=(), success_percentage=99.0, success=True,
                      scene_params={}, extras={"grasp_points_W": grasps.astype(np.float32),
                                               "tool_tip_trajectories_W": path})


def test_fit_cli_reports_the_baselines_and_refuses_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    data = write_records(tmp_path / "demos", "wrapping", "train", [_record(seed) for seed in range(40)])
    out = tmp_path / "fit.npz"
    assert main(["--data", str(data), "--out", str(out), "--train", "30", "--ridge", "0.001"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["validation_demos"] == 10
    assert line["regressor"]["worse_arm_median_mm"] < 0.2 * line["mean_tips"]["worse_arm_median_mm"]
    assert json.loads(out.with_suffix(".json").read_text())["validation_seeds"] == list(range(30, 40))
    assert EndPoseRegressor.load(out).train_seeds.tolist() == list(range(30))

    assert main(["--data", str(data), "--out", str(out), "--train", "40"]) == 2
    assert main(["--data", str(data), "--out", str(tmp_path / "no_such_folder" / "fit.npz")]) == 2
    assert main(["--data", str(tmp_path / "no_such_data"), "--out", str(tmp_path / "x.npz")]) == 2
    bare = write_records(tmp_path / "bare", "wrapping", "train", [
        DemoRecord(**{**_record(seed).__dict__, "extras": {}}) for seed in range(3)])
    assert main(["--data", str(bare), "--out", str(tmp_path / "bare.npz"), "--train", "2"]) == 2
    assert not (tmp_path / "bare.npz").exists()


def test_the_regressor_file_is_read_from_the_checkpoint_folder_in_use(tmp_path: Path) -> None:
    """A relative ``servo.end_pose_model`` names a file in the checkpoint folder given
    (``--checkpoints``), not always the shipped one; an absolute one is read as given."""
    servo = load_scenario(task="wrapping").servo
    assert servo.end_pose and not Path(servo.end_pose_model).is_absolute()
    with pytest.raises(EndPoseError, match=str(tmp_path / servo.end_pose_model)):
        load_end_pose_regressor(servo, tmp_path)  # an empty folder: no fallback to the shipped file
    shipped = EndPoseRegressor.load(SHIPPED)
    (tmp_path / servo.end_pose_model).write_bytes(SHIPPED.read_bytes())
    loaded = load_end_pose_regressor(servo, tmp_path)
    np.testing.assert_array_equal(loaded.weights, shipped.weights)
    assert end_pose_model_path(SHIPPED, tmp_path) == SHIPPED
    off = load_scenario(task="wrapping", overrides={"servo.end_pose": False}).servo
    assert load_end_pose_regressor(off, tmp_path / "absent") is None
