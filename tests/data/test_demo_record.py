"""DemoRecord validation, normalisation and exact comparison."""

from __future__ import annotations

import numpy as np
import pytest

from defgoal_sys.data.record import DemoRecord, DemoRecordError, default_units


def _cloud(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((count, 3)).astype(np.float32)


def _fields(**changes: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "task": "retraction",
        "seed": 4,
        "initial_object_cloud": _cloud(20, 1),
        "context_cloud": _cloud(10, 2),
        "final_object_cloud": _cloud(15, 3),
        "waypoint_clouds": [_cloud(5, 4), _cloud(7, 5)],
        "success_percentage": 93.5,
        "success": True,
        "scene_params": {"kidney": {"length_m": 0.11}, "yaw_rad": 0.3},
        "extras": {"p_grasp_W": np.zeros(3, dtype=np.float32)},
    }
    fields.update(changes)
    return fields


def test_valid_record_is_normalised_and_read_only() -> None:
    initial = _cloud(20, 1)
    record = DemoRecord(**_fields(initial_object_cloud=initial, scene_params={"size": (1, 2)}))
    assert record.waypoint_clouds[1].shape == (7, 3)
    assert isinstance(record.waypoint_clouds, tuple)
    assert record.scene_params == {"size": [1, 2]}  # as it will read back from JSON
    assert record.units == default_units()
    assert record.num_waypoints == 2
    with pytest.raises(ValueError):
        record.initial_object_cloud[0, 0] = 1.0
    initial[0, 0] = 5.0  # the caller's array stays writable
    with pytest.raises(AttributeError):
        record.seed = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"task": ""}, "task: expected a non-empty str"),
        ({"seed": -1}, "seed: expected 0 <= seed"),
        ({"seed": True}, "seed: expected an int, got bool"),
        ({"seed": 1.5}, "seed: expected an int, got float"),
        ({"initial_object_cloud": np.zeros((4, 2), np.float32)},
         "initial_object_cloud: expected shape (N, 3), got (4, 2)"),
        ({"context_cloud": np.zeros((4, 3), np.float64)},
         "context_cloud: expected dtype float32, got float64"),
        ({"final_object_cloud": np.zeros((0, 3), np.float32)},
         "final_object_cloud: expected N >= 1 points"),
        ({"initial_object_cloud": [[0.0, 0.0, 0.0]]},
         "initial_object_cloud: expected a numpy.ndarray"),
        ({"context_cloud": np.full((2, 3), np.nan, np.float32)},
         "context_cloud: expected finite coordinates, got 6 NaN/inf"),
        ({"waypoint_clouds": [_cloud(3), np.zeros((3, 3), np.float16)]},
         "waypoint_clouds[1]: expected dtype float32, got float16"),
        ({"waypoint_clouds": _cloud(3)}, "waypoint_clouds: expected a list"),
        ({"success_percentage": 100.5}, "success_percentage: expected a float in [0, 100]"),
        ({"success_percentage": float("nan")}, "success_percentage: expected a float in"),
        ({"success": 1}, "success: expected a bool, got int"),
        ({"scene_params": {"x": np.float32(1.0)}}, "scene_params: expected JSON-serialisable"),
        ({"scene_params": {"x": float("inf")}}, "scene_params: expected JSON-serialisable"),
        ({"scene_params": {1: 2}}, "scene_params: expected str keys"),
        ({"extras": {"a/b": np.zeros(3)}}, "extras: expected non-empty string keys"),
        ({"extras": {"v": [1, 2]}}, "extras['v']: expected a numpy.ndarray, got list"),
        ({"extras": {"v": np.array(["a"])}}, "extras['v']: expected a bool/int/uint/float"),
        ({"extras": {"v": np.array([np.inf])}}, "extras['v']: expected finite values"),
        ({"units": {"context_cloud": ""}}, "units: expected str field names mapped"),
    ],
)
def test_invalid_fields_raise_with_field_and_expectation(
    changes: dict[str, object], message: str
) -> None:
    with pytest.raises(DemoRecordError) as info:
        DemoRecord(**_fields(**changes))
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_equals_is_exact() -> None:
    record = DemoRecord(**_fields())
    assert record.equals(DemoRecord(**_fields()))
    nudged = _cloud(15, 3)
    nudged[3, 1] = np.nextafter(nudged[3, 1], np.float32(np.inf))
    assert not record.equals(DemoRecord(**_fields(final_object_cloud=nudged)))
    assert not record.equals(DemoRecord(**_fields(extras={})))
    assert not record.equals(DemoRecord(**_fields(success_percentage=93.4)))
    assert not record.equals("not a record")


def test_units_merge_over_defaults_and_repr_is_short() -> None:
    record = DemoRecord(**_fields(units={"p_grasp_W": "m", "context_cloud": "m"}))
    assert record.units["p_grasp_W"] == "m"
    assert record.units["success_percentage"] == "percent"
    text = repr(record)
    assert "seed=4" in text and "waypoints=[5, 7]" in text and len(text) < 400
