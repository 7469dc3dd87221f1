"""Vector algebra on component-major arrays, and norms that are safe to differentiate.

Contact arrays hold vectors as shape (3, ...): the three components are three
contiguous blocks, so XLA fuses the per-contact arithmetic component by component
instead of working on a trailing axis of length 3.
"""

import jax.numpy as jnp


def dot(a, b):
    """a . b for component-major vectors (3, ...) -> (...)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """a x b for component-major vectors (3, ...) -> (3, ...)."""
    return jnp.stack(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def safe_sqrt(s):
    """sqrt(s) for s >= 0 whose gradient at s = 0 is zero instead of inf (or NaN)."""
    positive = s > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0)


def safe_norm(a, axis=0, keepdims=False):
    """|a| along `axis`, with a zero (not NaN) gradient at a = 0."""
    return safe_sqrt(jnp.sum(a * a, axis=axis, keepdims=keepdims))
