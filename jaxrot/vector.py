"""Vectors as three component arrays, and norms that are safe to differentiate.

Contact quantities are `Vec3(x, y, z)` whose components are arrays of the
candidates' shape, (N, K) or (N, W). Per-contact arithmetic then runs on whole
(N, K) blocks that XLA fuses into one loop, instead of on a trailing axis of
length 3 (measured 2-3x faster on CPU for the pair forces).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Vec3(NamedTuple):
    """A 3-vector of arrays; +, -, unary -, and * or / by a scalar array broadcast component-wise."""

    x: jax.Array
    y: jax.Array
    z: jax.Array

    @staticmethod
    def of(a):
        """Vec3 of an array (..., 3)."""
        return Vec3(a[..., 0], a[..., 1], a[..., 2])

    def map(self, f):
        return Vec3(f(self.x), f(self.y), f(self.z))

    def __add__(self, other):
        return Vec3(self.x + other[0], self.y + other[1], self.z + other[2])

    def __sub__(self, other):
        return Vec3(self.x - other[0], self.y - other[1], self.z - other[2])

    def __neg__(self):
        return Vec3(-self.x, -self.y, -self.z)

    def __mul__(self, s):
        return Vec3(self.x * s, self.y * s, self.z * s)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return Vec3(self.x / s, self.y / s, self.z / s)


def dot(a, b):
    """a . b of two vectors (Vec3 or component-major arrays (3, ...)) -> (...)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """a x b -> Vec3."""
    return Vec3(
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def safe_sqrt(s):
    """sqrt(s) for s >= 0 whose gradient at s = 0 is zero instead of inf (or NaN); numpy in, numpy out."""
    if isinstance(s, (np.ndarray, np.generic)):  # host-side checks: no device ops to compile
        return np.sqrt(np.maximum(s, 0))
    positive = s > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0)


def safe_norm(a, axis=0, keepdims=False):
    """|a| with a zero (not NaN) gradient at a = 0; a Vec3, or an array reduced along `axis`."""
    if isinstance(a, Vec3):
        return safe_sqrt(dot(a, a))
    return safe_sqrt(jnp.sum(a * a, axis=axis, keepdims=keepdims))
