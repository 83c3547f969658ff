"""A constant-action servo: the closed-loop ablation that ignores what it sees.

:class:`ConstantActionPolicy` has the interface of
:class:`defgoal_sys.nets.deformernet.ServoPipeline`, ``predict(current_W, goal_W,
p_manip_W) -> (delta_p_W (A, 3) m, delta_R_W (A, 3, 3))``, but returns the same action
every step, whatever the clouds: the mean of the DeformerNet training labels. A servo
that does no better than this has learned nothing about the goal (the closed-loop
evaluation's ``constant_push`` variant).

The mean action is, per arm, the mean translation of the servo training pairs (world
frame, metres; :func:`defgoal_sys.data.servo_pairs.servo_training_arrays`) and the
chordal mean of their rotations (the element-wise mean of the matrices projected onto
SO(3)). It is read from a DeformerNet checkpoint whose training stored it
(``extra[LABEL_MEAN_TRANSLATION_KEY]`` ``(A, 3)`` metres, optionally
``extra[LABEL_MEAN_ROTATION_KEY]`` ``(A, 3, 3)``; no rotation stored: the identity), else
computed from a servo dataset with the checkpoint's training records and pair draw
(``extra["identity"]``) where that dataset holds them, else all its records.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from defgoal_sys.constants import BATCH_ROTATION, BATCH_TRANSLATION
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.servo_pairs import _project_to_rotation, servo_training_arrays
from defgoal_sys.nets.errors import NetInputError

_LOG = logging.getLogger(__name__)

LABEL_MEAN_TRANSLATION_KEY = "label_mean_translation_m"
LABEL_MEAN_ROTATION_KEY = "label_mean_rotation"


class ConstantActionPolicy:
    """Returns one fixed ``(delta_p_W, delta_R_W)`` for every input.

    Args:
        delta_p_W: ``(A, 3)`` translation per arm, metres, world frame.
        delta_R_W: ``(A, 3, 3)`` rotation per arm (default: identity), projected onto SO(3).
        source: Where the action came from (reported by the evaluation).

    Raises:
        NetInputError: On other shapes or non-finite values.
    """

    def __init__(self, delta_p_W: np.ndarray, delta_R_W: np.ndarray | None = None, *, source: str = "given") -> None:
        translation = np.asarray(delta_p_W, dtype=np.float64)
        if translation.ndim != 2 or translation.shape[1] != 3 or not len(translation):
            raise NetInputError(f"delta_p_W: expected an (A, 3) array with A >= 1, got shape {translation.shape}")
        rotation = np.broadcast_to(np.eye(3), (len(translation), 3, 3)) if delta_R_W is None else \
            np.asarray(delta_R_W, dtype=np.float64)
        if rotation.shape != (len(translation), 3, 3):
            raise NetInputError(f"delta_R_W: expected shape {(len(translation), 3, 3)}, got {rotation.shape}")
        if not (np.isfinite(translation).all() and np.isfinite(rotation).all()):
            raise NetInputError("delta_p_W/delta_R_W: expected finite values")
        self.delta_p_W = translation.copy()
        self.delta_R_W = _project_to_rotation(rotation)
        self.source = source

    @property
    def num_arms(self) -> int:
        """Arms ``A`` (checked against the task by the policy builder)."""
        return len(self.delta_p_W)

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray,
                p_manip_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The constant action; the clouds and manipulation points are ignored.

        Returns:
            Copies of ``delta_p_W (A, 3)`` float64 metres and ``delta_R_W (A, 3, 3)`` float64.
        """
        return self.delta_p_W.copy(), self.delta_R_W.copy()

    def digest(self) -> str:
        """SHA-256 of the action (stands in for weights digests in evaluation rows)."""
        return hashlib.sha256(self.delta_p_W.tobytes() + self.delta_R_W.tobytes()).hexdigest()

    @classmethod
    def from_servo_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "servo arrays") -> ConstantActionPolicy:
        """The labels' mean action of servo training arrays.

        Args:
            arrays: ``BATCH_TRANSLATION`` ``(S, A, 3)`` metres and ``BATCH_ROTATION``
                ``(S, A, 3, 3)`` (the keys of :func:`servo_training_arrays`).
        """
        translation = np.asarray(arrays[BATCH_TRANSLATION], dtype=np.float64)
        rotation = np.asarray(arrays[BATCH_ROTATION], dtype=np.float64)
        if translation.ndim != 3 or not len(translation):
            raise NetInputError(f"{BATCH_TRANSLATION}: expected (S >= 1, A, 3) labels, got {translation.shape}")
        return cls(translation.mean(axis=0), rotation.mean(axis=0), source=source)

    @classmethod
    def from_checkpoint_extra(cls, extra: Mapping[str, Any], *, source: str = "checkpoint") -> ConstantActionPolicy | None:
        """The mean action a DeformerNet training stored in its checkpoint, or None."""
        if LABEL_MEAN_TRANSLATION_KEY not in extra:
            return None
        rotation = extra.get(LABEL_MEAN_ROTATION_KEY)
        return cls(np.asarray(extra[LABEL_MEAN_TRANSLATION_KEY]),
                   None if rotation is None else np.asarray(rotation), source=source)

    @classmethod
    def from_servo_data(cls, dataset: DemoDataset, identity: Mapping[str, Any] | None = None) -> ConstantActionPolicy:
        """The labels' mean action of a servo dataset's training pairs.

        Args:
            dataset: Servo records (e.g. ``data/retraction_servo_train``).
            identity: A DeformerNet checkpoint's ``extra["identity"]``: its
                ``train_records``, ``max_pairs_per_record`` and ``pair_seed`` pick the same
                pairs the model was trained on (records missing from ``dataset``: all of
                its records are used instead, with a warning).

        Raises:
            ServoPairsError: If the records yield no training pair.
        """
        identity = identity or {}
        seeds = identity.get("train_records")
        if not isinstance(seeds, list) or not seeds or any(seed not in dataset for seed in seeds):
            if seeds:
                _LOG.warning("%s lacks the servo checkpoint's training records: the mean action is taken over "
                             "all %d of its records", dataset.path, len(dataset.seeds))
            seeds = None
        # The labels do not depend on the clouds' size: one point per cloud keeps this fast.
        arrays = servo_training_arrays(dataset, seeds, num_points=1,
                                       max_pairs_per_record=identity.get("max_pairs_per_record"),
                                       pair_seed=int(identity.get("pair_seed", 0)))
        records = len(dataset.seeds) if seeds is None else len(seeds)
        return cls.from_servo_arrays(arrays, source=f"{dataset.path} ({records} records, "
                                                    f"{len(arrays[BATCH_TRANSLATION])} pairs)")
