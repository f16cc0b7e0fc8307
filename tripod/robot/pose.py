"""Pose read-out of a node set: best-fit rigid frame, roll/pitch/yaw, linear/angular velocity.

The frame of a node set (the robot's platform) is fitted to its nodes, never read from fixed
node indices, so it survives remeshing. The rotation is the polar factor of the best-fit affine
map from the rest positions to the current ones, ``H = (Σ b aᵀ)(Σ a aᵀ)⁻¹`` with a, b the rest and
current positions relative to their centroids: exactly R for any rigid motion ``b = R a + t``,
and for a deformed set the rotation nearest to its mean deformation gradient. The polar factor
comes from Newton iterations ``X ← (X + X⁻ᵀ)/2`` (smooth, so gradients exist even for the
trefoil platform, whose in-plane second moments are equal and would make an SVD gradient
undefined).

Angles: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (extrinsic x-y-z, aerospace convention), radians.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Pose:
    """Pose of a node set (any leading batch shape ``...``).

    Attributes:
      position: (..., 3) centroid of the node set (mm).
      rotation: (..., 3, 3) best-fit rotation from the rest frame.
      rpy: (..., 3) roll, pitch, yaw (rad).
      velocity: (..., 3) mean velocity of the set (mm/s).
      angular_velocity: (..., 3) best-fit angular velocity (rad/s).
    """

    position: jnp.ndarray
    rotation: jnp.ndarray
    rpy: jnp.ndarray
    velocity: jnp.ndarray
    angular_velocity: jnp.ndarray


def polar_rotation(h, iters: int = 12):
    """Rotation factor of 3×3 matrices h (..., 3, 3) with det h > 0 (Newton iterations)."""

    def body(_, x):
        return 0.5 * (x + jnp.swapaxes(jnp.linalg.inv(x), -1, -2))

    return jax.lax.fori_loop(0, iters, body, h)


def euler_zyx(r):
    """(roll, pitch, yaw) (..., 3) of rotations r (..., 3, 3), ``R = Rz Ry Rx``."""
    roll = jnp.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = jnp.arcsin(jnp.clip(-r[..., 2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(r[..., 1, 0], r[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], axis=-1)


def rotation_zyx(roll, pitch, yaw) -> np.ndarray:
    """Host helper: the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (3, 3)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def fit_pose(rest, x, v=None) -> Pose:
    """Best-fit pose of a node set.

    Args:
      rest: (K, 3) rest positions of the set (mm).
      x: (..., K, 3) current positions (mm).
      v: (..., K, 3) velocities (mm/s), or None (zero velocities reported).
    """
    rest = jnp.asarray(rest)
    x = jnp.asarray(x)
    if rest.ndim != 2 or rest.shape[-1] != 3 or x.shape[-2:] != rest.shape:
        raise ValueError(f"fit_pose: rest must be (K, 3) and x (..., K, 3), got {rest.shape} "
                         f"and {x.shape}")
    a = rest - rest.mean(0)
    c = x.mean(-2)
    b = x - c[..., None, :]
    saa = a.T @ a
    h = jnp.einsum("...ki,kj->...ij", b, a) @ jnp.linalg.inv(saa)
    r = polar_rotation(h)
    if v is None:
        vel = jnp.zeros_like(c)
        omega = jnp.zeros_like(c)
    else:
        v = jnp.asarray(v)
        vel = v.mean(-2)
        dv = v - vel[..., None, :]
        ang_mom = jnp.cross(b, dv).sum(-2)
        bb = jnp.sum(b * b, -1).sum(-1)[..., None, None]
        inertia = bb * jnp.eye(3, dtype=x.dtype) - jnp.einsum("...ki,...kj->...ij", b, b)
        omega = jnp.linalg.solve(inertia, ang_mom[..., None])[..., 0]
    return Pose(position=c, rotation=r, rpy=euler_zyx(r), velocity=vel, angular_velocity=omega)
