"""Contact generation: neighbour pairs and walls -> a fixed-size set of candidate contacts.

Only geometry and kinematics live here (who may touch whom, the normal, the
overlap, the relative velocities); what force results is the job of
`jaxrot.laws`. Candidates come in two blocks of fixed shape:

- pairs, (N, K): row i lists the K neighbour slots of sphere i from the jax-md
  dense neighbour list. Every pair appears in both rows, so each sphere sums
  the force on itself and no scatter-add is needed.
- walls, (N, W): sphere i against each of the W walls (`jaxrot.walls`).

Vectors are `jaxrot.vector.Vec3`s of (N, K) or (N, W) component arrays.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import materials
from jaxrot import walls as primitives
from jaxrot.vector import Vec3, cross, dot, safe_sqrt


def minimum_image(d, box, axis=-1, slide=None):
    """The periodic image of displacements d nearest to zero; box None is free space.

    Written with round() so that the image of -d is exactly minus the image of
    d, which keeps pair forces antisymmetric to the last bit. With `slide` (a
    `jaxrot.lees_edwards.Slide`) the images across the gradient faces are the
    slid ones.
    """
    if box is None:
        return d
    if slide is not None:
        from jaxrot import lees_edwards

        parts, _ = lees_edwards.unslide([jnp.take(d, k, axis=axis) for k in range(3)], box, slide)
        d = jnp.stack(parts, axis=axis)
    shape = [1] * d.ndim
    shape[axis] = 3
    side = jnp.asarray(box, d.dtype).reshape(shape)
    return d - side * jnp.round(d / side)


def displacement_fn(box):
    """x_i, x_j -> x_ij on (..., 3) arrays, in the form jax-md's neighbour list takes."""
    box = None if box is None else np.asarray(box)
    return lambda x_i, x_j, **unused: minimum_image(x_i - x_j, box)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Contacts:
    """Candidate contacts of sphere i with partner j (a sphere or a wall).

    Attributes (shape S is (N, K) for pairs, (N, W) for walls; Vec3 components
    have shape S or broadcast to it):
      normal: Vec3, unit vector x_hat_ij pointing from j to i.
      overlap: S, sigma - |x_ij| (R_i - distance for a wall); > 0 in contact.
      v_ij: Vec3, relative velocity v_i - v_j of the centres.
      spin: Vec3, R_i omega_i + R_j omega_j, the lecture's rotational term.
      arm: S, lever arm from the centre of i to where F_t acts (R_i, the lecture's).
      size: S, the smaller radius of the pair, the scale for overlap checks.
      mask: S, bool, True where the candidate is a real contact (overlap > 0).
      radius_eff: S, R_i R_j / (R_i + R_j) (R_i for a wall), for laws that need it (Hertz).
      mass_eff: S, m_i m_j / (m_i + m_j) (m_i for a wall), or None where the
        masses were not given; for laws whose damping scales with it (LAMMPS').
      omega_ij: Vec3, omega_i - omega_j (omega_i for a wall), the relative
        spin that rolling and twisting resistances act against.
      radius_i: S, R_i, for laws that put their own lever arm on F_t (LAMMPS' R_i - delta/2).
      species_i, species_j: S int, the species of i and of its partner (a
        wall's own), or None in a scene without species (`jaxrot.materials`).
      wall: static bool, True for a block of sphere-wall candidates.
    """

    normal: jax.Array
    overlap: jax.Array
    v_ij: jax.Array
    spin: jax.Array
    arm: jax.Array
    size: jax.Array
    mask: jax.Array
    radius_eff: jax.Array = None
    mass_eff: jax.Array = None
    omega_ij: jax.Array = None
    radius_i: jax.Array = None
    species_i: jax.Array = None
    species_j: jax.Array = None
    wall: bool = dataclasses.field(default=False, metadata=dict(static=True))

    def surface_velocity(self):
        """v_ij - x_hat (x_hat . v_ij) + x_hat x (R_i omega_i + R_j omega_j), a Vec3."""
        n = self.normal
        return self.v_ij - n * dot(n, self.v_ij) + cross(n, self.spin)

    def normal_velocity(self):
        """x_hat . v_ij, negative while approaching, S."""
        return dot(self.normal, self.v_ij)


def _unit(d: Vec3):
    """d / |d| and |d|, with 0 for d / |d| where d = 0 (coincident centres)."""
    r = safe_sqrt(dot(d, d))
    inv = jnp.where(r > 0, 1.0 / jnp.where(r > 0, r, 1.0), 0.0)
    return d * inv, r


