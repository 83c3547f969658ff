"""DefGoalNet: (current object cloud, context cloud) -> goal object cloud (paper Sec. IV).

Two PointConv encoder towers with separate weights (one for the current cloud ``P_c``, one
for the context ``P_T``) give two 256-d vectors; their 512-d concatenation goes through
FC 256 -> FC 256 (each Linear + GroupNorm(1, C) + ReLU) -> FC 3N (no output activation),
reshaped to ``(N, 3)``. All inputs and outputs are in the *normalised* frame of
:class:`defgoal_sys.nets.processor.CloudNormalizer`; the network never sees metres.

Two options (off in the paper's layout and in configs stored before them):
``decoder_norm=False`` drops the per-sample ``GroupNorm(1, C)`` of the decoder's blocks,
and ``standardize_features`` standardises the 512-d concatenated encoder vector per
channel with a mean and deviation measured on training samples before training
(:meth:`DefGoalNet.fit_feature_statistics`, buffers in the checkpoint): the change that
stopped DeformerNet's head from answering every input alike, tried here as an option.

Loss (:func:`defgoalnet_loss`): Chamfer distance in the paper's form (sum over both
directions of squared nearest-neighbour distances) plus ``emd_weight`` times the earth
mover's distance in the paper's form (sum of matched distances under the optimal
one-to-one assignment, differentiable at the fixed matching), both computed in the
normalised frame and averaged over the batch. Optimiser: Adam.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch
from torch import nn

from defgoal_sys.constants import CLOUD_SIZE
from defgoal_sys.nets.config import (
    LR_SCHEDULES,
    ConfigDictMixin,
    PointConvLayerConfig,
    check_float,
    check_int,
    check_int_tuple,
    default_encoder_layers,
    scaled_encoder_layers,
    validate_encoder_layers,
)
from defgoal_sys.nets.errors import ConfigError
from defgoal_sys.nets.layers import (
    channel_statistics,
    materialise_and_initialise,
    meta_construction,
    mlp_stack,
)
from defgoal_sys.nets.pointconv import PointConvEncoder
from defgoal_sys.ops.chamfer import chamfer_distance
from defgoal_sys.ops.earth_movers_distance import earth_movers_distance_approx
from defgoal_sys.ops.errors import PointCloudError, check_points


@dataclasses.dataclass(frozen=True)
class DefGoalNetConfig(ConfigDictMixin):
    """DefGoalNet sizes and training hyper-parameters.

    Attributes:
        num_points: Points per input and output cloud ``N`` (512 shipped; tests use fewer
            with :meth:`for_num_points`).
        encoder_layers: PointConv layers of each tower (the paper's three by default).
        decoder_hidden: Hidden FC widths after the concatenated features.
        emd_weight: Weight ``lambda`` of the EMD term in the loss (Chamfer + lambda * EMD,
            both in sum form). 1.0: on the synthetic fold task (64 points, 16 demos, 150
            steps) it reached a held-out Chamfer of 0.0151 m^2 against 0.0213 m^2 with
            Chamfer alone.
        learning_rate: Adam learning rate (3e-4 learnt the synthetic fold task at least as
            well as 1e-3 and avoids the constant-output collapse 1e-3 caused for
            DeformerNet).
        weight_decay: Adam (L2) weight decay.
        batch_size: Samples per training step.
        seed: Seed for parameter initialisation (training derives its batch-order seed
            from it too).
        grad_clip_norm: Max global gradient norm, or ``None`` for no clipping.
        lr_schedule: ``"constant"``, or ``"cosine"`` (the learning rate decays from
            ``learning_rate`` to 1 % of it over the run).
        decoder_norm: Whether the decoder's hidden blocks normalise each sample's vector
            (``GroupNorm(1, C)``, the paper's layout) before their ReLU.
        standardize_features: Standardise the concatenated encoder vector per channel
            with statistics fitted on training samples (see the module docstring).
    """

    num_points: int = CLOUD_SIZE
    encoder_layers: tuple[PointConvLayerConfig, ...] = dataclasses.field(
        default_factory=default_encoder_layers
    )
    decoder_hidden: tuple[int, ...] = (256, 256)
    emd_weight: float = 1.0
    learning_rate: float = 3e-4
    weight_decay: float = 0.0
    batch_size: int = 8
    seed: int = 0
    grad_clip_norm: float | None = None
    lr_schedule: str = "constant"
    decoder_norm: bool = True
    standardize_features: bool = False

    _TUPLE_FIELDS = ("decoder_hidden",)
    # Values of fields added later, for configs stored before they existed.
    _LEGACY_DEFAULTS: ClassVar[dict[str, object]] = {
        "lr_schedule": "constant", "decoder_norm": True, "standardize_features": False}

    def __post_init__(self) -> None:
        check_int(self.num_points, "num_points", minimum=1)
        validate_encoder_layers(self.encoder_layers, self.num_points)
        check_int_tuple(self.decoder_hidden, "decoder_hidden", allow_empty=True)
        check_float(self.emd_weight, "emd_weight", minimum=0.0)
        check_float(self.learning_rate, "learning_rate", strictly_positive=True)
        check_float(self.weight_decay, "weight_decay", minimum=0.0)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        if self.grad_clip_norm is not None:
            check_float(self.grad_clip_norm, "grad_clip_norm", strictly_positive=True)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"lr_schedule: expected one of {list(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        for name in ("decoder_norm", "standardize_features"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: expected a bool, got {getattr(self, name)!r}")

    @classmethod
    def for_num_points(cls, num_points: int, **overrides: object) -> DefGoalNetConfig:
        """A config whose encoder is scaled to ``num_points`` (see
        :func:`defgoal_sys.nets.config.scaled_encoder_layers`); for 512 it is the default.

        Args:
            num_points: Points per cloud (>= 4).
            **overrides: Any other field.

        Raises:
            ConfigError: On invalid values.
        """
        if "encoder_layers" in overrides:
            raise ConfigError("for_num_points: expected no encoder_layers override, got one")
        return cls(num_points=num_points, encoder_layers=scaled_encoder_layers(num_points), **overrides)


class DefGoalNet(nn.Module):
    """Goal-shape generator ``P_g = D(g_c(P_c) . g_T(P_T))``.

    Parameters are initialised from ``config.seed`` with a private generator (the global
    torch RNG is not used), so equal configs give bit-identical networks.

    Args:
        config: Network configuration.
    """

    def __init__(self, config: DefGoalNetConfig) -> None:
        super().__init__()
        if not isinstance(config, DefGoalNetConfig):
            raise ConfigError(f"config: expected DefGoalNetConfig, got {type(config).__name__}")
        self.config = config
        with meta_construction():
            self.current_encoder = PointConvEncoder(config.encoder_layers)
            self.context_encoder = PointConvEncoder(config.encoder_layers)
            feature_width = self.current_encoder.out_channels + self.context_encoder.out_channels
            self.decoder_hidden = mlp_stack(feature_width, config.decoder_hidden, norm=config.decoder_norm)
            last_width = config.decoder_hidden[-1] if config.decoder_hidden else feature_width
            self.decoder_out = nn.Linear(last_width, 3 * config.num_points)
        materialise_and_initialise(self, config.seed)
        if config.standardize_features:
            self.register_buffer("feature_mean", torch.zeros(feature_width))
            self.register_buffer("feature_std", torch.ones(feature_width))

    def features(self, current: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The concatenated encoder vectors ``(B, 512)``, before any standardisation."""
        return torch.cat([self.current_encoder(current), self.context_encoder(context)], dim=-1)

    def fit_feature_statistics(self, current: torch.Tensor, context: torch.Tensor, batch_size: int = 16) -> None:
        """Sets the feature standardisation from training samples (before training).

        Each channel's mean and standard deviation over the samples
        (:func:`~defgoal_sys.nets.layers.channel_statistics`: the deviation floored, so that
        a channel that is dead on every sample is not amplified).

        Args:
            current, context: ``(S, N, 3)`` float32 samples in the normalised frame, ``S >= 2``.
            batch_size: Samples per forward pass.

        Raises:
            ConfigError: If the config does not standardise the features.
            PointCloudError: If fewer than two samples are given, or on a malformed cloud.
        """
        if not self.config.standardize_features:
            raise ConfigError("fit_feature_statistics: the config has standardize_features=False")
        if current.ndim != 3 or current.shape[0] < 2:
            raise PointCloudError(f"fit_feature_statistics: expected (S >= 2, N, 3) samples, got {tuple(current.shape)}")
        self._check_input(current, "current")
        self._check_input(context, "context", batch_size=current.shape[0])
        with torch.no_grad():
            mean, std = channel_statistics(torch.cat([
                self.features(current[i:i + batch_size], context[i:i + batch_size])
                for i in range(0, current.shape[0], batch_size)]))
            self.feature_mean.copy_(mean)
            self.feature_std.copy_(std)

    def forward(self, current: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Predicts goal clouds in the normalised frame.

        Args:
            current: ``(B, N, 3)`` float32 current object clouds (normalised frame),
                ``N = config.num_points``.
            context: ``(B, N, 3)`` float32 context clouds (same frame and size).

        Returns:
            ``(B, N, 3)`` float32 goal clouds in the normalised frame.

        Raises:
            PointCloudError: On a wrong shape, dtype, batch mismatch or non-finite values.
        """
        self._check_input(current, "current")
        self._check_input(context, "context", batch_size=current.shape[0])
        features = self.features(current, context)
        if self.config.standardize_features:
            features = (features - self.feature_mean) / self.feature_std
        flat = self.decoder_out(self.decoder_hidden(features))
        return flat.view(current.shape[0], self.config.num_points, 3)

    def _check_input(self, cloud: torch.Tensor, name: str, batch_size: int | None = None) -> None:
        check_points(cloud, name, expected_batch_size=batch_size)
        if cloud.shape[1] != self.config.num_points or cloud.dtype != torch.float32:
            raise PointCloudError(
                f"{name}: expected (B, {self.config.num_points}, 3) float32, got "
                f"{tuple(cloud.shape)} {cloud.dtype}"
            )


def defgoalnet_loss(
    predicted: torch.Tensor, target: torch.Tensor, emd_weight: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """Chamfer + ``emd_weight`` * EMD, both in the paper's *sum* form.

    ``chamfer`` is the sum over both directions of squared nearest-neighbour distances;
    ``emd`` is the sum over points of the matched Euclidean distances of the optimal
    one-to-one assignment (``N`` times the ops' mean matched distance). Both are computed in
    the normalised frame and averaged over the batch.

    Args:
        predicted: ``(B, N, 3)`` predicted goals (normalised frame).
        target: ``(B, N, 3)`` ground-truth goals (normalised frame).
        emd_weight: Weight ``lambda`` of the EMD term (0 disables it and skips its cost).

    Returns:
        Scalar loss (batch mean) and a dict of batch-mean floats ``loss``, ``chamfer``
        (normalised units squared) and ``emd`` (normalised units; 0 when disabled).
    """
    chamfer = chamfer_distance(predicted, target).sum_sq_m2.mean()
    if emd_weight > 0:
        emd = earth_movers_distance_approx(predicted, target).mean() * predicted.shape[1]
        loss = chamfer + emd_weight * emd
    else:
        emd = torch.zeros((), dtype=predicted.dtype)
        loss = chamfer
    parts = {"loss": float(loss.detach()), "chamfer": float(chamfer.detach()), "emd": float(emd.detach())}
    return loss, parts
