"""Training loops for DefGoalNet, DeformerNet and the dense predictor.

All three share one loop (:func:`run_training`): minibatches drawn from in-memory arrays
with a private ``torch.Generator`` (seeded, saved in checkpoints), Adam, optional gradient
clipping, tqdm progress, ``logging`` summaries every ``log_every`` steps, periodic
validation, and checkpoints that hold the optimizer and generator state, so that a run
resumed from step ``s`` continues exactly as the uninterrupted run would (bit-identical on
the same machine and thread count).

Training data are dicts of arrays keyed by the :mod:`defgoal_sys.constants` batch keys,
world frame, metres, already downsampled (FPS) to the network's ``num_points``; they are
validated and normalised once, before training, by the sample classes of
:mod:`defgoal_sys.nets.datasets` (which says which keys and shapes each network takes).

The history returned is a list of dicts, one per logging step: ``step``, the window means
of the loss parts (prefixed ``train_``) and, where validation ran, ``val_*`` metrics.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.nets.checkpoint import load_checkpoint, save_checkpoint
from defgoal_sys.nets.config import check_int
from defgoal_sys.nets.datasets import GoalDataset, GraspDataset, ServoDataset, sample_indices
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets.deformernet import (
    DeformerNet,
    DeformerNetConfig,
    calibrate_rotation_weight,
    deformernet_loss,
    geodesic_angle,
)
from defgoal_sys.nets.dense_predictor import (
    GRASP_MODES,
    DensePredictor,
    DensePredictorConfig,
    arm_probabilities,
    dense_predictor_loss,
    select_grasp_points,
)
from defgoal_sys.nets.errors import ConfigError
from defgoal_sys.nets.pointconv import reference_inference
from defgoal_sys.ops.chamfer import chamfer_distance
from defgoal_sys.ops.earth_movers_distance import earth_movers_distance

_LOG = logging.getLogger(__name__)

History = list[dict[str, float]]
# Offset between the init seed (config.seed) and the default batch-order seed.
DATA_SEED_OFFSET = 1_000_003
# The cosine schedule ends at this share of the initial learning rate.
COSINE_FINAL_FRACTION = 0.01
# Training samples the DeformerNet head-input statistics are measured on.
HEAD_STATISTICS_SAMPLES = 512


@dataclasses.dataclass
class TrainingSpec:
    """What :func:`run_training` needs besides the model.

    Attributes:
        kind: Checkpoint kind of the model.
        num_samples: Training-set size ``S``.
        batch_size: Samples per step.
        learning_rate: Adam learning rate.
        weight_decay: Adam weight decay.
        grad_clip_norm: Max gradient norm or ``None``.
        step_loss: ``(model, index (K,)) -> (loss, parts)`` for one minibatch.
        validate: ``model -> metrics`` (called in eval mode, no grad) or ``None``.
        extra: Extra plain data saved in every checkpoint (e.g. the rotation weight).
        lr_schedule: ``"constant"``, or ``"cosine"``: the learning rate decays from
            ``learning_rate`` to 1 % of it over the run's ``steps`` (half a cosine).
    """

    kind: str
    num_samples: int
    batch_size: int
    learning_rate: float
    weight_decay: float
    grad_clip_norm: float | None
    step_loss: Callable[[nn.Module, torch.Tensor], tuple[torch.Tensor, dict[str, float]]]
    validate: Callable[[nn.Module], dict[str, float]] | None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    lr_schedule: str = "constant"

    def learning_rate_at(self, step: int, steps: int) -> float:
        """The learning rate of step ``step`` (0-based) of a run of ``steps`` steps."""
        if self.lr_schedule == "constant" or steps <= 1:
            return self.learning_rate
        progress = min(step / (steps - 1), 1.0)
        final = COSINE_FINAL_FRACTION * self.learning_rate
        return final + 0.5 * (self.learning_rate - final) * (1.0 + math.cos(math.pi * progress))


@dataclasses.dataclass
class LoopOptions:
    """Schedule options of :func:`run_training`.

    Attributes:
        steps: Total optimisation steps (a resumed run continues up to this count).
        log_every: Steps between history entries / log lines.
        val_every: Steps between validations (``None``: at every log step).
        data_seed: Seed of the minibatch generator.
        resume_from: Checkpoint written by an earlier run of the same config, or ``None``.
        checkpoint_path: Where to write checkpoints, or ``None``.
        checkpoint_every: Steps between checkpoints (``None``: only at the end).
        progress: Whether to show a tqdm bar.
    """

    steps: int
    log_every: int = 50
    val_every: int | None = None
    data_seed: int = 0
    resume_from: str | os.PathLike[str] | None = None
    checkpoint_path: str | os.PathLike[str] | None = None
    checkpoint_every: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        check_int(self.steps, "steps", minimum=0)
        check_int(self.log_every, "log_every", minimum=1)
        if self.val_every is not None:
            check_int(self.val_every, "val_every", minimum=1)
        check_int(self.data_seed, "data_seed", minimum=0)
        if self.checkpoint_every is not None:
            check_int(self.checkpoint_every, "checkpoint_every", minimum=1)


@dataclasses.dataclass
class _LoopState:
    model: nn.Module
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    step: int
    history: History


def _initial_state(model: nn.Module, spec: TrainingSpec, options: LoopOptions) -> _LoopState:
    """Fresh optimizer and generator, or the state restored from ``resume_from``."""
    # fused=True: one kernel per parameter for the whole Adam update (about 3x faster than
    # the default per-op loop on the CPU); the same update rule.
    optimizer = torch.optim.Adam(
        model.parameters(), lr=spec.learning_rate, weight_decay=spec.weight_decay, fused=True
    )
    generator = torch.Generator().manual_seed(options.data_seed)
    if options.resume_from is None:
        return _LoopState(model, optimizer, generator, 0, [])
    loaded, config, extra = load_checkpoint(options.resume_from, spec.kind)
    if config != model.config:
        raise ConfigError(
            f"resume_from: expected a checkpoint of the same config, got {config} "
            f"(training config {model.config})"
        )
    missing = [key for key in ("optimizer", "generator_state", "step", "history") if key not in extra]
    if missing:
        raise ConfigError(f"resume_from: expected a training checkpoint with {missing} in extra, got none")
    model.load_state_dict(loaded.state_dict())
    optimizer.load_state_dict(extra["optimizer"])
    generator.set_state(extra["generator_state"])
    _LOG.info("resumed %s training at step %d from %s", spec.kind, extra["step"], options.resume_from)
    return _LoopState(model, optimizer, generator, int(extra["step"]), list(extra["history"]))


def _save(state: _LoopState, spec: TrainingSpec, path: str | os.PathLike[str]) -> None:
    extra = dict(spec.extra)
    extra.update(
        optimizer=state.optimizer.state_dict(),
        generator_state=state.generator.get_state(),
        step=state.step,
        history=state.history,
    )
    save_checkpoint(path, state.model, state.model.config, extra=extra)


def _train_step(state: _LoopState, spec: TrainingSpec, steps: int) -> dict[str, float]:
    state.model.train()
    for group in state.optimizer.param_groups:
        group["lr"] = spec.learning_rate_at(state.step, steps)
    index = sample_indices(spec.num_samples, spec.batch_size, state.generator)
    state.optimizer.zero_grad(set_to_none=True)
    loss, parts = spec.step_loss(state.model, index)
    if not math.isfinite(parts["loss"]):
        raise FloatingPointError(f"training loss became {parts['loss']} at step {state.step + 1}")
    loss.backward()
    if spec.grad_clip_norm is not None:
        nn.utils.clip_grad_norm_(state.model.parameters(), spec.grad_clip_norm)
    state.optimizer.step()
    state.step += 1
    return parts


def run_training(model: nn.Module, spec: TrainingSpec, options: LoopOptions) -> tuple[nn.Module, History]:
    """The shared training loop (see the module docstring).

    Args:
        model: Freshly built network (its config holds the init seed).
        spec: Loss, data size and optimiser settings.
        options: Schedule, seeds, checkpointing and resumption.

    Returns:
        ``(model, history)``; the model is left in eval mode.

    Raises:
        ConfigError: If ``resume_from`` holds another config or no training state.
        CheckpointError: If ``resume_from`` is not a valid checkpoint.
        FloatingPointError: If the loss becomes NaN or infinite.
    """
    state = _initial_state(model, spec, options)
    val_every = options.val_every or options.log_every
    window: list[dict[str, float]] = []
    bar = tqdm(
        total=options.steps,
        initial=min(state.step, options.steps),
        disable=not options.progress,
        desc=spec.kind,
    )
    try:
        while state.step < options.steps:
            window.append(_train_step(state, spec, options.steps))
            bar.update(1)
            entry: dict[str, float] = {}
            if state.step % options.log_every == 0 or state.step == options.steps:
                entry = {"step": state.step}
                entry.update({f"train_{k}": float(np.mean([p[k] for p in window])) for k in window[0]})
                window = []
            if spec.validate is not None and (state.step % val_every == 0 or state.step == options.steps):
                model.eval()
                # The reference (batched) path, like training: validation numbers do not
                # depend on the per-sample inference fast path.
                with torch.no_grad(), reference_inference(model):
                    entry.update({"step": state.step, **spec.validate(model)})
            if entry:
                state.history.append(entry)
                bar.set_postfix({k: f"{v:.4g}" for k, v in entry.items() if k != "step"})
                _LOG.info("%s step %d: %s", spec.kind, state.step, {k: round(v, 6) for k, v in entry.items()})
            if (
                options.checkpoint_path is not None
                and options.checkpoint_every
                and state.step % options.checkpoint_every == 0
            ):
                _save(state, spec, options.checkpoint_path)
    finally:
        bar.close()
    if options.checkpoint_path is not None:
        _save(state, spec, options.checkpoint_path)
    model.eval()
    return model, state.history


def goal_metrics(predicted_world: torch.Tensor, goal_world: torch.Tensor) -> dict[str, float]:
    """Chamfer metrics of world-frame goal predictions.

    Args:
        predicted_world: ``(S, N, 3)`` predictions, metres.
        goal_world: ``(S, N, 3)`` ground truth, metres.

    Returns:
        Means over the samples of ``chamfer_m2`` (the paper's Chamfer, m^2), ``mean_nn_mm``
        (mean nearest-neighbour distance, mm), ``emd_mm`` (exact earth mover's distance:
        mean matched distance of the optimal one-to-one assignment, mm) and
        ``nn_plus_emd_mm`` (``mean_nn_mm + emd_mm``: one score for both the Chamfer and
        the EMD metrics of the evaluation, mm).
    """
    predicted, goal = predicted_world.detach().float(), goal_world.detach().float()
    distance = chamfer_distance(predicted, goal)
    mean_nn_mm = float(distance.mean_nn_m.mean()) * 1000.0
    emd_mm = float(earth_movers_distance(predicted, goal).mean()) * 1000.0
    return {
        "chamfer_m2": float(distance.sum_sq_m2.mean()),
        "mean_nn_mm": mean_nn_mm,
        "emd_mm": emd_mm,
        "nn_plus_emd_mm": mean_nn_mm + emd_mm,
    }


def predict_goal_dataset(model: DefGoalNet, data: GoalDataset, batch_size: int = 16) -> torch.Tensor:
    """World-frame predictions for every sample of a :class:`GoalDataset`.

    Returns:
        ``(S, N, 3)`` float32 goal clouds, metres.
    """
    pieces = []
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            index = torch.arange(start, min(start + batch_size, len(data)))
            predicted = model(data.current[index], data.context[index])
            pieces.append(data.normalizer.select(index).denormalize(predicted))
    return torch.cat(pieces)


def train_defgoalnet(
    train_batch_source: Mapping[str, Any],
    config: DefGoalNetConfig,
    *,
    steps: int,
    val_data: Mapping[str, Any] | None = None,
    log_every: int = 50,
    val_every: int | None = None,
    data_seed: int | None = None,
    resume_from: str | os.PathLike[str] | None = None,
    checkpoint_path: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    progress: bool = True,
) -> tuple[DefGoalNet, History]:
    """Trains DefGoalNet on in-memory demonstrations.

    Args:
        train_batch_source: ``BATCH_CURRENT``/``BATCH_CONTEXT``/``BATCH_GOAL`` ->
            ``(S, N, 3)`` world-frame arrays (metres, ``N = config.num_points``).
        config: Network and optimiser configuration (``config.seed`` seeds the init).
        steps: Total optimisation steps.
        val_data: Same layout, validated every ``val_every`` steps, world frame:
            ``val_chamfer_m2`` (m^2), ``val_mean_nn_mm``, ``val_emd_mm`` and
            ``val_nn_plus_emd_mm`` (mm; see :func:`goal_metrics`).
        log_every: Steps per history entry.
        val_every: Steps per validation (default ``log_every``).
        data_seed: Minibatch-order seed (default ``config.seed + DATA_SEED_OFFSET``).
        resume_from: Checkpoint of an earlier run with the same config.
        checkpoint_path: Where to save checkpoints (always at the end when given).
        checkpoint_every: Steps between intermediate checkpoints.
        progress: Show a tqdm bar.

    Returns:
        ``(model, history)``, model in eval mode.

    Raises:
        NetInputError: On malformed data.
        ConfigError: On invalid options or a mismatching resume checkpoint.
    """
    if not isinstance(config, DefGoalNetConfig):
        raise ConfigError(f"config: expected DefGoalNetConfig, got {type(config).__name__}")
    train = GoalDataset.from_arrays(train_batch_source, config.num_points, "train_batch_source")
    val = None if val_data is None else GoalDataset.from_arrays(val_data, config.num_points, "val_data")

    def step_loss(model: nn.Module, index: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        batch = train.batch(index)
        predicted = model(batch[BATCH_CURRENT], batch[BATCH_CONTEXT])
        return defgoalnet_loss(predicted, batch[BATCH_GOAL], config.emd_weight)

    def validate(model: nn.Module) -> dict[str, float]:
        metrics = goal_metrics(predict_goal_dataset(model, val), val.goal_world)
        return {f"val_{k}": v for k, v in metrics.items()}

    spec = TrainingSpec(
        kind="defgoalnet",
        num_samples=len(train),
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        weight_decay=config.weight_decay,
        grad_clip_norm=config.grad_clip_norm,
        step_loss=step_loss,
        validate=None if val is None else validate,
        extra={"normalization": "current_mean_isotropic_std"},
        lr_schedule=config.lr_schedule,
    )
    options = _options(
        config.seed,
        steps,
        log_every,
        val_every,
        data_seed,
        resume_from,
        checkpoint_path,
        checkpoint_every,
        progress,
    )
    model = DefGoalNet(config)
    if config.standardize_features and resume_from is None:
        chosen = _statistics_samples(len(train), config.seed)
        with reference_inference(model):
            model.fit_feature_statistics(train.current[chosen], train.context[chosen])
    return run_training(model, spec, options)


def _statistics_samples(num_samples: int, seed: int) -> torch.Tensor:
    """Up to ``HEAD_STATISTICS_SAMPLES`` training-sample indices, drawn from ``seed``, on which
    input standardisation statistics are measured before training."""
    chosen = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed))
    return chosen[:HEAD_STATISTICS_SAMPLES]


def _options(
    seed: int,
    steps: int,
    log_every: int,
    val_every: int | None,
    data_seed: int | None,
    resume_from: Any,
    checkpoint_path: Any,
    checkpoint_every: int | None,
    progress: bool,
) -> LoopOptions:
    return LoopOptions(
        steps=steps,
        log_every=log_every,
        val_every=val_every,
        data_seed=seed + DATA_SEED_OFFSET if data_seed is None else data_seed,
        resume_from=resume_from,
        checkpoint_path=checkpoint_path,
        checkpoint_every=checkpoint_every,
        progress=progress,
    )


def train_deformernet(
    train_batch_source: Mapping[str, Any],
    config: DeformerNetConfig,
    *,
    steps: int,
    val_data: Mapping[str, Any] | None = None,
    log_every: int = 50,
    val_every: int | None = None,
    data_seed: int | None = None,
    resume_from: str | os.PathLike[str] | None = None,
    checkpoint_path: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    progress: bool = True,
    extra: Mapping[str, Any] | None = None,
) -> tuple[DeformerNet, History]:
    """Trains DeformerNet (arguments as :func:`train_defgoalnet`; data layout in the module
    docstring). The rotation weight is ``config.rotation_weight`` or, when ``None``,
    calibrated on the training labels (:func:`calibrate_rotation_weight`) and stored in the
    checkpoint's ``extra["rotation_weight"]``. Validation reports ``val_position_rmse_mm``
    and ``val_rotation_error_rad``. ``extra``: more plain data for every checkpoint's
    ``extra`` (e.g. ``label_mean_translation_m``).
    """
    if not isinstance(config, DeformerNetConfig):
        raise ConfigError(f"config: expected DeformerNetConfig, got {type(config).__name__}")
    train = ServoDataset.from_arrays(train_batch_source, config, "train_batch_source")
    val = None if val_data is None else ServoDataset.from_arrays(val_data, config, "val_data")
    weight = config.rotation_weight
    if weight is None:
        weight = calibrate_rotation_weight(train.translation_mm, train.rotation)
    _LOG.info("DeformerNet rotation weight %.4g mm^2/rad", weight)

    def step_loss(model: nn.Module, index: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        output = model(train.current[index], train.goal[index], train.flags[index])
        return deformernet_loss(output, train.translation_mm[index], train.rotation[index], weight)

    def validate(model: nn.Module) -> dict[str, float]:
        output = model(val.current, val.goal, val.flags)
        position = (output.translation_mm - val.translation_mm).square().mean().sqrt()
        angle = geodesic_angle(output.rotation, val.rotation).mean()
        return {"val_position_rmse_mm": float(position), "val_rotation_error_rad": float(angle)}

    spec = TrainingSpec(
        kind="deformernet",
        num_samples=len(train),
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        weight_decay=config.weight_decay,
        grad_clip_norm=config.grad_clip_norm,
        step_loss=step_loss,
        validate=None if val is None else validate,
        extra={"rotation_weight": float(weight), "translation_unit": "mm", **dict(extra or {})},
        lr_schedule=config.lr_schedule,
    )
    model = DeformerNet(config)
    if config.standardize_head_input and resume_from is None:
        chosen = _statistics_samples(len(train), config.seed)
        with reference_inference(model):
            model.fit_head_input_statistics(train.current[chosen], train.goal[chosen], train.flags[chosen])
    if config.linear_skip and resume_from is None:
        model.fit_linear_skip(train.current, train.goal, train.flags, train.translation_mm)
    options = _options(
        config.seed,
        steps,
        log_every,
        val_every,
        data_seed,
        resume_from,
        checkpoint_path,
        checkpoint_every,
        progress,
    )
    return run_training(model, spec, options)


def train_dense_predictor(
    train_batch_source: Mapping[str, Any],
    config: DensePredictorConfig,
    *,
    steps: int,
    val_data: Mapping[str, Any] | None = None,
    log_every: int = 50,
    val_every: int | None = None,
    data_seed: int | None = None,
    resume_from: str | os.PathLike[str] | None = None,
    checkpoint_path: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    progress: bool = True,
) -> tuple[DensePredictor, History]:
    """Trains the dense grasp predictor (arguments as :func:`train_defgoalnet`; data layout
    in the module docstring). Validation reports ``val_accuracy`` (per point) and, when
    grasp points are known, ``val_grasp_error_<mode>_mm`` for every selection mode
    (:data:`~defgoal_sys.nets.dense_predictor.GRASP_MODES`: distance of the selected point
    to the demonstrated grasp point, mean over samples and arms, mm) and
    ``val_grasp_error_mm``, the one of ``config.grasp_selection``.
    """
    if not isinstance(config, DensePredictorConfig):
        raise ConfigError(f"config: expected DensePredictorConfig, got {type(config).__name__}")
    train = GraspDataset.from_arrays(train_batch_source, config, "train_batch_source")
    val = None if val_data is None else GraspDataset.from_arrays(val_data, config, "val_data")

    class_weights = config.class_weights()

    def step_loss(model: nn.Module, index: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        logits = model(train.current[index], train.goal[index])
        return dense_predictor_loss(logits, train.labels[index], class_weights)

    def validate(model: nn.Module) -> dict[str, float]:
        logits = model(val.current, val.goal)
        metrics = {"val_accuracy": dense_predictor_loss(logits, val.labels)[1]["accuracy"]}
        if val.grasp_world is not None:
            probabilities = arm_probabilities(logits, config.num_arms)
            for mode in GRASP_MODES:
                chosen = select_grasp_points(val.current_world, probabilities, mode, config.grasp_neighbours)
                error_mm = float((chosen - val.grasp_world).norm(dim=-1).mean()) * 1000.0
                metrics[f"val_grasp_error_{mode}_mm"] = error_mm
                if mode == config.grasp_selection:
                    metrics["val_grasp_error_mm"] = error_mm
        return metrics

    spec = TrainingSpec(
        kind="dense_predictor",
        num_samples=len(train),
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        weight_decay=config.weight_decay,
        grad_clip_norm=config.grad_clip_norm,
        step_loss=step_loss,
        validate=None if val is None else validate,
        extra={"normalization": "current_mean_isotropic_std"},
    )
    options = _options(
        config.seed,
        steps,
        log_every,
        val_every,
        data_seed,
        resume_from,
        checkpoint_path,
        checkpoint_every,
        progress,
    )
    return run_training(DensePredictor(config), spec, options)
