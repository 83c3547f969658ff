"""Dense grasp predictor: labels, shapes, learning a synthetic grasp, and the pipeline."""

import numpy as np
import pytest
import torch

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_GRASP_LABEL,
    BATCH_MANIPULATION_POINT,
)
from defgoal_sys.nets.dense_predictor import (
    DensePredictor,
    DensePredictorConfig,
    GraspPipeline,
    arm_probabilities,
    grasp_labels,
    select_grasp_points,
)
from defgoal_sys.nets.errors import ConfigError, NetInputError
from defgoal_sys.nets.synthetic import make_grasp_dataset
from defgoal_sys.nets.training import train_dense_predictor


def _line_cloud(count: int) -> torch.Tensor:
    return torch.arange(float(count)).view(1, count, 1).expand(1, count, 3).contiguous()


def test_single_arm_labels_mark_the_nearest_points():
    labels = grasp_labels(_line_cloud(30), torch.tensor([[[10.0, 10.0, 10.0]]]), 5)
    assert labels.shape == (1, 30) and labels.dtype == torch.int64
    assert labels[0].nonzero().flatten().tolist() == [8, 9, 10, 11, 12]


def test_bimanual_labels_distinguish_arms_and_overlap():
    grasps = torch.tensor([[[5.0, 5.0, 5.0], [8.0, 8.0, 8.0]]])
    labels = grasp_labels(_line_cloud(20), grasps, 5)[0].tolist()
    # arm 1 region 3..7, arm 2 region 6..10, both at 6 and 7.
    assert labels[:12] == [0, 0, 0, 1, 1, 1, 3, 3, 2, 2, 2, 0]
    with pytest.raises(NetInputError, match=r"grasp_points: expected \(B, 1 or 2, 3\), got \(1, 3, 3\)"):
        grasp_labels(_line_cloud(20), torch.zeros(1, 3, 3), 5)


def test_arm_probabilities_and_selection_modes():
    logits = torch.full((1, 6, 4), -10.0)
    logits[0, 1, 1] = 10.0  # arm 1 only
    logits[0, 4, 3] = 10.0  # both arms
    logits[0, 5, 2] = 10.0  # arm 2 only
    probabilities = arm_probabilities(logits, 2)
    assert probabilities.shape == (1, 6, 2)
    cloud = _line_cloud(6)
    argmax = select_grasp_points(cloud, probabilities, "argmax", 2)
    assert argmax[0, 0].tolist() in ([1.0] * 3, [4.0] * 3)
    weighted = select_grasp_points(cloud, probabilities, "weighted", 2)
    assert weighted[0, 0].tolist() == pytest.approx([2.5] * 3, abs=1e-3)
    assert weighted[0, 1].tolist() == pytest.approx([4.5] * 3, abs=1e-3)
    with pytest.raises(NetInputError, match=r"mode: expected one of \('argmax', 'weighted', 'region'\), got 'mean'"):
        select_grasp_points(cloud, probabilities, "mean", 2)


def _naive_region_points(cloud: np.ndarray, probabilities: np.ndarray, k: int) -> np.ndarray:
    """Reference of the "region" mode: (N, 3), (N, A) -> (A, 3), with explicit loops."""
    scores = np.zeros(probabilities.shape)
    for index, point in enumerate(cloud):
        nearest = np.argsort(np.linalg.norm(cloud - point, axis=1), kind="stable")[:k]
        scores[index] = probabilities[nearest].sum(axis=0)
    return cloud[scores.argmax(axis=0)]


def test_region_selection_matches_the_naive_reference():
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-0.05, 0.05, (2, 200, 3))
    probabilities = rng.uniform(0.0, 1.0, (2, 200, 2))
    chosen = select_grasp_points(torch.from_numpy(cloud), torch.from_numpy(probabilities), "region", 12)
    assert chosen.shape == (2, 2, 3)
    for batch in range(2):
        np.testing.assert_array_equal(chosen[batch].numpy(), _naive_region_points(cloud[batch], probabilities[batch], 12))


def test_region_selection_finds_the_centre_of_an_edge_region():
    # A 2 cm grid ending at x = 0 (the edge); the label region of a grasp on the edge at
    # (0, 0) is a half disc. The argmax may sit anywhere in it (here: its inner rim), the
    # weighted mean lies inside the sheet, the region mode returns the grasp.
    xs, ys = np.meshgrid(np.arange(-0.1, 0.0001, 0.005), np.arange(-0.05, 0.0501, 0.005), indexing="ij")
    cloud = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    grasp = torch.tensor([[[0.0, 0.0, 0.0]]])
    cloud_t = torch.from_numpy(cloud)[None]
    region = grasp_labels(cloud_t, grasp.double(), 20)[0].numpy().astype(float)
    probabilities = 0.9 * region
    rim = np.argmax(np.where(region > 0, np.linalg.norm(cloud, axis=1), -1.0))
    probabilities[rim] = 0.95  # the most probable point is the region's farthest one
    probabilities = torch.from_numpy(probabilities).view(1, -1, 1)
    argmax = select_grasp_points(cloud_t, probabilities, "argmax", 20)[0, 0].numpy()
    weighted = select_grasp_points(cloud_t, probabilities, "weighted", 20)[0, 0].numpy()
    chosen = select_grasp_points(cloud_t, probabilities, "region", 20)[0, 0].numpy()
    assert np.linalg.norm(argmax) > 0.009
    assert weighted[0] < -0.003
    np.testing.assert_allclose(chosen, [0.0, 0.0, 0.0], atol=1e-12)


