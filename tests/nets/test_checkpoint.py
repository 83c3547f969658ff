"""Checkpoint round trips and every way a checkpoint file can be wrong."""

import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from defgoal_sys.nets.checkpoint import (
    SCHEMA_VERSION,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
    weights_digest,
)
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig
from defgoal_sys.nets.deformernet import DeformerNet, DeformerNetConfig, ServoPipeline
from defgoal_sys.nets.dense_predictor import (
    DensePredictor,
    DensePredictorConfig,
    GraspPipeline,
)
from defgoal_sys.nets.errors import CheckpointError
from defgoal_sys.nets.processor import GoalPredictorPipeline


def _cloud(batch: int, points: int, seed: int) -> torch.Tensor:
    return torch.randn(batch, points, 3, generator=torch.Generator().manual_seed(seed))


def _perturbed(model: torch.nn.Module) -> torch.nn.Module:
    """Moves every parameter away from its seeded init, so a load must restore them."""
    generator = torch.Generator().manual_seed(99)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.01 * torch.randn(parameter.shape, generator=generator))
    return model.eval()


@pytest.fixture()
def goal_checkpoint(tmp_path):
    model = _perturbed(DefGoalNet(DefGoalNetConfig.for_num_points(32, seed=1)))
    path = tmp_path / "goal.pt"
    save_checkpoint(path, model, model.config, extra={"step": 7, "note": "tiny", "t": torch.arange(3)})
    return path, model


def test_defgoalnet_round_trip_reproduces_outputs_exactly(goal_checkpoint):
    path, model = goal_checkpoint
    loaded, config, extra = load_checkpoint(path, "defgoalnet")
    assert config == model.config and not loaded.training
    assert extra["step"] == 7 and extra["note"] == "tiny" and torch.equal(extra["t"], torch.arange(3))
    current, context = _cloud(2, 32, 0), _cloud(2, 32, 1)
    with torch.no_grad():
        assert torch.equal(loaded(current, context), model(current, context))
    raw = torch.load(path, weights_only=True)
    assert raw["schema_version"] == SCHEMA_VERSION and raw["kind"] == "defgoalnet"
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert not [name for name in os.listdir(path.parent) if name.endswith(".tmp")]


def test_pipelines_load_from_checkpoints(tmp_path, goal_checkpoint):
    path, model = goal_checkpoint
    current = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        GoalPredictorPipeline.from_checkpoint(path).predict(current, current),
        GoalPredictorPipeline(model).predict(current, current),
    )
    servo = _perturbed(
        DeformerNet(DeformerNetConfig.for_num_points(64, num_arms=2, manipulation_neighbours=8))
    )
    save_checkpoint(tmp_path / "servo.pt", servo, servo.config)
    manip = current[:2].astype(np.float64)
    for got, want in zip(
        ServoPipeline.from_checkpoint(tmp_path / "servo.pt").predict(current, current, manip),
        ServoPipeline(servo).predict(current, current, manip),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want)
    dense = _perturbed(DensePredictor(DensePredictorConfig.for_num_points(64, grasp_neighbours=8)))
    save_checkpoint(tmp_path / "dense.pt", dense, dense.config)
    np.testing.assert_array_equal(
        GraspPipeline.from_checkpoint(tmp_path / "dense.pt").predict(current, current),
        GraspPipeline(dense).predict(current, current),
    )


def test_wrong_kind_is_refused(goal_checkpoint):
    path, _ = goal_checkpoint
    with pytest.raises(CheckpointError, match=r"expected kind 'deformernet', got 'defgoalnet'"):
        load_checkpoint(path, "deformernet")
    with pytest.raises(CheckpointError, match=r"expected_kind: expected one of"):
        load_checkpoint(path, "resnet")


def _rewrite(path, **changes):
    payload = torch.load(path, weights_only=True)
    for key, value in changes.items():
        if value is None:
            del payload[key]
        else:
            payload[key] = value
    torch.save(payload, path)


