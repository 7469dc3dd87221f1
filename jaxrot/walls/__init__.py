"""Wall primitives, one file each, and the registry that names them (scene files use the names).

A new primitive is a `Wall` subclass in its own file (`reference`, `gap`,
optionally `curvature_radius`; see `jaxrot.walls.base`) and one line in
`REGISTRY`. Every primitive can move (`jaxrot.walls.motion`) and carries a
material (`species`).
"""

import jax
import jax.numpy as jnp

from jaxrot.vector import Vec3, cross, dot
from jaxrot.walls.base import Wall
from jaxrot.walls.cylinder import Cylinder
from jaxrot.walls.motion import Motion, Prescribed, Rigid, Wiggle
from jaxrot.walls.plane import Plane
from jaxrot.walls.sphere import SphereWall

REGISTRY = {cls.kind: cls for cls in (Plane, Cylinder, SphereWall)}

__all__ = ["REGISTRY", "Cylinder", "Motion", "Plane", "Prescribed", "Rigid", "SphereWall", "Wall", "Wiggle",
           "initial_args", "surfaces"]


def initial_args(walls, dtype):
    """`State.walls` at the start: each moving wall's motion parameters as arrays of `dtype`, None for still ones."""
    return tuple(None if w.motion is None else {k: jnp.asarray(v, dtype) for k, v in w.motion.args.items()}
                 for w in walls)


def surfaces(walls, x, x_lo=None, t=0.0, args=None):
    """Each wall's surface as the spheres see it, stacked to (N, W).

    Args:
      walls: the scene's walls (static).
      x: (N, 3) sphere centres; x_lo: their float32 low parts (`State.x_lo`) or None.
      t: the time (traced scalar) the moving walls are placed at.
      args: `State.walls` (the motion parameters), or None for the walls' own initial values.
    Returns:
      normal: Vec3 of (N, W), from the wall to the centre; distance: (N, W);
      v_wall: Vec3 of (N, W) or None (all walls still), the wall's velocity at
      the contact point; omega_wall: Vec3 of (1, W) or None, its angular velocity.
    """
    n, dtype = x.shape[0], x.dtype
    if not walls:
        empty = jnp.zeros((n, 0), dtype)
        return Vec3(empty, empty, empty), empty, None, None
    if not args:  # None, or a State built without walls: the motions' own parameters
        args = initial_args(walls, dtype)
    moving = any(w.motion is not None for w in walls)
    t = jnp.asarray(t, dtype)
    normals, distances, velocities, spins = [], [], [], []
    for wall, a in zip(walls, args):
        r = x - jnp.asarray(wall.reference, dtype)  # the difference first: exact near a wall far from the origin
        if wall.motion is None:
            normal, distance = wall.gap(Vec3.of(r))
            normal = Vec3(*(jnp.broadcast_to(jnp.asarray(c, dtype), (n,)) for c in normal))
            v_wall, omega = Vec3(*(jnp.zeros((n,), dtype),) * 3), jnp.zeros((3,), dtype)
        else:
            d, rot, v, omega = wall.motion.frame(t, a)
            # into the still frame: p - ref = R^T (r - d) + (I - R^T)(c - ref), r = x - ref (rows: v R^T = v @ R)
            local = (r - d) @ rot + jnp.asarray(wall.motion.center - wall.reference, dtype) @ (
                jnp.eye(3, dtype=dtype) - rot)
            normal_local, distance = wall.gap(Vec3.of(local))
            normal_local = jnp.stack([jnp.broadcast_to(jnp.asarray(c, dtype), (n,)) for c in normal_local], axis=1)
            normal = Vec3.of(normal_local @ rot.T)
            contact = x - distance[:, None] * jnp.stack(normal, axis=1)  # the wall's surface point
            arm = contact - jnp.asarray(wall.motion.center, dtype) - d
            v_wall = Vec3.of(v) + cross(Vec3.of(omega), Vec3.of(arm))
        if x_lo is not None:  # the low parts, to first order (the distance's gradient is the normal)
            distance = distance + dot(Vec3.of(jax.lax.stop_gradient(x_lo)), normal)
        normals.append(normal)
        distances.append(distance)
        velocities.append(v_wall)
        spins.append(omega)
    stack = lambda cs: jnp.stack(cs, axis=1)  # noqa: E731
    normal = Vec3(*(stack([v[k] for v in normals]) for k in range(3)))
    distance = stack(distances)
    if not moving:
        return normal, distance, None, None
    v_wall = Vec3(*(stack([jnp.broadcast_to(v[k], (n,)) for v in velocities]) for k in range(3)))
    omega_wall = Vec3(*(jnp.stack([s[k] for s in spins])[None, :] for k in range(3)))
    return normal, distance, v_wall, omega_wall
