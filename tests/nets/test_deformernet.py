"""DeformerNet: rotation maths, manipulation flags, shapes, training and the servo pipeline."""

import dataclasses
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from defgoal_sys.constants import BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.nets.deformernet import (
    DeformerNet,
    DeformerNetConfig,
    ServoPipeline,
    calibrate_rotation_weight,
    geodesic_angle,
    gram_schmidt_6d_to_matrix,
    manipulation_channels,
    pair_geometry,
)
from defgoal_sys.nets.errors import ConfigError, NetInputError
from defgoal_sys.nets.servo_baselines import servo_baseline_errors
from defgoal_sys.nets.synthetic import make_servo_dataset
from defgoal_sys.nets.training import train_deformernet
from defgoal_sys.ops.errors import PointCloudError


def test_gram_schmidt_gives_proper_rotations():
    six_d = torch.randn(1000, 6, generator=torch.Generator().manual_seed(0)) * 3.0
    rotation = gram_schmidt_6d_to_matrix(six_d)
    identity = torch.eye(3).expand(1000, 3, 3)
    torch.testing.assert_close(rotation.transpose(1, 2) @ rotation, identity, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(1000), atol=1e-5, rtol=0)
    # The first column is the normalised first vector; the second lies in their plane.
    torch.testing.assert_close(rotation[:, :, 0], six_d[:, :3] / six_d[:, :3].norm(dim=1, keepdim=True))
    normal = torch.linalg.cross(six_d[:, :3], six_d[:, 3:], dim=1)
    assert float((rotation[:, :, 1] * normal).sum(dim=1).abs().max()) < 1e-4
    canonical = torch.tensor([[1.0, 0, 0, 0, 1, 0]])
    assert torch.equal(gram_schmidt_6d_to_matrix(canonical)[0], torch.eye(3))


def test_gram_schmidt_recovers_a_matrix_from_its_first_two_columns_and_checks_input():
    matrices = torch.from_numpy(Rotation.random(50, random_state=1).as_matrix())
    six_d = torch.cat([matrices[:, :, 0], matrices[:, :, 1]], dim=1)
    torch.testing.assert_close(gram_schmidt_6d_to_matrix(six_d), matrices)
    with pytest.raises(NetInputError, match=r"expected a tensor of shape \(\.\.\., 6\), got \(4, 5\)"):
        gram_schmidt_6d_to_matrix(torch.zeros(4, 5))
    with pytest.raises(NetInputError, match="expected finite values"):
        gram_schmidt_6d_to_matrix(torch.full((2, 6), float("nan")))


def test_geodesic_angle_matches_scipy_and_has_finite_gradient_at_zero():
    first = Rotation.random(64, random_state=2)
    second = Rotation.random(64, random_state=3)
    expected = (first.inv() * second).magnitude()
    got = geodesic_angle(torch.from_numpy(first.as_matrix()), torch.from_numpy(second.as_matrix()))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-6)
    six_d = torch.tensor([[1.0, 0, 0, 0, 1, 0]], requires_grad=True)
    geodesic_angle(gram_schmidt_6d_to_matrix(six_d), torch.eye(3)[None]).sum().backward()
    assert torch.isfinite(six_d.grad).all()


def test_manipulation_channels_flag_the_nearest_points():
    cloud = torch.arange(20.0).view(1, 20, 1).expand(1, 20, 3).contiguous()
    points = torch.tensor([[[0.0, 0.0, 0.0], [19.0, 19.0, 19.0]]])
    flags = manipulation_channels(cloud, points, 4)
    assert flags.shape == (1, 20, 2)
    assert flags[0, :, 0].nonzero().flatten().tolist() == [0, 1, 2, 3]
    assert flags[0, :, 1].nonzero().flatten().tolist() == [16, 17, 18, 19]


