"""Spheres that enter and leave: a fixed pool of N spheres with an active mask.

Under `jit` the number of spheres is a static shape, so a scene that pours or
drains holds N slots, each with its radius and mass fixed by the `Scene` (the
pool's size distribution: draw the radii from it and give them to `Scene`),
and `State.pool.active` says which take part. An inactive sphere is in no
cell of the neighbour grid and in no list row, touches no wall, feels no
gravity and does not move; it waits where it left (or where `Scene.init`
put it).

- `Inserter(region, rate, ...)` activates inactive spheres, lowest index
  first, at sites of a lattice inside `region` that no active sphere and no
  wall comes near, so a new sphere overlaps nothing (as LAMMPS' `fix pour`
  and LIGGGHTS' `insert/rate/region` insert without overlap).
- `Outlet(region)` deactivates every active sphere whose centre is inside
  `region` and counts it (number and mass: a hopper's discharge).

Both act at the end of a step, after the closing half kick; the step after
rebuilds the neighbour list, as the set of active spheres changed.
"""

import dataclasses
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import batching, errors
from jaxrot._jax_md import partition
from jaxrot.neighbors import squared_distances
from jaxrot.walls.base import vector3


@dataclasses.dataclass(frozen=True, eq=False)
class Region:
    """The axis-aligned box lower <= x <= upper (bounds may be +-inf: a half-space or a slab)."""

    lower: np.ndarray
    upper: np.ndarray

    def __init__(self, lower, upper):
        lower, upper = (np.asarray(a, float) for a in (lower, upper))
        if lower.shape != (3,) or upper.shape != (3,) or np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
            raise ValueError(f"a Region's lower = {lower.tolist()} and upper = {upper.tolist()} must be 3-vectors "
                             "(bounds may be -inf or inf).")
        if not np.all(lower < upper):
            raise ValueError(f"a Region needs lower < upper on every axis; got lower = {lower.tolist()}, "
                             f"upper = {upper.tolist()}.")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)

    def contains(self, x):
        """(N,) bool: the points x (N, 3) inside (traced, or numpy on the host)."""
        xp = np if isinstance(x, np.ndarray) else jnp
        lower, upper = (xp.asarray(a, x.dtype) for a in (self.lower, self.upper))
        return xp.all((x >= lower) & (x <= upper), axis=-1)

    def describe(self):
        return f"Region(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


def _region(region, name):
    if isinstance(region, Region):
        return region
    try:
        lower, upper = region
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a jaxrot.pool.Region or a pair (lower, upper) of 3-vectors; "
                         f"got {region!r}.") from None
    return Region(lower, upper)


