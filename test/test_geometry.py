"""SO(3) maps against analytic identities."""

import numpy as np
import pytest

from relloc_ros.core.so3 import (
    GeometryError,
    hat,
    hat_batch,
    is_so3,
    matrix_from_quat,
    project_to_so3,
    project_to_so3_batch,
    quat_from_matrix,
    rotation_angle_rad,
    so3_exp,
    so3_log,
    so3_log_batch,
    vee,
)


def test_hat_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(hat(a) @ b, np.cross(a, b))
    assert np.allclose(vee(hat(a)), a)
    assert np.allclose(hat_batch(np.stack([a, b])), np.stack([hat(a), hat(b)]))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-3, 0.5, 2.0, 3.1, np.pi - 1e-7, np.pi - 1e-10])
def test_exp_log_round_trip(angle):
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    phi = axis * angle
    R = so3_exp(phi)
    assert is_so3(R, atol=1e-12)
    assert np.allclose(so3_log(R), phi, atol=1e-10)
    assert rotation_angle_rad(np.eye(3), R) == pytest.approx(angle, abs=1e-10)


def test_exp_matches_rodrigues_series():
    phi = np.array([0.1, 0.2, 0.3])
    K = hat(phi)
    series = sum(np.linalg.matrix_power(K, k) / np.prod(np.arange(1, k + 1)) for k in range(25))
    assert np.allclose(so3_exp(phi), series, atol=1e-14)


def test_projection_returns_rotation_not_reflection():
    rng = np.random.default_rng(1)
    R = so3_exp(np.array([0.3, -0.2, 1.0]))
    assert np.allclose(project_to_so3(R + 1e-3 * rng.normal(size=(3, 3))), R, atol=5e-3)
    reflection = np.diag([1.0, 1.0, -1.0]) @ R
    P = project_to_so3(reflection)
    assert is_so3(P) and np.linalg.det(P) == pytest.approx(1.0)


def test_quaternion_round_trip_scalar_last():
    R = so3_exp(np.array([0.1, 0.2, 0.3]))
    q = quat_from_matrix(R)
    assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(matrix_from_quat(q), R)
    assert np.allclose(quat_from_matrix(np.eye(3)), [0, 0, 0, 1])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: hat(np.array([1.0, 2.0])), "shape"),
        (lambda: so3_exp(np.array([np.nan, 0.0, 0.0])), "finite"),
        (lambda: so3_log(np.diag([1.0, 1.0, -1.0])), "not a rotation"),
        (lambda: vee(np.eye(3)), "skew"),
        (lambda: matrix_from_quat(np.array([0.0, 0.0, 0.0, 2.0])), "unit"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    assert issubclass(GeometryError, ValueError)
    with pytest.raises(ValueError, match=match):
        call()


def test_log_at_pi_returns_the_axis_up_to_sign():
    rng = np.random.default_rng(4)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        phi = so3_log(so3_exp(axis * np.pi))
        assert np.linalg.norm(phi) == pytest.approx(np.pi, abs=1e-9)
        assert np.allclose(so3_exp(phi), so3_exp(axis * np.pi), atol=1e-9)


def test_log_matches_scipy_on_random_rotations():
    from scipy.spatial.transform import Rotation

    for R in Rotation.random(50, random_state=3).as_matrix():
        assert np.allclose(so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-10)


def test_batched_projection_equals_single() -> None:
    rng = np.random.default_rng(2)
    m = rng.standard_normal((6, 3, 3))
    m[0] = np.diag([1.0, 1.0, -1.0])  # a reflection: the det fix must flip it into SO(3)
    out = project_to_so3_batch(m)
    for k in range(6):
        assert is_so3(out[k])
        assert np.allclose(out[k], project_to_so3(m[k]), atol=1e-12)


def test_so3_log_batch_matches_so3_log() -> None:
    rng = np.random.default_rng(4)
    phis = rng.normal(size=(50, 3)) * 0.8
    phis = phis[np.linalg.norm(phis, axis=1) < 3.0]  # away from pi (documented limit)
    Rs = np.stack([so3_exp(p) for p in phis])
    out = so3_log_batch(Rs)
    np.testing.assert_allclose(out, np.stack([so3_log(R) for R in Rs]), atol=1e-12)
    np.testing.assert_allclose(out, phis, atol=1e-9)
    np.testing.assert_array_equal(so3_log_batch(np.eye(3)[None]), np.zeros((1, 3)))