ARM_CHOICES = ("radius", "contact_point")


def displacements(x, x_lo, reference, box, slide=None):
    """d (N, 3): how far each sphere has moved since the neighbour list was built at `reference`.

    With the list's pair offsets (`jaxrot.neighbors.NeighborList.offset`), the
    separation of a listed pair is offset + d_i - d_j: x + x_lo (the position,
    `State.x_lo` in float32, None in float64) less the rebuild's position,
    minimum image in a periodic box (with `slide`, Lees-Edwards boundaries at
    this instant: a sphere that crossed a gradient face counts the slid image
    it moved into). |d| stays below about skin/2, so float32 holds it to ~1e-9
    wherever the spheres are; x_lo carries no derivative.
    """
    d = minimum_image(x - reference, box, slide=slide)
    return d if x_lo is None else d + jax.lax.stop_gradient(x_lo)


def pair_contacts(d, v, omega, radius, idx, offset, arm="radius", mass=None, species=None,
                  image_velocity=None) -> Contacts:
    """Sphere-sphere candidates from a dense neighbour index (N, K); N marks an empty slot.

    Args:
      d: (N, 3) the spheres' displacements since the list was built (`displacements`).
      v, omega: (N, 3).
      radius: (N,).
      idx: (N, K) int neighbour indices.
      offset: (3, N, K) the pairs' separations x_i - x_j when the list was
        built (`jaxrot.neighbors.NeighborList.offset`, minimum image); the
        separation now is x_ij = offset + d_i - d_j. For an ad-hoc index,
        `pair_offsets_now(x, idx, box)` gives (zero displacements, offsets).
      arm: "radius" takes R_i and R_j as the arms of the rotational term and the
        torque (the lecture); "contact_point" takes R_i - overlap/2 and
        R_j - overlap/2, the distances to a contact point between the centres,
        whose arms add up to |x_ij| so that total angular momentum is conserved.
      mass: (N,) or None: the masses, for `Contacts.mass_eff`.
      species: (N,) int or None: the spheres' species, for `Contacts.species_i`, `species_j`.
      image_velocity: (3, N, K) or None: the velocity of each partner's periodic image relative to the
        partner (Lees-Edwards boundaries, `jaxrot.lees_edwards.pair_images`), added to its velocity.
    """
    n = d.shape[0]
    valid = idx < n
    j = jnp.where(valid, idx, 0)
    # One (N, K) gather per component; everything after is fused (N, K) arithmetic.
    own = lambda c: c[:, None]
    partner = lambda c: c[j]
    ds, vs, ws = Vec3.of(d), Vec3.of(v), Vec3.of(omega)
    x_ij = Vec3(*offset) + ds.map(own) - ds.map(partner)
    normal, r = _unit(x_ij)
    r_i = radius[:, None]
    r_j = radius[j]
    radius_i = jnp.broadcast_to(r_i, r.shape)
    overlap = r_i + r_j - r
    size = jnp.minimum(r_i, r_j)
    radius_eff = r_i * r_j / (r_i + r_j)
    mass_eff = None if mass is None else mass[:, None] * mass[j] / (mass[:, None] + mass[j])
    if arm == "contact_point":
        r_i, r_j = r_i - 0.5 * overlap, r_j - 0.5 * overlap
    v_ij = vs.map(own) - vs.map(partner)
    if image_velocity is not None:
        v_ij = v_ij - Vec3(*image_velocity)
    return Contacts(
        normal=normal,
        overlap=overlap,
        v_ij=v_ij,
        spin=ws.map(own) * r_i + ws.map(partner) * r_j,
        arm=jnp.broadcast_to(r_i, overlap.shape),
        size=size,
        mask=valid & (overlap > 0),
        radius_eff=radius_eff,
        mass_eff=mass_eff,
        omega_ij=ws.map(own) - ws.map(partner),
        radius_i=radius_i,
        species_i=None if species is None else jnp.broadcast_to(species[:, None], r.shape),
        species_j=None if species is None else species[j],
    )


def pair_offsets_now(x, idx, box=None):
    """(zero displacements (N, 3), offsets (3, N, K)) of positions x for any dense index idx (N, K):
    the arguments of `pair_contacts` for a list built at x (between Lees-Edwards images:
    `jaxrot.lees_edwards.pair_terms_now`)."""
    n = x.shape[0]
    j = jnp.where(idx < n, idx, jnp.arange(n, dtype=idx.dtype)[:, None])
    offset = jnp.stack([minimum_image(x[:, None] - x[j], box)[..., k] for k in range(3)])
    return jnp.zeros_like(x), offset


