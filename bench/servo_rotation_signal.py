"""How much of a servo's rotation labels any predictor can explain, beside the servo's own error.

    .venv/bin/python bench/servo_rotation_signal.py \\
        --checkpoint models/checkpoints/hand_retraction_deformernet.pt

The validation pairs are the checkpoint's: its ``.json`` names the records (``data_dir``,
``train_records``, ``val_records``) and the pair options; up to 256 validation pairs are
drawn as ``train servo`` draws them. One JSON line gives the mean rotation error (rad, the
angle of ``R_predicted^T R_label``) on those pairs of:

* ``identity``: no rotation;
* ``mean_label``: the training labels' mean rotation vector;
* ``centroid_linear_map``: per arm, a least-squares affine map from (goal centroid -
  current centroid, manipulation point - current centroid) to the rotation vector;
* ``true_translation_linear_map``: the same from the pair's *true* translation label (an
  upper bound on what the commanded motion explains);
* ``servo``: the checkpoint's network.

All angles are computed the same way (each float32 label projected to the nearest rotation
in float64), so they compare with each other, not to digits of ``train servo``'s log.
"""

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from defgoal_sys.constants import BATCH_ROTATION, BATCH_TRANSLATION
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.servo_pairs import servo_training_arrays
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.datasets import ServoDataset
from defgoal_sys.nets.servo_baselines import centroid_features
from defgoal_sys.train import servo_validation_pairs

LOGGER = logging.getLogger("bench.servo_rotation_signal")


def rotation_vectors(matrices: np.ndarray) -> np.ndarray:
    """``(S, A, 3)`` rotation vectors (rad) of ``(S, A, 3, 3)`` near-rotation matrices."""
    count, arms = matrices.shape[:2]
    flat = np.asarray(matrices, np.float64).reshape(-1, 3, 3)
    u, _, vt = np.linalg.svd(flat)
    nearest = u @ vt  # the closest orthonormal matrix (the labels are float32 products)
    return Rotation.from_matrix(nearest).as_rotvec().reshape(count, arms, 3)


def mean_angle_rad(predicted: np.ndarray, labels: np.ndarray) -> float:
    """Mean angle (rad) between ``(S, A, 3)`` predicted and true rotation vectors."""
    relative = Rotation.from_rotvec(predicted.reshape(-1, 3)).inv() * Rotation.from_rotvec(labels.reshape(-1, 3))
    return float(np.linalg.norm(relative.as_rotvec(), axis=1).mean())


def affine_fit_predict(train_features: np.ndarray, train_targets: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Per-arm least-squares affine map: ``(S, A, F)`` features (with a constant column) to
    ``(S, A, 3)`` targets, applied to ``features``."""
    return np.stack([features[:, arm] @ np.linalg.lstsq(train_features[:, arm], train_targets[:, arm], rcond=None)[0]
                     for arm in range(train_targets.shape[1])], axis=1)


def with_constant(values: np.ndarray) -> np.ndarray:
    """``(S, A, F)`` -> ``(S, A, F + 1)`` with a trailing column of ones."""
    return np.concatenate([values, np.ones(values.shape[:2] + (1,))], axis=-1)


def servo_rotation_vectors(checkpoint: Path, val: dict[str, np.ndarray], batch: int = 64) -> np.ndarray:
    """``(S, A, 3)`` rotation vectors the checkpoint's DeformerNet predicts on ``val``."""
    model, config, _ = load_checkpoint(checkpoint, "deformernet")
    data = ServoDataset.from_arrays(val, config, "val")
    outputs = []
    with torch.no_grad():
        for start in range(0, len(data), batch):
            part = slice(start, start + batch)
            outputs.append(model(data.current[part], data.goal[part], data.flags[part]).rotation.double().numpy())
    return rotation_vectors(np.concatenate(outputs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="DeformerNet checkpoint with its .json beside it")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    run = json.loads(args.checkpoint.with_suffix(".json").read_text())
    dataset = DemoDataset(run["data_dir"])
    pairs = {key: run[key] for key in ("num_points", "max_pairs_per_record", "identity_pairs", "both_directions")}
    pairs["pair_seed"] = run["pair_seed"]
    start = time.perf_counter()
    train = servo_training_arrays(dataset, run["train_records"], **pairs)
    val = servo_validation_pairs(servo_training_arrays(dataset, run["val_records"], **pairs), run["seed"])
    train_rotation, labels = rotation_vectors(train[BATCH_ROTATION]), rotation_vectors(val[BATCH_ROTATION])
    predictions = {
        "identity": np.zeros_like(labels),
        "mean_label": np.broadcast_to(train_rotation.mean(axis=0), labels.shape),
        "centroid_linear_map": affine_fit_predict(centroid_features(train), train_rotation, centroid_features(val)),
        "true_translation_linear_map": affine_fit_predict(
            with_constant(train[BATCH_TRANSLATION].astype(np.float64)), train_rotation,
            with_constant(val[BATCH_TRANSLATION].astype(np.float64))),
        "servo": servo_rotation_vectors(args.checkpoint, val),
    }
    errors = {name: mean_angle_rad(value, labels) for name, value in predictions.items()}
    print(json.dumps({
        "what": "servo_rotation_signal", "checkpoint": str(args.checkpoint), "val_pairs": int(len(labels)),
        "train_pairs": int(len(train_rotation)), "label_angle_rad": float(np.linalg.norm(labels, axis=-1).mean()),
        "rotation_error_rad": errors, "wall_time_s": time.perf_counter() - start,
    }))


if __name__ == "__main__":
    main()
