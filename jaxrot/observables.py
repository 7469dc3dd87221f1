"""Quantities measured on a state: energies, momenta, and the forces the walls take."""

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxrot import contacts, forces, materials, pool
from jaxrot import walls as primitives
from jaxrot.state import State


def energy(scene, state: State, params=None):
    """Energy budget of a state, a dict of scalars.

    kinetic: sum 1/2 m v^2; rotational: sum 1/2 I omega^2; gravitational:
    -sum m g . x (zero without gravity); elastic: the law's stored energy
    (`law.elastic_energy`, 1/2 k_n overlap^2 for the lecture's) summed over
    sphere-sphere contacts (each once) and sphere-wall contacts (needs params);
    total: their sum. Damping and friction only remove energy, so in a closed
    scene the total falls by what they dissipated. In a scene with a pool
    (`jaxrot.pool`) the sums run over the active spheres.
    """
    dtype = state.x.dtype
    mass = jnp.asarray(scene.mass, dtype)
    inertia = jnp.asarray(scene.inertia, dtype)
    active = pool.active_of(state)
    if active is not None:  # the waiting spheres are still (no kinetic energy) but sit somewhere
        mass, inertia = jnp.where(active, mass, 0.0), jnp.where(active, inertia, 0.0)
    out = {
        "kinetic": 0.5 * jnp.sum(mass * jnp.sum(state.v**2, axis=1)),
        "rotational": 0.5 * jnp.sum(inertia * jnp.sum(state.omega**2, axis=1)),
        "gravitational": jnp.zeros((), dtype)
        if scene.gravity is None
        else -jnp.sum(mass * (state.x @ jnp.asarray(scene.gravity, dtype))),
    }
    if params is not None:
        pairs, both = _pairs(scene, state)
        walls = contacts.scene_wall_contacts(scene, state.x, state.v, state.omega, state.x_lo,
                                             state.step.astype(dtype) * scene.dt, state.walls, active)
        p = params.astype(dtype)
        pair_history, wall_history = state.history

        def stored(c, h, eligible):
            per = materials.per_contact(p, c)
            c = forces.law_contacts(scene.law, c, per, h, eligible)
            return jnp.sum(jnp.where(c.mask, scene.law.elastic_energy(c, per, h), 0.0))

        # every pair sits in both of its spheres' rows
        out["elastic"] = 0.5 * stored(pairs, pair_history, both) + stored(walls, wall_history, contacts.active_rows(active))
    out["total"] = sum(out.values())
    return out


def momentum(scene, state: State):
    """Total linear momentum sum m v, (3,)."""
    return jnp.sum(jnp.asarray(scene.mass, state.x.dtype)[:, None] * state.v, axis=0)


def angular_momentum(scene, state: State, origin=(0.0, 0.0, 0.0)):
    """Total angular momentum about `origin`, orbital plus spin: sum m (x - o) x v + I omega, (3,)."""
    dtype = state.x.dtype
    mass = jnp.asarray(scene.mass, dtype)[:, None]
    r = state.x - jnp.asarray(origin, dtype)
    return jnp.sum(mass * jnp.cross(r, state.v) + jnp.asarray(scene.inertia, dtype)[:, None] * state.omega, axis=0)


def wall_forces(scene, state: State, params):
    """The force each wall takes from the spheres, (n_walls, 3), in the scene's order of walls.

    The law's contact forces at the state as it stands (its velocities and
    history, no time passing: dt = 0, as `Scene.init` computes the first
    forces), summed over the spheres touching each wall (all columns of a
    mesh or a `Revolution`) with the sign reversed: a pile at rest on a floor
    puts its weight sum m g on it. With moving walls: the load a wall's
    drive must hold (a shear cell's lid: -F_x / F_z is the effective
    friction). In a scene with a pool the active spheres only.
    """
    dtype = state.x.dtype
    if not scene.walls:
        return jnp.zeros((0, 3), dtype)
    active = pool.active_of(state)
    walls = contacts.scene_wall_contacts(scene, state.x, state.v, state.omega, state.x_lo,
                                         state.step.astype(dtype) * scene.dt, state.walls, active)
    history = primitives.carry_history(scene.walls, state.history[1], walls.mask)
    walls, force, *_ = forces.law_block(scene.law, walls, params.astype(dtype), history, 0.0,
                                        contacts.active_rows(active))
    on_spheres = jnp.stack([jnp.sum(jnp.where(walls.mask, c, 0.0), axis=0) for c in force], axis=-1)  # (W, 3)
    first = np.cumsum([0] + [w.columns for w in scene.walls])
    return -jnp.stack([jnp.sum(on_spheres[a:b], axis=0) for a, b in zip(first[:-1], first[1:])])