def test_wrong_schema_version_and_missing_keys(goal_checkpoint):
    path, _ = goal_checkpoint
    _rewrite(path, schema_version=SCHEMA_VERSION + 1)
    wrong_version = rf"expected schema version {SCHEMA_VERSION} .*got {SCHEMA_VERSION + 1}"
    with pytest.raises(CheckpointError, match=wrong_version):
        load_checkpoint(path, "defgoalnet")
    _rewrite(path, schema_version=SCHEMA_VERSION, weights_sha256=None)
    with pytest.raises(CheckpointError, match=r"missing \['weights_sha256'\]"):
        load_checkpoint(path, "defgoalnet")
    _rewrite(path, schema_version=1)  # version 1 had no digest: only read when allowed
    with pytest.raises(CheckpointError, match="schema version 1, whose weights cannot be verified"):
        load_checkpoint(path, "defgoalnet")
    with pytest.raises(CheckpointError, match="cannot be verified"):
        read_checkpoint(path, "defgoalnet")
    load_checkpoint(path, "defgoalnet", allow_unverified=True)
    _rewrite(path, schema_version=SCHEMA_VERSION, state_dict=None)
    with pytest.raises(CheckpointError, match=r"missing \['state_dict', 'weights_sha256'\]"):
        load_checkpoint(path, "defgoalnet")


def test_weights_that_do_not_fit_the_config(goal_checkpoint):
    path, _ = goal_checkpoint
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["decoder_out.bias"] += 1.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="expected weights matching their stored SHA-256"):
        load_checkpoint(path, "defgoalnet")
    del payload["state_dict"]["decoder_out.bias"]
    payload["weights_sha256"] = weights_digest(payload["state_dict"])
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"weights do not fit the defgoalnet config.*decoder_out.bias"):
        load_checkpoint(path, "defgoalnet")
    payload["config"]["num_points"] = "many"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"invalid config: num_points: expected an int, got str"):
        load_checkpoint(path, "defgoalnet")


def test_corrupt_truncated_and_foreign_files(tmp_path, goal_checkpoint):
    path, _ = goal_checkpoint
    data = path.read_bytes()
    cases = {
        "truncated.pt": data[: len(data) // 2],
        "empty.pt": b"",
        "text.pt": b"this is not a checkpoint\n",
        "flipped.pt": data[:200] + bytes(b ^ 0xFF for b in data[200:400]) + data[400:],
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(
            CheckpointError, match=r"expected a torch checkpoint readable with weights_only=True"
        ):
            load_checkpoint(tmp_path / name, "defgoalnet")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("hello.txt", "hi")
    with pytest.raises(CheckpointError, match="weights_only=True"):
        load_checkpoint(tmp_path / "other.zip", "defgoalnet")
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt", "defgoalnet")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


class _Gadget:
    """A custom class: the weights-only unpickler must refuse it."""


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_pickled_objects_and_non_dict_payloads_are_refused(tmp_path):
    torch.save({"format": _Gadget()}, tmp_path / "gadget.pt")
    with pytest.raises(CheckpointError, match="weights_only=True"):
        read_checkpoint(tmp_path / "gadget.pt", "defgoalnet")
    (tmp_path / "pickle.pt").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CheckpointError, match="weights_only=True"):
        read_checkpoint(tmp_path / "pickle.pt", "defgoalnet")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match="expected a checkpoint dict, got Tensor"):
        read_checkpoint(tmp_path / "tensor.pt", "defgoalnet")


def test_save_refuses_non_plain_extra_and_foreign_configs(tmp_path):
    model = DefGoalNet(DefGoalNetConfig.for_num_points(32))
    with pytest.raises(CheckpointError, match=r"extra\['gadget'\]: expected tensors or plain Python"):
        save_checkpoint(tmp_path / "x.pt", model, model.config, extra={"gadget": _Gadget()})
    with pytest.raises(CheckpointError, match=r"config: expected the model's own DefGoalNetConfig"):
        save_checkpoint(tmp_path / "x.pt", model, DefGoalNetConfig.for_num_points(32, seed=5))
    with pytest.raises(CheckpointError, match=r"model: expected one of"):
        save_checkpoint(tmp_path / "x.pt", torch.nn.Linear(2, 2), model.config)
    assert os.listdir(tmp_path) == []


def test_overwrite_is_atomic_and_keeps_the_old_file_on_failure(tmp_path, goal_checkpoint, monkeypatch):
    path, model = goal_checkpoint
    before = path.read_bytes()

    def failing_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, model, model.config)
    assert path.read_bytes() == before
    assert sorted(os.listdir(path.parent)) == ["goal.pt"]


def test_many_random_corruptions_all_raise_checkpoint_error(tmp_path, goal_checkpoint):
    path, _ = goal_checkpoint
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    for trial in range(40):
        corrupted = bytearray(data)
        start = int(rng.integers(0, len(data) - 64))
        corrupted[start : start + 64] = rng.integers(0, 256, size=64, dtype=np.uint8).tobytes()
        target = tmp_path / f"corrupt_{trial}.pt"
        target.write_bytes(bytes(corrupted))
        with pytest.raises(CheckpointError):
            load_checkpoint(target, "defgoalnet")