@pytest.mark.parametrize("num_arms", [1, 2])
def test_forward_shapes_and_checks(num_arms):
    config = DeformerNetConfig.for_num_points(64, num_arms=num_arms, manipulation_neighbours=8)
    model = DeformerNet(config)
    current = torch.randn(3, 64, 3, generator=torch.Generator().manual_seed(0))
    output = model(current, current, torch.zeros(3, 64, num_arms))
    assert output.translation_mm.shape == (3, num_arms, 3)
    assert output.rotation_6d.shape == (3, num_arms, 6)
    assert output.rotation.shape == (3, num_arms, 3, 3)
    with pytest.raises(
        NetInputError, match=rf"manipulation: expected shape \(3, 64, {num_arms}\), got \(3, 64, 3\)"
    ):
        model(current, current, torch.zeros(3, 64, 3))
    with pytest.raises(PointCloudError, match="goal: expected batch size B = 3"):
        model(current, current[:2], torch.zeros(3, 64, num_arms))


@pytest.mark.parametrize("num_arms", [1, 2])
def test_linear_skip_is_the_least_squares_map_of_the_pair_geometry(num_arms):
    """Labels that are an exact linear function of the pair geometry are reproduced by the
    fitted map alone (head output zeroed), and the fitted map moves the action with the goal."""
    generator = torch.Generator().manual_seed(3)
    config = DeformerNetConfig.for_num_points(64, num_arms=num_arms, manipulation_neighbours=8)
    model = DeformerNet(config)
    current = torch.randn(40, 64, 3, generator=generator)
    goal = current + torch.randn(40, 1, 3, generator=generator) + 0.1 * torch.randn(40, 64, 3, generator=generator)
    points = current[:, :num_arms] + 0.0
    flags = manipulation_channels(current, points, 8)
    geometry = model.pair_geometry(current, goal, flags)
    assert geometry.shape == (40, 6 + 3 * num_arms)
    assert DeformerNet(dataclasses.replace(config, patch_features=True)).pair_geometry(current, goal, flags).shape == (
        40, 15 if num_arms == 1 else 6 + 15 * num_arms)
    mapping = torch.randn(geometry.shape[1], 3 * num_arms, generator=generator)
    labels = (geometry @ mapping + 5.0).view(40, num_arms, 3)
    model.fit_linear_skip(current, goal, flags, labels)
    with torch.no_grad():
        model.head_out.weight.zero_()
        model.head_out.bias.zero_()
        output = model(current, goal, flags)
    torch.testing.assert_close(output.translation_mm, labels, atol=1e-3, rtol=1e-4)
    with pytest.raises(NetInputError, match="translation_mm of shape"):
        model.fit_linear_skip(current, goal, flags, labels[:, :, :2])


