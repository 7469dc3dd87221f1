"""Wall primitives, one file each, and the registry that names them (scene files use the names).

A new primitive is a `Wall` subclass in its own file (`reference`, `gap`,
optionally `curvature_radius`; see `jaxrot.walls.base`) and one line in
`REGISTRY`. Every primitive can move (`jaxrot.walls.motion`) and carries a
material (`species`).
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot.vector import Vec3, cross, dot
from jaxrot.walls.base import Wall
from jaxrot.walls.cylinder import Cylinder
from jaxrot.walls.mesh import TriangleMesh
from jaxrot.walls.motion import Motion, Prescribed, Rigid, Wiggle
from jaxrot.walls.plane import Plane
from jaxrot.walls.revolution import Revolution
from jaxrot.walls.sphere import SphereWall

REGISTRY = {cls.kind: cls for cls in (Plane, Cylinder, SphereWall, Revolution, TriangleMesh)}

__all__ = ["REGISTRY", "Cylinder", "Motion", "Plane", "Prescribed", "Revolution", "Rigid", "SphereWall",
           "TriangleMesh", "Wall", "Wiggle",
           "carry_history", "initial_args", "remap_history", "surfaces"]


def initial_args(walls, dtype):
    """`State.walls` at the start: each moving wall's motion parameters as arrays of `dtype`, None for still ones."""
    return tuple(None if w.motion is None else {k: jnp.asarray(v, dtype) for k, v in w.motion.args.items()}
                 for w in walls)


def surfaces(walls, x, x_lo=None, t=0.0, args=None):
    """Each wall's contact columns as the spheres see them, stacked to (N, W), W = sum of `Wall.columns`.

    Args:
      walls: the scene's walls (static).
      x: (N, 3) sphere centres; x_lo: their float32 low parts (`State.x_lo`) or None.
      t: the time (traced scalar) the moving walls are placed at.
      args: `State.walls` (the motion parameters), or None for the walls' own initial values.
    Returns:
      normal: Vec3 of (N, W), from the wall to the centre; distance: (N, W);
      inverse_radius: (N, W), 1 / r_w of the wall where it is touched (0 flat);
      v_wall: Vec3 of (N, W) or None (all walls still), the wall's velocity at
      the contact point; omega_wall: Vec3 of (1, W) or None, its angular velocity.
    """
    n, dtype = x.shape[0], x.dtype
    if not walls:
        empty = jnp.zeros((n, 0), dtype)
        return Vec3(empty, empty, empty), empty, empty, None, None
    args = _checked_args(walls, args, dtype)
    moving = any(w.motion is not None for w in walls)
    t = jnp.asarray(t, dtype)
    zeros = lambda c: jnp.zeros((n, c), dtype)  # noqa: E731
    blocks = []  # (normal, distance, inverse radius, v_wall, omega_wall) of consecutive columns, (N, c) each

    def still_planes(planes):  # one (N, P) block for a run of still planes (a box): one fused computation
        points = jnp.asarray(np.array([w.point for w in planes]), dtype)
        units = jnp.asarray(np.array([w.normal for w in planes]), dtype)
        # (x - p) . n: the difference first, exact near a plane far from the origin
        distance = sum((x[:, k, None] - points[None, :, k]) * units[None, :, k] for k in range(3))
        if x_lo is not None:
            distance = distance + jax.lax.stop_gradient(x_lo) @ units.T
        p = len(planes)
        normal = Vec3(*(jnp.broadcast_to(units[None, :, k], (n, p)) for k in range(3)))
        return normal, distance, zeros(p), Vec3(zeros(p), zeros(p), zeros(p)), Vec3(*(jnp.zeros((1, p), dtype),) * 3)

    run = []
    for wall, a in zip(walls, args):
        if isinstance(wall, Plane) and wall.motion is None:
            run.append(wall)
            continue
        if run:
            blocks.append(still_planes(run))
            run = []
        local, frame = _still_frame(wall, x, t, a)
        normal, distance, inverse = wall.columns_block(local)  # Vec3 of (N, c), (N, c), (N, c)
        c = distance.shape[1]
        if frame is not None:  # the normal back into the scene frame
            d, rot, v, omega = frame
            normal = Vec3(*jnp.moveaxis(jnp.stack(normal, axis=-1) @ rot.T, -1, 0))
        if x_lo is not None:  # the low parts, to first order (the distance's gradient is the normal)
            distance = distance + dot(Vec3.of(jax.lax.stop_gradient(x_lo)).map(lambda a: a[:, None]), normal)
        if frame is None:
            v_wall, spin = Vec3(zeros(c), zeros(c), zeros(c)), Vec3(*(jnp.zeros((1, c), dtype),) * 3)
        else:
            # the wall's velocity at its surface point x - distance n
            centre = jnp.asarray(wall.motion.center, dtype)
            arm = Vec3(*(x[:, k, None] - distance * normal[k] - centre[k] - d[k] for k in range(3)))
            v_wall = Vec3.of(v) + cross(Vec3.of(omega), arm)
            v_wall = Vec3(*(jnp.broadcast_to(vk, (n, c)) for vk in v_wall))
            spin = Vec3(*(jnp.broadcast_to(omega[k], (1, c)) for k in range(3)))
        blocks.append((normal, distance, inverse, v_wall, spin))
    if run:
        blocks.append(still_planes(run))
    join = lambda cs: cs[0] if len(cs) == 1 else jnp.concatenate(cs, axis=1)  # noqa: E731
    normal = Vec3(*(join([b[0][k] for b in blocks]) for k in range(3)))
    distance, inverse_radius = join([b[1] for b in blocks]), join([b[2] for b in blocks])
    if not moving:
        return normal, distance, inverse_radius, None, None
    v_wall = Vec3(*(join([b[3][k] for b in blocks]) for k in range(3)))
    omega_wall = Vec3(*(join([b[4][k] for b in blocks]) for k in range(3)))
    return normal, distance, inverse_radius, v_wall, omega_wall


