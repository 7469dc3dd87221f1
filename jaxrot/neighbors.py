"""Neighbour lists: a capacity that cannot overflow, the in-step rebuild, and when to rebuild.

The list is jax-md's dense `NeighborList` (idx (N, K), N marking an empty
slot, each row front-packed), on jax-md's cell list. This module owns its
whole life: allocation, the rebuild inside a step, and the policy.

Capacity. The K slots per sphere and the C slots per cell are static shapes,
so a list that runs out of them inside `jit` can only drop pairs (and flag
it). By default both come from geometric bounds that no configuration within
the overlap guard can exceed: the most centres that fit within the list's
reach of a sphere, or in one cell, when no two centres are closer than
s = (2 - max_overlap) r_min, the closest two spheres of the scene can be
while their overlap stays within `Scene(max_overlap=...)`
(`capacity_bound`, `cell_capacity_bound`). The bound is generous (a gas uses
a fraction of it), so nothing pays for the empty slots: the rebuild gathers
cell slots in blocks and skips the blocks no cell uses, the pure-JAX pair
forces (`jaxrot.forces`) evaluate slot blocks only where some row uses
them, and the compiled kernel stops at a row's first empty slot.

Rebuild. jax-md's in-step rebuild of a `Dense` list computes the distances of
all 27 C candidates of every sphere twice on (N, 27 C, 3) arrays and
compacts them with a scatter; here the distances are computed once, component
by component, per block of cell slots, and the kept candidates are compacted
with a running count and one scatter per block, loop-free so that the rebuild
can sit in the step's `lax.cond` at no cost while it is not taken
(benchmarks/results/profile_neighbor_update.md). A domain under three cells
across has no cell list: every sphere is a candidate.

Policy. A list is rebuilt when a sphere has moved more than skin/2 since the
last rebuild (`needs_rebuild`); `update` decides it with a `lax.cond` that
stays a decision per member under `jax.vmap` (`jaxrot.batching.per_member`),
or, with the compiled kernels on a cell grid, in the update kernel itself,
member by member and with no conditional (`jaxrot.compiled.neighbor_update`).
"""

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jaxrot import batching, cache, compiled, lees_edwards
from jaxrot._jax_md import dataclasses as jax_md_dataclasses
from jaxrot._jax_md import partition
from jaxrot.contacts import minimum_image, pair_offsets_now

# the rebuild gathers the cells' slots CELL_BLOCK layers at a time (layer k: every cell's k-th
# sphere); a block runs only if some cell reaches it. Each candidate costs a slot of XLA's (slow,
# ~15 ns) compaction scatter, used or not.
CELL_BLOCK = 2
# a list of more than this many entries in all (N K slots and 3 N K pair offsets) falls back to a measured capacity
MAX_BOUND_SLOTS = 2**27


# ---- geometric bounds -------------------------------------------------------------


def _fejes_toth(theta):
    """The most points on a sphere at pairwise angular distance >= theta (Fejes Toth's bound, 1943).

    N points at mutual angle >= theta need theta <= arccos((cot^2 w - 1) / 2),
    w = N pi / (6 (N - 2)); exact for N = 3, 4, 6, 12.
    """
    n = 3
    while True:
        w = n * math.pi / (6 * (n - 2))
        limit = math.acos(max(-1.0, min(1.0, (1.0 / math.tan(w) ** 2 - 1.0) / 2.0)))
        if limit < theta:
            return n - 1
        n += 1


def _shell_angle(r0, r1):
    """Smallest angle, seen from the centre, between two points of the shell r0 <= |p| <= r1
    that are at least 1 apart; None when the shell is too thick for a bound (r1 - r0 >= 1)."""
    if r1 - r0 >= 1.0:
        return None
    # |p - q|^2 = a^2 + b^2 - 2 a b cos(angle) >= 1 for |p| = a <= |q| = b: cos(angle) <= f(a, b) =
    # (a^2 + b^2 - 1) / (2 a b), which grows with b and, at b = r1, has its maximum over a at an end
    f = lambda a, b: (a * a + b * b - 1.0) / (2 * a * b)  # noqa: E731
    return math.acos(min(1.0, max(f(r0, r1), f(r1, r1))))


