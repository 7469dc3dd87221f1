"""Rebuilding jax-md dense neighbour lists inside a step, fast on the CPU.

jax-md allocates the list (on the host: it measures the capacity) and keeps
its cell list; this module replaces only the in-step rebuild of a `Dense`
list, whose jax-md form computes the distances of all 27 C candidates of every
sphere twice on (N, 27 C, 3) arrays and compacts them with a scatter, and so
costs 8-10 force evaluations. Here the distances are computed once, component
by component on (N, 27 C) arrays, and the kept candidates are compacted with a
running count and one scatter, loop-free so that the rebuild can sit in the
step's `lax.cond` at no cost while it is not taken. The result is the
same list, slot for slot (same candidate order as jax-md), in the same
`NeighborList` with the same overflow flags, so everything downstream is
unchanged.

A list without a cell list (a domain under three cells across) is rebuilt by
jax-md itself.
"""

import dataclasses

import jax
import jax.numpy as jnp
from jax_md import partition

def _candidates(cell_list, n):
    """The ids (N, 27 C) of the spheres in the 27 cells around each sphere; n marks an empty slot.

    Each cell's C slots are gathered as one block. The order of the 27 cells is jax-md's.
    """
    cells = cell_list.id_buffer  # (c_z, c_y, c_x, C, 1)
    shape, capacity = cells.shape[:3], cells.shape[3]
    per_side = jnp.asarray(shape[::-1], jnp.int32)
    hash_mult = jnp.asarray([1, shape[2], shape[2] * shape[1]], jnp.int32)  # jax-md's cell hash, x fastest
    shifts = jnp.stack(
        [jax.lax.broadcasted_iota(jnp.int32, (3, 3, 3), d) - 1 for d in range(3)], axis=-1
    ).reshape(27, 3)
    neighbor_cells = jnp.mod(cell_list.particle_cell_id[:, None, :] + shifts[None], per_side)
    flat = jnp.sum(neighbor_cells * hash_mult, axis=-1)  # (N, 27)
    return cells.reshape(-1, capacity)[flat].reshape(n, 27 * capacity)


def _compact(keep, candidates, capacity, empty):
    """The kept candidates of each row moved to its front, in order: (N, capacity), padded with
    `empty`; and the number kept per row (N,).

    A running count gives each kept candidate its slot, and one scatter
    writes them; the candidates that do not fit go to a spare column that is
    cut off. Loop-free on purpose: a `lax.cond` whose branch holds a loop
    costs 2-3x a whole step on every step under XLA on the CPU, even when the
    branch is not taken (benchmarks/results/profile_neighbor_update.md),
    whereas this compaction costs nothing until it runs.
    """
    n = keep.shape[0]
    count = jnp.cumsum(keep.astype(jnp.int32), axis=1)  # (N, M): slot + 1 of each kept candidate
    slot = jnp.where(keep & (count <= capacity), count - 1, capacity)
    out = jnp.full((n, capacity + 1), empty, candidates.dtype)
    out = out.at[jnp.arange(n)[:, None], slot].set(candidates)
    return out[:, :capacity], count[:, -1]


def rebuild_dense(neighbors: partition.NeighborList, x, box, reach):
    """`neighbors` rebuilt at positions x (N, 3), same capacity; overflow flagged as jax-md does.

    Args:
      neighbors: a jax-md Dense neighbour list with a cell list
        (`neighbors.cell_list_fn` not None).
      box: (3,) periodic box lengths, or None for free space.
      reach: pairs closer than this (cutoff + skin) are listed.
    """
    n = x.shape[0]
    cl = neighbors.cell_list_fn.update(x, neighbors.cell_list_capacity)
    candidates = _candidates(cl, n)
    present = jnp.minimum(candidates, n - 1)
    d2 = 0.0
    for k in range(3):  # component by component on (N, 27 C) arrays (gathers of (N, 27 C, 3) are slower)
        x_k = x[:, k]
        d = x_k[:, None] - x_k[present]
        if box is not None:
            side = jnp.asarray(box[k], x.dtype)
            d = d - side * jnp.round(d / side)  # minimum image, as contacts.minimum_image
        d2 = d2 + d * d
    self_id = jnp.arange(n, dtype=candidates.dtype)[:, None]
    keep = (d2 < reach**2) & (candidates < n) & (candidates != self_id)
    # the capacity is the list's static max_occupancy (its idx may be a template's of other shape)
    capacity = min(neighbors.max_occupancy, candidates.shape[1])
    idx, occupancy = _compact(keep, candidates, capacity, n)
    error = neighbors.error.update(partition.PEC.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
    error = error.update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, jnp.max(occupancy) > neighbors.max_occupancy)
    return dataclasses.replace(neighbors, idx=idx, reference_position=x, error=error)
