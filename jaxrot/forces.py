"""Per-sphere force and torque: candidates -> law -> sums over candidates, plus gravity."""

import jax.numpy as jnp

from jaxrot import compiled, contacts, errors
from jaxrot.vector import cross


def _sum_over_candidates(mask, f):
    """Sum Vec3 contributions (N, C) over C where mask (N, C) holds -> (N, 3)."""
    return jnp.stack([jnp.sum(jnp.where(mask, c, 0.0), axis=-1) for c in f], axis=1)


def _block_sums(scene, block, force, f_t):
    """Sums over one block's candidates: force (N, 3); torque (N, 3), None without friction; too deep (bool).

    Args:
      block: `contacts.Contacts`; force, f_t: the law's force and tangential force per candidate.
    """
    torque = None
    if f_t is not None:  # torque on i from F_t acting at -arm x_hat from its centre
        torque = _sum_over_candidates(block.mask, cross(block.normal, f_t) * -block.arm)
    too_deep = jnp.any(block.mask & (block.overlap > scene.max_overlap * block.size))
    return _sum_over_candidates(block.mask, force), torque, too_deep


def lecture_pair_sums(scene, x, v, omega, idx, params):
    """Force and torque (N, 3) on each sphere from its pairs under the lecture's law, and the too-deep flag.

    Pure JAX: what `total_forces` computes for the pairs with
    `SpringDashpotHaffWerner`, and the reference of the compiled kernel
    (`jaxrot.compiled.pair_sums`), which takes its derivatives from it.
    """
    radius = jnp.asarray(scene.radius, x.dtype)
    pairs = contacts.pair_contacts(x, v, omega, radius, idx, scene.box, scene.contact_arm)
    force, torque, too_deep = _block_sums(scene, pairs, *scene.law._one_block(pairs, params))
    return force, jnp.zeros_like(x) if torque is None else torque, too_deep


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
    if scene.pair_kernel == "cpu":  # the pairs by the compiled kernel (the lecture's law, history-free)
        pair = compiled.pair_sums(lecture_pair_sums, scene, x, v, omega, neighbors.idx, params)
        wall = _block_sums(scene, walls, *scene.law._one_block(walls, params))
    else:
        pairs = contacts.pair_contacts(x, v, omega, radius, neighbors.idx, scene.box, scene.contact_arm)
        pair_force, pair_f_t, wall_force, wall_f_t, history = scene.law(pairs, walls, params, history)
        pair = _block_sums(scene, pairs, pair_force, pair_f_t)
        wall = _block_sums(scene, walls, wall_force, wall_f_t)

    force = force + pair[0] + wall[0]
    for block_torque in (pair[1], wall[1]):
        if block_torque is not None:
            torque = torque + block_torque
    error = errors.flag(pair[2], errors.EXCESSIVE_OVERLAP) | errors.flag(wall[2], errors.EXCESSIVE_OVERLAP)
    return force, torque, history, error
