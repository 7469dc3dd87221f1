"""What a wall primitive provides, and how a wall's motion places it at time t.

A wall is static geometry in the scene's frame (a `Wall` subclass, one file
each), a material (`species`, an index into the scene's species tables) and an
optional `motion` (`jaxrot.walls.motion`). Per sphere it gives the signed
distance from the sphere's centre to the wall's surface and the unit normal
there, pointing from the wall to the centre; `jaxrot.contacts.wall_contacts`
turns that into candidate contacts, and the scene's law gives the forces.

A moving wall is its still geometry carried by a rigid pose: a point p of the
scene frame is at y = c + d(t) + R(t) (p - c) at time t (c the motion's
centre). Spheres are taken into the still frame, the distance found there,
and the normal taken back; the wall's velocity at the contact point
y_c = x - distance n is v_w = d'(t) + Omega(t) x (y_c - c - d(t)).
"""

import abc
import dataclasses
from typing import ClassVar, Optional

import jax.numpy as jnp
import numpy as np

from jaxrot.vector import Vec3, dot, safe_sqrt


def vector3(value, name):
    """A finite (3,) float array, or a ValueError naming `name`."""
    a = np.asarray(value, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {a.shape}.")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} = {a.tolist()} must be finite.")
    return a


def unit3(value, name):
    """vector3 normalised; a zero vector is refused."""
    a = vector3(value, name)
    length = np.linalg.norm(a)
    if length == 0:
        raise ValueError(f"{name} is zero; give a direction.")
    return a / length


def constant(a, like):
    """The static vector a (3,) as a Vec3 of scalars in the dtype of the traced `like` (a float64 numpy
    scalar would promote a float32 computation)."""
    if isinstance(like, (np.ndarray, np.generic)):  # host-side checks stay numpy
        return Vec3(*(like.dtype.type(c) for c in a))
    dtype = jnp.result_type(like)
    return Vec3(*(jnp.asarray(c, dtype) for c in a))


