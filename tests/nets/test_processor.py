"""Normalisation, downsampling and the DefGoalNet inference pipeline."""

import numpy as np
import pytest
import torch

from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig
from defgoal_sys.nets.processor import (
    MIN_SCALE_M,
    CloudNormalizer,
    GoalPredictorPipeline,
    downsample_cloud,
    downsample_indices,
)
from defgoal_sys.ops.errors import PointCloudError


def _raw(count: int, seed: int, offset: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(count, 3)) * np.array([0.06, 0.04, 0.01]) + offset).astype(np.float32)


@pytest.fixture(scope="module")
def pipeline() -> GoalPredictorPipeline:
    return GoalPredictorPipeline(DefGoalNet(DefGoalNetConfig.for_num_points(64, seed=3)))


def test_normalizer_uses_the_current_mean_and_isotropic_std():
    current = torch.from_numpy(_raw(200, 0, offset=0.5)).unsqueeze(0)
    normalizer = CloudNormalizer.from_current(current)
    centre = current.double().mean(dim=1)
    expected_scale = ((current.double() - centre).square().sum(-1).mean() / 3.0).sqrt()
    torch.testing.assert_close(normalizer.centre[0, 0], centre[0])
    torch.testing.assert_close(normalizer.scale.reshape(()), expected_scale)
    normalised = normalizer.normalize(current).double()
    torch.testing.assert_close(
        normalised.mean(dim=1), torch.zeros(1, 3, dtype=torch.float64), atol=1e-6, rtol=0
    )
    pooled_variance = normalised.square().sum(-1).mean() / 3.0
    assert float(pooled_variance) == pytest.approx(1.0, abs=1e-5)


def test_round_trip_is_exact_to_the_working_precision():
    current = torch.from_numpy(_raw(300, 1, offset=-2.0)).unsqueeze(0)
    context = torch.from_numpy(_raw(100, 2, offset=3.0)).unsqueeze(0)
    normalizer = CloudNormalizer.from_current(current)
    context64 = context.double()
    back64 = normalizer.denormalize(normalizer.normalize(context64))
    assert back64.dtype == torch.float64
    assert float((back64 - context64).abs().max()) < 1e-14
    back32 = normalizer.denormalize(normalizer.normalize(context))
    assert back32.dtype == torch.float32
    # float32 round trip: within one unit in the last place of the coordinates.
    ulp = torch.finfo(torch.float32).eps * context.abs().max()
    assert float((back32 - context).abs().max()) <= float(ulp)


def test_fixed_scale_and_a_degenerate_cloud_gets_the_floor_scale():
    current = torch.from_numpy(_raw(50, 3, offset=1.0)).unsqueeze(0)
    centred = CloudNormalizer.from_current(current, fixed_scale_m=0.05)
    assert float(centred.scale) == 0.05
    torch.testing.assert_close(centred.normalize(current).double() * 0.05, current.double() - centred.centre)
    single = torch.full((1, 10, 3), 0.25)
    floor = CloudNormalizer.from_current(single)
    assert float(floor.scale) == MIN_SCALE_M
    assert torch.isfinite(floor.normalize(single)).all()


def test_normalizer_rejects_mismatched_batches():
    normalizer = CloudNormalizer.from_current(torch.zeros(2, 5, 3) + torch.arange(5.0).view(1, 5, 1))
    with pytest.raises(PointCloudError, match="expected batch size B = 2"):
        normalizer.normalize(torch.zeros(3, 5, 3))


def test_downsampling_rules():
    big = _raw(700, 4)
    indices = downsample_indices(big, 512)
    assert indices.shape == (512,) and len(set(indices.tolist())) == 512 and indices[0] == 0
    exact = _raw(512, 5)
    assert np.array_equal(downsample_cloud(exact, 512), exact)
    small = _raw(100, 6)
    resampled = downsample_indices(small, 512)
    counts = np.bincount(resampled, minlength=100)
    assert counts.min() == 5 and counts.max() == 6  # 512 = 5 * 100 + 12
    assert np.array_equal(resampled, downsample_indices(small, 512))  # deterministic
    single = _raw(1, 7)
    assert np.array_equal(downsample_cloud(single, 8), np.repeat(single, 8, axis=0))


@pytest.mark.parametrize(
    ("cloud", "message"),
    [
        (np.zeros((10, 3), dtype=np.float64), "current_W: expected dtype float32, got float64"),
        (np.zeros((10, 2), dtype=np.float32), r"current_W: expected shape \(N, 3\), got \(10, 2\)"),
        (np.zeros((0, 3), dtype=np.float32), r"current_W: expected at least 1 point"),
        (np.full((4, 3), np.nan, dtype=np.float32), "current_W: expected finite coordinates"),
        ([[0.0, 0.0, 0.0]], "current_W: expected a numpy.ndarray"),
    ],
)
def test_pipeline_rejects_bad_clouds(pipeline, cloud, message):
    with pytest.raises(PointCloudError, match=message):
        pipeline.predict(cloud, _raw(20, 0))


def test_pipeline_output_and_modes(pipeline):
    pipeline.model.train()
    goal = pipeline.predict(_raw(300, 8), _raw(40, 9))
    assert goal.shape == (64, 3) and goal.dtype == np.float32
    assert not pipeline.model.training
    assert all(p.grad is None for p in pipeline.model.parameters())


def test_pipeline_is_translation_equivariant(pipeline):
    current, context = _raw(300, 10), _raw(200, 11, offset=0.1)
    shift = np.array([0.25, -0.5, 1.0], dtype=np.float32)
    moved = pipeline.predict(current + shift, context + shift)
    base = pipeline.predict(current, context)
    np.testing.assert_allclose(moved, base + shift, atol=2e-5, rtol=0)
    # A context moved relative to the object is different information.
    assert np.abs(pipeline.predict(current, context + shift) - base).max() > 1e-3


def test_pipeline_predicts_relative_to_the_object_size(pipeline):
    current, context = _raw(300, 12), _raw(200, 13, offset=0.1)
    base = pipeline.predict(current, context)
    scaled = pipeline.predict(current * 2.0, context * 2.0)
    np.testing.assert_allclose(scaled, base * 2.0, atol=2e-5, rtol=1e-5)