def capacity_bound(reach, separation):
    """The most centres within `reach` of a sphere's centre when no two centres are closer than `separation`.

    In units of s = separation the neighbours lie in the shell 1 <= |p| < rho,
    rho = reach / s. Two rigorous bounds, the smaller wins:
    - volume: balls of radius 1/2 around them are disjoint, outside the
      centre's own and inside radius rho + 1/2: (2 rho + 1)^3 - 1;
    - angles: split the shell into m sub-shells of equal radius ratio; two
      points of one sub-shell subtend at least its `_shell_angle`, so it holds
      at most `_fejes_toth` of them (m = 1..5).
    """
    rho = float(reach) / float(separation)
    if rho <= 1.0:
        return 0
    best = (2 * rho + 1) ** 3 - 1
    for m in range(1, 6):
        edges = np.geomspace(1.0, rho, m + 1)
        angles = [_shell_angle(r0, r1) for r0, r1 in zip(edges[:-1], edges[1:])]
        if all(a is not None for a in angles):
            best = min(best, sum(_fejes_toth(a) for a in angles))
    return int(math.floor(best))


def cell_capacity_bound(cell_sides, separation):
    """The most centres in a box with edges `cell_sides` (3,) when no two are closer than `separation`.

    The smaller of two rigorous bounds: volume (balls of radius s/2 inside the
    box grown by s/2 on every side: prod(L/s + 1) 6/pi), and sub-boxes (a box
    of diagonal below s holds at most one centre: prod(ceil(L sqrt(3) / s))).
    """
    lam = np.asarray(cell_sides, float) / float(separation)
    volume = float(np.prod(lam + 1)) * 6 / math.pi
    subcubes = float(np.prod(np.ceil(lam * math.sqrt(3) * (1 + 1e-12))))
    return int(math.floor(min(volume, subcubes)))


def separation(radius, max_overlap):
    """The closest two centres of the scene can be with every overlap within the guard: (2 - f) r_min.

    Spheres i, j with overlap at most f min(R_i, R_j) are at least
    R_i + R_j - f min(R_i, R_j) >= (2 - f) min(R_i, R_j) apart.
    """
    return (2.0 - float(max_overlap)) * float(np.min(radius))


# ---- the list ----------------------------------------------------------------------


@jax_md_dataclasses.dataclass
class NeighborList(partition.NeighborList):
    """jax-md's dense `NeighborList` with the pairs' separations at the last rebuild.

    offset: (3, N, K), component-major: offset[:, i, k] = x_i - x_j (minimum
      image) at the positions `reference_position` the list was built at, for
      j = idx[i, k] (anything for an empty slot). A pair's separation now is
      offset + d_i - d_j with d the spheres' displacements since the rebuild
      (`jaxrot.contacts.displacements`): small numbers, precise in float32
      wherever the spheres are, and no periodic image to find per step.
    active: (N,) bool, the spheres the list was built for (`jaxrot.pool`), or
      None in a scene without a pool (every sphere): inactive spheres are in
      no cell and no row, and a change of the mask rebuilds the list.
    image: (N, K) int8, with Lees-Edwards boundaries (`jaxrot.lees_edwards`):
      the boxes k up the gradient axis of the image of j that `offset`
      measures to (-1, 0, 1); None otherwise.
    built_at: int32 scalar, with Lees-Edwards boundaries: the step the list was
      built at (how far the images have slid since); None otherwise.
    rebuilds: int32 scalar, the rebuilds this list has taken (`rebuild`, and
      the compiled update's in place): a step moves the law's history to new
      slots only when it changed, which costs a scalar, not a pass over the
      (N, K) slots (None in a list made elsewhere: the slots are compared). It
      counts from the list's allocation (a restart's list counts afresh): only
      a step's two lists are compared.
    """

    offset: jax.Array = None
    active: jax.Array = None
    image: jax.Array = None
    built_at: jax.Array = None
    rebuilds: jax.Array = None