def _checked_args(walls, args, dtype):
    """`State.walls` checked against the walls and cast to the positions' dtype (a replaced entry may be
    float64 in a float32 run); None: the motions' own parameters."""
    if not args:  # None, or a State built without walls
        args = initial_args(walls, dtype)
    if len(args) != len(walls) or any((a is None) != (w.motion is None) for w, a in zip(walls, args)):
        raise ValueError(f"State.walls has {len(args)} entries for {len(walls)} walls; give one per wall: None for a "
                         "still wall, its motion's parameters (a dict) for a moving one (as Scene.init sets them).")
    return [None if a is None else {k: jnp.asarray(v, dtype) for k, v in a.items()} for a in args]


def _still_frame(wall, x, t, a):
    """(r, frame): centres x (N, 3) in the wall's still frame relative to its reference point (a Vec3), and
    None for a still wall or its pose (d, R, v, Omega) at t."""
    dtype = x.dtype
    r = x - jnp.asarray(wall.reference, dtype)  # the difference first: exact near a wall far from the origin
    if wall.motion is None:
        return Vec3.of(r), None
    d, rot, v, omega = wall.motion.frame(jnp.asarray(t, dtype), a)
    # into the still frame: p - ref = R^T (r - d) + (I - R^T)(c - ref), r = x - ref (rows: v R^T = v @ R)
    local = (r - d) @ rot + jnp.asarray(wall.motion.center - wall.reference, dtype) @ (jnp.eye(3, dtype=dtype) - rot)
    return Vec3.of(local), (d, rot, v, omega)


def remap_history(walls, history, x_old, x_new, t_old, t_new, args=None):
    """The law's wall history, laid out for the columns at positions `x_old` (time `t_old`), moved to those
    at `x_new`: for walls whose columns change with position (`Wall.moving_columns`, a mesh's candidate
    triangles), a column takes the history held by the old column of the same key (`Wall.column_keys`:
    a mesh's flat facet); other walls' columns stay. A traced function; free when no wall needs it.

    Args:
      history: the law's wall history, leaves (N, W, ...); x_old, x_new: (N, 3); args: `State.walls`.
    """
    leaves = jax.tree_util.tree_leaves(history)
    if not leaves or not any(w.moving_columns for w in walls):
        return history
    args = _checked_args(walls, args, x_new.dtype)
    held = _held(leaves)
    first, moves = 0, []
    for wall, a in zip(walls, args):
        if wall.moving_columns:
            old = wall.column_keys(_still_frame(wall, x_old, t_old, a)[0])
            new = wall.column_keys(_still_frame(wall, x_new, t_new, a)[0])
            same = (new[:, :, None] == old[:, None, :]) & (new[:, :, None] >= 0) \
                & held[:, None, first:first + wall.columns]
            moves.append((first, wall.columns, jnp.any(same, axis=-1), jnp.argmax(same, axis=-1)))
        first += wall.columns

    def move(leaf):
        for start, width, found, source in moves:
            block = leaf[:, start:start + width]
            extra = (1,) * (leaf.ndim - 2)
            moved = jnp.take_along_axis(block, source.reshape(source.shape + extra), axis=1)
            leaf = leaf.at[:, start:start + width].set(jnp.where(found.reshape(found.shape + extra), moved, 0))
        return leaf

    return jax.tree_util.tree_map(move, history)


def _held(leaves):
    """(N, W) bool: the columns holding some history (a law zeroes a column's history when it is not in
    contact: its `forget`)."""
    held = jnp.zeros(leaves[0].shape[:2], bool)
    for leaf in leaves:
        held = held | jnp.any(leaf.reshape(leaf.shape[:2] + (-1,)) != 0, axis=-1)
    return held


def carry_history(walls, history, mask):
    """A contact moving from one column of a wall to its neighbour (across a join of a `Revolution`'s
    bands) keeps the law's history (a tangential spring): a column that starts touching with an empty
    history takes that of the neighbour that stopped touching in this step.

    Args:
      walls: the scene's walls (static); history: the law's wall history, leaves (N, W, ...);
      mask: (N, W) bool, the columns in contact now.
    A column's history is zero exactly when it was not in contact at the last step (the law's `forget`).
    """
    leaves = jax.tree_util.tree_leaves(history)
    if not leaves or not any(w.adjacent_columns and w.columns > 1 for w in walls):
        return history
    first = 0
    pairs = []
    for w in walls:
        if w.adjacent_columns:
            pairs += [(first + k, first + k + 1) for k in range(w.columns - 1)]
        first += w.columns
    held = _held(leaves)

    def carry(leaf):
        for a, b in pairs:
            for src, dst in ((a, b), (b, a)):
                take = mask[:, dst] & ~held[:, dst] & ~mask[:, src] & held[:, src]
                take = take.reshape(take.shape + (1,) * (leaf.ndim - 2))
                leaf = leaf.at[:, dst].set(jnp.where(take, leaf[:, src], leaf[:, dst]))
        return leaf

    return jax.tree_util.tree_map(carry, history)