@dataclasses.dataclass(frozen=True, eq=False)
class Inserter:
    """Insert spheres of the pool into `region`, `rate` per unit time, without overlap.

    By time t it has inserted floor(rate (t - start)) spheres (at most
    `count`), trying every `every` steps: a try fills, in a random order,
    the free sites of a cubic lattice of spacing 2 R_max + 3 a inside
    `region` (a = min(R_max, skin) / 4), each new sphere at its site plus a
    random offset of length at most a. A site is free when no active sphere
    is within R_j + R_max + a of it and no wall within R_max + a: the new
    sphere then touches nothing, and spheres just put on the neighbouring
    sites leave it free. Spheres due while the sites are full
    wait for the next try (the run inserts more slowly than `rate`: lower it,
    or enlarge the region); `State.pool.inserted` counts what went in.

    Args:
      region: where the inserted spheres lie entirely (a `Region` or (lower,
        upper)), finite.
      rate: spheres per unit time, > 0.
      count: the most spheres to insert, or None for as long as the pool has
        inactive ones (with a count, a pool that runs out first raises the
        POOL_EMPTY warning, `jaxrot.errors`).
      velocity: (3,) the inserted spheres' velocity (angular velocity zero).
      start: the time of the first insertion.
      every: steps between tries (each costs about a neighbour-list rebuild).
      seed: the random order and offsets (the same seed, the same run; the
        members of an ensemble, which share the scene, draw the same).
    """

    region: Region
    rate: float
    count: Optional[int] = None
    velocity: Any = (0.0, 0.0, 0.0)
    start: float = 0.0
    every: int = 10
    seed: int = 0

    def __post_init__(self):
        region = _region(self.region, "Inserter region")
        if not (np.all(np.isfinite(region.lower)) and np.all(np.isfinite(region.upper))):
            raise ValueError(f"Inserter region {region.describe()} must be finite: it holds the insertion sites.")
        object.__setattr__(self, "region", region)
        if isinstance(self.rate, bool) or not (isinstance(self.rate, (int, float, np.number))
                                               and math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"Inserter rate = {self.rate!r} must be a finite number of spheres per unit time > 0.")
        object.__setattr__(self, "rate", float(self.rate))
        for name, low in (("count", 1), ("every", 1), ("seed", 0)):
            value = getattr(self, name)
            if name == "count" and value is None:
                continue
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"Inserter {name} = {value!r} must be a whole number >= {low}"
                                 + (", or None (as long as the pool lasts)." if name == "count" else "."))
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, "velocity", vector3(self.velocity, "Inserter velocity"))
        if isinstance(self.start, (bool, np.bool_)) or not (
                isinstance(self.start, (int, float, np.number)) and math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"Inserter start = {self.start!r} must be a finite time >= 0.")
        object.__setattr__(self, "start", float(self.start))

    def inserted_by(self, t):
        """floor(rate (t - start)), at most count: the spheres due by time t (traced int32). The product is
        nudged up by 1e-6 of itself, so that a whole number in exact arithmetic (rate 100, t = 0.01) is not
        floored to the one below by float32's rounding of t = step dt."""
        due = jnp.floor(self.rate * (t - self.start) * (1 + 1e-6)).astype(jnp.int32)
        return due if self.count is None else jnp.minimum(due, self.count)

    def jitter(self, r_max, skin):
        """a: the largest distance of a new sphere from its site."""
        return 0.25 * min(r_max, skin)

    def clearance(self, r_max, skin):
        """R_max + a: a site is free when every active sphere j is R_j + this away, every wall this away."""
        return r_max + self.jitter(r_max, skin)

    def sites(self, r_max, skin):
        """(S, 3) the lattice of sites (centres) of spacing 2 R_max + 3 a inside the region, a sphere's
        radius plus a from its faces; a ValueError if not one fits."""
        a = self.jitter(r_max, skin)
        h = 2 * r_max + 3 * a  # a sphere just put on a neighbouring site is >= 2 R_max + 2 a away: the site stays free
        margin = r_max + a
        length = self.region.upper - self.region.lower - 2 * margin
        if np.any(length < 0):
            raise ValueError(
                f"Inserter region {self.region.describe()} is too small for spheres of radius {r_max:g}: each edge "
                f"must be at least 2 (R_max + a) = {2 * margin:g} (a = {a:g}, the sites' random offset)."
            )
        per_axis = [self.region.lower[k] + margin + h * np.arange(int(np.floor(length[k] / h * (1 + 1e-12))) + 1)
                    for k in range(3)]
        return np.stack(np.meshgrid(*per_axis, indexing="ij"), axis=-1).reshape(-1, 3)

    def describe(self):
        return (f"Inserter({self.region.describe()}, rate={self.rate!r}, count={self.count!r}, "
                f"velocity={self.velocity.tolist()}, start={self.start!r}, every={self.every}, seed={self.seed})")


@dataclasses.dataclass(frozen=True, eq=False)
class Outlet:
    """Remove (deactivate) every sphere whose centre enters `region`; `State.pool.removed` counts them."""

    region: Region

    def __post_init__(self):
        object.__setattr__(self, "region", _region(self.region, "Outlet region"))

    def describe(self):
        return f"Outlet({self.region.describe()})"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pool:
    """The pool's state (`State.pool`).

    active: (N,) bool, the spheres taking part.
    inserted: (P,) int32, spheres each inserter has inserted.
    removed: (O,) int32, spheres each outlet has removed; removed_mass: (O,) their mass [mass].
    """

    active: jax.Array
    inserted: jax.Array
    removed: jax.Array
    removed_mass: jax.Array


def checked_active(scene, active):
    """`Scene.init`'s `active`, checked: (N,) numpy bool (None: every sphere), or None without a pool."""
    if not scene.pooled:
        if active is not None and not np.all(np.asarray(active)):
            raise ValueError("active marks spheres inactive, but the scene has no inserters or outlets to change "
                             "it; give Scene(inserters=..., outlets=...), or leave out the inactive spheres.")
        return None
    if active is None:
        return np.ones(scene.n, bool)
    a = np.asarray(active)
    if a.shape != (scene.n,) or a.dtype != bool:
        raise ValueError(f"active must be {scene.n} booleans, one per sphere (False: waiting in the pool); "
                         f"got shape {a.shape}, dtype {a.dtype}.")
    return a


