"""An end-pose stage beside DeformerNet: head for the tool tips that the goal shape implies.

On the wrapping task the learned loop leaves the tool tips about 24 mm (median, the worse
arm) from where the demonstrator's ended, at a pose where the measured goal distance no
longer falls, 4.5 mm from the shape. Sent on to the demonstrator's own final tool tips
from there, the same loop ends within 2 mm (docs/servo.md, "Wrapping: the end pose"). The
tool tips of a wrapped layer are readable off its shape: each tool holds the middle of
one far edge, so where that edge lies in the goal cloud says where the tool has to be.

:class:`EndPoseRegressor` is that reading, a ridge regression fitted on demonstrations
from descriptors of the goal cloud (its mean, extremes and 10th/90th percentiles, and the
same of the goal points within ``slice_half_width_m`` of each arm's grasp along world x,
the tube's axis) to the ``(A, 3)`` final tool tips, world metres. It sees the goal and
where the tools hold the layer, not the scene it came from, so another scene's goal sends
the tools elsewhere. :class:`EndPoseStage` runs the learned servo until every component of
its step is at most ``switch_step_m``, then commands each tool straight for its regressed
tip (the servo's step bound, keep-out and stopping rules still apply; the compass search,
where the scenario has it, follows).

``python -m defgoal_sys.control.end_pose --data DIR --out FILE.npz`` fits one on a
demonstration folder and reports its validation error beside two baselines fitted on the
same demos (the mean tool tips, and a ridge map from the grasps alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

LOGGER = logging.getLogger(__name__)
SHIPPED_DIR = Path(__file__).resolve().parents[2] / "models" / "checkpoints"
FORMAT = "defgoal_sys.end_pose_regressor/1"
TOOL_TIPS_KEY = "tool_tip_trajectories_W"
GRASPS_KEY = "grasp_points_W"
# Cloud descriptors: mean, min, max, 10th and 90th percentile (5 x 3 values), whole goal
# and per arm slice (the slice: mean, min, max).
_GLOBAL_STATS, _SLICE_STATS = 5, 3


class EndPoseError(ValueError):
    """A bad input, file or fit of the end-pose regressor."""


def end_pose_model_path(name: str | Path, checkpoints_dir: str | Path | None = None) -> Path:
    """``servo.end_pose_model``: an absolute path as given, else relative to the checkpoint
    folder in use (``checkpoints_dir``; default ``models/checkpoints``)."""
    path = Path(name)
    return path if path.is_absolute() else Path(checkpoints_dir or SHIPPED_DIR) / path


def load_end_pose_regressor(servo_config, checkpoints_dir: str | Path | None = None) -> EndPoseRegressor | None:
    """The regressor of ``servo_config`` (a :class:`~defgoal_sys.scenario.ServoConfig`):
    ``None`` while ``servo.end_pose`` is off, else the file ``servo.end_pose_model`` names
    (:func:`end_pose_model_path`, relative to ``checkpoints_dir``).

    Raises:
        EndPoseError: If the file is missing or not a regressor file (the message names it).
    """
    if not servo_config.end_pose:
        return None
    return EndPoseRegressor.load(end_pose_model_path(servo_config.end_pose_model, checkpoints_dir))


def _cloud(array: np.ndarray, name: str) -> np.ndarray:
    cloud = np.asarray(array, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or not len(cloud):
        raise EndPoseError(f"{name}: expected a non-empty (N, 3) cloud, got shape {cloud.shape}")
    if not np.isfinite(cloud).all():
        raise EndPoseError(f"{name}: expected finite values, got NaN or inf")
    return cloud


def end_pose_features(goal_W: np.ndarray, grasps_W: np.ndarray, slice_half_width_m: float = 0.01) -> np.ndarray:
    """Descriptors of a goal cloud for the regression.

    Args:
        goal_W: ``(K, 3)`` goal cloud, world frame, metres.
        grasps_W: ``(A, 3)`` the tools' grasp points (their tips at the start), metres.
        slice_half_width_m: Half width (m) along world x of each arm's slice of the goal.

    Returns:
        ``(15 + 9 A,)`` float64: the goal's mean, min, max, 10th and 90th percentiles, then
        per arm the mean, min and max of its slice (the whole goal where the slice is empty).

    Raises:
        EndPoseError: On a wrong shape, NaN/inf or an empty cloud.
    """
    goal = _cloud(goal_W, "goal_W")
    grasps = _cloud(grasps_W, "grasps_W")
    parts = [goal.mean(0), goal.min(0), goal.max(0), np.percentile(goal, 10, axis=0), np.percentile(goal, 90, axis=0)]
    for grasp in grasps:
        near = goal[np.abs(goal[:, 0] - grasp[0]) < slice_half_width_m]
        near = near if len(near) else goal
        parts += [near.mean(0), near.min(0), near.max(0)]
    return np.concatenate(parts)


@dataclasses.dataclass(frozen=True)
class EndPoseRegressor:
    """Ridge regression from :func:`end_pose_features` to the ``(A, 3)`` final tool tips (m).

    Attributes:
        feature_mean: ``(F,)`` training features' mean.
        feature_scale: ``(F,)`` their standard deviation (plus 1e-9).
        weights: ``(F + 1, 3 A)`` weights of the standardised features and a bias.
        num_arms: ``A``.
        slice_half_width_m: See :func:`end_pose_features`.
        ridge: The ridge penalty the weights were fitted with.
        train_seeds: ``(S,)`` the demos fitted on.
    """

    feature_mean: np.ndarray
    feature_scale: np.ndarray
    weights: np.ndarray
    num_arms: int
    slice_half_width_m: float = 0.01
    ridge: float = 1.0
    train_seeds: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        features = _GLOBAL_STATS * 3 + _SLICE_STATS * 3 * self.num_arms
        shapes = {"feature_mean": (features,), "feature_scale": (features,), "weights": (features + 1, 3 * self.num_arms)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape or not np.isfinite(value).all():
                raise EndPoseError(f"{name}: expected a finite array of shape {shape} for {self.num_arms} arm(s), "
                                   f"got shape {value.shape}")
        if not (np.asarray(self.feature_scale) > 0).all():
            raise EndPoseError("feature_scale: expected positive values")
        if not self.slice_half_width_m > 0:
            raise EndPoseError(f"slice_half_width_m: expected > 0, got {self.slice_half_width_m}")

    @classmethod
    def fit(cls, goals_W: Sequence[np.ndarray], grasps_W: np.ndarray, tips_W: np.ndarray, *, ridge: float = 1.0,
            slice_half_width_m: float = 0.01, seeds: Sequence[int] | None = None) -> EndPoseRegressor:
        """Fits on ``S`` demos: goal clouds ``(K_i, 3)``, grasps and final tips ``(S, A, 3)``, metres.

        Raises:
            EndPoseError: On fewer than 2 demos, mismatched shapes or a non-positive ridge.
        """
        grasps, tips = np.asarray(grasps_W, np.float64), np.asarray(tips_W, np.float64)
        if grasps.ndim != 3 or grasps.shape[2] != 3 or tips.shape != grasps.shape or len(goals_W) != len(grasps):
            raise EndPoseError(f"fit: expected S goal clouds and (S, A, 3) grasps and tips, got {len(goals_W)} "
                               f"clouds, grasps {grasps.shape}, tips {tips.shape}")
        if len(grasps) < 2:
            raise EndPoseError(f"fit: expected at least 2 demos, got {len(grasps)}")
        if not ridge > 0:
            raise EndPoseError(f"ridge: expected > 0, got {ridge}")
        x = np.stack([end_pose_features(goal, grasp, slice_half_width_m) for goal, grasp in zip(goals_W, grasps)])
        mean, scale, weights = _fit_ridge(x, tips.reshape(len(tips), -1), ridge)
        chosen = np.asarray(seeds if seeds is not None else np.arange(len(x)), np.int64)
        return cls(mean, scale, weights, grasps.shape[1], float(slice_half_width_m), float(ridge), chosen)

    def predict(self, goal_W: np.ndarray, grasps_W: np.ndarray) -> np.ndarray:
        """The ``(A, 3)`` tool tips (m, world) for a goal cloud and the tools' grasps.

        Raises:
            EndPoseError: On bad clouds or an arm count other than :attr:`num_arms`.
        """
        grasps = _cloud(grasps_W, "grasps_W")
        if len(grasps) != self.num_arms:
            raise EndPoseError(f"grasps_W: expected {self.num_arms} arm(s), got {len(grasps)}")
        x = (end_pose_features(goal_W, grasps, self.slice_half_width_m) - self.feature_mean) / self.feature_scale
        return (np.r_[x, 1.0] @ self.weights).reshape(self.num_arms, 3)

    def save(self, path: str | Path) -> Path:
        """Writes an ``.npz`` (no pickled objects)."""
        path = Path(path)
        meta = {"format": FORMAT, "num_arms": self.num_arms, "slice_half_width_m": self.slice_half_width_m,
                "ridge": self.ridge}
        with path.open("wb") as handle:
            np.savez(handle, meta=np.array(json.dumps(meta)), feature_mean=self.feature_mean,
                     feature_scale=self.feature_scale, weights=self.weights, train_seeds=self.train_seeds)
        return path

    @classmethod
    def load(cls, path: str | Path) -> EndPoseRegressor:
        """Reads a file :meth:`save` wrote.

        Raises:
            EndPoseError: If the file is missing, not such an ``.npz``, or inconsistent.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError, EOFError) as error:
            raise EndPoseError(f"{path}: not a readable end-pose regressor file ({error})") from error
        missing = {"meta", "feature_mean", "feature_scale", "weights", "train_seeds"} - set(arrays)
        if missing:
            raise EndPoseError(f"{path}: not an end-pose regressor file (missing {sorted(missing)})")
        try:
            meta = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as error:
            raise EndPoseError(f"{path}: unreadable meta ({error})") from error
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise EndPoseError(f"{path}: expected format {FORMAT!r}, got {meta.get('format') if isinstance(meta, dict) else meta!r}")
        try:
            return cls(arrays["feature_mean"], arrays["feature_scale"], arrays["weights"], int(meta["num_arms"]),
                       float(meta["slice_half_width_m"]), float(meta["ridge"]), arrays["train_seeds"])
        except EndPoseError as error:
            raise EndPoseError(f"{path}: {error}") from error