def pair_offsets(x, idx, box, slide=None):
    """x_i - x_j (3, N, K) for the partners j = idx (N, K) of each i (minimum image; 0 for empty slots);
    with `slide` (Lees-Edwards images, `jaxrot.lees_edwards.Slide`), (offsets, image counts (N, K) int8)."""
    if slide is None:
        return pair_offsets_now(x, idx, box)[1]
    n = x.shape[0]
    j = jnp.where(idx < n, idx, jnp.arange(n, dtype=idx.dtype)[:, None])
    d, k = lees_edwards.unslide([x[:, None, c] - x[j, c] for c in range(3)], box, slide)  # the image counts once
    return minimum_image(jnp.stack(d), box, axis=0), jnp.where(idx < n, k, 0).astype(jnp.int8)


# ---- the cell grid ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CellGrid:
    """A grid of cells of edges >= the list's reach over a domain, C slots per cell (static).

    Stands where jax-md's `NeighborList.cell_list_fn` stands. Cells are found
    with floor(x / side) modulo the cells per side, so in free space spheres
    that leave the domain wrap around onto it (still found, as the 27 cells
    around each sphere are searched).

    Attributes:
      per_side: cells along x, y, z (each >= 3).
      side: cell edges along x, y, z.
    """

    per_side: tuple
    side: tuple

    @property
    def count(self):
        return int(np.prod(self.per_side))

    def cell_of(self, x):
        """(M, 3) int32: the cell of each point x (M, 3), floor(x / side) modulo the cells per side."""
        per_side = jnp.asarray(self.per_side, jnp.int32)
        return jnp.mod(jnp.floor(x / jnp.asarray(self.side, x.dtype)).astype(jnp.int32), per_side)

    def bin(self, x, capacity, active=None):
        """(slots (capacity, cells) of sphere ids: slots[k, c] is the k-th sphere of cell c, N where
        cell c holds k or fewer; cell (N, 3) of each sphere; overflow: a cell held more than `capacity`).
        With `active` (N,) bool, only the active spheres are binned."""
        n = x.shape[0]
        per_side = jnp.asarray(self.per_side, jnp.int32)
        cell = self.cell_of(x)
        hashes = cell[:, 0] + per_side[0] * (cell[:, 1] + per_side[1] * cell[:, 2])
        if active is not None:  # the inactive go to a cell past the last, dropped
            hashes = jnp.where(active, hashes, self.count)
        order = jnp.argsort(hashes).astype(jnp.int32)
        sorted_hash = hashes[order]
        # rank of each sphere within its cell: its place in the sorted order minus its cell's first
        # place (a scatter-min; a cumulative max over N lowers to an O(N^2) window on the CPU)
        i = jnp.arange(n, dtype=jnp.int32)
        first = jnp.full((self.count + 1,), n, jnp.int32).at[sorted_hash].min(i)
        rank = i - first[sorted_hash]
        # slot-major: layer k holds every cell's k-th sphere, so a block of layers is one contiguous slice
        binned = (rank < capacity) & (sorted_hash < self.count)
        flat = jnp.where(binned, rank * self.count + sorted_hash, self.count * capacity)
        slots = jnp.full((self.count * capacity + 1,), n, jnp.int32).at[flat].set(order)
        overflow = jnp.any((rank >= capacity) & (sorted_hash < self.count))
        return slots[:-1].reshape(capacity, self.count), cell, overflow

    def around(self, cell, x=None, slide=None):
        """Flat indices (N, 27) of the 27 cells around each sphere's cell (N, 3).

        With `slide` (Lees-Edwards images) and the spheres' positions x, the
        cells of the rows across a gradient face are those of the slid image:
        around x_f - s along the flow in the row above the top, x_f + s below
        the bottom.
        """
        per_side = jnp.asarray(self.per_side, jnp.int32)
        shifts = jnp.stack(
            [jax.lax.broadcasted_iota(jnp.int32, (3, 3, 3), d) - 1 for d in range(3)], axis=-1
        ).reshape(27, 3)
        c = cell[:, None, :] + shifts[None]
        if slide is not None:
            f, g = slide.flow, slide.gradient
            side = jnp.asarray(self.side[f], x.dtype)
            slid = lambda sign: jnp.floor((x[:, f] - sign * slide.shift) / side).astype(jnp.int32)[:, None]  # noqa: E731
            c_f = jnp.where(c[..., g] >= self.per_side[g], slid(1) + shifts[None, :, f],
                            jnp.where(c[..., g] < 0, slid(-1) + shifts[None, :, f], c[..., f]))
            c = c.at[..., f].set(c_f)
        c = jnp.mod(c, per_side)
        return c[..., 0] + per_side[0] * (c[..., 1] + per_side[1] * c[..., 2])