def wall_contacts(walls, x, v, omega, radius, arm="radius", x_lo=None, mass=None, species=None, wall_species=None,
                  t=0.0, wall_args=None) -> Contacts:
    """Sphere-wall candidates, (N, W); a wall is infinitely heavy, and moves only as its motion prescribes.

    Args:
      walls: the scene's walls (`jaxrot.walls` primitives, static).
      x, v, omega: (N, 3).
      radius: (N,).
      arm: "radius" (R_i) or "contact_point" (R_i - overlap, the distance to the wall).
      x_lo: (N, 3) or None, the low part of the positions (`State.x_lo`).
      mass: (N,) or None: the masses, for `Contacts.mass_eff`.
      species, wall_species: (N,) and (W,) int, or None: the species of the spheres and the walls.
      t, wall_args: the time and the walls' motion parameters (`State.walls`; None: the walls' own),
        for moving walls: the relative velocity is v_i less the wall's velocity at the contact
        point, the relative spin omega_i less the wall's angular velocity.
    """
    normal, distance, inverse_radius, v_wall, omega_wall = primitives.surfaces(walls, x, x_lo, t, wall_args)  # (N, W)
    size = jnp.broadcast_to(radius[:, None], distance.shape)
    overlap = size - distance
    lever = distance if arm == "contact_point" else size
    column = lambda c: c[:, None]  # noqa: E731
    v_ij, omega_ij = Vec3.of(v).map(column), Vec3.of(omega).map(column)
    if v_wall is not None:
        v_ij, omega_ij = v_ij - v_wall, omega_ij - omega_wall
    # R_i r_w / (R_i + r_w) against a curved wall, R_i against a flat one (1 / r_w = 0)
    radius_eff = size / (1.0 + size * inverse_radius)
    return Contacts(
        normal=normal,
        overlap=overlap,
        v_ij=v_ij,
        spin=Vec3.of(omega).map(column) * lever,
        arm=lever,
        size=size,
        mask=overlap > 0,
        radius_eff=radius_eff,
        mass_eff=None if mass is None else jnp.broadcast_to(mass[:, None], distance.shape),
        omega_ij=omega_ij,
        radius_i=size,
        species_i=None if species is None else jnp.broadcast_to(species[:, None], distance.shape),
        species_j=None if species is None else jnp.broadcast_to(wall_species[None, :], distance.shape),
        wall=True,
    )


def scene_wall_contacts(scene, x, v, omega, x_lo=None, t=0.0, wall_args=None, active=None) -> Contacts:
    """`wall_contacts` of a scene's walls, with its radii, masses, species and contact arm; with `active`
    (N,) bool (a scene's pool), the inactive spheres touch nothing."""
    dtype = x.dtype
    block = wall_contacts(
        scene.walls, x, v, omega, jnp.asarray(scene.radius, dtype), scene.contact_arm, x_lo,
        jnp.asarray(scene.mass, dtype), *materials.species_arrays(scene), t=t, wall_args=wall_args,
    )
    return block if active is None else dataclasses.replace(block, mask=block.mask & active_rows(active))


def active_rows(active):
    """(N, 1) bool: the rows of a pool's active spheres (`active` (N,)), which alone may touch a wall; None
    without a pool."""
    return None if active is None else active[:, None]


def remap_pair_history(history, old_idx, new_idx):
    """Carry per-pair contact state across a change of neighbour slots.

    After a rebuild (or a reallocation to a new capacity) the partner of
    sphere i in slot k changes; a history-carrying law needs each value to
    follow its partner. Values of partners that are new to the list start at
    zero, values of partners that left are dropped.

    Args:
      history: pytree of arrays (N, K_old, ...).
      old_idx: (N, K_old) neighbour indices the history was laid out for.
      new_idx: (N, K_new) neighbour indices to lay it out for.
    Returns:
      The pytree with arrays (N, K_new, ...).
    """
    n = old_idx.shape[0]
    if old_idx.shape[1] == 0:  # no slots before: every partner is new
        return jax.tree_util.tree_map(lambda h: jnp.zeros(new_idx.shape + h.shape[2:], h.dtype), history)
    same = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)  # (N, K_new, K_old)
    found = jnp.any(same, axis=-1)
    source = jnp.argmax(same, axis=-1)

    def remap(h):
        moved = jnp.take_along_axis(h, source.reshape(source.shape + (1,) * (h.ndim - 2)), axis=1)
        return jnp.where(found.reshape(found.shape + (1,) * (h.ndim - 2)), moved, 0)

    return jax.tree_util.tree_map(remap, history)
