"""Velocity Verlet for (x, v), the same kicks for omega, and the orientation update.

One step is: half kick (v, omega) -> drift (x, q) -> forces -> half kick. For
spheres the inertia tensor is I 1, so d omega / dt = tau / I needs no body frame.
"""

import jax
import jax.numpy as jnp

from jaxrot import quaternion


def half_kick(v, omega, force, torque, mass, inertia, dt):
    """v += dt/2 F/m and omega += dt/2 tau/I; mass, inertia (N,)."""
    v = v + (0.5 * dt) * force / mass[:, None]
    omega = omega + (0.5 * dt) * torque / inertia[:, None]
    return v, omega


def compensated_add(x, x_lo, dx):
    """(x, x_lo) + dx: x' + x_lo' = x + x_lo + dx, exactly up to roundoff of order |x| 2^-2p.

    The exact error of s = x + dx (Knuth's two-sum) goes into x_lo, which is
    then folded back (a fast two-sum, |x_lo| << |s|), so x' is the sum rounded
    to the dtype and x_lo' what is left. x_lo carries no derivative: the
    two-sum error has none, so the tangent of x' is that of x + dx. Computed
    on flat arrays: on (N, 3) ones XLA's CPU loops over the short rows run
    2.5x slower for these chains of dependent operations.
    """
    shape = x.shape
    x, x_lo, dx = (jnp.ravel(a) for a in jnp.broadcast_arrays(x, x_lo, dx))
    s = x + dx
    back = s - x
    err = (x - (s - back)) + (dx - back)
    lo = jax.lax.stop_gradient(x_lo + err)
    hi = s + lo
    return hi.reshape(shape), jax.lax.stop_gradient(lo - (hi - s)).reshape(shape)


def periodic_wrap(x, box, x_lo=None):
    """(x, x_lo) moved by whole boxes into [0, L) on every axis (box (3,)); with x_lo (float32), by a
    compensated sum (`compensated_add`); x_lo None stays None."""
    side = jnp.asarray(box, x.dtype)
    if x_lo is None:
        return jnp.mod(x, side), None
    return compensated_add(x, x_lo, -side * jax.lax.stop_gradient(jnp.floor(x / side)))


def drift(x, q, v, omega, dt, box=None, orientation="lecture", x_lo=None):
    """x += dt v, wrapped into a periodic box; q advanced by omega with the chosen update.

    `orientation` is a key of `quaternion.ORIENTATION_UPDATES`, or None to
    leave q as it is. With `x_lo` (float32 runs), the position is x + x_lo
    and the drift and the wrap are compensated sums (`compensated_add`).
    Returns (x, q), or (x, q, x_lo) with x_lo.
    """
    if x_lo is None:
        x = x + dt * v
    else:
        x, x_lo = compensated_add(x, x_lo, dt * v)
    if box is not None:
        x, x_lo = periodic_wrap(x, box, x_lo)
    if orientation is not None:
        q = quaternion.ORIENTATION_UPDATES[orientation](q, omega, dt)
    return (x, q) if x_lo is None else (x, q, x_lo)
