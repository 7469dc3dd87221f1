"""Per-sphere force and torque: candidates -> law -> sums over candidates, plus gravity.

The pair candidates are the neighbour list's (N, K) slots, evaluated in blocks
of columns (`PAIR_BLOCK` wide, wider past `PAIR_DOUBLE_AFTER`; one block for
fewer than `PAIR_BLOCKS_FROM` spheres). Rows are front-packed (a row's
neighbours come first), so a block that no row reaches is empty everywhere: it is skipped by a
`lax.cond`, which stays a decision under `vmap` (`jaxrot.batching.any_member`).
The list's capacity is a bound no configuration within the overlap guard can
exceed (`jaxrot.neighbors`); this keeps the work that of the slots in use.
"""

import dataclasses

import jax
import jax.numpy as jnp

from jaxrot import batching, compiled, contacts, errors, lees_edwards, materials
from jaxrot import walls as primitives
from jaxrot.vector import cross

# pair slots are evaluated PAIR_BLOCK columns at a time; a block runs only if some row has a neighbour
# in it. The pure-JAX path pays for every slot of the blocks it runs, and a fixed cost per block run
# (benchmarks/pure_path_cost.py measures both against a list grown just enough).
PAIR_BLOCK = 4
# past this many slots (a dense packing's 12 contacts and some) the blocks double: 4 blocks to
# slot 16, then 16-32, 32-64, ... (fewer copies of the law to compile for a roomy capacity)
PAIR_DOUBLE_AFTER = 16
# below this many spheres all slots are one block: the skipped work is too little to pay for a
# cond per block and a copy of the law per block to compile (measured: ~0.35 s of compile per block;
# at 1000 spheres the blocks already make a gas's step 3.4x and a dense packing's 1.4x faster)
PAIR_BLOCKS_FROM = 256


def _sum_over_candidates(mask, f):
    """Sum Vec3 contributions (N, C) over C where mask (N, C) holds -> (N, 3)."""
    return jnp.stack([jnp.sum(jnp.where(mask, c, 0.0), axis=-1) for c in f], axis=1)


def overlap_flags(scene, block):
    """The overlap guard's bits for one block of candidates (int32 scalar, `jaxrot.errors`).

    LARGE_OVERLAP where a contact's overlap exceeds max_overlap x the smaller
    radius; UNRESOLVED_CONTACT where such an overlap also changes by more than
    UNRESOLVED_FRACTION of itself in this step (|v_n| dt, with the normal
    velocity the law sees): too fast for dt, not a soft spring.
    """
    deep = block.mask & (block.overlap > scene.max_overlap * block.size)
    fast = deep & (jnp.abs(block.normal_velocity()) * scene.dt > errors.UNRESOLVED_FRACTION * block.overlap)
    return errors.flag(deep, errors.LARGE_OVERLAP) | errors.flag(fast, errors.UNRESOLVED_CONTACT)


def law_contacts(law, block, params, history, eligible=None):
    """The block with the law's contacts as its mask (`ContactLaw.touching`: a cohesive neck holds on past
    touching), within `eligible` (bool, broadcast to S: the candidates that may be in contact at all, e.g. a
    pool's active spheres; None: all); the block itself for a law without `beyond_contact`. params: gathered per
    contact."""
    if not law.beyond_contact:
        return block
    mask = law.touching(block, params, history)
    return dataclasses.replace(block, mask=mask if eligible is None else mask & eligible)


def law_block(law, block, params, history, dt, eligible=None):
    """(block, force, f_t, history, torque) of `law.block`, with species tables gathered to the block's
    contacts (`jaxrot.materials`); the block returned has the law's mask (`law_contacts`, within
    `eligible`); torque (the law's own torque on i beyond -arm x_hat x F_t: rolling, twisting) is None
    for a law whose block returns three values."""
    p = materials.per_contact(params, block)
    block = law_contacts(law, block, p, history, eligible)
    out = law.block(block, p, history, dt)
    return (block, *out) if len(out) == 4 else (block, *out, None)


def _block_sums(scene, block, force, f_t, extra=None):
    """Sums over one block's candidates: force (N, 3); torque (N, 3), None without friction; overlap flags.

    Args:
      block: `contacts.Contacts`; force, f_t: the law's force and tangential force per candidate;
      extra: the law's own torque on i per candidate (a Vec3), or None.
    """
    torque = None
    if f_t is not None:  # torque on i from F_t acting at -arm x_hat from its centre
        torque = cross(block.normal, f_t) * -block.arm
    if extra is not None:
        torque = extra if torque is None else torque + extra
    if torque is not None:
        torque = _sum_over_candidates(block.mask, torque)
    return _sum_over_candidates(block.mask, force), torque, overlap_flags(scene, block)