def domain(scene, x):
    """The region the cell grid tiles: the periodic box, or in free space a whole number of
    cells fitted to `x` (so that nearby initial configurations share one compiled function)."""
    if scene.box is not None:
        return np.asarray(scene.box, float)
    cell = scene.cutoff + scene.skin
    extent = np.ptp(np.asarray(x, float), axis=0) + 2 * cell
    return cell * (np.maximum(3, np.ceil(extent / cell)) + 0.5)


def _static(scene, x):
    """(CellGrid or None, update_fn) for the domain of x, made once per scene and domain, so
    that the lists of one scene share them (and their compiled code). A domain under three
    cells across on some axis has no grid: every sphere is a candidate."""
    dom = domain(scene, x)
    key = ("neighbors_static", tuple(np.round(dom, 12)))

    def make():
        reach = scene.cutoff + scene.skin
        per_side = np.floor(dom / reach).astype(int)
        grid = CellGrid(tuple(int(p) for p in per_side), tuple(float(d) for d in dom / per_side))
        if np.any(per_side < 3):
            grid = None
        # jax-md's NeighborList.update, with this policy (the scene held weakly: this lives in its cache)
        update_fn = cache.bind(lambda s, position, neighbors, **unused: update(s, neighbors, position), scene)
        return grid, update_fn

    return cache.per_scene(scene, key, make)


# ---- allocation ------------------------------------------------------------------


def capacities(scene, x, like=None, active=None):
    """(K, C): slots per sphere and per cell that scene.init allocates at x (in the domain of `like`,
    default x; see `allocate`), measured where measured on the `active` spheres (a pool's; None: all).

    The geometric bounds for the scene (min with N - 1 and N), unless
    `Scene(capacity=...)` asks for K, or `Scene(capacity_multiplier=...)` for
    the occupancy measured at x times the multiplier (a list that can then
    overflow: `State.error`), or the bound's list would exceed
    `MAX_BOUND_SLOTS` in all (very small spheres beside large ones), where the
    measured capacity is taken with a warning.
    """
    n = scene.n
    s = separation(scene.radius, scene.max_overlap)
    grid, _ = _static(scene, x if like is None else like)
    c = min(n, cell_capacity_bound(grid.side, s)) if grid is not None else None
    if scene.capacity is not None:
        return min(max(n - 1, 0), scene.capacity), c
    k = min(max(n - 1, 0), capacity_bound(scene.cutoff + scene.skin, s))
    fits = n * (k + 3 * k) <= MAX_BOUND_SLOTS and (c is None or c * grid.count <= MAX_BOUND_SLOTS)
    if scene.capacity_multiplier is None and fits:
        return k, c
    multiplier = 1.25 if scene.capacity_multiplier is None else scene.capacity_multiplier
    at = np.asarray(x, float) if active is None else np.asarray(x, float)[np.asarray(active)]  # the waiting: nowhere
    neighbours, per_cell = _measure(scene, at, grid) if len(at) else (0, 0)
    measured_k = min(max(n - 1, 0), math.ceil(neighbours * multiplier))
    measured_c = None if grid is None else min(n, max(1, math.ceil(per_cell * multiplier)))
    if scene.capacity_multiplier is None:
        warnings.warn(
            f"the neighbour capacity that no configuration within the overlap guard can exceed is {k} slots per "
            f"sphere ({n * k:.3g} in all, radii {float(np.min(scene.radius)):g} to {float(np.max(scene.radius)):g}); "
            f"allocating {measured_k}, measured at the start, instead. jaxrot.run grows it when it overflows; a "
            "pure lax.scan of step can overflow: check state.error (jaxrot.errors.check).",
            RuntimeWarning, stacklevel=4,
        )
    return measured_k, measured_c