def initial(scene, active, dtype):
    """`State.pool` at the start: `active` (N,) (None: every sphere), counters at zero; None for a scene
    without inserters or outlets."""
    a = checked_active(scene, active)
    if a is None:
        return None
    return Pool(active=jnp.asarray(a), inserted=jnp.zeros((len(scene.inserters),), jnp.int32),
                removed=jnp.zeros((len(scene.outlets),), jnp.int32),
                removed_mass=jnp.zeros((len(scene.outlets),), dtype))


def active_of(state):
    """(N,) bool of the active spheres, or None where every sphere always is (no pool)."""
    return None if state.pool is None else state.pool.active


def span(scene, x, active):
    """The points (M, 3) a pooled scene's free-space cell grid must span: the active spheres and the
    insertion sites (not the waiting spheres, which may wait anywhere)."""
    x = np.asarray(x, float).reshape(-1, 3)
    a = np.asarray(active).reshape(-1)
    return np.concatenate([x[a]] + [np.asarray(s) for s in scene.insertion_sites] + [x[:1]])


def check_state(scene, state):
    """Refuse (at trace time, on shapes) a state whose pool is not the scene's: stepped without one, a pooled
    scene would never insert or remove; with another's counters, it would count into the wrong ones."""
    if (state.pool is None) == scene.pooled:
        want = "a pool (State.pool)" if scene.pooled else "no pool"
        raise ValueError(f"the scene has {'inserters or outlets' if scene.pooled else 'no inserters or outlets'}, so "
                         f"its state needs {want}; make the state with this scene's init.")
    if state.pool is not None:
        got = (state.pool.active.shape[-1], state.pool.inserted.shape[-1], state.pool.removed.shape[-1])
        if got != (scene.n, len(scene.inserters), len(scene.outlets)):
            raise ValueError(f"State.pool holds {got[0]} spheres, {got[1]} inserters' and {got[2]} outlets' counts; "
                             f"the scene has {scene.n}, {len(scene.inserters)} and {len(scene.outlets)}: make the "
                             "state with this scene's init.")


def _crowded(scene, sites, x, active, neighbors, clearance):
    """(S,) bool: sites with an active sphere j closer than R_j + clearance, found in the 27 cells of the
    list's grid around each site (or among all spheres without a grid); and whether a cell overflowed."""
    radius = jnp.asarray(scene.radius, x.dtype)
    grid = neighbors.cell_list_fn
    n = x.shape[0]
    if grid is None:
        candidates = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None], (sites.shape[0], n))
        overflow = jnp.bool_(False)
    else:
        slots, _, overflow = grid.bin(x, neighbors.cell_list_capacity, active)
        around = grid.around(grid.cell_of(sites))
        candidates = jnp.concatenate([slots[k][around] for k in range(slots.shape[0])], axis=1)
    present = jnp.minimum(candidates, n - 1)
    d2 = squared_distances(sites, x, present, scene.box)
    near = (candidates < n) & active[present] & (d2 < (radius[present] + clearance) ** 2)
    return jnp.any(near, axis=1), overflow


