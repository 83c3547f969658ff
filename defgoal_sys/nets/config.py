"""Configuration building blocks shared by every network config.

Configs are frozen dataclasses that validate themselves in ``__post_init__`` and raise
:class:`defgoal_sys.nets.errors.ConfigError` with an expected-vs-got message. They convert
to and from plain Python dicts (lists, ints, floats, bools, strings, ``None``) so that a
checkpoint can store them and be read back with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Self

from defgoal_sys.nets.errors import ConfigError

# Learning-rate schedules a training config may name (see nets.training.TrainingSpec).
LR_SCHEDULES = ("constant", "cosine")


def check_int(value: object, name: str, *, minimum: int | None = None) -> None:
    """Requires ``value`` to be a Python int (not bool), optionally ``>= minimum``.

    Args:
        value: The value to check.
        name: Field name used in the message.
        minimum: Smallest allowed value, or ``None`` for no bound.

    Raises:
        ConfigError: If the type or range is wrong.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name}: expected an int, got {type(value).__name__} ({value!r})")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name}: expected an int >= {minimum}, got {value}")


def check_float(
    value: object,
    name: str,
    *,
    minimum: float | None = None,
    strictly_positive: bool = False,
) -> None:
    """Requires ``value`` to be a finite real number (int or float, not bool).

    Args:
        value: The value to check.
        name: Field name used in the message.
        minimum: Smallest allowed value (inclusive), or ``None``.
        strictly_positive: Whether the value must be ``> 0``.

    Raises:
        ConfigError: If the type is wrong, the value is NaN/inf or out of range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name}: expected a float, got {type(value).__name__} ({value!r})")
    if not math.isfinite(value):
        raise ConfigError(f"{name}: expected a finite float, got {value}")
    if strictly_positive and value <= 0:
        raise ConfigError(f"{name}: expected a float > 0, got {value}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name}: expected a float >= {minimum}, got {value}")


def check_int_tuple(value: object, name: str, *, allow_empty: bool = False) -> None:
    """Requires ``value`` to be a tuple of positive ints (layer widths).

    Args:
        value: The value to check.
        name: Field name used in the message.
        allow_empty: Whether ``()`` is acceptable.

    Raises:
        ConfigError: If it is not a tuple, is empty (unless allowed) or holds a non-positive
            or non-int entry.
    """
    if not isinstance(value, tuple):
        raise ConfigError(f"{name}: expected a tuple of ints, got {type(value).__name__}")
    if not value and not allow_empty:
        raise ConfigError(f"{name}: expected at least one layer width, got ()")
    for position, width in enumerate(value):
        check_int(width, f"{name}[{position}]", minimum=1)


@dataclasses.dataclass(frozen=True)
class PointConvLayerConfig:
    """One PointConv set-abstraction layer.

    Attributes:
        npoint: Number of centroids chosen by farthest point sampling (``None`` for the
            group-all layer). When it equals the layer's input size every input point is a
            centroid, in input order.
        k: Neighbours per centroid, found by kNN (``None`` for the group-all layer).
        mlp: Output widths of the shared per-neighbour MLP; the last is the layer's output
            channel count ``C_out``.
        bandwidth: Gaussian kernel-density bandwidth, in the units of the layer's input
            coordinates (the normalised frame for DefGoalNet).
        group_all: Whether this is the group-all layer (one group holding every point,
            centred on the points' mean).
    """

    npoint: int | None
    k: int | None
    mlp: tuple[int, ...]
    bandwidth: float
    group_all: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.group_all, bool):
            raise ConfigError(f"group_all: expected a bool, got {type(self.group_all).__name__}")
        if self.group_all:
            if self.npoint is not None or self.k is not None:
                raise ConfigError(
                    "group-all layer: expected npoint=None and k=None, got "
                    f"npoint={self.npoint!r}, k={self.k!r}"
                )
        else:
            check_int(self.npoint, "npoint", minimum=1)
            check_int(self.k, "k", minimum=1)
        check_int_tuple(self.mlp, "mlp")
        check_float(self.bandwidth, "bandwidth", strictly_positive=True)

    @property
    def out_channels(self) -> int:
        """Number of output feature channels ``C_out``."""
        return self.mlp[-1]

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (lists instead of tuples)."""
        return {
            "npoint": self.npoint,
            "k": self.k,
            "mlp": list(self.mlp),
            "bandwidth": float(self.bandwidth),
            "group_all": self.group_all,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Builds a layer config from :meth:`to_dict` output.

        Raises:
            ConfigError: On missing or unknown keys or invalid values.
        """
        _check_keys(data, {f.name for f in dataclasses.fields(cls)}, cls.__name__)
        values = dict(data)
        values["mlp"] = _as_tuple(values["mlp"], "mlp")
        return cls(**values)


def default_encoder_layers() -> tuple[PointConvLayerConfig, ...]:
    """The paper's encoder: SA1 (512, k 32, [64], h 0.1), SA2 (128, k 64, [128], h 0.2),
    SA3 group-all ([256], h 0.4); outputs (512, 64), (128, 128), then a 256-d vector."""
    return (
        PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1),
        PointConvLayerConfig(npoint=128, k=64, mlp=(128,), bandwidth=0.2),
        PointConvLayerConfig(npoint=None, k=None, mlp=(256,), bandwidth=0.4, group_all=True),
    )


def scaled_encoder_layers(num_points: int) -> tuple[PointConvLayerConfig, ...]:
    """The default encoder shrunk for small clouds (tests, quick experiments).

    Centroid counts are ``min(default, num_points)`` then a quarter of that; neighbour
    counts are capped by the layer's input size. For ``num_points >= 512`` this equals
    :func:`default_encoder_layers`.

    Args:
        num_points: Points per input cloud ``N`` (>= 4).

    Returns:
        Three layer configs, the last group-all.
    """
    check_int(num_points, "num_points", minimum=4)
    first_npoint = min(512, num_points)
    second_npoint = min(128, max(1, first_npoint // 4))
    return (
        PointConvLayerConfig(npoint=first_npoint, k=min(32, num_points), mlp=(64,), bandwidth=0.1),
        PointConvLayerConfig(npoint=second_npoint, k=min(64, first_npoint), mlp=(128,), bandwidth=0.2),
        PointConvLayerConfig(npoint=None, k=None, mlp=(256,), bandwidth=0.4, group_all=True),
    )


def compact_encoder_layers(
    num_points: int, widths: tuple[int, int, int] = (32, 64, 128), k: int = 16
) -> tuple[PointConvLayerConfig, ...]:
    """A narrow encoder for small clouds that trains fast on a CPU (DeformerNet).

    Centroids ``num_points // 2`` then ``num_points // 8``, ``k`` neighbours each (capped by
    the layer's input), MLP widths ``widths``, bandwidths as :func:`default_encoder_layers`.

    Args:
        num_points: Points per input cloud ``N`` (>= 8).
        widths: Output widths of the three layers.
        k: Neighbours per centroid.

    Returns:
        Three layer configs, the last group-all.
    """
    check_int(num_points, "num_points", minimum=8)
    check_int_tuple(tuple(widths), "widths")
    if len(widths) != 3:
        raise ConfigError(f"widths: expected 3 layer widths, got {len(widths)}")
    check_int(k, "k", minimum=1)
    first, second = num_points // 2, num_points // 8
    return (
        PointConvLayerConfig(npoint=first, k=min(k, num_points), mlp=(widths[0],), bandwidth=0.1),
        PointConvLayerConfig(npoint=second, k=min(k, first), mlp=(widths[1],), bandwidth=0.2),
        PointConvLayerConfig(npoint=None, k=None, mlp=(widths[2],), bandwidth=0.4, group_all=True),
    )


def validate_encoder_layers(layers: object, num_points: int, name: str = "encoder_layers") -> None:
    """Checks a layer stack against the cloud size it will see.

    Requirements: a non-empty tuple of :class:`PointConvLayerConfig`; the last layer is
    group-all (to produce a global vector) and no earlier one is; each layer's ``npoint``
    is at most its input size and each ``k`` at most its input size.

    Args:
        layers: The candidate layer stack.
        num_points: Input cloud size ``N`` of the first layer.
        name: Field name used in messages.

    Raises:
        ConfigError: If any requirement fails.
    """
    if not isinstance(layers, tuple) or not layers:
        raise ConfigError(f"{name}: expected a non-empty tuple of PointConvLayerConfig, got {layers!r}")
    input_size = num_points
    for position, layer in enumerate(layers):
        label = f"{name}[{position}]"
        if not isinstance(layer, PointConvLayerConfig):
            raise ConfigError(f"{label}: expected PointConvLayerConfig, got {type(layer).__name__}")
        is_last = position == len(layers) - 1
        if layer.group_all != is_last:
            raise ConfigError(
                f"{label}: expected group_all={is_last} (only the last layer groups all "
                f"points), got group_all={layer.group_all}"
            )
        if layer.group_all:
            continue
        if layer.npoint > input_size:
            raise ConfigError(
                f"{label}.npoint: expected <= {input_size} (points entering the layer), got {layer.npoint}"
            )
        if layer.k > input_size:
            raise ConfigError(
                f"{label}.k: expected <= {input_size} (points entering the layer), got {layer.k}"
            )
        input_size = layer.npoint


def _check_keys(data: Mapping[str, Any], expected: set[str], owner: str) -> None:
    """Raises :class:`ConfigError` unless ``data`` has exactly the ``expected`` keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{owner}: expected a dict, got {type(data).__name__}")
    missing = expected - set(data)
    unknown = set(data) - expected
    if missing or unknown:
        raise ConfigError(
            f"{owner}: expected keys {sorted(expected)}, got missing {sorted(missing)} and "
            f"unknown {sorted(map(str, unknown))}"
        )


def _as_tuple(value: object, name: str) -> tuple:
    """Converts a list/tuple read from a dict into a tuple."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(f"{name}: expected a list, got {type(value).__name__}")
    return tuple(value)


class ConfigDictMixin:
    """``to_dict``/``from_dict`` for frozen config dataclasses.

    Tuple fields become lists, ``encoder_layers`` becomes a list of layer dicts; the reverse
    conversion checks for missing and unknown keys.
    """

    _TUPLE_FIELDS: ClassVar[tuple[str, ...]] = ()
    # Values of fields added later, for configs stored before they existed: the values
    # the stored networks were built or trained with.
    _LEGACY_DEFAULTS: ClassVar[dict[str, object]] = {}

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict of every field (safe for ``weights_only`` checkpoints)."""
        result: dict[str, Any] = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "encoder_layers":
                value = [layer.to_dict() for layer in value]
            elif isinstance(value, tuple):
                value = list(value)
            result[field.name] = value
        return result

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Builds the config from :meth:`to_dict` output; fields a stored config predates
        take their ``_LEGACY_DEFAULTS`` value.

        Raises:
            ConfigError: On missing or unknown keys or any invalid value.
        """
        if isinstance(data, Mapping):
            data = {**{k: v for k, v in cls._LEGACY_DEFAULTS.items() if k not in data}, **data}
        _check_keys(data, {f.name for f in dataclasses.fields(cls)}, cls.__name__)
        values = dict(data)
        if "encoder_layers" in values:
            layers = _as_tuple(values["encoder_layers"], "encoder_layers")
            values["encoder_layers"] = tuple(PointConvLayerConfig.from_dict(d) for d in layers)
        for name in cls._TUPLE_FIELDS:
            if values[name] is not None:
                values[name] = _as_tuple(values[name], name)
        return cls(**values)