def test_patch_features_say_where_each_arms_patch_went():
    """A goal that moves only arm 0's grasped patch by d: arm 0's patch displacement is d,
    arm 1's is zero, while the goal's centroid moves by a fraction of d; without ``patch``
    the summary has no per-arm displacement at all."""
    generator = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(torch.linspace(-2, 2, 16), torch.linspace(-1, 1, 8), indexing="ij"), -1)
    current = torch.cat([grid.reshape(-1, 2), torch.zeros(128, 1)], dim=1)[None]  # a flat sheet, spacing 0.27
    points = torch.tensor([[[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    flags = manipulation_channels(current, points, 8)
    shift = torch.tensor([0.0, 0.0, 0.1])  # below half the spacing: nearest goal points are the moved ones
    goal = current + flags[..., :1] * shift
    goal = goal[:, torch.randperm(128, generator=generator)]  # no index correspondence
    geometry = pair_geometry(current, goal, flags, patch=True)
    patch, wide = geometry[0, 12:18].view(2, 3), geometry[0, 18:24].view(2, 3)
    side = geometry[0, 24:].view(2, 6)  # each arm's side: the 64 points nearer its grasp
    torch.testing.assert_close(patch[0], shift, atol=1e-6, rtol=0)
    torch.testing.assert_close(patch[1], torch.zeros(3), atol=1e-6, rtol=0)
    # The wider patch (32 points) holds the 8 moved ones and 24 that stay.
    torch.testing.assert_close(wide[0], shift * 8 / 32, atol=1e-6, rtol=0)
    torch.testing.assert_close(wide[1], torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(side[0, :3], shift * 8 / 64, atol=1e-6, rtol=0)
    torch.testing.assert_close(side[1], torch.zeros(6), atol=1e-6, rtol=0)
    assert float(side[0, 5]) > 0.0  # the raised patch spreads arm 0's side along z
    torch.testing.assert_close(geometry[0, 2], shift[2] * 8 / 128, atol=1e-6, rtol=0)
    assert pair_geometry(current, goal, flags).shape == (1, 12)


def test_patch_features_config_checks_and_legacy_default():
    with pytest.raises(ConfigError, match="patch_features: needs geometry_features"):
        DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, geometry_features=False, linear_skip=False,
                                         patch_features=True)
    stored = DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, patch_features=True).to_dict()
    assert DeformerNetConfig.from_dict(stored).patch_features is True
    del stored["patch_features"]
    assert DeformerNetConfig.from_dict(stored).patch_features is False  # the checkpoints from before them


def test_linear_skip_config_checks_and_legacy_default():
    with pytest.raises(ConfigError, match="linear_skip: needs geometry_features"):
        DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, geometry_features=False)
    stored = DeformerNetConfig.for_num_points(64, manipulation_neighbours=8).to_dict()
    del stored["linear_skip"]
    assert DeformerNetConfig.from_dict(stored).linear_skip is False  # checkpoints from before the map
    without = DeformerNet(DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, linear_skip=False))
    with pytest.raises(ConfigError, match="linear_skip=False"):
        without.fit_linear_skip(torch.zeros(2, 64, 3), torch.zeros(2, 64, 3), torch.zeros(2, 64, 1),
                                torch.zeros(2, 1, 3))


def test_rotation_weight_calibration_sets_a_ten_to_one_ratio():
    translation_mm = torch.full((10, 1, 3), 10.0)  # position term 100 mm^2
    rotation = torch.from_numpy(Rotation.from_rotvec([[0.0, 0.0, 0.2]] * 10).as_matrix()).float()[:, None]
    weight = calibrate_rotation_weight(translation_mm, rotation)
    assert weight == pytest.approx(100.0 / (10 * 0.2), rel=1e-4)
    assert calibrate_rotation_weight(translation_mm, torch.eye(3).expand(10, 1, 3, 3)) == 1.0
    # Labels that hardly rotate (0.003 rad) are weighted as if they rotated by the 0.02 rad floor.
    tiny = torch.from_numpy(Rotation.from_rotvec([[0.0, 0.0, 0.003]] * 10).as_matrix()).float()[:, None]
    assert calibrate_rotation_weight(translation_mm, tiny) == pytest.approx(100.0 / (10 * 0.02), rel=1e-4)


def _held_out_servo_run(blind: bool) -> tuple[dict, dict]:
    """Trains on 128 synthetic rigid moves and validates on 32 others (never trained on);
    ``blind`` replaces every goal by its current cloud. Returns (last history entry,
    baselines fitted on the same 128)."""
    config = DeformerNetConfig.for_num_points(32, manipulation_neighbours=8, seed=0, batch_size=16)
    train = make_servo_dataset(128, 32, seed=0)
    val = make_servo_dataset(32, 32, seed=100)
    baselines = servo_baseline_errors(train, val)
    if blind:
        train = {**train, BATCH_GOAL: train[BATCH_CURRENT]}
        val = {**val, BATCH_GOAL: val[BATCH_CURRENT]}
    _, history = train_deformernet(train, config, steps=60, val_data=val, log_every=30, progress=False)
    return history[-1], baselines


def test_training_beats_the_mean_label_on_held_out_servo_samples():
    """Measured: 7.8 mm against 11.8 mm for the mean label (7.4 mm for the centroid linear
    map, which the network starts from; these rigid moves turn up to 22 deg about the
    grasp, which 60 steps do not learn: rotation error 0.38 rad, the identity's)."""
    last, baselines = _held_out_servo_run(blind=False)
    assert last["val_position_rmse_mm"] < 0.75 * baselines["val_mean_label_rmse_mm"], (last, baselines)


def test_a_goal_blind_network_fails_the_held_out_check():
    """The same run with every goal replaced by the current cloud stays at the mean label's
    error or above (measured 12.2 mm against 11.8 mm): the check above can fail."""
    last, baselines = _held_out_servo_run(blind=True)
    assert last["val_position_rmse_mm"] > 0.95 * baselines["val_mean_label_rmse_mm"], (last, baselines)


def test_servo_pipeline_units_frames_and_checks():
    config = DeformerNetConfig.for_num_points(64, num_arms=2, manipulation_neighbours=8, seed=4)
    pipeline = ServoPipeline(DeformerNet(config))
    rng = np.random.default_rng(0)
    current = (rng.normal(size=(200, 3)) * 0.05).astype(np.float32)
    goal = current + np.float32(0.01)
    manip = current[:2].astype(np.float64)
    delta_p, delta_r = pipeline.predict(current, goal, manip)
    assert delta_p.shape == (2, 3) and delta_p.dtype == np.float64
    assert delta_r.shape == (2, 3, 3) and delta_r.dtype == np.float64
    np.testing.assert_allclose(
        delta_r @ delta_r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(delta_r), 1.0, atol=1e-12)
    with torch.inference_mode():
        raw = pipeline.model(*pipeline.prepare(current, goal, manip))
    np.testing.assert_allclose(delta_p, raw.translation_mm[0].double().numpy() / 1000.0, rtol=0, atol=1e-9)
    shift = np.array([0.5, -0.25, 0.125], dtype=np.float32)
    moved_p, moved_r = pipeline.predict(current + shift, goal + shift, manip + shift)
    np.testing.assert_allclose(moved_p, delta_p, atol=1e-6)  # a pure scene shift changes no action
    with pytest.raises(PointCloudError, match=r"p_manip_W: expected shape \(2, 3\), got \(1, 3\)"):
        pipeline.predict(current, goal, manip[:1])
    with pytest.raises(PointCloudError, match="goal_W: expected dtype float32, got float64"):
        pipeline.predict(current, goal.astype(np.float64), manip)


def _servo_scene(seed: int, current_points: int):
    """A small untrained DeformerNet and random current/goal clouds (m) with a grasp point."""
    model = DeformerNet(DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, seed=5))
    rng = np.random.default_rng(seed)
    current = (rng.normal(size=(current_points, 3)) * 0.05).astype(np.float32)
    goal = (rng.normal(size=(150, 3)) * 0.05).astype(np.float32)
    return model, current, goal, current[:1].astype(np.float64)