def _insert(scene, inserter, p, state, sites, t, go):
    """The state with inserter p's due spheres placed on free sites (none where `go` is False: a member
    of a batch that does not try now); and its warning bits."""
    from jaxrot import walls as primitives

    x, pool = state.x, state.pool
    dtype = x.dtype
    n, s = x.shape[0], sites.shape[0]
    r_max = float(np.max(scene.radius))
    a = inserter.jitter(r_max, scene.skin)
    clearance = inserter.clearance(r_max, scene.skin)
    world = x if state.x_lo is None else x + state.x_lo
    sites_t = jnp.asarray(sites, dtype)
    crowded, overflow = _crowded(scene, sites_t, world, pool.active, state.neighbors, clearance)
    moving = tuple(w for w in scene.walls if w.motion is not None)  # still walls were checked on the host
    if moving:
        args = tuple(a_ for w, a_ in zip(scene.walls, state.walls) if w.motion is not None)
        distance = primitives.surfaces(moving, sites_t, None, t, args)[1]
        crowded = crowded | jnp.any(distance < clearance, axis=1)

    due = jnp.where(go, jnp.maximum(inserter.inserted_by(t) - pool.inserted[p], 0), 0)
    key = jax.random.fold_in(jax.random.PRNGKey(inserter.seed), state.step)
    order_key, offset_key = jax.random.split(key)
    order = jax.random.permutation(order_key, s).astype(jnp.int32)
    free = ~crowded[order]
    waiting = ~pool.active
    k = jnp.minimum(due, jnp.minimum(jnp.sum(free), jnp.sum(waiting))).astype(jnp.int32)
    site_rank = jnp.cumsum(free) - 1  # rank of each free site in the random order
    site_of_rank = jnp.zeros((s + 1,), jnp.int32).at[jnp.where(free, site_rank, s)].set(order)
    slot_rank = jnp.cumsum(waiting) - 1  # the waiting spheres, lowest index first
    enter = waiting & (slot_rank < k)
    site = site_of_rank[jnp.clip(slot_rank, 0, s)]
    direction_key, length_key = jax.random.split(offset_key)
    direction = jax.random.normal(direction_key, (n, 3), dtype)
    direction = direction / jnp.maximum(jnp.linalg.norm(direction, axis=1, keepdims=True), 1e-30)
    offset = a * jax.random.uniform(length_key, (n, 1), dtype) ** (1 / 3) * direction  # uniform in the ball
    new_x = sites_t[site] + offset
    if scene.box is not None:
        new_x = jnp.mod(new_x, jnp.asarray(scene.box, dtype))
    mass = jnp.asarray(scene.mass, dtype)
    gravity = jnp.zeros((3,), dtype) if scene.gravity is None else jnp.asarray(scene.gravity, dtype)
    pick = lambda new, old: jnp.where(enter[:, None], new, old)  # noqa: E731
    state = state.replace(
        x=pick(new_x, x), v=pick(jnp.asarray(inserter.velocity, dtype), state.v),
        omega=pick(jnp.zeros(3, dtype), state.omega),
        force=pick(mass[:, None] * gravity, state.force),  # nothing touches it: gravity alone
        torque=pick(jnp.zeros(3, dtype), state.torque),
        x_lo=None if state.x_lo is None else pick(jnp.zeros(3, dtype), state.x_lo),
        pool=dataclasses.replace(pool, active=pool.active | enter, inserted=pool.inserted.at[p].add(k)),
    )
    short = (due > k) & (jnp.sum(waiting) == k)
    bits = errors.flag(overflow, errors.NEIGHBOR_OVERFLOW)
    # a cell overflowed in this search: the list's own flag too, so that jaxrot.run grows the cells
    nb = state.neighbors
    state = state.replace(neighbors=dataclasses.replace(
        nb, error=nb.error.update(partition.PEC.CELL_LIST_OVERFLOW, overflow)))
    if inserter.count is not None:
        bits = bits | errors.flag(short, errors.POOL_EMPTY)
    return state, bits


def exchange(scene, state):
    """`state` (just stepped) with the outlets' spheres removed and the inserters' due spheres inserted,
    on each inserter's free sites (`Scene.insertion_sites`).

    Returns:
      The state, and warning or fatal bits to OR into its error (`jaxrot.errors`).
    """
    check_state(scene, state)
    if state.pool is None:
        return state, jnp.int32(0)
    dtype = state.x.dtype
    pool = state.pool
    world = state.x if state.x_lo is None else state.x + state.x_lo
    mass = jnp.asarray(scene.mass, dtype)
    active, removed, removed_mass = pool.active, pool.removed, pool.removed_mass
    for o, outlet in enumerate(scene.outlets):
        out = active & outlet.region.contains(world)
        removed = removed.at[o].add(jnp.sum(out, dtype=jnp.int32))
        removed_mass = removed_mass.at[o].add(jnp.sum(jnp.where(out, mass, 0.0)))
        active = active & ~out
    gone = pool.active & ~active
    zero = lambda a: jnp.where(gone[:, None], 0.0, a)  # noqa: E731 (a removed sphere waits at rest)
    state = state.replace(v=zero(state.v), omega=zero(state.omega), force=zero(state.force),
                          torque=zero(state.torque),
                          pool=Pool(active=active, inserted=pool.inserted, removed=removed, removed_mass=removed_mass))
    bits = jnp.int32(0)
    t = state.step.astype(dtype) * scene.dt
    for p, (inserter, site) in enumerate(zip(scene.inserters, scene.insertion_sites)):
        tries = (state.step % inserter.every == 0) & (t >= inserter.start)
        behind = tries & (inserter.inserted_by(t) > state.pool.inserted[p])
        go = behind & jnp.any(~state.pool.active)
        if inserter.count is not None:  # due, and nothing waiting at all (the try does not run)
            bits = bits | errors.flag(behind & ~go, errors.POOL_EMPTY)
        # a try for any member runs for all under vmap: for the others it inserts nothing (due 0)
        state, b = jax.lax.cond(
            batching.any_member(jax.lax.stop_gradient(go)),
            lambda st, p=p, inserter=inserter, site=site, go=go: _insert(scene, inserter, p, st, site, t, go),
            lambda st: (st, jnp.int32(0)), state,
        )
        bits = bits | b
    return state, bits
