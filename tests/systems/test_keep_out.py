"""The wrapping tube's keep-out region: the cylinder fit (synthetic and rendered clouds),
the projection, and ShapeServo keeping its commands out of it in a Drake simulation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.systems.keep_out import CylinderKeepOut
from tests.systems.test_shape_servo import _run


def _tube_points(rng: np.random.Generator, *, radius: float, length: float, yaw: float,
                 centre: np.ndarray) -> np.ndarray:
    """A tube's upper 240 degrees of surface and one visible end cap (the cap's points are
    off the curved surface, like a camera sees them)."""
    axial = rng.uniform(-length / 2, length / 2, 1500)
    angle = rng.uniform(math.radians(-30), math.radians(210), 1500)
    surface = np.column_stack([axial, radius * np.cos(angle), radius * np.sin(angle)])
    cap_r, cap_a = radius * np.sqrt(rng.uniform(0, 1, 200)), rng.uniform(0, 2 * math.pi, 200)
    cap = np.column_stack([np.full(200, length / 2), cap_r * np.cos(cap_a), cap_r * np.sin(cap_a)])
    local = np.vstack([surface, cap])
    rotation = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    return (local @ rotation.T + centre).astype(np.float32)


def test_fit_recovers_a_partially_seen_tube_with_an_end_cap() -> None:
    rng = np.random.default_rng(0)
    centre = np.array([0.01, -0.005, 0.03])
    cloud = _tube_points(rng, radius=0.0125, length=0.15, yaw=math.radians(20), centre=centre)
    keep_out = CylinderKeepOut.FromCloud(cloud, clearance_m=0.002)
    assert abs(keep_out.radius_m - 0.0145) < 3e-4  # fitted 12.5 mm + 2 mm clearance
    expected_axis = np.array([math.cos(math.radians(20)), math.sin(math.radians(20)), 0.0])
    assert abs(abs(keep_out.axis_W @ expected_axis) - 1.0) < 1e-4  # within ~1 degree
    assert keep_out.distance_to_axis(centre) < 3e-4


def test_projection_moves_inside_points_onto_the_surface_only() -> None:
    keep_out = CylinderKeepOut(p_WA=np.zeros(3), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.01)
    outside = np.array([0.3, 0.0, 0.02])
    np.testing.assert_array_equal(keep_out.project(outside), outside)
    np.testing.assert_allclose(keep_out.project(np.array([0.2, 0.003, -0.004])), [0.2, 0.006, -0.008], atol=1e-12)
    np.testing.assert_allclose(keep_out.project(np.array([0.1, 0.0, 0.0])), [0.1, 0.0, 0.01], atol=1e-12)


@pytest.mark.parametrize(("cloud", "clearance", "fragment"), [
    (np.zeros((20, 2)), 0.0, "(K, 3)"),
    (np.zeros((5, 3)), 0.0, ">= 10 points"),
    (np.full((20, 3), np.nan), 0.0, "finite"),
    (np.random.default_rng(1).normal(size=(50, 3)), -0.001, "clearance_m"),
])
def test_bad_clouds_fail_clearly(cloud: np.ndarray, clearance: float, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        CylinderKeepOut.FromCloud(cloud, clearance_m=clearance)


def test_fit_on_the_rendered_wrapping_context_cloud(tmp_path: Path) -> None:
    from defgoal_sys.episode import sense_initial_clouds
    from defgoal_sys.scenario import load_scenario
    from defgoal_sys.tasks.wrapping import make_wrapping_layout, sample_wrapping_params

    scenario = load_scenario(task="wrapping", overrides={"tissue.divisions": [4, 8, 1]})
    params = sample_wrapping_params(scenario, 3)
    _, context_cloud = sense_initial_clouds(scenario, make_wrapping_layout(scenario, params), tmp_path)
    keep_out = CylinderKeepOut.FromCloud(context_cloud, clearance_m=0.0)
    assert abs(keep_out.radius_m - params.cylinder_radius_m) < 1.5e-3  # rendered, downsampled view
    axis = np.array([math.cos(params.yaw_rad), math.sin(params.yaw_rad), 0.0])
    assert abs(abs(keep_out.axis_W @ axis) - 1.0) < 1e-3


def test_shape_servo_keeps_its_commands_out_of_the_region() -> None:
    """The constant +x push drives the tool through a cylinder across its path (axis along
    y at x = 3 cm, 4 mm below the path); with the keep-out every command stays outside it,
    and the tool slides over the top and past it."""
    keep_out = CylinderKeepOut(p_WA=np.array([0.03, 0.0, -0.004]), axis_W=np.array([0.0, 1.0, 0.0]),
                               radius_m=0.012)
    commands = _pushed_commands(keep_out)
    distances = [keep_out.distance_to_axis(p) for p in commands[1:]]
    assert min(distances) >= 0.012 - 1e-9 and max(p[0] for p in commands) > 0.04  # went past it
    commands = _pushed_commands(None)
    assert min(keep_out.distance_to_axis(p) for p in commands[1:]) < 0.012  # without: through it


def _pushed_commands(keep_out: CylinderKeepOut | None) -> list[np.ndarray]:
    """The commanded tool-tip positions of a ShapeServo whose model pushes 1 cm along +x
    every period (the measured tip is the last command)."""
    commands: list[np.ndarray] = []

    class RecordingPush:
        def predict(self, current_W, goal_W, p_manip_W):
            commands.append(np.array(p_manip_W[0], float))
            return np.array([[0.01, 0.0, 0.0]]), np.eye(3)[None]

    _run(RecordingPush(), keep_out=keep_out)
    return commands


def test_axial_bands_hold_each_arm_near_its_grasp() -> None:
    tube = CylinderKeepOut(p_WA=np.array([0.0, 0.0, 0.02]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.01)
    grasps = np.array([[0.01, -0.06, 0.0], [-0.02, 0.06, 0.0]])
    banded = tube.WithAxialBand(grasps, half_width_m=0.005)
    assert banded.band_centres_m == pytest.approx((0.01, -0.02))
    inside_band = np.array([0.012, -0.05, 0.01])
    np.testing.assert_array_equal(banded.project(inside_band, 0), inside_band)
    np.testing.assert_allclose(banded.project(inside_band, 1), [-0.015, -0.05, 0.01], atol=1e-12)  # arm 1's band
    np.testing.assert_allclose(banded.project(np.array([0.05, 0.06, 0.0]), 0), [0.015, 0.06, 0.0], atol=1e-12)
    # The band and the tube together: moved along the axis, then radially out.
    np.testing.assert_allclose(banded.project(np.array([0.05, 0.0, 0.025]), 0), [0.015, 0.0, 0.03], atol=1e-12)
    np.testing.assert_allclose(tube.project(np.array([0.05, 0.06, 0.0]), 1), [0.05, 0.06, 0.0])  # no bands
    for grasps, width, fragment in [(np.zeros((2, 2)), 0.0, r"\(A, 3\)"), (np.full((1, 3), np.nan), 0.0, "finite"),
                                    (np.zeros((1, 3)), -0.001, "half_width_m")]:
        with pytest.raises(ValueError, match=fragment):
            tube.WithAxialBand(grasps, half_width_m=width)


def test_shape_servo_stops_a_push_along_the_axis_at_the_band() -> None:
    """The constant +x push along a tube's axis (far off the path): with a +-2 cm band
    round the start the commands stop at x = 2 cm; without it the push runs on."""
    tube = CylinderKeepOut(p_WA=np.array([0.0, 1.0, 0.0]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.01)
    x_final, _ = _run(keep_out=tube.WithAxialBand(np.zeros((1, 3)), half_width_m=0.02), stall_steps=3)
    assert x_final == pytest.approx(0.02, abs=1e-9)
    x_final, _ = _run(keep_out=tube, stall_steps=3)
    assert x_final > 0.04


def test_a_tool_inside_the_region_leaves_it_at_the_step_bound() -> None:
    """The tool starts on the axis of a 3 cm keep-out cylinder: the projection alone would
    jump it 3 cm in one period; the servo moves it out 1 cm (its max_step_m) per period."""
    keep_out = CylinderKeepOut(p_WA=np.zeros(3), axis_W=np.array([0.0, 1.0, 0.0]), radius_m=0.03)
    commands: list[np.ndarray] = []

    class StandStill:
        def predict(self, current_W, goal_W, p_manip_W):
            commands.append(np.array(p_manip_W[0], float))  # measured = last command
            return np.array([[1e-4, 0.0, 0.0]]), np.eye(3)[None]

    _run(StandStill(), keep_out=keep_out, small_step_m=0.0, stall_steps=6)
    steps = np.linalg.norm(np.diff(np.array(commands), axis=0), axis=1)
    assert steps.max() <= 0.01 + 1e-9
    assert keep_out.distance_to_axis(commands[-1]) >= 0.03 - 1e-9  # out after three periods
    assert np.sum(steps > 0.009) == 3


def test_each_arm_keeps_to_its_own_band() -> None:
    """Two arms pushed +x from the origin: the left one's band is +-1 cm round x = 0, the
    right one's round x = 5 cm; each stops at its own band's end."""
    from tests.systems.test_shape_servo import _run_two_arms

    class BothPush:
        def predict(self, current_W, goal_W, p_manip_W):
            return np.array([[0.01, 0.0, 0.0], [0.01, 0.0, 0.0]]), np.stack([np.eye(3)] * 2)

    tube = CylinderKeepOut(p_WA=np.array([0.0, 1.0, 0.0]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.01)
    banded = tube.WithAxialBand(np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]), half_width_m=0.01)
    servo, context = _run_two_arms(BothPush(), duration_s=1.05, keep_out=banded)
    assert servo.GetOutputPort("X_WE_desired_left").Eval(context).translation()[0] == pytest.approx(0.01)
    assert servo.GetOutputPort("X_WE_desired_right").Eval(context).translation()[0] == pytest.approx(0.06)


def test_floors_hold_each_arm_above_its_grasp_height() -> None:
    """Floors 2 mm under each grasp; a point the radial move would push below the floor
    goes to the tube's surface at the floor's height, on its own side of the axis."""
    tube = CylinderKeepOut(p_WA=np.array([0.0, 0.0, 0.026]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.0134)
    grasps = np.array([[0.0, -0.07, 0.016], [0.0, 0.07, 0.010]])
    floored = tube.WithFloor(grasps, below_grasp_m=0.002)
    assert floored.floor_heights_m == pytest.approx((0.014, 0.008))
    np.testing.assert_allclose(floored.project(np.array([0.0, -0.05, -0.01]), 0), [0.0, -0.05, 0.014], atol=1e-12)
    np.testing.assert_allclose(floored.project(np.array([0.0, -0.05, -0.01]), 1), [0.0, -0.05, 0.008], atol=1e-12)
    above = np.array([0.0, 0.05, 0.02])
    np.testing.assert_array_equal(floored.project(above, 0), above)
    low_in_tube = floored.project(np.array([0.0, -0.005, 0.02]), 0)  # radially out would end at z = 15.7 mm
    assert low_in_tube[2] >= 0.014 - 1e-12 and floored.distance_to_axis(low_in_tube) >= 0.0134 - 1e-12
    under = floored.project(np.array([0.0, 0.001, 0.015]), 0)  # under the axis: sideways out, at the floor
    assert under[2] == pytest.approx(0.014) and under[1] > 0.0 and floored.distance_to_axis(under) == pytest.approx(0.0134)
    for grasps, margin, fragment in [(np.zeros(3), 0.0, r"\(A, 3\)"), (np.full((1, 3), np.inf), 0.0, "finite"),
                                     (np.zeros((1, 3)), -0.001, "below_grasp_m")]:
        with pytest.raises(ValueError, match=fragment):
            tube.WithFloor(grasps, below_grasp_m=margin)


def test_shape_servo_stops_a_downward_push_at_the_floor() -> None:
    """A push down and along +x (a tube far off the path): with a floor 1 cm under the
    grasp the commands never go lower; without it they sink 3 cm in three periods."""
    lowest: list[float] = []

    class PushDown:
        def predict(self, current_W, goal_W, p_manip_W):
            lowest.append(float(p_manip_W[0][2]))  # measured = last command
            return np.array([[0.005, 0.0, -0.01]]), np.eye(3)[None]

    tube = CylinderKeepOut(p_WA=np.array([0.0, 1.0, 0.0]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.01)
    _run(PushDown(), keep_out=tube.WithFloor(np.zeros((1, 3)), below_grasp_m=0.01), stall_steps=6)
    assert min(lowest) == pytest.approx(-0.01, abs=1e-9)
    lowest.clear()
    _run(PushDown(), keep_out=tube, stall_steps=6)
    assert min(lowest) < -0.025



def test_over_the_top_moves_points_below_the_axis_up_round_the_tube() -> None:
    """Inside and below the axis: to the surface at the mirror point above it, not radially
    down; inside above the axis, and outside, as without the rule."""
    tube = CylinderKeepOut(p_WA=np.array([0.0, 0.0, 0.03]), axis_W=np.array([1.0, 0.0, 0.0]), radius_m=0.015)
    over = tube.WithOverTheTop()
    assert over.over_the_top and not tube.over_the_top
    low = np.array([0.002, 0.01, 0.025])  # 5 mm under the axis, 1 cm to its side
    np.testing.assert_allclose(tube.project(low), [0.002, 0.015 / np.hypot(0.01, 0.005) * 0.01,
                                                   0.03 - 0.015 / np.hypot(0.01, 0.005) * 0.005], atol=1e-12)
    up = over.project(low)
    np.testing.assert_allclose(up, [0.002, tube.project(low)[1], 0.03 + 0.03 - tube.project(low)[2]], atol=1e-12)
    assert over.distance_to_axis(up) == pytest.approx(0.015)
    np.testing.assert_allclose(over.project(np.array([0.0, 0.0, 0.02])), [0.0, 0.0, 0.045], atol=1e-12)
    for point in ([0.0, 0.012, 0.035], [0.0, 0.03, 0.02], [0.0, -0.01, 0.001]):  # above the axis; outside
        np.testing.assert_array_equal(over.project(np.array(point)), tube.project(np.array(point)))
    floored = over.WithFloor(np.array([[0.0, 0.0, 0.02]]), below_grasp_m=0.002)  # keeps the rule
    assert floored.over_the_top and floored.project(np.array([0.0, 0.01, 0.025]))[2] > 0.03


def test_shape_servo_goes_over_the_tube_not_under_it() -> None:
    """A push along +x aimed 1 mm under a tube's axis (axis along y at x = 3 cm): the
    radial move slides the commands down round the tube's lower half; over the top, they
    stay above the axis and pass over it."""
    keep_out = CylinderKeepOut(p_WA=np.array([0.03, 0.0, 0.001]), axis_W=np.array([0.0, 1.0, 0.0]),
                               radius_m=0.012)
    commands = _pushed_commands(keep_out)
    assert min(p[2] for p in commands) < 0.001 - 0.01  # under the axis, round the lower half
    commands = _pushed_commands(keep_out.WithOverTheTop())
    assert min(p[2] for p in commands[1:]) >= -1e-9 and max(p[2] for p in commands) > 0.01
    assert min(keep_out.distance_to_axis(p) for p in commands[1:]) >= 0.012 - 1e-9
    assert max(p[0] for p in commands) > 0.04  # went past it


def test_the_wrapping_scenario_builds_its_region_with_band_and_floor() -> None:
    """``keep_out_region`` from the shipped wrapping servo config: the fitted tube plus a
    1 cm band and a floor 2 mm under each grasp; with both switched off, neither."""
    import dataclasses as dc

    from defgoal_sys.episode import keep_out_region
    from defgoal_sys.scenario import load_scenario

    config = load_scenario(task="wrapping").servo
    cloud = _tube_points(np.random.default_rng(1), radius=0.0125, length=0.15, yaw=0.3,
                         centre=np.array([0.0, 0.0, 0.028]))
    grasps = np.array([[0.0, -0.07, 0.016], [0.01, 0.07, 0.009]])
    region = keep_out_region(config, cloud, grasps)
    assert region.radius_m == pytest.approx(0.0125 + config.keep_out_clearance_m, abs=3e-4)
    assert region.band_half_width_m == 0.01 and len(region.band_centres_m) == 2
    assert region.floor_heights_m == pytest.approx((0.014, 0.007))
    bare = keep_out_region(dc.replace(config, keep_out_axial_band_m=-1.0, keep_out_floor_below_grasp_m=-1.0),
                           cloud, grasps)
    assert bare.band_centres_m == () and bare.floor_heights_m == ()
    assert not region.over_the_top  # as shipped
    assert keep_out_region(dc.replace(config, keep_out_over_the_top=True), cloud, grasps).over_the_top
