"""The record of one demonstration: what a demonstrator returns and what the dataset stores.

A :class:`DemoRecord` is a frozen, self-validating dataclass. Clouds are ``(N, 3)``
float32 arrays in metres, world frame. The record is what crosses the contract between a
demonstration function (e.g.
``defgoal_sys.data.demonstrations:run_retraction_demonstration``) and the collector, and
what :class:`defgoal_sys.data.dataset.DemoDataset` hands back.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from defgoal_sys.constants import (
    DEMO_CONTEXT_CLOUD,
    DEMO_FINAL_CLOUD,
    DEMO_INITIAL_CLOUD,
    DEMO_SUCCESS_PERCENTAGE,
    DEMO_WAYPOINT_CLOUDS,
)

# Largest seed a record may carry: seeds are stored as int64 on disk.
MAX_SEED = 2**63 - 1
# Array dtype kinds accepted in ``extras``: bool, signed int, unsigned int, float.
_EXTRA_DTYPE_KINDS = "biuf"


class DemoRecordError(ValueError):
    """A :class:`DemoRecord` field is invalid; the message names the field, expected vs got."""


def default_units() -> dict[str, str]:
    """Returns the default unit of each record field that carries a unit.

    Returns:
        Mapping field name -> unit string: every cloud in metres (``"m"``), the success
        percentage in ``"percent"`` (0..100).
    """
    return {
        DEMO_INITIAL_CLOUD: "m",
        DEMO_CONTEXT_CLOUD: "m",
        DEMO_FINAL_CLOUD: "m",
        DEMO_WAYPOINT_CLOUDS: "m",
        DEMO_SUCCESS_PERCENTAGE: "percent",
    }


def _frozen_view(array: np.ndarray) -> np.ndarray:
    """Returns a read-only view of ``array`` (the caller's array keeps its own flags)."""
    view = array.view()
    view.flags.writeable = False
    return view


def check_cloud(value: Any, field_name: str) -> np.ndarray:
    """Validates one cloud of a record.

    Args:
        value: Candidate cloud, expected a ``(N, 3)`` float32 ``np.ndarray`` with N >= 1
            and only finite values (metres).
        field_name: Field name for messages, e.g. ``"context_cloud"``.

    Returns:
        A read-only view of ``value``, shape ``(N, 3)``.

    Raises:
        DemoRecordError: On a non-array, wrong shape, wrong dtype, zero points or
            non-finite coordinates.
    """
    if not isinstance(value, np.ndarray):
        raise DemoRecordError(
            f"{field_name}: expected a numpy.ndarray of shape (N, 3) float32, "
            f"got {type(value).__name__}"
        )
    if value.ndim != 2 or value.shape[1] != 3:
        raise DemoRecordError(f"{field_name}: expected shape (N, 3), got {value.shape}")
    if value.dtype != np.float32:
        raise DemoRecordError(f"{field_name}: expected dtype float32, got {value.dtype}")
    if value.shape[0] == 0:
        raise DemoRecordError(f"{field_name}: expected N >= 1 points, got shape {value.shape}")
    if not np.isfinite(value).all():
        bad = int((~np.isfinite(value)).sum())
        raise DemoRecordError(
            f"{field_name}: expected finite coordinates, got {bad} NaN/inf value(s)"
        )
    return _frozen_view(value)


def _check_extra(name: Any, value: Any) -> np.ndarray:
    """Validates one ``extras`` entry and returns a read-only view of its array."""
    if not isinstance(name, str) or not name or "/" in name or name in {".", ".."}:
        raise DemoRecordError(
            f"extras: expected non-empty string keys without '/', got key {name!r}"
        )
    if not isinstance(value, np.ndarray):
        raise DemoRecordError(
            f"extras[{name!r}]: expected a numpy.ndarray, got {type(value).__name__}"
        )
    if value.dtype.kind not in _EXTRA_DTYPE_KINDS:
        raise DemoRecordError(
            f"extras[{name!r}]: expected a bool/int/uint/float dtype, got {value.dtype}"
        )
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise DemoRecordError(f"extras[{name!r}]: expected finite values, got NaN/inf")
    return _frozen_view(value)


def _normalised_json_dict(value: Any, field_name: str) -> dict[str, Any]:
    """Returns a deep copy of a JSON-serialisable dict, as it will read back from disk."""
    if not isinstance(value, dict):
        raise DemoRecordError(f"{field_name}: expected a dict, got {type(value).__name__}")
    try:
        text = json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise DemoRecordError(
            f"{field_name}: expected JSON-serialisable values (str, int, float, bool, None, "
            f"list, dict with str keys; finite floats), got a value that is not: {error}"
        ) from error
    normalised = json.loads(text)
    if set(normalised) != set(value):
        raise DemoRecordError(
            f"{field_name}: expected str keys, got keys {sorted(map(repr, value))}"
        )
    return normalised


@dataclass(frozen=True, eq=False, repr=False)
class DemoRecord:
    """One demonstration of a task, validated on construction.

    Attributes:
        task: Task name, e.g. ``"retraction"``.
        seed: Seed the scene and demonstrator were drawn from, ``0 <= seed < 2**63``.
        initial_object_cloud: ``(N, 3)`` float32, m: object cloud before manipulation (the
            DefGoalNet input ``P_c``).
        context_cloud: ``(M, 3)`` float32, m: contextual cloud ``P_T`` (e.g. the visible
            kidney).
        final_object_cloud: ``(K, 3)`` float32, m: object cloud at the end (goal ``P_g``).
        waypoint_clouds: Tuple of ``(N_i, 3)`` float32 clouds, m, along the trajectory;
            sizes may differ; may be empty. A list given here is stored as a tuple.
        success_percentage: Task success in percent, 0..100.
        success: The demonstrator's verdict (e.g. ``success_percentage >= threshold``).
        scene_params: JSON-serialisable dict (sizes, poses, material, mesh resolution);
            stored as its JSON round trip (tuples become lists).
        extras: Optional named arrays (bool/int/float, any shape), e.g. the full-mesh
            vertices ``(V, 3)``, the grasp point ``p_grasp_W`` ``(3,)``, the end-effector
            trajectory ``(T, 7)``. Names must not contain ``/``.
        units: Field -> unit string; :func:`default_units` filled in for missing fields.

    Raises:
        DemoRecordError: If any field is invalid (the message names the field, expected vs
            got).
    """

    task: str
    seed: int
    initial_object_cloud: np.ndarray
    context_cloud: np.ndarray
    final_object_cloud: np.ndarray
    waypoint_clouds: tuple[np.ndarray, ...] = ()
    success_percentage: float = 0.0
    success: bool = False
    scene_params: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=default_units)

    def __post_init__(self) -> None:
        """Validates every field and stores normalised, read-only copies/views."""
        if not isinstance(self.task, str) or not self.task.strip():
            raise DemoRecordError(f"task: expected a non-empty str, got {self.task!r}")
        self._set("seed", _checked_seed(self.seed))
        for name in (DEMO_INITIAL_CLOUD, DEMO_CONTEXT_CLOUD, DEMO_FINAL_CLOUD):
            self._set(name, check_cloud(getattr(self, name), name))
        if not isinstance(self.waypoint_clouds, (list, tuple)):
            raise DemoRecordError(
                f"waypoint_clouds: expected a list of (N_i, 3) float32 arrays, got "
                f"{type(self.waypoint_clouds).__name__}"
            )
        self._set(
            "waypoint_clouds",
            tuple(
                check_cloud(cloud, f"waypoint_clouds[{index}]")
                for index, cloud in enumerate(self.waypoint_clouds)
            ),
        )
        self._set("success_percentage", _checked_percentage(self.success_percentage))
        if not isinstance(self.success, (bool, np.bool_)):
            raise DemoRecordError(f"success: expected a bool, got {type(self.success).__name__}")
        self._set("success", bool(self.success))
        self._set("scene_params", _normalised_json_dict(self.scene_params, "scene_params"))
        if not isinstance(self.extras, dict):
            raise DemoRecordError(f"extras: expected a dict, got {type(self.extras).__name__}")
        self._set("extras", {name: _check_extra(name, arr) for name, arr in self.extras.items()})
        self._set("units", _checked_units(self.units))

    def _set(self, name: str, value: Any) -> None:
        """Assigns a normalised value to a field of this frozen instance."""
        object.__setattr__(self, name, value)

    @property
    def num_waypoints(self) -> int:
        """Number of trajectory waypoint clouds."""
        return len(self.waypoint_clouds)

    def equals(self, other: object) -> bool:
        """Exact comparison: same scalars, dicts, array shapes, dtypes and bits.

        Args:
            other: Any object.

        Returns:
            True if ``other`` is a :class:`DemoRecord` equal to this one in every field.
        """
        if not isinstance(other, DemoRecord):
            return False
        same_scalars = (
            self.task == other.task
            and self.seed == other.seed
            and self.success == other.success
            and self.success_percentage == other.success_percentage
            and self.scene_params == other.scene_params
            and self.units == other.units
            and self.extras.keys() == other.extras.keys()
            and self.num_waypoints == other.num_waypoints
        )
        if not same_scalars:
            return False
        pairs = [
            (getattr(self, name), getattr(other, name))
            for name in (DEMO_INITIAL_CLOUD, DEMO_CONTEXT_CLOUD, DEMO_FINAL_CLOUD)
        ]
        pairs += list(zip(self.waypoint_clouds, other.waypoint_clouds))
        pairs += [(self.extras[name], other.extras[name]) for name in self.extras]
        return all(_arrays_identical(first, second) for first, second in pairs)

    def __repr__(self) -> str:
        """Short summary (the arrays' shapes, not their contents)."""
        waypoint_sizes = [cloud.shape[0] for cloud in self.waypoint_clouds]
        return (
            f"DemoRecord(task={self.task!r}, seed={self.seed}, "
            f"initial={self.initial_object_cloud.shape}, context={self.context_cloud.shape}, "
            f"final={self.final_object_cloud.shape}, waypoints={waypoint_sizes}, "
            f"success_percentage={self.success_percentage:.2f}, success={self.success}, "
            f"extras={sorted(self.extras)})"
        )


