"""Config validation (expected-vs-got errors), dict round trips and seeded construction."""

import dataclasses

import pytest
import torch

from defgoal_sys.constants import CLOUD_SIZE, SERVO_CLOUD_SIZE
from defgoal_sys.nets.config import (
    PointConvLayerConfig,
    default_encoder_layers,
    scaled_encoder_layers,
)
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig
from defgoal_sys.nets.deformernet import DeformerNetConfig
from defgoal_sys.nets.dense_predictor import DensePredictorConfig
from defgoal_sys.nets.errors import ConfigError


def test_defaults_follow_the_paper():
    config = DefGoalNetConfig()
    assert config.num_points == CLOUD_SIZE == 512
    assert config.encoder_layers == default_encoder_layers()
    first, second, third = config.encoder_layers
    assert (first.npoint, first.k, first.mlp, first.bandwidth) == (512, 32, (64,), 0.1)
    assert (second.npoint, second.k, second.mlp, second.bandwidth) == (128, 64, (128,), 0.2)
    assert third.group_all and third.mlp == (256,) and third.bandwidth == 0.4
    assert config.decoder_hidden == (256, 256)
    assert DeformerNetConfig().num_points == SERVO_CLOUD_SIZE
    assert DeformerNetConfig().head_hidden == (512, 256, 128, 64)
    assert DensePredictorConfig().num_classes == 2
    assert DensePredictorConfig(num_arms=2).num_classes == 4
    assert scaled_encoder_layers(512) == default_encoder_layers()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_points": 0}, r"num_points: expected an int >= 1, got 0"),
        ({"num_points": 5.0}, r"num_points: expected an int, got float"),
        ({"num_points": 256}, r"npoint: expected <= 256 \(points entering the layer\), got 512"),
        ({"emd_weight": -1.0}, r"emd_weight: expected a float >= 0.0, got -1.0"),
        ({"emd_weight": float("nan")}, r"emd_weight: expected a finite float, got nan"),
        ({"learning_rate": 0.0}, r"learning_rate: expected a float > 0, got 0.0"),
        ({"batch_size": True}, r"batch_size: expected an int, got bool"),
        ({"decoder_hidden": (256, 0)}, r"decoder_hidden\[1\]: expected an int >= 1, got 0"),
        ({"decoder_hidden": [256]}, r"decoder_hidden: expected a tuple of ints, got list"),
        ({"seed": -3}, r"seed: expected an int >= 0, got -3"),
        ({"grad_clip_norm": 0.0}, r"grad_clip_norm: expected a float > 0, got 0.0"),
        ({"lr_schedule": "step"}, r"lr_schedule: expected one of \['constant', 'cosine'\], got 'step'"),
    ],
)
def test_defgoalnet_config_rejects_bad_values(overrides, message):
    with pytest.raises(ConfigError, match=message):
        DefGoalNetConfig(**overrides)


def test_layer_stack_rules():
    with pytest.raises(ConfigError, match=r"group-all layer: expected npoint=None and k=None"):
        PointConvLayerConfig(npoint=4, k=2, mlp=(8,), bandwidth=0.1, group_all=True)
    with pytest.raises(ConfigError, match=r"bandwidth: expected a float > 0, got 0"):
        PointConvLayerConfig(npoint=4, k=2, mlp=(8,), bandwidth=0)
    middle_only = default_encoder_layers()[:2]
    with pytest.raises(ConfigError, match=r"encoder_layers\[1\]: expected group_all=True"):
        DefGoalNetConfig(encoder_layers=middle_only)
    too_many_neighbours = (
        PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1),
        PointConvLayerConfig(npoint=128, k=600, mlp=(128,), bandwidth=0.2),
        default_encoder_layers()[2],
    )
    with pytest.raises(ConfigError, match=r"encoder_layers\[1\]\.k: expected <= 512"):
        DefGoalNetConfig(encoder_layers=too_many_neighbours)


def test_servo_and_dense_configs_reject_bad_values():
    with pytest.raises(ConfigError, match=r"num_arms: expected 1 or 2, got 3"):
        DeformerNetConfig(num_arms=3)
    with pytest.raises(ConfigError, match=r"manipulation_neighbours: expected <= num_points = 64, got 100"):
        DeformerNetConfig.for_num_points(64, manipulation_neighbours=100)
    with pytest.raises(ConfigError, match=r"rotation_weight: expected a float >= 0.0, got -1"):
        DeformerNetConfig(rotation_weight=-1)
    with pytest.raises(ConfigError, match=r"propagation_mlps: expected a tuple of 3 width tuples"):
        DensePredictorConfig(propagation_mlps=((8,),))
    with pytest.raises(ConfigError, match=r"grasp_neighbours: expected <= num_points = 32, got 50"):
        DensePredictorConfig.for_num_points(32)


@pytest.mark.parametrize(
    "config",
    [
        DefGoalNetConfig(emd_weight=0.5, grad_clip_norm=2.0),
        DefGoalNetConfig(lr_schedule="cosine"),
        DefGoalNetConfig.for_num_points(64),
        DeformerNetConfig(num_arms=2, rotation_weight=3.0),
        DensePredictorConfig.for_num_points(128, num_arms=2, grasp_neighbours=10),
    ],
)
def test_dict_round_trip_uses_plain_python(config):
    data = config.to_dict()

    def plain(value):
        if isinstance(value, dict):
            return all(isinstance(k, str) and plain(v) for k, v in value.items())
        if isinstance(value, list):
            return all(plain(v) for v in value)
        return value is None or isinstance(value, (bool, int, float, str))

    assert plain(data)
    assert type(config).from_dict(data) == config


def test_a_stored_defgoalnet_config_without_a_schedule_loads_as_constant():
    data = DefGoalNetConfig(lr_schedule="cosine").to_dict()
    del data["lr_schedule"]  # configs stored before the field existed
    assert DefGoalNetConfig.from_dict(data).lr_schedule == "constant"


def test_from_dict_reports_missing_and_unknown_keys():
    data = DefGoalNetConfig().to_dict()
    del data["seed"]
    data["colour"] = "red"
    with pytest.raises(ConfigError, match=r"missing \['seed'\] and unknown \['colour'\]"):
        DefGoalNetConfig.from_dict(data)


def test_construction_is_seeded_and_leaves_the_global_rng_alone():
    config = DefGoalNetConfig.for_num_points(32, seed=7)
    state = torch.random.get_rng_state()
    first, second = DefGoalNet(config), DefGoalNet(config)
    assert torch.equal(torch.random.get_rng_state(), state)
    for (name, a), (_, b) in zip(first.state_dict().items(), second.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    other = DefGoalNet(dataclasses.replace(config, seed=8))
    assert not torch.equal(other.decoder_out.weight, first.decoder_out.weight)
