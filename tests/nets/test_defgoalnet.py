"""DefGoalNet: shapes, input checks, the loss, and real training on a generated task.

The shipped config uses 512 points per cloud; the training tests use 32-64 points (same
architecture, encoder scaled by ``DefGoalNetConfig.for_num_points``) to stay fast on one
thread.
"""

import dataclasses

import numpy as np
import pytest
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.nets.baselines import (
    MeanGoalBaseline,
    NearestNeighbourDemoBaseline,
    evaluate_goal_predictor,
)
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets.errors import ConfigError, NetInputError
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.nets.synthetic import make_fold_dataset
from defgoal_sys.nets.training import train_defgoalnet
from defgoal_sys.ops.earth_movers_distance import earth_movers_distance
from defgoal_sys.ops.errors import PointCloudError


def _cloud(batch: int, points: int, seed: int) -> torch.Tensor:
    return torch.randn(batch, points, 3, generator=torch.Generator().manual_seed(seed))


def test_shipped_network_maps_512_point_clouds_to_a_512_point_goal():
    model = DefGoalNet(DefGoalNetConfig()).eval()
    current, context = _cloud(2, 512, 0), _cloud(2, 512, 1)
    with torch.no_grad():
        goal = model(current, context)
        alone = model(current[1:], context[1:])
        swapped_context = model(current, context.flip(0))
        swapped_current = model(current.flip(0), context)
    assert goal.shape == (2, 512, 3) and goal.dtype == torch.float32 and torch.isfinite(goal).all()
    assert model.decoder_out.out_features == 3 * 512
    # One sample's goal does not depend on the rest of the batch (GroupNorm per sample).
    torch.testing.assert_close(alone[0], goal[1], rtol=0, atol=1e-5)
    # Both towers reach the output: another context, or another current cloud, moves every
    # sample's goal (measured: 0.07 and 0.09 in the normalised frame); the goal is a cloud
    # of distinct points, not one point repeated (measured spread 0.4 per axis).
    assert (swapped_context - goal).abs().amax(dim=(1, 2)).min() > 0.01
    assert (swapped_current - goal).abs().amax(dim=(1, 2)).min() > 0.01
    assert goal.std(dim=1).min() > 0.05


@pytest.mark.parametrize(
    ("current", "context", "message"),
    [
        (_cloud(2, 48, 0), _cloud(2, 32, 1), r"current: expected \(B, 32, 3\) float32, got \(2, 48, 3\)"),
        (
            _cloud(2, 32, 0).double(),
            _cloud(2, 32, 1),
            r"current: expected \(B, 32, 3\) float32, got .* torch.float64",
        ),
        (_cloud(2, 32, 0), _cloud(3, 32, 1), r"context: expected batch size B = 2"),
        (_cloud(1, 32, 0) * float("nan"), _cloud(1, 32, 1), r"current: expected finite coordinates"),
        (torch.zeros(32, 3), _cloud(1, 32, 1), r"current: expected shape \(B, N, 3\), got \(32, 3\)"),
    ],
)
def test_forward_rejects_bad_inputs(current, context, message):
    model = DefGoalNet(DefGoalNetConfig.for_num_points(32))
    with pytest.raises(PointCloudError, match=message):
        model(current, context)


def test_loss_is_chamfer_plus_weighted_sum_form_emd():
    target = _cloud(2, 40, 0)
    permuted = target[:, torch.randperm(40, generator=torch.Generator().manual_seed(1))]
    loss, parts = defgoalnet_loss(permuted, target, emd_weight=2.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-9)
    predicted = target + 0.1
    loss, parts = defgoalnet_loss(predicted, target, emd_weight=2.0)
    emd_sum = float(earth_movers_distance(predicted, target).mean()) * 40
    assert parts["emd"] == pytest.approx(emd_sum, rel=1e-5)
    assert parts["loss"] == pytest.approx(parts["chamfer"] + 2.0 * emd_sum, rel=1e-5)
    _, no_emd = defgoalnet_loss(predicted, target, emd_weight=0.0)
    assert no_emd["emd"] == 0.0 and no_emd["loss"] == pytest.approx(parts["chamfer"], rel=1e-6)


def test_training_beats_the_mean_goal_baseline_on_held_out_samples():
    train = make_fold_dataset(16, 64, seed=0)
    test = make_fold_dataset(8, 64, seed=1)
    config = DefGoalNetConfig.for_num_points(64, seed=0)
    model, history = train_defgoalnet(train, config, steps=60, val_data=test, log_every=30, progress=False)
    assert [entry["step"] for entry in history] == [30, 60]
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    learned = evaluate_goal_predictor(GoalPredictorPipeline(model), test)
    mean = evaluate_goal_predictor(MeanGoalBaseline.fit(train, iterations=300), test)
    nearest = evaluate_goal_predictor(NearestNeighbourDemoBaseline.fit(train), test)
    assert history[-1]["val_chamfer_m2"] == pytest.approx(learned["chamfer_m2"], rel=1e-3)
    # Measured (60 steps): 0.061 m^2 learned, ~0.37 m^2 mean goal, ~0.015 m^2 nearest demo.
    assert learned["chamfer_m2"] < 0.25 * mean["chamfer_m2"], (learned, mean, nearest)
    assert learned["mean_nn_mm"] < 0.5 * mean["mean_nn_mm"]