def _measure(scene, x, grid):
    """(most neighbours within the reach of any sphere, most spheres in any cell of `grid`) at x (host side)."""
    from scipy.spatial import cKDTree

    reach = scene.cutoff + scene.skin
    if scene.box is not None:
        box = np.asarray(scene.box, float)
        tree = cKDTree(np.mod(x, box), boxsize=box)
    else:
        tree = cKDTree(x)
    neighbours = int(np.max(tree.query_ball_point(tree.data, reach * (1 - 1e-12), return_length=True))) - 1
    per_cell = 0
    if grid is not None:
        cells = np.mod(np.floor(x / np.asarray(grid.side)).astype(np.int64), np.asarray(grid.per_side))
        per_cell = int(np.max(np.unique(cells, axis=0, return_counts=True)[1]))
    return neighbours, per_cell


def _empty(scene, x, k, c, like=None, active=None):
    grid, update_fn = _static(scene, x if like is None else like)
    n = x.shape[0]
    sheared = scene.lees_edwards is not None
    return NeighborList(
        idx=jnp.full((n, k), n, jnp.int32),
        offset=jnp.zeros((3, n, k), x.dtype),
        active=None if active is None else jnp.asarray(active),
        image=jnp.zeros((n, k), jnp.int8) if sheared else None,
        built_at=jnp.int32(0) if sheared else None,
        rebuilds=jnp.int32(0),
        reference_position=x,
        error=partition.PartitionError(jnp.zeros((), jnp.uint8)),
        cell_list_capacity=c if grid is not None else None,
        max_occupancy=k,
        format=partition.Dense,
        cell_size=scene.cutoff + scene.skin,
        cell_list_fn=grid,
        update_fn=update_fn,
    )


def allocate(scene, x, capacity=None, cell_capacity=None, like=None, active=None, step=0):
    """A new list of `scene` built at x (N, 3): K = `capacity` slots per sphere and C =
    `cell_capacity` per cell, by default `capacities(scene, x)`; with `active` (N,) bool (a scene's pool,
    `jaxrot.pool`), of the active spheres; with Lees-Edwards boundaries, for the images at `step`.

    Lists allocated for the same domain share their static parts, so states
    of one scene reuse compiled code. In free space the domain is fitted to
    the positions `like` (default x): positions (M, 3) that span what the
    list must cover, e.g. every member of an ensemble.
    """
    x = jnp.asarray(x)
    k, c = capacities(scene, x, like, active) if capacity is None or cell_capacity is None else (None, None)
    k = k if capacity is None else min(max(scene.n - 1, 0), int(capacity))
    grid, _ = _static(scene, x if like is None else like)
    c = (c if cell_capacity is None else min(scene.n, int(cell_capacity))) if grid is not None else None
    return rebuild_now(scene, _empty(scene, x, k, c, like, active), x, active, step)


# ---- the rebuild -----------------------------------------------------------------


def squared_distances(points, x, present, box, slide=None):
    """|p_i - x_j|^2 (R, M) between points (R, 3) and the spheres j = present[i, m] of x (N, 3), the
    minimum image in a periodic box (`box` (3,), or None; with `slide`, Lees-Edwards images), component
    by component on (R, M) arrays."""
    d = [points[:, k, None] - x[present, k] for k in range(3)]
    if slide is not None:
        d, _ = lees_edwards.unslide(d, box, slide)
    d2 = 0.0
    for k in range(3):
        if box is not None:
            side = jnp.asarray(box[k], x.dtype)
            d[k] = d[k] - side * jnp.round(d[k] / side)  # minimum image, as contacts.minimum_image
        d2 = d2 + d[k] * d[k]
    return d2


