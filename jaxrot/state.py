"""The pytree of the dynamical variables, `State`.

Every leaf is an array (or a jax-md neighbour list, itself a pytree), so it
passes through `jit`, `lax.scan`, `vmap` and `grad` unchanged. The
differentiable physics, a law's parameters, are the law's (`jaxrot.laws`).
"""

import dataclasses
from typing import Any

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Dynamical state of N spheres.

    Attributes:
      x: (N, 3) positions [length], world coordinates (wrapped into a periodic box).
      v: (N, 3) velocities [length / time].
      q: (N, 4) unit quaternions, scalar first, rotating body frame to world frame.
      omega: (N, 3) angular velocities in the world frame [1 / time].
      force: (N, 3) total force at the current x (contacts and gravity) [force].
      torque: (N, 3) total torque at the current x [force * length].
      neighbors: jax-md neighbour list (dense format, (N, capacity) indices).
      history: per-contact state of the contact law (an empty tuple for
        history-free laws such as the lecture's), laid out like the candidates.
      step: number of steps taken (int32 scalar).
      error: bit flags of `jaxrot.errors` raised so far (int32 scalar): fatal
        ones stop the state changing, warnings only accumulate.
      x_lo: (N, 3) in float32, None in float64: the part of each position below
        float32's resolution at x, so that the position is x + x_lo to about
        2^-48 of |x| (a compensated, "double-float" sum). Far from the origin a
        step's drift v dt falls below the spacing of float32 numbers near x;
        the drift and the contact geometry use x + x_lo, so a scene 1e4 radii
        out is as accurate as at the origin. x alone is the position rounded
        to float32; it carries all derivatives (x_lo none).
      walls: one entry per wall of the scene: None for a still wall, the
        motion's parameters (a dict of arrays, e.g. "velocity",
        "angular_velocity" of `jaxrot.walls.Rigid`) for a moving one; set by
        `Scene.init` from the walls' motions. Change them with
        `state.replace(walls=...)`; derivatives with respect to them are
        derivatives with respect to the motion (d outcome / d drum speed).
      pool: None, or in a scene with inserters or outlets a `jaxrot.pool.Pool`:
        `pool.active` (N,) bool, the spheres taking part (the others wait,
        untouched and still), and the inserters' and outlets' counts.
    """

    x: jax.Array
    v: jax.Array
    q: jax.Array
    omega: jax.Array
    force: jax.Array
    torque: jax.Array
    neighbors: Any
    history: Any
    step: jax.Array
    error: jax.Array
    x_lo: Any = None
    walls: Any = ()
    pool: Any = None

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


# moved to jaxrot.laws with the lecture's law that owns them; the old names still work
_MOVED = ("ContactParams", "contact_duration", "effective_mass", "params_from_restitution")


def __getattr__(name):
    if name in _MOVED:
        from jaxrot.laws import lecture

        return getattr(lecture, name)
    raise AttributeError(f"module 'jaxrot.state' has no attribute {name!r}")