def _arrays_identical(first: np.ndarray, second: np.ndarray) -> bool:
    """True if both arrays have the same shape, dtype and bytes."""
    return (
        first.shape == second.shape
        and first.dtype == second.dtype
        and first.tobytes() == second.tobytes()
    )


def _checked_seed(seed: Any) -> int:
    """Validates a seed: an int (not bool) with ``0 <= seed <= MAX_SEED``."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise DemoRecordError(f"seed: expected an int, got {type(seed).__name__}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise DemoRecordError(f"seed: expected 0 <= seed <= {MAX_SEED}, got {seed}")
    return int(seed)


def _checked_percentage(value: Any) -> float:
    """Validates a success percentage: a finite real number in [0, 100]."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise DemoRecordError(
            f"success_percentage: expected a float in [0, 100], got {type(value).__name__}"
        )
    as_float = float(value)
    if not math.isfinite(as_float) or not 0.0 <= as_float <= 100.0:
        raise DemoRecordError(
            f"success_percentage: expected a float in [0, 100] (percent), got {value}"
        )
    return as_float


def _checked_units(units: Any) -> dict[str, str]:
    """Validates a field -> unit mapping and fills in :func:`default_units`."""
    if not isinstance(units, dict):
        raise DemoRecordError(f"units: expected a dict, got {type(units).__name__}")
    for key, unit in units.items():
        if not isinstance(key, str) or not isinstance(unit, str) or not unit:
            raise DemoRecordError(
                f"units: expected str field names mapped to non-empty unit strings, got "
                f"{key!r}: {unit!r}"
            )
    merged = default_units()
    merged.update(units)
    return merged