class EndPoseStage:
    """The learned servo, then straight for the regressed end pose.

    Args:
        servo: ``predict(current_W, goal_W, p_manip_W (A, 3)) -> (delta_p_W (A, 3) m, delta_R_W (A, 3, 3))``.
        regressor: The :class:`EndPoseRegressor`; its targets are computed at the first
            call from the goal and the tool tips then (the grasps).
        switch_step_m: Switch once every component of the servo's step is at most this (m).

    Attributes:
        targets_W: ``(A, 3)`` the regressed tool tips (m), after the first call.
        switched_at: The call (1-based) at which it switched, or None.
    """

    def __init__(self, servo, regressor: EndPoseRegressor, *, switch_step_m: float = 0.006) -> None:
        if not switch_step_m > 0:
            raise ValueError(f"switch_step_m: expected > 0, got {switch_step_m}")
        self._servo = servo
        self._regressor = regressor
        self._switch_step_m = float(switch_step_m)
        self.targets_W: np.ndarray | None = None
        self.switched_at: int | None = None
        self._calls = 0

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray,
                p_manip_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The servo's step, or (after the switch) each target less its tool tip, metres,
        with identity rotations."""
        self._calls += 1
        tips = np.asarray(p_manip_W, np.float64).reshape(-1, 3)
        if self.targets_W is None:
            self.targets_W = self._regressor.predict(goal_W, tips)
        if self.switched_at is None:
            delta_p, delta_R = self._servo.predict(current_W, goal_W, p_manip_W)
            if np.abs(delta_p).max() > self._switch_step_m:
                return delta_p, delta_R
            self.switched_at = self._calls
        return self.targets_W - tips, np.broadcast_to(np.eye(3), (len(tips), 3, 3)).copy()


def demo_arrays(data: Path, seeds: Sequence[int] | None = None) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, list[int]]:
    """Goal clouds, grasps and final tool tips of a demonstration folder's demos.

    Returns:
        ``(goals [(K, 3)], grasps (S, A, 3), tips (S, A, 3), seeds)``, metres.

    Raises:
        EndPoseError: If a demo lacks ``extras["grasp_points_W"]`` or
            ``extras["tool_tip_trajectories_W"]`` (several-arm demos carry both).
    """
    from defgoal_sys.data.dataset import DemoDataset

    dataset = DemoDataset(data)
    chosen = list(dataset.seeds if seeds is None else seeds)
    goals, grasps, tips = [], [], []
    for seed in chosen:
        record = dataset.get(seed)
        if GRASPS_KEY not in record.extras or TOOL_TIPS_KEY not in record.extras:
            raise EndPoseError(f"{data}: demo seed {seed} has no extras {GRASPS_KEY!r} and {TOOL_TIPS_KEY!r} "
                               "(demos of a several-arm task carry them)")
        goals.append(np.asarray(record.final_object_cloud, np.float64))
        grasps.append(np.asarray(record.extras[GRASPS_KEY], np.float64))
        tips.append(np.asarray(record.extras[TOOL_TIPS_KEY], np.float64)[:, -1])
    return goals, np.stack(grasps), np.stack(tips), chosen


def tip_errors_mm(predicted_W: np.ndarray, true_W: np.ndarray) -> dict[str, float]:
    """Median per arm and median/mean of the worse arm of ``(S, A, 3)`` tip errors, mm."""
    error = 1e3 * np.linalg.norm(np.asarray(predicted_W) - np.asarray(true_W), axis=2)
    row = {f"arm{arm}_median_mm": float(np.median(error[:, arm])) for arm in range(error.shape[1])}
    row.update(worse_arm_median_mm=float(np.median(error.max(axis=1))), worse_arm_mean_mm=float(error.max(axis=1).mean()))
    return row


def _fit_ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ridge regression on standardised features: ``x (S, F)``, ``y (S, D)`` ->
    ``(mean (F,), scale (F,), weights (F + 1, D))``, the last row the intercept (also
    penalised, as the shipped file was fitted)."""
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-9
    design = np.c_[(x - mean) / scale, np.ones(len(x))]
    weights = np.linalg.solve(design.T @ design + ridge * np.eye(design.shape[1]), design.T @ y)
    return mean, scale, weights


