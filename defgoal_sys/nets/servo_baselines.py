"""Baselines a DeformerNet must beat, fitted on the same servo pairs.

* **Mean label**: every sample gets the training labels' mean translation (per arm), the
  best constant action; its validation RMSE is the labels' spread.
* **Centroid linear map**: per arm, a least-squares affine map from
  ``(goal centroid - current centroid, manipulation point - current centroid)`` (6
  numbers, metres) to the translation: 7 parameters per output component.
* **Identity rotation**: the rotation error of predicting no rotation.

Arrays are the world-frame dicts of :func:`defgoal_sys.data.servo_pairs.servo_training_arrays`
(translations in metres); errors are reported like the training loop's validation: the
RMSE over every translation component (mm) and the mean geodesic angle (rad).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_TRANSLATION,
)

MM_PER_M = 1000.0


def mean_action_m(train: Mapping[str, np.ndarray]) -> np.ndarray:
    """The training labels' mean translation, ``(A, 3)`` float64 metres, world frame."""
    return np.asarray(train[BATCH_TRANSLATION], np.float64).mean(axis=0)


def centroid_features(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """``(S, A, 7)`` features of the linear map: goal - current centroid, manipulation
    point - current centroid (metres) and a constant 1."""
    centre = np.asarray(data[BATCH_CURRENT], np.float64).mean(axis=1)  # (S, 3)
    goal = np.asarray(data[BATCH_GOAL], np.float64).mean(axis=1) - centre
    manip = np.asarray(data[BATCH_MANIPULATION_POINT], np.float64) - centre[:, None, :]  # (S, A, 3)
    count, arms = manip.shape[:2]
    return np.concatenate(
        [np.broadcast_to(goal[:, None, :], (count, arms, 3)), manip, np.ones((count, arms, 1))], axis=-1)


def fit_centroid_linear_map(train: Mapping[str, np.ndarray]) -> np.ndarray:
    """Least-squares ``(A, 7, 3)`` weights of the centroid linear map (metres to metres)."""
    features = centroid_features(train)
    labels = np.asarray(train[BATCH_TRANSLATION], np.float64)
    return np.stack([np.linalg.lstsq(features[:, arm], labels[:, arm], rcond=None)[0]
                     for arm in range(features.shape[1])])


def predict_centroid_linear_map(weights: np.ndarray, data: Mapping[str, np.ndarray]) -> np.ndarray:
    """``(S, A, 3)`` translations (metres) of the fitted map."""
    return np.einsum("sak,akc->sac", centroid_features(data), weights)


def _identity_angle_rad(rotation: np.ndarray) -> float:
    """Mean rotation angle (rad) of ``(S, A, 3, 3)`` matrices, i.e. the identity's error."""
    cosine = (np.trace(np.asarray(rotation, np.float64), axis1=-2, axis2=-1) - 1.0) / 2.0
    return float(np.arccos(np.clip(cosine, -1.0, 1.0)).mean())


def servo_baseline_errors(train: Mapping[str, np.ndarray], val: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Validation errors of the baselines fitted on ``train``.

    Returns:
        ``val_mean_label_rmse_mm``, ``val_linear_map_rmse_mm`` (per-component RMSE, mm) and
        ``val_identity_rotation_rad`` (mean angle, rad).
    """
    labels = np.asarray(val[BATCH_TRANSLATION], np.float64)
    mean = mean_action_m(train)
    linear = predict_centroid_linear_map(fit_centroid_linear_map(train), val)
    return {
        "val_mean_label_rmse_mm": float(np.sqrt(np.mean((labels - mean) ** 2)) * MM_PER_M),
        "val_linear_map_rmse_mm": float(np.sqrt(np.mean((labels - linear) ** 2)) * MM_PER_M),
        "val_identity_rotation_rad": _identity_angle_rad(val[BATCH_ROTATION]),
    }
