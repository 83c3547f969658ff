"""The two goal baselines and the evaluation helper."""

import numpy as np
import pytest
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.nets.baselines import (
    MeanGoalBaseline,
    NearestNeighbourDemoBaseline,
    evaluate_goal_predictor,
)
from defgoal_sys.nets.errors import NetInputError
from defgoal_sys.nets.synthetic import make_fold_dataset
from defgoal_sys.ops.chamfer import chamfer_distance
from defgoal_sys.ops.errors import PointCloudError


@pytest.fixture(scope="module")
def data():
    return make_fold_dataset(12, 48, seed=5)


def test_nearest_demo_returns_the_training_goal_for_a_training_input(data):
    baseline = NearestNeighbourDemoBaseline.fit(data)
    for index in (0, 7):
        predicted = baseline.predict(data[BATCH_CURRENT][index], data[BATCH_CONTEXT][index])
        np.testing.assert_allclose(predicted, data[BATCH_GOAL][index], atol=1e-6)


def test_nearest_demo_moves_the_goal_into_the_test_frame(data):
    baseline = NearestNeighbourDemoBaseline.fit(data)
    shift = np.array([0.3, -0.2, 0.05], dtype=np.float32)
    moved = baseline.predict(data[BATCH_CURRENT][3] + shift, data[BATCH_CONTEXT][3] + shift)
    np.testing.assert_allclose(moved, data[BATCH_GOAL][3] + shift, atol=1e-6)


def test_mean_goal_fits_better_than_its_starting_medoid(data):
    baseline = MeanGoalBaseline.fit(data, iterations=200)
    start = MeanGoalBaseline.fit(data, iterations=0)
    goals = torch.from_numpy(data[BATCH_GOAL])

    def average_chamfer(candidate: MeanGoalBaseline) -> float:
        predictions = np.stack(
            [candidate.predict(c, t) for c, t in zip(data[BATCH_CURRENT], data[BATCH_CONTEXT], strict=True)]
        )
        return float(chamfer_distance(torch.from_numpy(predictions), goals).sum_sq_m2.mean())

    assert average_chamfer(baseline) < average_chamfer(start)
    # Context is ignored: only the current cloud's frame matters.
    current = data[BATCH_CURRENT][0]
    np.testing.assert_array_equal(
        baseline.predict(current, data[BATCH_CONTEXT][0]), baseline.predict(current, data[BATCH_CONTEXT][5])
    )


def test_evaluation_helper_reports_units_and_checks_keys(data):
    baseline = NearestNeighbourDemoBaseline.fit(data)
    result = evaluate_goal_predictor(baseline, data)
    assert result["chamfer_m2"] == pytest.approx(0.0, abs=1e-9)
    assert result["chamfer_m2_per_sample"].shape == (12,)
    with pytest.raises(NetInputError, match=r"missing \['goal_cloud'\]"):
        evaluate_goal_predictor(
            baseline, {BATCH_CURRENT: data[BATCH_CURRENT], BATCH_CONTEXT: data[BATCH_CONTEXT]}
        )
    with pytest.raises(PointCloudError, match="context_W: expected finite coordinates"):
        baseline.predict(data[BATCH_CURRENT][0], np.full((10, 3), np.nan, dtype=np.float32))