def test_servo_pipeline_fast_downsampling_takes_an_exact_fps_subset():
    """Fast downsampling: exact FPS from the kernel's start; off: FPS from index 0 (as trained)."""
    from defgoal_sys.ops.farthest_point_sample import farthest_point_sample_any_start
    from defgoal_sys.ops.reference import farthest_point_sample_naive

    model, current, goal, manip = _servo_scene(seed=2, current_points=300)
    fast, exact = ServoPipeline(model), ServoPipeline(model, fast_downsampling=False)
    for pipeline, index in ((fast, farthest_point_sample_any_start(current, 64)),
                            (exact, farthest_point_sample_naive(current, 64, 0))):
        current_n, _, _ = pipeline.prepare(current, goal, manip)
        chosen = current[index]
        np.testing.assert_allclose(current_n[0].numpy() * model.config.input_scale_m + chosen.mean(0), chosen,
                                   atol=1e-6)
    index = farthest_point_sample_any_start(current, 64)
    np.testing.assert_array_equal(index, farthest_point_sample_naive(current, 64, int(index[0])))
    assert index[0] != 0  # this cloud's fast subset starts elsewhere: the two paths differ
    assert not np.allclose(fast.predict(current, goal, manip)[0], exact.predict(current, goal, manip)[0])


def test_servo_pipeline_goal_cache_matches_recomputing_and_follows_goal_edits():
    """The per-goal cache (FPS and the goal encoder's geometry, moved with the centre each
    step) gives what recomputing every call gives, to float rounding, and follows edits."""
    model, current, goal, manip = _servo_scene(seed=1, current_points=200)
    cached, uncached = ServoPipeline(model), ServoPipeline(model, cache_goal=False)
    computed = []
    original = model.goal_encoder.compute_geometries
    model.goal_encoder.compute_geometries = lambda xyz: computed.append(1) or original(xyz)
    first = cached.predict(current, goal, manip)
    np.testing.assert_allclose(first[0], uncached.predict(current, goal, manip)[0], rtol=0, atol=1e-8)
    for shift in (0.001, 0.02, -0.03):  # served from the cache, the current cloud moving
        moved = current + np.float32(shift) * np.array([1.0, -0.5, 0.3], np.float32)
        again = cached.predict(moved, goal, manip)
        expected = uncached.predict(moved, goal, manip)
        np.testing.assert_allclose(again[0], expected[0], rtol=0, atol=1e-8)  # metres
        np.testing.assert_allclose(again[1], expected[1], rtol=0, atol=1e-6)  # ~1e-6 rad
        assert not np.allclose(again[0], first[0], rtol=0, atol=1e-8)  # an untrained net: ~1e-7 m
    assert len(computed) == 1
    goal[:75] += np.float32(0.02)  # edited in place: the cache must not serve the old goal
    edited = cached.predict(current, goal, manip)
    expected = uncached.predict(current, goal, manip)
    np.testing.assert_allclose(edited[0], expected[0], rtol=0, atol=1e-8)
    assert len(computed) == 2 and not np.allclose(edited[0], first[0])
    _, goal_n, _ = cached.prepare(current, goal, manip)
    goal_n.add_(1.0)  # a caller editing its tensor leaves the cache intact
    np.testing.assert_allclose(cached.predict(current, goal, manip)[0], expected[0], rtol=0, atol=1e-8)


