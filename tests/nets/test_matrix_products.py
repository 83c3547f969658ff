"""The fast path's matrix products: oneDNN's linear against ``addmm`` and a float64 product.

Both backends must compute ``bias + features @ weight.T`` to float32 rounding, the choice
must follow ``$DEFGOAL_SYS_ONEDNN`` and the size thresholds, and the shipped network must
give the reference path's goals whichever backend runs.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from defgoal_sys.nets import matrix_products
from defgoal_sys.nets.matrix_products import (
    ENABLE_VARIABLE,
    MIN_MULTIPLY_ADDS,
    MIN_ROWS,
    forced_backend,
    linear_product,
    onednn_enabled,
    uses_onednn,
)
from defgoal_sys.nets.pointconv import reference_inference
from defgoal_sys.nets.synthetic import box_surface_points

CHECKPOINT = Path(__file__).resolve().parents[2] / "models" / "checkpoints" / "retraction_defgoalnet.pt"
HAS_ONEDNN = matrix_products._onednn_linear_available()
needs_onednn = pytest.mark.skipif(not HAS_ONEDNN, reason="this torch build has no oneDNN linear")
# (rows, inner, columns): the shipped network's aggregate and first-layer products, and
# products below each threshold.
SHAPES = [(512, 1024, 64), (128, 2048, 128), (512, 67, 128), (512, 3, 64), (8, 4096, 256)]


@pytest.fixture
def fresh_setting(monkeypatch):
    """Clears the cached per-process choice before and after a test that sets the variable."""
    onednn_enabled.cache_clear()
    yield monkeypatch
    monkeypatch.delenv(ENABLE_VARIABLE, raising=False)
    onednn_enabled.cache_clear()


def _operands(rows: int, inner: int, columns: int, seed: int) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(seed)
    return (
        torch.randn(rows, inner, generator=generator),
        torch.randn(columns, inner, generator=generator) / inner**0.5,
        torch.randn(columns, generator=generator),
    )


@pytest.mark.parametrize("onednn", [pytest.param(True, marks=needs_onednn), False])
@pytest.mark.parametrize("rows, inner, columns", SHAPES)
def test_both_backends_match_a_float64_product(rows, inner, columns, onednn):
    features, weight, bias = _operands(rows, inner, columns, seed=rows + inner)
    expected = (bias.double() + features.double() @ weight.double().t()).numpy()
    with forced_backend(onednn):
        result = linear_product(features, weight, bias)
    assert result.shape == (rows, columns) and result.dtype == torch.float32
    np.testing.assert_allclose(result.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_addmm_case_writes_into_the_given_buffer():
    features, weight, bias = _operands(512, 3, 64, seed=1)
    out = torch.empty(512, 64)
    with forced_backend(False):
        result = linear_product(features, weight, bias, out=out)
    assert result.data_ptr() == out.data_ptr()
    torch.testing.assert_close(out, torch.addmm(bias, features, weight.t()), rtol=0, atol=0)


def test_thresholds_keep_small_products_on_addmm():
    with forced_backend(True) if HAS_ONEDNN else forced_backend(False):
        assert not uses_onednn(MIN_ROWS - 1, 1 << 16, 1 << 10)  # enough work, too few rows
        assert not uses_onednn(512, 3, 64)  # 98,304 multiply-adds
        assert uses_onednn(MIN_ROWS, MIN_MULTIPLY_ADDS // MIN_ROWS, 1) == HAS_ONEDNN
    with forced_backend(False):
        assert not uses_onednn(512, 1024, 64)


@needs_onednn
def test_forced_backend_is_restored_after_an_error():
    with forced_backend(False):
        with pytest.raises(RuntimeError, match="inside"):
            with forced_backend(True):
                assert uses_onednn(512, 1024, 64)
                raise RuntimeError("inside")
        assert not uses_onednn(512, 1024, 64)


@pytest.mark.parametrize("setting, expected", [("0", False), ("1", HAS_ONEDNN)])
def test_environment_variable_forces_the_choice(fresh_setting, setting, expected):
    fresh_setting.setenv(ENABLE_VARIABLE, setting)
    assert onednn_enabled() is expected
    assert uses_onednn(512, 1024, 64) is expected


@pytest.mark.parametrize("setting", ["yes", "true", "2", " 1"])
def test_environment_variable_rejects_other_values(fresh_setting, setting):
    fresh_setting.setenv(ENABLE_VARIABLE, setting)
    with pytest.raises(ValueError, match=r"expected 0 or 1, got"):
        onednn_enabled()


@pytest.mark.parametrize(
    "features, weight, bias, message",
    [
        (torch.zeros(4, 5), torch.zeros(3, 6), torch.zeros(3), r"got \(4, 5\) and \(3, 6\)"),
        (torch.zeros(4, 5, 1), torch.zeros(3, 5), torch.zeros(3), r"got \(4, 5, 1\)"),
        (torch.zeros(4, 5), torch.zeros(3, 5), torch.zeros(4), r"bias of shape \(3,\), got \(4,\)"),
    ],
)
def test_mismatched_operands_fail_clearly(features, weight, bias, message):
    with pytest.raises(ValueError, match=message):
        linear_product(features, weight, bias)


@pytest.mark.skipif(not CHECKPOINT.exists(), reason="no shipped DefGoalNet checkpoint")
@pytest.mark.parametrize("onednn", [pytest.param(True, marks=needs_onednn), False])
def test_shipped_network_gives_the_reference_goals_on_either_backend(onednn):
    from defgoal_sys.nets.processor import GoalPredictorPipeline

    pipeline = GoalPredictorPipeline.from_checkpoint(CHECKPOINT)
    rng = np.random.default_rng(5)
    current = (box_surface_points(np.array([0.12, 0.08, 0.02]), 512, rng) + [0.0, 0.0, 0.05]).astype(np.float32)
    context = (rng.normal(size=(512, 3)) * [0.05, 0.03, 0.02] + [0.1, 0.0, 0.02]).astype(np.float32)
    with forced_backend(onednn):
        goal = pipeline.predict(current, context)
    with reference_inference(pipeline.model):
        expected = pipeline.predict(current, context)
    assert float(np.abs(goal - expected).max()) <= 1e-5