def pair_sums(scene, d, v, omega, idx, offset, params, history=(), blocks=True, dt=None, image_velocity=None):
    """Force and torque (N, 3) on each sphere from its pairs, the overlap flags, and the pair history.

    Pure JAX, the law's `block` on blocks of slot columns (module docstring) of
    the dense neighbour index idx (N, K); a block past every row's last neighbour
    is skipped. d (N, 3), offset (3, N, K): the displacements since the list
    was built and the pair offsets then (`jaxrot.contacts.pair_contacts`).
    history: the law's pair history, leaves (N, K, ...); blocks: False
    evaluates all K slots at once, without the skipping conds; dt: the step
    the history advances by (default scene.dt); image_velocity: (3, N, K) the
    partners' image velocities (Lees-Edwards boundaries), or None.
    """
    dt = scene.dt if dt is None else dt
    n, width = idx.shape
    radius = jnp.asarray(scene.radius, d.dtype)
    mass = jnp.asarray(scene.mass, d.dtype)
    species = materials.species_arrays(scene)[0]
    law = scene.law
    sums = (jnp.zeros_like(d), jnp.zeros_like(d), jnp.int32(0))
    if blocks and n >= PAIR_BLOCKS_FROM:
        bounds = batching.block_bounds(width, PAIR_BLOCK, double_after=PAIR_DOUBLE_AFTER)
    else:
        bounds = [(0, width)] * (width > 0)
    pieces = []  # each block's new history, joined once at the end (a carried .at[].set copies it per block)
    for b, (k0, k1) in enumerate(bounds):

        def add(sums, hist, k0=k0, k1=k1):
            force, torque, flags = sums
            block = contacts.pair_contacts(
                d, v, omega, radius, idx[:, k0:k1], offset[:, :, k0:k1], scene.contact_arm, mass, species,
                None if image_velocity is None else image_velocity[:, :, k0:k1],
            )
            block, f, f_t, h, extra = law_block(law, block, params, hist, dt)
            h = law.forget(h, block.mask)
            f, t, block_flags = _block_sums(scene, block, f, f_t, extra)
            return (force + f, torque if t is None else torque + t, flags | block_flags), h

        def skip(sums, hist, k0=k0, k1=k1):  # no row reaches the block: no contact, nothing to remember
            return sums, law.forget(hist, jnp.zeros((n, k1 - k0), bool))

        hist = jax.tree_util.tree_map(lambda a: a[:, k0:k1], history)
        if b == 0:
            sums, h = add(sums, hist)
        else:  # slot k0 holds a neighbour in some row (rows are front-packed)
            sums, h = jax.lax.cond(batching.any_member(jnp.any(idx[:, k0] < n)), add, skip, sums, hist)
        pieces.append(h)
    if pieces:
        history = jax.tree_util.tree_map(lambda *p: jnp.concatenate(p, axis=1), *pieces)
    force, torque, flags = sums
    return force, torque, flags, history


def lecture_pair_sums(scene, d, v, omega, idx, offset, params):
    """Force, torque (N, 3) and the overlap flags from the pairs under the lecture's law, pure JAX.

    What `total_forces` computes for the pairs with `SpringDashpotHaffWerner`,
    and the reference of the compiled kernel (`jaxrot.compiled.pair_sums`),
    which takes its (forward-mode and second) derivatives from it: all slots
    in one block, without the skipping conds (they make no difference to the
    values, and a simpler program to differentiate twice).
    """
    return pair_sums(scene, d, v, omega, idx, offset, params, blocks=False)[:3]


def reference_pair_sums(scene, d, v, omega, idx, offset, params, history=(), dt=None):
    """`pair_sums` (the pure-JAX path's, in blocks): the reference of the compiled kernels of laws with a
    history (`jaxrot.compiled_granular`), which take their derivatives from it."""
    return pair_sums(scene, d, v, omega, idx, offset, params, history, dt=dt)