def test_servo_pipeline_action_does_not_depend_on_the_calls_before_it():
    """The same inputs give the same action bit for bit, whatever the pipeline served before.

    An evaluation runs one variant's episode after another's in one process; when the first
    episode's goal (another configuration's shape) is the next episode's oracle goal, the
    goal cache used to serve geometries centred on the first episode's cloud, so the
    second episode's actions (and, the loop being chaotic, its end) differed in the last
    bits from the same episode run alone."""
    model, current, goal, manip = _servo_scene(seed=4, current_points=200)
    _, _, other_goal, _ = _servo_scene(seed=5, current_points=200)
    fresh = ServoPipeline(model).predict(current, goal, manip)
    used = ServoPipeline(model)
    used.predict(current + np.float32(0.013), goal, manip)  # the same goal, another cloud first
    after_same_goal = used.predict(current, goal, manip)
    used.predict(current, other_goal, manip)
    used.predict(current + np.float32(-0.021), goal, manip)
    after_other_goals = used.predict(current, goal, manip)
    for again in (after_same_goal, after_other_goals):
        np.testing.assert_array_equal(again[0], fresh[0])
        np.testing.assert_array_equal(again[1], fresh[1])


def test_encoder_with_translated_geometries_matches_computing_them():
    """A translated cloud's groupings are the untranslated ones with moved centroids."""
    model = DeformerNet(DeformerNetConfig.for_num_points(64, manipulation_neighbours=8, seed=6))
    encoder = model.goal_encoder
    cloud = torch.from_numpy((np.random.default_rng(3).normal(size=(1, 64, 3))).astype(np.float32))
    offset = torch.tensor([[[0.3, -0.2, 0.1]]])
    for mode in (torch.no_grad, torch.inference_mode):
        with mode():
            geometries = encoder.compute_geometries(cloud)
            moved = [geometry.translated(offset) for geometry in geometries]
            torch.testing.assert_close(encoder(cloud + offset, geometries=moved), encoder(cloud + offset),
                                       rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(encoder(cloud, geometries=geometries), encoder(cloud), rtol=0, atol=0)
    with pytest.raises(ValueError, match="geometries"), torch.no_grad():
        encoder(cloud, geometries=geometries[:1])