def _add_block(x, box, reach, candidates, out, count, active=None, slide=None):
    """Append the candidates (N, M) closer than reach to each row of out (N, K + 1), after count (N,).

    A running count gives each kept candidate its slot, one scatter writes
    them; the ones past the capacity go to the spare last column (cut off
    later), and count keeps counting them (the overflow test).
    """
    n, width = out.shape[0], out.shape[1] - 1
    present = jnp.minimum(candidates, n - 1)
    d2 = squared_distances(x, x, present, box, slide)
    self_id = jnp.arange(n, dtype=candidates.dtype)[:, None]
    keep = (d2 < reach**2) & (candidates < n) & (candidates != self_id)
    if active is not None:
        keep = keep & active[:, None] & active[present]
    slot = count[:, None] + jnp.cumsum(keep.astype(jnp.int32), axis=1)  # slot + 1 of each kept candidate
    slot = jnp.where(keep & (slot <= width), slot - 1, width)
    out = out.at[jnp.arange(n)[:, None], slot].set(candidates)
    return out, count + jnp.sum(keep, axis=1, dtype=jnp.int32)


def _rows(neighbors, x, box, reach, active=None, slide=None):
    """The list's rows rebuilt at x: idx (N, K + 1) (last column spare), neighbours per row (N,),
    and whether a cell held more spheres than its slots."""
    n, k = x.shape[0], neighbors.max_occupancy
    out = jnp.full((n, k + 1), n, jnp.int32)
    count = jnp.zeros((n,), jnp.int32)
    grid = neighbors.cell_list_fn
    if grid is None:  # a small domain: every sphere is a candidate
        everyone = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None], (n, n))
        return (*_add_block(x, box, reach, everyone, out, count, active, slide), jnp.bool_(False))
    slots, cell, cell_overflow = grid.bin(x, neighbors.cell_list_capacity, active)
    around = grid.around(cell, x, slide)
    for b, (c0, c1) in enumerate(batching.block_bounds(slots.shape[0], CELL_BLOCK)):

        def add(carry, c0=c0, c1=c1):
            candidates = jnp.concatenate([slots[k][around] for k in range(c0, c1)], axis=1)  # (N, 27 (c1 - c0))
            return _add_block(x, box, reach, candidates, *carry, active, slide)

        if b == 0:
            out, count = add((out, count))
        else:  # some cell holds more than c0 spheres: gather their layers
            used = batching.any_member(jnp.any(slots[c0] < n))
            out, count = jax.lax.cond(used, add, lambda carry: carry, (out, count))
    return out, count, cell_overflow


def rebuild(neighbors, x, box, reach, active=None, shear=None, step=None, kernel="jax"):
    """`neighbors` rebuilt at positions x (N, 3), same capacities; overflows flagged in its error.

    Args:
      neighbors: a dense list of this module (`allocate`).
      box: (3,) periodic box lengths, or None for free space.
      reach: pairs closer than this (cutoff + skin) are listed.
      active: (N,) bool, the spheres to list (a scene's pool), or None for all.
      shear: (`jaxrot.lees_edwards.LeesEdwards`, dt) of a box with Lees-Edwards
        boundaries, or None; step: the step x is at (int32 scalar), with it.
      kernel: the scene's `pair_kernel`: with "cpu" a list on a cell grid is
        rebuilt by the compiled loop (`jaxrot.compiled.neighbor_rows`: the same
        pairs and offsets, rows in another order, cells without a capacity).
    """
    grid = neighbors.cell_list_fn
    if neighbors.rebuilds is not None:
        neighbors = dataclasses.replace(neighbors, rebuilds=neighbors.rebuilds + 1)
    if kernel == "cpu" and grid is not None and shear is None:
        idx, offset, most = compiled.neighbor_rows(grid, x, active, box, reach, neighbors.max_occupancy)
        error = neighbors.error.update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, most > neighbors.max_occupancy)
        return dataclasses.replace(neighbors, idx=idx, offset=offset, reference_position=x, error=error, active=active)
    slide = None if shear is None else shear[0].at(box, shear[1], step, x.dtype)
    out, count, cell_overflow = _rows(neighbors, x, box, reach, active, slide)
    error = neighbors.error.update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, jnp.max(count) > neighbors.max_occupancy)
    error = error.update(partition.PEC.CELL_LIST_OVERFLOW, cell_overflow)
    idx = out[:, :-1]
    if slide is None:
        return dataclasses.replace(neighbors, idx=idx, offset=pair_offsets(x, idx, box), reference_position=x,
                                   error=error, active=active)
    offset, image = pair_offsets(x, idx, box, slide)
    return dataclasses.replace(neighbors, idx=idx, offset=offset, image=image, built_at=jnp.asarray(step, jnp.int32),
                               reference_position=x, error=error, active=active)