def stress(scene, state: State, params):
    """The mean stress tensor of the spheres in a periodic box, (3, 3), positive in compression.

    sigma_ab = (1/V) [sum_i m_i v'_ia v'_ib + 1/2 sum_i sum_j (x_i - x_j)_a F_ij,b]:
    the kinetic part with the velocities v' relative to the box's mean flow
    (rate (x_g - L_g / 2) along the flow with Lees-Edwards boundaries, none
    without), and the contact part with each pair's force on i from j (the
    law's, at the state as it stands: dt = 0, as `wall_forces`) and the
    branch vector between the centres (Love-Weber; each pair is in both rows,
    hence 1/2): sigma_ab is the flux of b-momentum across planes normal to a,
    the traction n_a sigma_ab. V is the box's volume; forces from walls are
    not in it. In simple shear mu = -sigma_gf / sigma_gg (g the gradient, f
    the flow axis) is the effective friction, and the pressure is the trace /
    3. In a scene with a pool the active spheres only.
    """
    if scene.box is None:
        raise ValueError("stress is the mean over a periodic box's volume; give Scene(box=...).")
    dtype = state.x.dtype
    box = np.asarray(scene.box, float)
    v = state.v
    le = scene.lees_edwards
    if le is not None:
        v = v.at[:, le.flow].add(-le.flow_speed(state.x, box))
    mass = jnp.asarray(scene.mass, dtype)
    active = pool.active_of(state)
    if active is not None:
        mass = jnp.where(active, mass, 0.0)
    kinetic = jnp.einsum("i,ia,ib->ab", mass, v, v)
    pairs, both = _pairs(scene, state)
    block, force, *_ = forces.law_block(scene.law, pairs, params.astype(dtype), state.history[0], 0.0, both)
    radius = jnp.asarray(scene.radius, dtype)
    j = jnp.minimum(state.neighbors.idx, scene.n - 1)
    distance = radius[:, None] + radius[j] - block.overlap  # |x_i - x_j|
    branch = [c * distance for c in block.normal]
    contact = 0.5 * jnp.stack([jnp.stack([jnp.sum(jnp.where(block.mask, a * f, 0.0)) for f in force]) for a in branch])
    return (kinetic + contact) / float(np.prod(box))


def contacts_per_sphere(scene, state: State):
    """Average number of overlapping sphere-sphere pairs per (active) sphere (each pair counted for both)."""
    active = pool.active_of(state)
    count = scene.n if active is None else jnp.maximum(jnp.sum(active), 1)
    return jnp.sum(_pairs(scene, state)[0].mask) / count


def _pairs(scene, state):
    """(the sphere-sphere candidates of `state`'s neighbour list, the candidates between active spheres
    (N, K) bool, or None without a pool)."""
    nb = state.neighbors
    d, offset, image_velocity = forces.pair_geometry(scene, state.x, state.x_lo, nb, state.step)
    radius = jnp.asarray(scene.radius, state.x.dtype)
    mass = jnp.asarray(scene.mass, state.x.dtype)
    species = materials.species_arrays(scene)[0]
    pairs = contacts.pair_contacts(d, state.v, state.omega, radius, nb.idx, offset, scene.contact_arm, mass, species,
                                   image_velocity)
    active = pool.active_of(state)
    if active is None:
        return pairs, None
    # the list may still hold a sphere the last step took out (the next step's list drops it)
    both = active[:, None] & active[jnp.minimum(nb.idx, scene.n - 1)]
    return dataclasses.replace(pairs, mask=pairs.mask & both), both


def heap_angle(x, radius, center=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), sectors=8, bin_width=None,
               band=(0.2, 0.8)):
    """The angle of repose of a heap on a floor, from its surface: (angle, standard error, per sector), degrees.

    The heap stands on the floor through `center` with `up` its normal
    (against gravity). Each sphere's top is h = (x - c) . up + R above the
    floor, at r from the heap's axis. The plane around the axis is cut into
    `sectors` equal sectors and each sector into rings of `bin_width`
    (default: the mean diameter); the surface of a ring is its highest top.
    In each sector a straight line h = a - r tan(theta) is fitted to the
    rings whose surface lies within `band` of the heap's peak height (the
    flank: above the foot's spread layer, below the rounded top), and theta
    is the sector's angle. The angle is the sectors' mean and the standard
    error their spread / sqrt(sectors).

    Args:
      x: (N, 3) centres (numpy or jax; of a float32 state, state.x + state.x_lo),
        radius: (N,) or a number.
    Raises:
      ValueError if a sector has fewer than two rings in the band (a heap too
      small or too flat for the bins: fewer sectors or a narrower bin_width).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"heap_angle: x must be (N, 3) finite centres, N >= 1, got shape {x.shape}.")
    radius = np.broadcast_to(np.asarray(radius, dtype=float), x.shape[:1])
    up = np.asarray(up, dtype=float)
    up = up / np.linalg.norm(up)
    lo, hi = band
    if not (0 <= lo < hi <= 1) or int(sectors) != sectors or sectors < 1:
        raise ValueError(f"heap_angle: band = {band!r} must be 0 <= lo < hi <= 1 and sectors = {sectors!r} a whole "
                         "number >= 1.")
    w = 2.0 * radius.mean() if bin_width is None else float(bin_width)
    if not (np.isfinite(w) and w > 0):
        raise ValueError(f"heap_angle: bin_width = {bin_width!r} must be > 0.")
    d = x - np.asarray(center, dtype=float)
    top = d @ up + radius
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    r = np.hypot(d @ e1, d @ e2)
    sector = np.minimum((np.arctan2(d @ e2, d @ e1) + np.pi) / (2 * np.pi) * sectors, sectors - 1).astype(int)
    ring = (r // w).astype(int)
    peak = top.max()
    angles = []
    for s in range(int(sectors)):
        inside = sector == s
        k = np.unique(ring[inside])
        rings = (k + 0.5) * w
        surface = np.array([top[inside & (ring == j)].max() for j in k])
        flank = (surface >= lo * peak) & (surface <= hi * peak)
        if flank.sum() < 2:
            raise ValueError(f"heap_angle: sector {s} has {int(flank.sum())} rings of width {w:g} whose surface lies "
                             f"within {band} of the peak height {peak:g}; give fewer sectors or a smaller bin_width.")
        slope = np.polyfit(rings[flank], surface[flank], 1)[0]
        angles.append(np.degrees(np.arctan(-slope)))
    angles = np.array(angles)
    error = angles.std(ddof=1) / np.sqrt(len(angles)) if len(angles) > 1 else np.nan
    return float(angles.mean()), float(error), angles
