"""Quaternion algebra for orientations, scalar first: q = (q0, q1, q2, q3).

A unit quaternion q_alpha = (cos(alpha/2), n sin(alpha/2)) rotates by the angle
alpha about the unit axis n; a vector r is rotated as r' = q (0, r) q*.
All functions broadcast over leading axes; the last axis holds the components.
"""

import jax.numpy as jnp

from jaxrot.vector import safe_norm

IDENTITY = (1.0, 0.0, 0.0, 0.0)


def multiply(a, b):
    """Hamilton product a b of quaternions of shape (..., 4)."""
    a0, a1, a2, a3 = jnp.moveaxis(a, -1, 0)
    b0, b1, b2, b3 = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ],
        axis=-1,
    )


def conjugate(q):
    """q* = (q0, -q1, -q2, -q3); the inverse of a unit quaternion."""
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype)


def normalize(q):
    """q / |q|."""
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def pure(r):
    """The pure quaternion (0, r) of a vector r of shape (..., 3)."""
    return jnp.concatenate([jnp.zeros_like(r[..., :1]), r], axis=-1)


def rotate(q, r):
    """Rotate vectors r (..., 3) from the body frame to the world frame: q (0, r) q*."""
    return multiply(multiply(q, pure(r)), conjugate(q))[..., 1:]


def from_axis_angle(axis, angle):
    """(cos(angle/2), n sin(angle/2)) with n = axis/|axis|; angle in radians."""
    axis = jnp.asarray(axis)
    angle = jnp.asarray(angle, axis.dtype)[..., None]
    n = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    return jnp.concatenate([jnp.cos(angle / 2), n * jnp.sin(angle / 2)], axis=-1)


def rotation_angle(q):
    """Angle in [0, pi] of the rotation that the unit quaternion q describes."""
    s = jnp.linalg.norm(q[..., 1:], axis=-1)
    return 2.0 * jnp.arctan2(s, jnp.abs(q[..., 0]))


def to_matrix(q):
    """The rotation matrix A (..., 3, 3) of the lecture, r_world = A r_body."""
    q0, q1, q2, q3 = jnp.moveaxis(q, -1, 0)
    rows = [
        [q0**2 + q1**2 - q2**2 - q3**2, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
        [2 * (q1 * q2 + q0 * q3), q0**2 - q1**2 + q2**2 - q3**2, 2 * (q2 * q3 - q0 * q1)],
        [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0**2 - q1**2 - q2**2 + q3**2],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def update_lecture(q, omega, dt):
    """The lecture's update: one Euler step of dq/dt = 1/2 (0, omega) q, then q -> q/|q|.

    For constant omega this rotates by 2 atan(|omega| dt / 2) per step instead of
    |omega| dt: a relative angle error of about (|omega| dt)^2 / 12.
    """
    return normalize(q + 0.5 * dt * multiply(pure(omega), q))


def update_exponential(q, omega, dt):
    """Exact update for constant world-frame omega over dt: q -> exp(dt/2 (0, omega)) q.

    The exponential of the pure quaternion is the rotation by |omega| dt about
    omega/|omega|; the renormalisation only removes roundoff.
    """
    w = safe_norm(omega, axis=-1, keepdims=True)
    half_angle = 0.5 * dt * w
    # sin(x)/|omega| written as dt/2 sinc so that omega = 0 has a finite gradient.
    axis_factor = 0.5 * dt * jnp.sinc(half_angle / jnp.pi)
    dq = jnp.concatenate([jnp.cos(half_angle), axis_factor * omega], axis=-1)
    return normalize(multiply(dq, q))


ORIENTATION_UPDATES = {"lecture": update_lecture, "exponential": update_exponential}