def cells_overflowed(neighbors):
    """True (host side) if some cell of the list's grid held more spheres than its slots (any member)."""
    code = np.bitwise_or.reduce(np.asarray(neighbors.error.code).reshape(-1))
    return bool(int(code) & int(partition.PEC.CELL_LIST_OVERFLOW))


# ---- the policy ------------------------------------------------------------------


def needs_rebuild(scene, neighbors, x, active=None, step=None):
    """True (a bool scalar) when a sphere has moved more than skin/2 since the list was built, or the
    active spheres (`active`, a scene's pool) are not those it was built for. With Lees-Edwards
    boundaries (at `step`), when twice the largest move plus the images' slide since passes the skin."""
    return _moved_too_far(scene.box, scene.skin, _shear(scene), neighbors, x, active, step)


def _shear(scene):
    """(the scene's `LeesEdwards`, dt), or None without Lees-Edwards boundaries: what a rebuild needs."""
    return None if scene.lees_edwards is None else (scene.lees_edwards, scene.dt)


def _moved_too_far(box, skin, shear, neighbors, x, active=None, step=None):
    if shear is None:
        d = minimum_image(x - neighbors.reference_position, box)
        moved = jnp.max(jnp.sum(d * d, axis=-1)) > (0.5 * skin) ** 2
    else:  # a pair's separation changes by at most |d_i| + |d_j| + |slid| (its image count k is -1, 0 or 1)
        le, dt = shear
        d = minimum_image(x - neighbors.reference_position, box, slide=le.at(box, dt, step, x.dtype))
        slid = le.slid(box, dt, step - neighbors.built_at, x.dtype)
        moved = 2 * jnp.sqrt(jnp.max(jnp.sum(d * d, axis=-1))) + jnp.abs(slid) > skin
    if active is not None:
        moved = moved | jnp.any(active != neighbors.active)
    return moved