def test_training_is_deterministic_and_resumes_exactly(tmp_path):
    data = make_fold_dataset(6, 32, seed=2)
    held_out = make_fold_dataset(3, 32, seed=4)  # validated on, never trained on
    config = DefGoalNetConfig.for_num_points(32, batch_size=4, seed=3)
    run = {"log_every": 3, "progress": False, "val_data": held_out}
    straight, history = train_defgoalnet(data, config, steps=6, **run)
    again, _ = train_defgoalnet(data, config, steps=6, **run)
    checkpoint = tmp_path / "half.pt"
    train_defgoalnet(data, config, steps=3, checkpoint_path=checkpoint, **run)
    resumed, resumed_history = train_defgoalnet(data, config, steps=6, resume_from=checkpoint, **run)
    # The held-out validation is part of the history, and the resumed run reproduces it.
    assert [entry["step"] for entry in history if "val_mean_nn_mm" in entry] == [3, 6]
    assert history[-1]["val_mean_nn_mm"] == pytest.approx(
        evaluate_goal_predictor(GoalPredictorPipeline(straight), held_out)["mean_nn_mm"], rel=1e-3)
    for name, value in straight.state_dict().items():
        assert torch.equal(value, again.state_dict()[name]), name
        assert torch.equal(value, resumed.state_dict()[name]), name
    assert resumed_history == history
    other_seed, _ = train_defgoalnet(data, config, steps=6, log_every=3, progress=False, data_seed=11)
    assert not torch.equal(other_seed.decoder_out.weight, straight.decoder_out.weight)
    with pytest.raises(ConfigError, match="expected a checkpoint of the same config"):
        train_defgoalnet(
            data,
            dataclasses.replace(config, learning_rate=0.5),
            steps=6,
            progress=False,
            resume_from=checkpoint,
        )


def test_training_data_are_validated():
    data = make_fold_dataset(2, 32, seed=0)
    config = DefGoalNetConfig.for_num_points(32)
    with pytest.raises(NetInputError, match=r"missing \['goal_cloud'\]"):
        train_defgoalnet(
            {k: data[k] for k in (BATCH_CURRENT, BATCH_CONTEXT)}, config, steps=1, progress=False
        )
    bad = dict(data)
    bad[BATCH_GOAL] = data[BATCH_GOAL][:, :16]
    with pytest.raises(NetInputError, match=r"goal_cloud\]: expected shape \(2, 32, 3\)"):
        train_defgoalnet(bad, config, steps=1, progress=False)
    bad[BATCH_GOAL] = np.full_like(data[BATCH_GOAL], np.inf)
    with pytest.raises(NetInputError, match="expected finite values"):
        train_defgoalnet(bad, config, steps=1, progress=False)
    with pytest.raises(ConfigError, match="steps: expected an int >= 0"):
        train_defgoalnet(data, config, steps=-1, progress=False)


def test_standardized_features_are_fitted_on_training_samples_and_stored(tmp_path):
    from defgoal_sys.nets.checkpoint import load_checkpoint, save_checkpoint

    data = make_fold_dataset(6, 32, seed=2)
    config = DefGoalNetConfig.for_num_points(32, batch_size=4, seed=3, decoder_norm=False,
                                             standardize_features=True)
    model, _ = train_defgoalnet(data, config, steps=2, log_every=1, progress=False)
    assert all(isinstance(block.norm, torch.nn.Identity) for block in model.decoder_hidden)
    # The buffers are the statistics of the untrained encoders on the training samples
    # (the encoders are trained afterwards): refit an untrained twin and compare.
    twin = DefGoalNet(config)
    from defgoal_sys.nets.datasets import GoalDataset

    samples = GoalDataset.from_arrays(data, 32)
    twin.fit_feature_statistics(samples.current, samples.context)
    assert torch.allclose(model.feature_mean, twin.feature_mean, atol=1e-5)
    assert torch.allclose(model.feature_std, twin.feature_std, atol=1e-5)
    standardized = (twin.features(samples.current, samples.context) - twin.feature_mean) / twin.feature_std
    live = twin.feature_std > twin.feature_std.min()  # channels above the deviation floor
    assert torch.allclose(standardized.mean(0), torch.zeros(()), atol=1e-4)
    assert torch.allclose(standardized.std(0)[live], torch.ones(()), atol=1e-3)
    path = tmp_path / "goal.pt"
    save_checkpoint(path, model, config)
    loaded, loaded_config, _ = load_checkpoint(path, "defgoalnet")
    assert loaded_config == config
    assert torch.equal(loaded.feature_std, model.feature_std)
    with torch.no_grad():
        assert torch.equal(loaded.eval()(samples.current, samples.context),
                           model.eval()(samples.current, samples.context))


def test_decoder_options_config_checks_and_legacy_defaults():
    with pytest.raises(ConfigError, match="decoder_norm: expected a bool"):
        DefGoalNetConfig.for_num_points(32, decoder_norm=1)
    stored = DefGoalNetConfig.for_num_points(32, decoder_norm=False, standardize_features=True).to_dict()
    assert DefGoalNetConfig.from_dict(stored).standardize_features is True
    del stored["decoder_norm"], stored["standardize_features"]
    legacy = DefGoalNetConfig.from_dict(stored)  # the checkpoints from before the options
    assert legacy.decoder_norm is True and legacy.standardize_features is False
    with pytest.raises(ConfigError, match="standardize_features=False"):
        DefGoalNet(legacy).fit_feature_statistics(_cloud(2, 32, 0), _cloud(2, 32, 1))