def test_grasp_selection_is_a_checked_config_field_the_pipeline_defaults_to():
    with pytest.raises(ConfigError, match=r"grasp_selection: expected one of \('argmax', 'weighted', 'region'\), got 'mean'"):
        DensePredictorConfig(grasp_selection="mean")
    # A stored config from before the field reads as the argmax it was used with.
    legacy = DensePredictorConfig().to_dict()
    del legacy["grasp_selection"]
    assert DensePredictorConfig.from_dict(legacy).grasp_selection == "argmax"
    data = make_grasp_dataset(1, 64, seed=0)
    current, goal = data[BATCH_CURRENT][0], data[BATCH_GOAL][0]
    for mode in ("argmax", "weighted", "region"):
        config = DensePredictorConfig.for_num_points(64, grasp_neighbours=6, seed=0, grasp_selection=mode)
        pipeline = GraspPipeline(DensePredictor(config))
        np.testing.assert_array_equal(pipeline.predict(current, goal), pipeline.predict(current, goal, mode=mode))


@pytest.mark.parametrize(("num_arms", "classes"), [(1, 2), (2, 4)])
def test_forward_gives_per_point_logits_of_both_clouds(num_arms, classes):
    model = DensePredictor(DensePredictorConfig.for_num_points(64, num_arms=num_arms, grasp_neighbours=8)).eval()
    cloud = torch.randn(3, 64, 3, generator=torch.Generator().manual_seed(0))
    lifted_goal = cloud + torch.tensor([0.0, 0.0, 0.5])
    with torch.no_grad():
        logits = model(cloud, cloud)
        alone = model(cloud[2:], cloud[2:])
        lifted = model(cloud, lifted_goal)
    assert logits.shape == (3, 64, classes) and torch.isfinite(logits).all()
    # One cloud's logits do not depend on the rest of the batch (GroupNorm per sample).
    torch.testing.assert_close(alone[0], logits[2], rtol=0, atol=1e-6)
    # Per point: the logits differ from point to point, and the goal reaches every sample
    # (measured: ~0.13 spread over the points, 0.08-0.12 change for a goal 0.5 up).
    assert logits.std(dim=1).min() > 0.01
    assert (lifted - logits).abs().amax(dim=(1, 2)).min() > 0.01


def test_shipped_size_forward_depends_on_the_goal():
    model = DensePredictor(DensePredictorConfig()).eval()
    cloud = torch.randn(1, 1024, 3, generator=torch.Generator().manual_seed(1))
    goals = torch.cat([cloud, cloud + torch.tensor([0.0, 0.0, 0.5])])
    with torch.no_grad():
        logits = model(cloud.expand(2, -1, -1).contiguous(), goals)
    assert logits.shape == (2, 1024, 2) and torch.isfinite(logits).all()
    # Measured: ~0.16 spread over the points, up to 0.2 change for the lifted goal.
    assert logits.std(dim=1).min() > 0.01
    assert (logits[1] - logits[0]).abs().max() > 0.01


def test_learns_a_synthetic_grasp_label():
    config = DensePredictorConfig.for_num_points(64, grasp_neighbours=6, seed=0)
    train = make_grasp_dataset(16, 64, seed=0)
    test = make_grasp_dataset(6, 64, seed=1)
    model, history = train_dense_predictor(
        train, config, steps=90, val_data=test, log_every=45, progress=False
    )
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"], history
    pipeline = GraspPipeline(model)
    errors_mm, random_mm = [], []
    rng = np.random.default_rng(0)
    for current, goal, grasp in zip(
        test[BATCH_CURRENT], test[BATCH_GOAL], test[BATCH_MANIPULATION_POINT], strict=True
    ):
        chosen = pipeline.predict(current, goal, mode="argmax")
        assert chosen.shape == (1, 3) and chosen.dtype == np.float64
        assert np.min(np.linalg.norm(current - chosen, axis=1)) < 1e-6  # a point of the cloud
        errors_mm.append(1000 * np.linalg.norm(chosen[0] - grasp[0]))
        random_mm.append(1000 * np.linalg.norm(current[rng.integers(len(current))] - grasp[0]))
        weighted = pipeline.predict(current, goal, mode="weighted")
        assert 1000 * np.linalg.norm(weighted[0] - grasp[0]) < 60.0
    # Measured: ~3 mm median against ~90 mm for a random cloud point.
    assert np.median(errors_mm) < 0.4 * np.median(random_mm), (errors_mm, random_mm)
    assert history[-1]["val_grasp_error_mm"] == pytest.approx(np.mean(errors_mm), rel=1e-3)


def test_labels_can_be_given_directly_and_are_checked():
    config = DensePredictorConfig.for_num_points(32, grasp_neighbours=4)
    data = make_grasp_dataset(2, 32, seed=0)
    given = {BATCH_CURRENT: data[BATCH_CURRENT], BATCH_GOAL: data[BATCH_GOAL]}
    given[BATCH_GRASP_LABEL] = np.zeros((2, 32), dtype=np.int64)
    _, history = train_dense_predictor(given, config, steps=1, log_every=1, progress=False)
    assert history[0]["step"] == 1
    given[BATCH_GRASP_LABEL] = np.full((2, 32), 2, dtype=np.int64)
    with pytest.raises(NetInputError, match=r"expected labels in \[0, 2\), got range \[2, 2\]"):
        train_dense_predictor(given, config, steps=1, progress=False)
    del given[BATCH_GRASP_LABEL]
    with pytest.raises(
        NetInputError, match="expected key 'manipulation_point' or 'grasp_label', got neither"
    ):
        train_dense_predictor(given, config, steps=1, progress=False)