def reference_block_sums(scene, block, params, history, dt, eligible=None):
    """(force, torque (N, 3), the overlap flags, the new history) of one block of candidates (the walls'),
    pure JAX: the law on the block (within `eligible`, `law_block`), its history forgotten where nothing
    touches, the sums over candidates. The reference of the compiled kernels' blocks
    (`jaxrot.compiled.law_block_sums`)."""
    block, force, f_t, history, extra = law_block(scene.law, block, params, history, dt, eligible)
    history = scene.law.forget(history, block.mask)
    return (*_block_sums(scene, block, force, f_t, extra), history)


def pair_geometry(scene, x, x_lo, neighbors, step=None):
    """(displacements d (N, 3), pair offsets (3, N, K), image velocities (3, N, K) or None): what
    `pair_contacts` takes for the list's pairs at x, at `step` with Lees-Edwards boundaries
    (`jaxrot.lees_edwards.pair_images`)."""
    le = scene.lees_edwards
    if le is not None and step is None:
        raise ValueError("the pair forces in a box with Lees-Edwards boundaries need the step x is at (step=...).")
    slide = None if le is None else le.at(scene.box, scene.dt, step, x.dtype)
    d = contacts.displacements(x, x_lo, neighbors.reference_position, scene.box, slide)
    return (d, *lees_edwards.pair_images(scene, neighbors, step, x.dtype))


def total_forces(scene, x, v, omega, neighbors, history, params, x_lo=None, dt=None, t=0.0, wall_args=None,
                 active=None, step=None):
    """Force and torque on every sphere at positions x, with the velocities the damping sees.

    Args:
      scene: the `Scene` (static).
      x, v, omega: (N, 3).
      neighbors: jax-md dense neighbour list valid for x.
      history: the law's per-contact state, (pair history, wall history).
      params: the law's parameters (`scene.law.Params`) in the dtype of x, or None for gravity alone.
      x_lo: the positions' low parts (`State.x_lo`), or None.
      dt: the step the law's history advances by: scene.dt (None), or 0 for
        the forces of a state at its start (`Scene.init`), as LAMMPS' setup.
      t, wall_args: the time and the walls' motion parameters (`State.walls`),
        where moving walls are (`jaxrot.walls.motion`).
      active: (N,) bool, the spheres taking part (`State.pool`), or None for all:
        the others feel no gravity and touch no wall (and are in no list row).
      step: the step x is at (int32 scalar), required with Lees-Edwards boundaries.
    Returns:
      force (N, 3), torque (N, 3), the law's new history, and the overlap
      guard's bits (`overlap_flags`).
    """
    dtype = x.dtype
    dt = scene.dt if dt is None else dt
    mass = jnp.asarray(scene.mass, dtype)
    force = jnp.zeros_like(x)
    if scene.gravity is not None:
        weight = mass[:, None] * jnp.asarray(scene.gravity, dtype)
        force = force + (weight if active is None else jnp.where(active[:, None], weight, 0.0))
    torque = jnp.zeros_like(x)
    if params is None:
        return force, torque, history, jnp.int32(0)

    pair_history, wall_history = history
    kernel = scene.pair_kernel == "cpu" and isinstance(dt, (int, float))  # the law's compiled kernel
    wall = None  # a scene without walls adds no wall sums (zeros: a pass over (N, 3) each to add)
    if scene.walls:
        walls = contacts.scene_wall_contacts(scene, x, v, omega, x_lo, t, wall_args, active)
        wall_history = primitives.carry_history(scene.walls, wall_history, walls.mask)
        wall = compiled.law_block_sums(scene, walls, params, wall_history, dt) if kernel else None
        if wall is None:
            wall = reference_block_sums(scene, walls, params, wall_history, dt, contacts.active_rows(active))
        *wall, wall_history = wall
    d, offset, image_velocity = pair_geometry(scene, x, x_lo, neighbors, step)
    if kernel:  # the pairs by the law's compiled kernel
        *pair, pair_history = compiled.law_pair_sums(scene, d, v, omega, neighbors.idx, offset, params, pair_history,
                                                     dt)
    else:
        *pair, pair_history = pair_sums(scene, d, v, omega, neighbors.idx, offset, params, pair_history, dt=dt,
                                        image_velocity=image_velocity)

    force, flags = force + pair[0], pair[2]
    if pair[1] is not None:
        torque = torque + pair[1]
    if wall is not None:  # added after the pairs', in the order the sums always had
        force, flags = force + wall[0], flags | wall[2]
        if wall[1] is not None:
            torque = torque + wall[1]
    return force, torque, (pair_history, wall_history), flags