def side(value, name):
    """`inside` of a closed surface: a bool, or a ValueError naming `name`."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} inside = {value!r} must be True (spheres inside) or False (outside).")
    return bool(value)


def radial_gap(radial: Vec3, radius, inside):
    """(normal, distance) of a centre at `radial` from the axis or centre of a round surface of `radius`:
    the normal points to the centre's side (inwards for spheres inside); on the axis (radial = 0) the
    direction is undefined and the normal is 0 (no contact there unless the surface is smaller than R)."""
    rho = safe_sqrt(dot(radial, radial))
    outward = radial * (1.0 / (rho + (rho == 0)))
    return (-outward, radius - rho) if inside else (outward, rho - radius)


def finite_number(value):
    """True for a finite real number (a Python or numpy int or float; not a bool)."""
    return (not isinstance(value, bool) and isinstance(value, (int, float, np.floating, np.integer))
            and bool(np.isfinite(value)))


def positive(value, name):
    if not (finite_number(value) and value > 0):
        raise ValueError(f"{name} = {value!r} must be a finite number > 0.")
    return float(value)


@dataclasses.dataclass(frozen=True, eq=False)
class Wall(abc.ABC):
    """A wall primitive. Subclasses are frozen dataclasses whose fields are static
    (numbers and numpy arrays, validated in `__post_init__`, which ends by
    calling `_check_common`); every wall has two keyword fields:

      species: the wall's material, an index into the scene's species tables
        (`Scene(species=...)`, `jaxrot.materials`); 0 by default.
      motion: None (still), or a `jaxrot.walls.motion.Motion`.

    A subclass sets `kind` (its registry name) and implements `reference`,
    `gap` and `curvature_radius`.
    """

    kind: ClassVar[str] = ""
    species: int = dataclasses.field(default=0, kw_only=True)
    motion: Optional["Motion"] = dataclasses.field(default=None, kw_only=True)  # noqa: F821

    def _check_common(self):
        from jaxrot.walls.motion import Motion

        if isinstance(self.species, (bool, np.bool_)) or not isinstance(self.species, (int, np.integer)) \
                or self.species < 0:
            raise ValueError(f"{type(self).__name__} species = {self.species!r} must be a whole number >= 0 (an "
                             "index into the scene's species tables).")
        object.__setattr__(self, "species", int(self.species))
        if self.motion is not None and not isinstance(self.motion, Motion):
            raise ValueError(f"{type(self).__name__} motion = {self.motion!r}; give None (still) or a "
                             "jaxrot.walls.Rigid, Wiggle or Prescribed.")
        if self.motion is not None and self.motion.center is None:  # turning about the wall's own point
            object.__setattr__(self, "motion", dataclasses.replace(self.motion, center=self.reference))

    @property
    @abc.abstractmethod
    def reference(self) -> np.ndarray:
        """(3,) a point of the wall's still frame; `gap` gets positions relative to it."""

    @abc.abstractmethod
    def gap(self, r: Vec3):
        """(normal, distance) of sphere centres at r = x - reference in the still frame.

        Args:
          r: Vec3 of (N,) arrays.
        Returns:
          normal: Vec3 of (N,) (or scalar) arrays, the unit normal of the surface
            at the point nearest the centre, pointing towards the centre (the
            side the spheres live on).
          distance: (N,), the signed distance of the centre from the surface,
            positive on the spheres' side; the overlap is R_i - distance.
        """

    # contact columns per sphere: one for a primitive that touches a sphere at one point at most
    columns: ClassVar[int] = 1
    # consecutive columns are neighbouring pieces of one surface (a `Revolution`'s bands): a contact moving
    # from one to the next keeps the law's history (`jaxrot.walls.carry_history`)
    adjacent_columns: ClassVar[bool] = False
    # a column's piece of surface depends on where the sphere is (a mesh's candidate triangles): the history
    # follows the column's key (`column_keys`, `jaxrot.walls.remap_history`)
    moving_columns: ClassVar[bool] = False

    def columns_gap(self, r: Vec3):
        """([normal], [distance], [1 / r_w]) per contact column (one here): `gap`, and the inverse of the
        signed curvature radius the contact's effective radius takes (0 for a flat wall). A primitive that
        can touch a sphere at several places (`Revolution`) gives a column each."""
        normal, distance = self.gap(r)
        r_w = self.curvature_radius
        return [normal], [distance], [0.0 if r_w is None else 1.0 / r_w]

    def columns_block(self, r: Vec3):
        """`columns_gap` as arrays: (normal Vec3 of (N, c), distance (N, c), 1 / r_w (N, c)) of traced r."""
        normals, distances, inverses = self.columns_gap(r)
        dtype = jnp.result_type(r.x)
        full = lambda c: jnp.broadcast_to(jnp.asarray(c, dtype), jnp.shape(r.x))  # noqa: E731
        stack = lambda cs: jnp.stack([full(c) for c in cs], axis=1)  # noqa: E731
        return Vec3(*(stack([nk[i] for nk in normals]) for i in range(3))), stack(distances), stack(inverses)

    def nearest_column(self, r: Vec3):
        """(normal, distance) of the nearest of `columns_gap`'s columns: `gap` for a primitive with several
        (numpy for host-side checks, or traced)."""
        xp = np if isinstance(r.x, (np.ndarray, np.generic)) else jnp
        normals, distances, _ = self.columns_gap(r)
        stack = lambda cs: xp.stack([xp.broadcast_to(c, xp.shape(r.x)) for c in cs], axis=-1)  # noqa: E731
        k = xp.argmin(stack(distances), axis=-1)[..., None]
        pick = lambda cs: xp.take_along_axis(stack(cs), k, axis=-1)[..., 0]  # noqa: E731
        return Vec3(*(pick([n[i] for n in normals]) for i in range(3))), pick(distances)

    def for_spheres(self, largest_radius: float) -> "Wall":
        """The wall a scene with spheres up to `largest_radius` uses (a mesh sizes its candidate grid by it);
        itself for most primitives. Raises a ValueError where the wall cannot serve such spheres."""
        return self

    @property
    def curvature_radius(self) -> Optional[float]:
        """The wall's radius for the effective radius R_i r_w / (R_i + r_w) of a
        curvature-dependent law (Hertz): None for a flat wall (R_eff = R_i),
        negative for a concave one (spheres inside)."""
        return None

    @abc.abstractmethod
    def surface_mesh(self, center, half):
        """(points (P, 3), quads (Q, 4) int) of the still wall's surface for a picture (VTK): near `center`
        (3,), covering at least `half` on each side of it for an unbounded wall."""

    def distance(self, x):
        """Signed distances (N,) of points x (N, 3) from the still wall (host side, numpy; the nearest
        column's)."""
        r = np.asarray(x, dtype=float) - self.reference
        return np.asarray(self.gap(Vec3.of(r))[1], dtype=float)

    def describe(self) -> str:
        """A text that changes with every number of the geometry, the material and the motion."""
        fields = [f"{f.name}={_text(getattr(self, f.name))}" for f in dataclasses.fields(self)]
        return f"{self.kind}({', '.join(fields)})"


def _frame(axis):
    """Two unit vectors that make a right-handed frame with the unit `axis`."""
    t1 = np.cross(axis, np.eye(3)[int(np.argmin(np.abs(axis)))])
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(axis, t1)


def ring_mesh(point, axis, radius, z, around=48):
    """(points, quads) of a surface of revolution about the line point + s axis, radii `radius` (M,) at the
    axial positions `z` (M,), `around` segments round."""
    t1, t2 = _frame(axis)
    angles = np.linspace(0, 2 * np.pi, around, endpoint=False)
    points = np.array([point + zi * axis + ri * (np.cos(a) * t1 + np.sin(a) * t2)
                       for zi, ri in zip(z, radius) for a in angles])
    quads = [[i * around + k, i * around + (k + 1) % around, (i + 1) * around + (k + 1) % around,
              (i + 1) * around + k] for i in range(len(z) - 1) for k in range(around)]
    return points, np.asarray(quads, int).reshape(-1, 4)


def _text(value):
    if isinstance(value, np.ndarray):
        return repr(value.tolist())
    if hasattr(value, "describe"):
        return value.describe()
    return repr(value)