def _updater(scene):
    """update(neighbors, x) for `scene`: rebuild if needed, one decision per member under vmap.

    It keeps only the scene's geometry (not the scene: it lives in the scene's cache)."""
    box, skin, reach, shear, kernel = scene.box, scene.skin, scene.cutoff + scene.skin, _shear(scene), scene.pair_kernel
    needs_rebuild = functools.partial(_moved_too_far, box, skin, shear)

    def rebuilt(neighbors, x, active, step):
        """The list rebuilt at x; if it no longer fits, the list as it was with the overflow flagged:
        the step that needed it is then flagged fatal, and the state it freezes at keeps a list
        that is complete for its positions."""
        new = rebuild(neighbors, x, box, reach, active, shear, step, kernel)
        fits = ~new.did_buffer_overflow
        keep = jax.tree_util.tree_map(lambda a, b: jnp.where(fits, a, b), new, neighbors)
        return dataclasses.replace(keep, error=new.error)

    def one(neighbors, x, active, step):
        return jax.lax.cond(needs_rebuild(neighbors, x, active, step), lambda: rebuilt(neighbors, x, active, step),
                            lambda: neighbors)

    def in_place(neighbors, x, active, step):
        """The compiled update of a list on a cell grid: each member's own decision, no conditional (a
        cond copied the (N, K) list every step), and under vmap one call for all members."""
        # the kernel tests the moves itself (a pass of XLA's over x cost more than the rest of it)
        forced = False if active is None else jnp.any(active != neighbors.active)
        idx, offset, reference, most, need = compiled.neighbor_update(
            neighbors.cell_list_fn, x, active, forced, neighbors.reference_position, neighbors.idx, neighbors.offset,
            box, reach, skin)
        overflow = need & (most > neighbors.max_occupancy)
        # an overflowing rebuild is not taken: the step is flagged (see `rebuilt`); the kernel's own
        # rule (the rows fit the list's slots) says what it took
        took = need & (most <= neighbors.idx.shape[-1])
        error = neighbors.error.update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, overflow)
        return dataclasses.replace(neighbors, idx=idx, offset=offset, error=error, reference_position=reference,
                                   active=None if active is None else jnp.where(took, active, neighbors.active),
                                   rebuilds=None if neighbors.rebuilds is None else
                                   neighbors.rebuilds + took.astype(jnp.int32))

    def batched(neighbors, x, active, step):  # off the CPU: rebuild all members when any needs it, keep the others'
        need = jax.vmap(needs_rebuild)(neighbors, x, active, step)

        def rebuild_needy():
            new = jax.vmap(rebuilt)(neighbors, x, active, step)
            pick = lambda a, b: jnp.where(need.reshape(need.shape + (1,) * (a.ndim - 1)), a, b)
            return jax.tree_util.tree_map(pick, new, neighbors)

        return jax.lax.cond(jnp.any(need), rebuild_needy, lambda: neighbors)

    per_member = batching.per_member(one, batched, needed=needs_rebuild, unchanged=lambda nb, x, active, step: nb)
    if kernel != "cpu" or shear is not None:
        return per_member

    def compiled_or_per_member(neighbors, x, active, step):
        if neighbors.cell_list_fn is None:  # (static) a small domain without cells: every pair a candidate
            return per_member(neighbors, x, active, step)
        return in_place(neighbors, x, active, step)

    return compiled_or_per_member


def update(scene, neighbors, x, active=None, step=None):
    """The list for positions x: rebuilt if a sphere has moved more than skin/2 since it was built, or
    if the active spheres (`active` (N,) bool, a scene's pool; None: all) changed. With Lees-Edwards
    boundaries `step` (int32 scalar, the step x is at) is required: the images slide with it.

    Neither x nor the list carries a derivative here (`stop_gradient`): the
    list is integers and the positions it was built at, which only enter
    comparisons, and its pair offsets, whose derivative reaches the forces
    through the displacements since (`jaxrot.contacts.pair_contacts`). The
    per-member rule (`jaxrot.batching.per_member`) has no reverse mode, so
    nothing that reaches it may carry one, also when a user differentiates
    with respect to a whole `State`.
    """
    if scene.lees_edwards is not None and step is None:
        raise ValueError("neighbors.update needs the step x is at in a box with Lees-Edwards boundaries "
                         "(update(scene, neighbors, x, active, step=...)).")
    step = None if scene.lees_edwards is None else jnp.asarray(step, jnp.int32)
    updater = cache.per_scene(scene, "neighbors_update", lambda: _updater(scene))
    return updater(jax.tree_util.tree_map(jax.lax.stop_gradient, neighbors), jax.lax.stop_gradient(x), active, step)


def rebuild_now(scene, neighbors, x, active=None, step=0):
    """The list rebuilt at x unconditionally, same capacities (and overflow flags if it no longer fits);
    with Lees-Edwards boundaries, for the images at `step`. Jitted when called from the host (compiled
    once per list shape)."""
    return _jitted_rebuild(neighbors, x, _static_box(scene.box), scene.cutoff + scene.skin,
                           None if active is None else jnp.asarray(active), _shear(scene),
                           None if scene.lees_edwards is None else jnp.asarray(step, jnp.int32), scene.pair_kernel)


def _static_box(box):
    return None if box is None else tuple(float(b) for b in box)


_jitted_rebuild = jax.jit(rebuild, static_argnums=(2, 3, 5, 7))

