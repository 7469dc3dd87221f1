"""Velocity Verlet for (x, v), the same kicks for omega, and the orientation update.

One step is: half kick (v, omega) -> drift (x, q) -> forces -> half kick. For
spheres the inertia tensor is I 1, so d omega / dt = tau / I needs no body frame.
"""

import jax.numpy as jnp

from jaxrot import quaternion


def half_kick(v, omega, force, torque, mass, inertia, dt):
    """v += dt/2 F/m and omega += dt/2 tau/I; mass, inertia (N,)."""
    v = v + (0.5 * dt) * force / mass[:, None]
    omega = omega + (0.5 * dt) * torque / inertia[:, None]
    return v, omega


def drift(x, q, v, omega, dt, box=None, orientation="lecture"):
    """x += dt v, wrapped into a periodic box; q advanced by omega with the chosen update.

    `orientation` is a key of `quaternion.ORIENTATION_UPDATES`, or None to
    leave q as it is.
    """
    x = x + dt * v
    if box is not None:
        x = jnp.mod(x, jnp.asarray(box, x.dtype))
    if orientation is not None:
        q = quaternion.ORIENTATION_UPDATES[orientation](q, omega, dt)
    return x, q