def _grasps_only(train_grasps: np.ndarray, train_tips: np.ndarray, grasps: np.ndarray, ridge: float) -> np.ndarray:
    """Baseline: a ridge map from the grasps alone (standardised) to the tips."""
    mean, scale, weights = _fit_ridge(train_grasps.reshape(len(train_grasps), -1),
                                      train_tips.reshape(len(train_tips), -1), ridge)
    return (np.c_[(grasps.reshape(len(grasps), -1) - mean) / scale, np.ones(len(grasps))] @ weights).reshape(grasps.shape)


def main(argv: Sequence[str] | None = None) -> int:
    """Fits a regressor on the first ``--train`` demos, validates on the rest; prints JSON."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.control.end_pose",
                                     description="Fit the end-pose regressor on demonstrations.")
    parser.add_argument("--data", type=Path, required=True, help="demonstration folder (several-arm task)")
    parser.add_argument("--out", type=Path, required=True, help="output .npz")
    parser.add_argument("--train", type=int, default=320, help="demos fitted on (the first, by seed); the rest validate")
    parser.add_argument("--ridge", type=float, default=1.0)
    parser.add_argument("--slice-half-width", type=float, default=0.01, help="m")
    args = parser.parse_args(None if argv is None else list(argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if not args.out.parent.is_dir():
            raise EndPoseError(f"--out: no such folder {args.out.parent}")
        goals, grasps, tips, seeds = demo_arrays(args.data)
        if not 2 <= args.train < len(seeds):
            raise EndPoseError(f"--train: expected 2 to {len(seeds) - 1} for {len(seeds)} demos, got {args.train}")
        n = args.train
        model = EndPoseRegressor.fit(goals[:n], grasps[:n], tips[:n], ridge=args.ridge,
                                     slice_half_width_m=args.slice_half_width, seeds=seeds[:n])
    except (ValueError, OSError) as error:  # EndPoseError, and the dataset's DatasetError
        LOGGER.error("error: %s", error)
        return 2
    predicted = np.stack([model.predict(goal, grasp) for goal, grasp in zip(goals[n:], grasps[n:])])
    report = {
        "data": str(args.data), "out": str(args.out), "train_demos": n, "validation_demos": len(seeds) - n,
        "validation_seeds": [int(s) for s in seeds[n:]], "ridge": args.ridge,
        "regressor": tip_errors_mm(predicted, tips[n:]),
        "mean_tips": tip_errors_mm(np.broadcast_to(tips[:n].mean(0), tips[n:].shape), tips[n:]),
        "grasps_only_ridge": tip_errors_mm(_grasps_only(grasps[:n], tips[:n], grasps[n:], args.ridge), tips[n:]),
    }
    model.save(args.out)
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({key: report[key] for key in ("out", "train_demos", "validation_demos", "regressor",
                                                    "mean_tips", "grasps_only_ridge")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
