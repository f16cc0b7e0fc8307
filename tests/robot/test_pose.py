"""Platform pose read-out: exact on rigid motions, Euler angles round-trip, velocities."""

import jax
import numpy as np
import pytest

from tripod.robot.pose import euler_zyx, fit_pose, polar_rotation, rotation_zyx


@pytest.fixture(scope="module")
def cloud():
    return np.random.default_rng(0).normal(0.0, 30.0, (40, 3))


def test_rigid_motion_is_recovered_exactly(cloud):
    r = rotation_zyx(0.3, -0.2, 1.1)
    t = np.array([12.0, -7.0, 3.0])
    x = (cloud - cloud.mean(0)) @ r.T + cloud.mean(0) + t
    p = fit_pose(cloud, x)
    np.testing.assert_allclose(np.asarray(p.rotation), r, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.rpy), [0.3, -0.2, 1.1], atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.position), cloud.mean(0) + t, atol=1e-9)


def test_rigid_velocity_is_recovered(cloud):
    v0, w = np.array([5.0, 0.0, -2.0]), np.array([0.1, -0.3, 0.7])
    v = v0 + np.cross(w, cloud - cloud.mean(0))
    p = fit_pose(cloud, cloud, v)
    np.testing.assert_allclose(np.asarray(p.velocity), v0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.angular_velocity), w, atol=1e-9)


def test_euler_round_trip_and_polar_factor():
    for rpy in [(0.0, 0.0, 0.0), (0.5, 0.4, -2.5), (-1.0, 1.2, 3.0)]:
        np.testing.assert_allclose(np.asarray(euler_zyx(rotation_zyx(*rpy))), rpy, atol=1e-9)
    r = rotation_zyx(0.2, 0.1, -0.4)
    stretch = np.diag([1.2, 0.9, 1.05])  # symmetric positive: polar factor is r
    np.testing.assert_allclose(np.asarray(polar_rotation(r @ stretch)), r, atol=1e-9)


def test_batched_pose_equals_loop_and_bad_shapes_raise(cloud):
    xs = np.stack([cloud @ rotation_zyx(0.0, 0.0, a).T for a in (0.1, 0.2, 0.3)])
    batched = fit_pose(cloud, xs)
    for k in range(3):
        one = fit_pose(cloud, xs[k])
        np.testing.assert_allclose(np.asarray(batched.rpy[k]), np.asarray(one.rpy), atol=1e-12)
    jitted = jax.jit(lambda x: fit_pose(cloud, x).rpy)(xs)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(batched.rpy), atol=1e-12)
    with pytest.raises(ValueError, match="fit_pose"):
        fit_pose(cloud, cloud[:5])
