"""Per-sphere force and torque: candidates -> law -> sums over candidates, plus gravity."""

import jax.numpy as jnp

from jaxrot import compiled, contacts, errors
from jaxrot.vector import cross


def _sum_over_candidates(mask, f):
    """Sum Vec3 contributions (N, C) over C where mask (N, C) holds -> (N, 3)."""
    return jnp.stack([jnp.sum(jnp.where(mask, c, 0.0), axis=-1) for c in f], axis=1)


def total_forces(scene, x, v, omega, neighbors, history, params):
    """Force and torque on every sphere at positions x, with the velocities the damping sees.

    Args:
      scene: the `Scene` (static).
      x, v, omega: (N, 3).
      neighbors: jax-md dense neighbour list valid for x.
      history: the law's per-contact state.
      params: `ContactParams` in the dtype of x, or None for gravity alone.
    Returns:
      force (N, 3), torque (N, 3), the law's new history, and error bits
      (excessive overlap).
    """
    dtype = x.dtype
    mass = jnp.asarray(scene.mass, dtype)
    force = jnp.zeros_like(x)
    if scene.gravity is not None:
        force = force + mass[:, None] * jnp.asarray(scene.gravity, dtype)
    torque = jnp.zeros_like(x)
    if params is None:
        return force, torque, history, jnp.int32(0)

    radius = jnp.asarray(scene.radius, dtype)
    walls = contacts.wall_contacts(
        x, v, omega, radius,
        jnp.asarray(scene.wall_points, dtype), jnp.asarray(scene.wall_normals, dtype), scene.contact_arm,
    )
    too_deep = lambda c: c.mask & (c.overlap > scene.max_overlap * c.size)  # noqa: E731
    if scene.pair_kernel == "cpu":  # the pairs by the compiled kernel (the lecture's law, history-free)
        pair_force, pair_torque, pairs_too_deep = compiled.pair_sums(scene, x, v, omega, neighbors.idx, params)
        wall_force, wall_f_t = scene.law._one_block(walls, params)
        force = force + pair_force + _sum_over_candidates(walls.mask, wall_force)
        torque = torque + pair_torque
        if wall_f_t is not None:
            torque = torque + _sum_over_candidates(walls.mask, cross(walls.normal, wall_f_t) * -walls.arm)
        error = errors.flag(pairs_too_deep, errors.EXCESSIVE_OVERLAP) | errors.flag(
            too_deep(walls), errors.EXCESSIVE_OVERLAP
        )
        return force, torque, history, error

    pairs = contacts.pair_contacts(x, v, omega, radius, neighbors.idx, scene.box, scene.contact_arm)
    pair_force, pair_f_t, wall_force, wall_f_t, history = scene.law(pairs, walls, params, history)

    force = force + _sum_over_candidates(pairs.mask, pair_force) + _sum_over_candidates(walls.mask, wall_force)
    for block, f_t in ((pairs, pair_f_t), (walls, wall_f_t)):
        if f_t is not None:
            # torque on i from F_t acting at -arm x_hat from its centre
            torque = torque + _sum_over_candidates(block.mask, cross(block.normal, f_t) * -block.arm)

    error = errors.flag(too_deep(pairs), errors.EXCESSIVE_OVERLAP) | errors.flag(
        too_deep(walls), errors.EXCESSIVE_OVERLAP
    )
    return force, torque, history, error
