"""The centroid-Jacobian refinement stage on a cloud whose centroid is a known linear
function of the tool position (every point moves by ``J_true @ p``): the Jacobian it fits
is that map, and once switched on it drives the centroid onto the goal's."""

import numpy as np
import pytest

from defgoal_sys.control.jacobian_refinement import JacobianRefinedServo
from defgoal_sys.nets.constant_action import ConstantActionPolicy

# Centroid metres per tool metre: an anchored layer follows the tool partly and couples axes.
J_TRUE = np.array([[0.6, 0.1, 0.0], [0.0, 0.5, 0.2], [0.05, 0.0, 0.7]])


def _cloud(base_W: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    """``(N, 3)`` cloud of the tool at ``p_W``: the base shape moved by ``J_TRUE @ p_W``."""
    return base_W + J_TRUE @ p_W


def _episode(gain: float, steps: int = 25) -> tuple[JacobianRefinedServo, list[float]]:
    """Tool starts at 0, goal shape is the one of the tool at (20, -30, 25) mm; the learned
    servo's stand-in is a constant 4 mm push along +x. Returns the servo and the centroid
    error (m) before each step."""
    generator = np.random.default_rng(0)
    base = generator.uniform(-0.03, 0.03, (300, 3))
    goal = _cloud(base, np.array([0.02, -0.03, 0.025]))
    servo = JacobianRefinedServo(ConstantActionPolicy(np.array([[0.004, 0.0, 0.0]])),
                                 switch_distance_m=0.05, gain=gain)
    p = np.zeros(3)
    errors = []
    for _ in range(steps):
        current = _cloud(base, p)
        errors.append(float(np.linalg.norm(goal.mean(axis=0) - current.mean(axis=0))))
        delta_p, delta_R = servo.predict(current, goal, p[None])
        assert delta_p.shape == (1, 3) and delta_R.shape == (1, 3, 3)
        p = p + np.clip(delta_p[0], -0.01, 0.01)
    return servo, errors


def test_fitted_jacobian_is_the_true_map():
    servo = JacobianRefinedServo(ConstantActionPolicy(np.zeros((1, 3))), history=6, ridge=1e-9)
    generator = np.random.default_rng(1)
    base = generator.uniform(-0.03, 0.03, (200, 3))
    p = np.zeros(3)
    for _ in range(7):
        servo.predict(_cloud(base, p), base, p[None])
        p = p + generator.uniform(-0.005, 0.005, 3)
    np.testing.assert_allclose(servo.jacobian(), J_TRUE, atol=1e-4)


def test_refinement_drives_the_centroid_onto_the_goal():
    servo, errors = _episode(gain=0.7)
    assert servo.refining and servo.refined_steps > 0
    assert errors[0] > 0.02 and errors[-1] < 1e-4, errors


def test_without_a_correcting_gain_the_error_stays():
    """The same episode with gain 0: the check above fails when the refinement does nothing."""
    _, errors = _episode(gain=0.0)
    assert errors[-1] > 0.01, errors


def test_one_arm_only():
    servo = JacobianRefinedServo(ConstantActionPolicy(np.zeros((2, 3))))
    with pytest.raises(ValueError, match="expected one arm, got 2"):
        servo.predict(np.zeros((10, 3)), np.zeros((10, 3)), np.zeros((2, 3)))
