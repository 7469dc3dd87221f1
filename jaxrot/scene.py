"""Static scene description and host-side validation.

A `Scene` fixes everything that decides shapes and code paths: the number of
spheres and their radii and masses, the periodic box or free space, the walls,
gravity, dt, and which physics is switched on. It is validated once, on the
host, with messages that say what to change; nothing in it is traced.
"""

import math
import warnings
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import compiled, contacts, laws
from jaxrot.laws.base import is_concrete
from jaxrot.state import State
from jaxrot.walls import Plane, Wall
from jaxrot.walls.base import vector3

# dt may be at most this fraction of the shortest contact duration (refused by check_params);
# finer choices for a target accuracy are documented in the README.
MAX_DT_FRACTION = 0.1

ORIENTATION_CHOICES = ("lecture", "exponential", None)
DAMPING_VELOCITY_CHOICES = ("half_step", "predicted")
PAIR_KERNEL_CHOICES = ("auto", "jax", "cpu")


def _species(species, n, walls):
    """(species (N,) int32 read-only or None, the number of species S) of the scene's spheres and walls."""
    if species is None:
        if any(w.species for w in walls):
            raise ValueError("a wall has species > 0 but the spheres have none; give Scene(species=...), one index per "
                             "sphere, and the law's parameters as (S, S) tables (jaxrot.materials).")
        return None, 1
    a = np.asarray(species)
    if a.shape != (n,) or a.dtype.kind not in "iu" or np.any(a < 0):
        raise ValueError(f"species must be {n} whole numbers >= 0, one per sphere (the indices of their materials); "
                         f"got shape {a.shape}, dtype {a.dtype}.")
    a = a.astype(np.int32)
    a.setflags(write=False)
    return a, int(max([a.max(initial=0)] + [w.species for w in walls])) + 1


def _pool_parts(inserters, outlets):
    """(inserters, outlets) as tuples, each a list of `jaxrot.pool.Inserter` / `Outlet` objects."""
    from jaxrot.pool import Inserter, Outlet

    for name, items, cls in (("inserters", inserters, Inserter), ("outlets", outlets, Outlet)):
        if not isinstance(items, (list, tuple)):
            raise ValueError(f"{name} = {items!r} must be a list of jaxrot.pool.{cls.__name__} objects "
                             f"([] for none).")
        for k, item in enumerate(items):
            if not isinstance(item, cls):
                raise ValueError(f"{name}[{k}] is of type {type(item).__name__}; give jaxrot.pool.{cls.__name__} "
                                 "objects.")
    return tuple(inserters), tuple(outlets)


def _check_distinct(walls):
    """Refuse two walls that are the same (the same still plane, or equal in every number): each would push, so
    its force would count twice."""
    still = lambda w: isinstance(w, Plane) and w.motion is None  # noqa: E731
    for j, b in enumerate(walls):
        for i, a in enumerate(walls[:j]):
            if a.describe() == b.describe():
                raise ValueError(f"walls[{i}] and walls[{j}] are the same wall ({a.describe()}): a sphere touching "
                                 "it would feel its force twice. Remove one of them.")
            if not (still(a) and still(b)):
                continue
            offset_a, offset_b = a.point @ a.normal, b.point @ b.normal
            scale = max(1.0, abs(offset_a), abs(offset_b))
            if np.allclose(a.normal, b.normal, rtol=0, atol=1e-12) and abs(offset_a - offset_b) <= 1e-12 * scale:
                raise ValueError(
                    f"walls[{i}] and walls[{j}] are the same plane (normal {a.normal.tolist()}, through "
                    f"{a.point.tolist()}): a sphere touching it would feel its force twice. Remove one of them "
                    "(a box from box_walls already has its floor)."
                )


def box_walls(lower, upper):
    """The six inward-facing planes of the closed box lower <= x <= upper."""
    lower = vector3(lower, "box_walls lower")
    upper = vector3(upper, "box_walls upper")
    walls = []
    for axis in range(3):
        e = np.eye(3)[axis]
        walls += [Plane(lower, e), Plane(upper, -e)]
    return tuple(walls)


def _positive_per_sphere(value, name, n=None):
    a = np.asarray(value, dtype=float)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = f"({n},)" if n is not None else "(N,)"
        raise ValueError(f"{name} must have shape {want}, one value per sphere; got shape {a.shape}.")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty; a scene needs at least one sphere.")
    bad = np.flatnonzero(~(np.isfinite(a) & (a > 0)))
    if bad.size:
        i = bad[0]
        raise ValueError(
            f"{name}[{i}] = {a[i]} must be finite and > 0 ({bad.size} bad value(s); first at index {i})."
        )
    a = a.copy()
    a.setflags(write=False)
    return a


class Scene:
    """Static description of a simulation of N spheres.

    Args:
      radius: (N,) sphere radii R_i > 0.
      mass: (N,) masses m_i > 0.
      box: three edge lengths of a periodic box with its corner at the origin,
        or None for free space. Positions are wrapped into [0, box).
      walls: sequence of walls (`jaxrot.walls`: `Plane`, `Cylinder`,
        `SphereWall`, `Revolution`, `TriangleMesh`, each still or moving
        with a `motion`).
      gravity: (3,) acceleration, or None.
      dt: time step (required).
      inertia: (N,) moments of inertia; default 2/5 m R^2 (solid spheres).
      clamp_normal: if True the normal force is max(F_n, 0), so a separating,
        damped contact never attracts; default False is the lecture's formula.
      friction: if False the tangential force (and so every torque) is skipped.
      orientation: "exponential" (default: exact for the constant omega of a
        step), "lecture" (Euler step of dq/dt = 1/2 (0, omega) q, then
        renormalise; second-order angle error), or None to leave q untouched
        (a scene that never reads orientations). Both cost the same.
      damping_velocity: which velocity the dashpot and the friction see at the
        force evaluation of step n+1: "predicted" (default) uses the explicit
        estimate v(t + dt/2) + dt/2 F(t)/m (likewise for omega); "half_step"
        uses v(t + dt/2) and omega(t + dt/2), as LAMMPS' velocity Verlet does.
        Over arbitrary dt and contact start times both give a damped
        collision's restitution to first order in dt, "predicted" with about
        half the worst error (6% against 14% at dt = t_c/50, zeta = 0.6;
        benchmarks/results/restitution_table.md); at a whole number of steps
        per contact "predicted" is second order. "predicted" halves the
        stability margin of the explicit damping (`jaxrot.stability`).
      skin: neighbour-list skin; the list holds pairs closer than
        2 max(R) + skin and is rebuilt when a sphere has moved skin/2.
        Default: half the largest radius.
      capacity: neighbour slots per sphere. Default None: the most neighbours
        any configuration can have while every overlap stays within
        `max_overlap` (`jaxrot.neighbors.capacity_bound`), so that no list
        overflows, in `run` or in a plain `lax.scan` of `step`; the empty
        slots cost (almost) nothing. A smaller number saves memory and can
        overflow: `run` then grows the list, a pure scan stops and flags it
        in `state.error` (`jaxrot.errors.check`).
      capacity_multiplier: instead of the bound, the neighbours counted at
        `init` times this factor (jax-md's way): smaller, and can overflow as
        `capacity` can.
      max_overlap: the largest overlap, as a fraction of the smaller radius of
        the pair, that the scene is sized for (the neighbour capacity) and
        that counts as normal; beyond it the step flags the overlap
        (`jaxrot.errors`).
      law: a contact law (a `jaxrot.laws.ContactLaw`, e.g. one of
        `jaxrot.laws.REGISTRY`) to use instead of the lecture's
        `SpringDashpotHaffWerner(clamp_normal, friction)`; `params` are then
        the law's `Params`.
      contact_arm: "radius", the lecture's arms R_i, R_j in the surface velocity
        and the torques; or "contact_point", the distances from the centres to
        the contact point (R_i - overlap/2 for a pair, the distance to the plane
        for a wall), which conserve total angular momentum (orbital plus spin)
        to roundoff in sphere-sphere contacts.
      species: None (one material), or an int array (N,) of each sphere's
        species 0..S-1: the law's parameters may then be (S, S) tables, entry
        [a, b] for a contact of species a and b (walls have their own
        species, `Plane(species=...)`); `jaxrot.materials` builds tables from
        per-species parameters with the law's mixing rule.
      pair_kernel: who computes the sphere-sphere forces (and, for LAMMPS'
        granular laws, the law on the walls' contacts): "auto" (default)
        takes "cpu" where it computes the scene (the lecture's law, pair
        granular without jkr or smoothing and gran/*/history, with species
        tables; the lecture's law with one material; no Lees-Edwards
        boundaries, JAX on the CPU) and can be built, else "jax"
        (with a warning if only the build failed); the choice is
        `scene.pair_kernel`. "jax": pure JAX, every backend, any law. "cpu": a
        compiled C++ loop called through XLA's FFI (`jaxrot.compiled`,
        `jaxrot.compiled_granular`): the same forces and histories to
        roundoff, several times faster on the CPU; derivatives (grad, jacfwd)
        are those of the "jax" path (for the lecture's law reverse mode runs a
        compiled reverse loop too); under `vmap` one call takes every member. With "cpu" the neighbour list is rebuilt and updated by
        compiled code too. It is built on first use (seconds, cached on disk)
        and needs a C++ compiler.
      inserters: `jaxrot.pool.Inserter`s that bring waiting spheres of the
        pool in (the N spheres are the pool; `Scene.init(..., active=...)`
        says which take part at the start).
      outlets: `jaxrot.pool.Outlet`s that take the spheres entering them out.
      lees_edwards: a `jaxrot.LeesEdwards(rate, flow, gradient)`: the periodic
        box's images across the gradient faces slide along the flow at
        rate x L_gradient (Lees-Edwards boundaries), so that a bed without
        walls shears steadily at `rate` (`jaxrot.lees_edwards`). Needs a box;
        the "jax" pair kernel.
    """

    def __init__(
        self,
        radius,
        mass,
        box=None,
        walls: Sequence[Wall] = (),
        gravity=None,
        dt: Optional[float] = None,
        *,
        inertia=None,
        clamp_normal: bool = False,
        friction: bool = True,
        orientation: Optional[str] = "exponential",
        damping_velocity: str = "predicted",
        skin: Optional[float] = None,
        capacity: Optional[int] = None,
        capacity_multiplier: Optional[float] = None,
        max_overlap: float = 0.3,
        contact_arm: str = "radius",
        law=None,
        pair_kernel: str = "auto",
        species=None,
        inserters=(),
        outlets=(),
        lees_edwards=None,
    ):
        self.radius = _positive_per_sphere(radius, "radius")
        self.n = n = self.radius.shape[0]
        self.mass = _positive_per_sphere(mass, "mass", n)
        if inertia is None:
            inertia = 0.4 * self.mass * self.radius**2
        self.inertia = _positive_per_sphere(inertia, "inertia", n)

        if dt is None:
            raise ValueError("dt is required: Scene(..., dt=...); a fiftieth of the contact duration is a good start.")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt} must be finite and > 0.")
        self.dt = float(dt)

        if skin is None:
            skin = 0.5 * float(self.radius.max())
        if not (np.isfinite(skin) and skin > 0):
            raise ValueError(f"skin = {skin} must be finite and > 0.")
        self.skin = float(skin)
        if law is None:
            law = laws.SpringDashpotHaffWerner(clamp_normal=bool(clamp_normal), friction=bool(friction))
        elif clamp_normal or not friction:
            raise ValueError(
                f"clamp_normal and friction switch the lecture's default law; with law = {law!r} give the law's "
                "own switches (e.g. SpringDashpotHaffWerner(friction=False))."
            )
        self.law = laws.check_law(law)
        # contacts up to touching (2 max radius); a law whose contacts hold on past touching (a JKR neck,
        # `ContactLaw.beyond_contact`) up to half the skin beyond it (`check_params` holds its reach to that)
        self.cutoff = 2.0 * float(self.radius.max()) + (0.5 * self.skin if self.law.beyond_contact else 0.0)

        if box is not None:
            box = np.asarray(box, dtype=float)
            if box.shape == ():
                box = np.full(3, float(box))
            if box.shape != (3,) or not np.all(np.isfinite(box) & (box > 0)):
                raise ValueError(f"box = {box.tolist()} must be three finite edge lengths > 0, or None for free space.")
            reach = self.cutoff + self.skin
            if np.any(box <= 2 * reach):
                raise ValueError(
                    f"box = {box.tolist()} is too small for the minimum-image convention: every edge must exceed "
                    f"2 (2 max(radius) + skin) = {2 * reach:g}; enlarge the box or reduce the skin."
                )
            box.setflags(write=False)
        self.box = box

        self.inserters, self.outlets = _pool_parts(inserters, outlets)
        walls = list(walls)
        # a mesh serves distances up to the largest radius, or to what an inserter's site check reads
        r_max = float(self.radius.max())
        serve = max([r_max] + [i.clearance(r_max, self.skin) for i in self.inserters])
        for k, w in enumerate(walls):
            if not isinstance(w, Wall):
                raise ValueError(f"walls[{k}] is a {type(w).__name__}; give jaxrot.Plane, Cylinder, SphereWall, "
                                 "Revolution or TriangleMesh objects (jaxrot.walls).")
            if self.law.beyond_contact and (w.adjacent_columns or w.moving_columns):
                raise ValueError(
                    f"walls[{k}] is a {type(w).__name__}, whose contacts move between columns (a Revolution's "
                    f"bands, a mesh's facets); a contact of {self.law!r} holds on past touching (a JKR neck) and "
                    "is not carried across them. Use Plane, Cylinder or SphereWall walls with this law.")
            try:  # sized for these spheres (a mesh's candidate grid)
                walls[k] = w.for_spheres(serve)
            except ValueError as e:
                raise ValueError(f"walls[{k}]: {e}") from None
        walls = tuple(walls)
        _check_distinct(walls)
        for k, w in enumerate(walls):
            if getattr(w, "inside", False) and w.radius <= self.radius.max():
                raise ValueError(f"walls[{k}] ({w.describe()}) is too small for the spheres inside it (radius up "
                                 f"to {self.radius.max():g}); make it larger.")
        self.walls = walls
        self.species, self.n_species = _species(species, n, walls)
        self.gravity = None if gravity is None else vector3(gravity, "gravity")

        if orientation not in ORIENTATION_CHOICES:
            raise ValueError(f"orientation = {orientation!r}; choose one of {ORIENTATION_CHOICES}.")
        if damping_velocity not in DAMPING_VELOCITY_CHOICES:
            raise ValueError(f"damping_velocity = {damping_velocity!r}; choose one of {DAMPING_VELOCITY_CHOICES}.")
        if capacity is not None and (
            isinstance(capacity, (bool, np.bool_)) or not isinstance(capacity, (int, np.integer)) or capacity < 1
        ):
            raise ValueError(f"capacity = {capacity!r} must be a whole number of neighbour slots >= 1, or None.")
        if capacity_multiplier is not None and not (
            isinstance(capacity_multiplier, (int, float, np.floating)) and capacity_multiplier >= 1
        ):
            raise ValueError(f"capacity_multiplier = {capacity_multiplier!r} must be a number >= 1, or None.")
        if capacity is not None and capacity_multiplier is not None:
            raise ValueError("give capacity or capacity_multiplier, not both.")
        if isinstance(max_overlap, bool) or not (isinstance(max_overlap, (int, float, np.floating)) and 0 < max_overlap < 2):
            raise ValueError(
                f"max_overlap = {max_overlap!r} must be a number in (0, 2): the largest overlap as a fraction of the "
                "smaller radius (at 2 a sphere's centre could reach the other's far side; the default is 0.3)."
            )
        if contact_arm not in contacts.ARM_CHOICES:
            raise ValueError(f"contact_arm = {contact_arm!r}; choose one of {contacts.ARM_CHOICES}.")
        self.contact_arm = contact_arm
        self.orientation = orientation
        self.damping_velocity = damping_velocity
        self.capacity = None if capacity is None else int(capacity)
        self.capacity_multiplier = None if capacity_multiplier is None else float(capacity_multiplier)
        self.max_overlap = float(max_overlap)
        if pair_kernel not in PAIR_KERNEL_CHOICES:
            raise ValueError(f"pair_kernel = {pair_kernel!r}; choose one of {PAIR_KERNEL_CHOICES}.")
        self.lees_edwards = self._checked_lees_edwards(lees_edwards)
        self.pair_kernel = self._chosen_pair_kernel(pair_kernel)
        self.insertion_sites = self._insertion_sites()

    def _chosen_pair_kernel(self, choice):
        """"jax" or "cpu" for Scene(pair_kernel=choice): "auto" takes the compiled
        kernel where it computes this scene and can be built here, else pure JAX."""
        if choice == "jax":
            return "jax"
        why_not = compiled.unsupported(self.law, self.species, self.lees_edwards)
        if choice == "cpu":
            if why_not is not None:
                raise ValueError(f"{why_not}; use pair_kernel='jax' (or 'auto', which chooses).")
            compiled.check_available()
            return "cpu"
        if why_not is not None:
            return "jax"
        try:
            compiled.check_available()
        except compiled.KernelBuildError as error:
            warnings.warn(f"pair_kernel='auto' uses the pure-JAX pair forces, slower on the CPU, because the "
                          f"compiled kernel is not available: {error} (pair_kernel='jax' silences this).",
                          RuntimeWarning, stacklevel=3)
            return "jax"
        return "cpu"

    def _checked_lees_edwards(self, le):
        from jaxrot.lees_edwards import LeesEdwards

        if le is None:
            return None
        if not isinstance(le, LeesEdwards):
            raise ValueError(f"lees_edwards = {le!r}; give jaxrot.LeesEdwards(rate, flow, gradient), or None.")
        if self.box is None:
            raise ValueError("Lees-Edwards boundaries slide the images of a periodic box: give Scene(box=...).")
        if self.inserters:
            raise ValueError("inserters are not supported with Lees-Edwards boundaries (their site checks use "
                             "the still images); fill the box at the start, or use a box without them.")
        return le

    def _insertion_sites(self):
        """Each inserter's sites clear of the still walls, (S, 3) read-only; refusals that say what to move."""
        r_max = float(self.radius.max())
        sites = []
        for k, inserter in enumerate(self.inserters):
            try:
                s = inserter.sites(r_max, self.skin)
            except ValueError as e:
                raise ValueError(f"inserters[{k}]: {e}") from None
            edges = inserter.region.upper - inserter.region.lower
            if self.box is not None and np.any(edges > self.box):
                raise ValueError(f"inserters[{k}]: {inserter.region.describe()} is longer than the periodic box "
                                 f"{self.box.tolist()} on some axis: its sites would wrap onto each other; make it "
                                 "fit in the box.")
            for o, outlet in enumerate(self.outlets):
                if np.any(np.asarray(outlet.region.contains(s))):
                    raise ValueError(f"inserters[{k}]: some of its sites lie in outlets[{o}] "
                                     f"({outlet.region.describe()}): what it inserts would leave at once; move "
                                     "one of the regions.")
            clearance = inserter.clearance(r_max, self.skin)
            for wall in self.walls:
                if wall.motion is None:
                    s = s[wall.distance(s) >= clearance]
            if not len(s):
                raise ValueError(f"inserters[{k}]: no insertion site of {inserter.region.describe()} is a sphere's "
                                 f"radius ({r_max:g}) plus its offset clear of the walls; move the region inside "
                                 "the container, or enlarge it.")
            s.setflags(write=False)
            sites.append(s)
        return tuple(sites)

    @property
    def pooled(self):
        """True if spheres can enter or leave (inserters or outlets): the state then has a `pool`."""
        return bool(self.inserters or self.outlets)

    # Scenes are immutable and compared by identity, so they can key jit caches (jaxrot.cache).
    __hash__ = object.__hash__

    def __eq__(self, other):
        return self is other

    def __repr__(self):
        space = "free space" if self.box is None else f"periodic box {self.box.tolist()}"
        if self.lees_edwards is not None:
            space += f" ({self.lees_edwards.describe()})"
        pool = f", inserters={len(self.inserters)}, outlets={len(self.outlets)}" if self.pooled else ""
        return (
            f"Scene(N={self.n}, {space}, walls={len(self.walls)}{pool}, dt={self.dt:g}, "
            f"law={self.law}, orientation={self.orientation!r})"
        )

    @property
    def wall_columns(self):
        """The number of sphere-wall contact columns, W of the (N, W) wall block (`Wall.columns` summed)."""
        return sum(w.columns for w in self.walls)

    @property
    def wall_species(self):
        return np.array([w.species for w in self.walls for _ in range(w.columns)], dtype=np.int32)

    # ---- host-side checks -------------------------------------------------

    def shortest_contact_duration(self, params) -> float:
        """The shortest contact duration (the law's) among the scene's kinds of contact.

        The lightest effective mass gives the shortest duration: the two lightest
        spheres for sphere-sphere contacts, the lightest sphere for walls (inside
        the most curved concave wall, whose R_eff is the largest, for a law whose
        duration depends on the radius).
        """
        from jaxrot import materials

        durations = []
        for a, b, (i, j) in materials.lightest_pairs(self):
            p = materials.pair_params(params, a, b)
            if j is None:  # a wall: the one of the largest R_eff (most concave) is the stiffest for Hertz
                r_i = float(self.radius[i])
                r_j = self._most_concave(r_i, (a, b))
                durations.append(self.law.contact_duration(p, self.mass[i], math.inf, r_i, r_j))
            else:
                durations.append(self.law.contact_duration(p, self.mass[i], self.mass[j], self.radius[i],
                                                           self.radius[j]))
        return float(min(durations)) if durations else math.inf

    def _most_concave(self, r_i, species=None):
        """The curvature radius r_w < 0 of the most concave wall (of `species`, a tuple; None: any) that a
        sphere of radius r_i fits inside, the one whose R_eff = r_i r_w / (r_i + r_w) is the largest; None
        if there is none."""
        concave = [w.curvature_radius for w in self.walls if w.curvature_radius is not None
                   and -w.curvature_radius > r_i and (species is None or self.species is None or w.species in species)]
        return max(concave) if concave else None  # r_w closest to -r_i

    def check_params(self, params) -> None:
        """Validate concrete parameters (the law's checks) and refuse a dt above a tenth of the contact duration."""
        from jaxrot import materials

        if is_concrete(params):  # read on the host: under a user's jit a closed-over jax array's own ops are traced
            params = jax.tree_util.tree_map(np.asarray, params)
        self.law.check_params(params)
        materials.check_tables(self, params)
        if not is_concrete(params):
            return
        if self.law.beyond_contact:  # the lists serve contacts to half the skin past touching
            # the largest effective radius: the largest sphere on a flat wall, or inside the most concave one
            r = float(self.radius.max())
            r_w = self._most_concave(r)
            r_eff = r if r_w is None else r * r_w / (r + r_w)
            reach = max(self.law.reach(materials.pair_params(params, a, b), r_eff)
                        for a, b in materials.species_pairs(self))
            if reach > 0.5 * self.skin:
                raise ValueError(
                    f"the law's contacts hold on up to {reach:.4g} past touching (its pull-off distance at the "
                    f"largest effective radius, {r_eff:.4g}), more than half the skin ({self.skin:g}): the "
                    f"neighbour lists could miss them. Give Scene(skin=...) >= {2 * reach:.4g}.")
        t_c = self.shortest_contact_duration(params)
        if self.dt > MAX_DT_FRACTION * t_c:
            raise ValueError(
                f"dt = {self.dt:g} exceeds {MAX_DT_FRACTION:g} of the shortest contact duration "
                f"t_c = {t_c:.6g} (lightest pair); the collision would be resolved in fewer than "
                f"{1 / MAX_DT_FRACTION:g} steps. Use dt <= {MAX_DT_FRACTION * t_c:.4g}, or soften the contact "
                "(jaxrot.stability.recommend_dt gives the dt for a target error of the restitution)."
            )
        # within the refusal limit, the law can still be unstable or inaccurate (explicit friction
        # chatters): warn, naming the limit
        messages = []
        for a, b in materials.species_pairs(self):  # the law's checks see one material at a time
            messages += [m for m in self.law.time_step_warnings(self, materials.pair_params(params, a, b))
                         if m not in messages]
        for message in messages:
            warnings.warn(message, RuntimeWarning, stacklevel=3)

    def _per_sphere(self, value, name, width, dtype, default):
        if value is None:
            return jnp.broadcast_to(jnp.asarray(default, dtype), (self.n, width))
        a = np.asarray(value)
        if a.shape != (self.n, width):
            raise ValueError(f"{name} must have shape ({self.n}, {width}), got {a.shape}.")
        if not np.all(np.isfinite(a)):
            i = np.argwhere(~np.isfinite(a))[0][0]
            raise ValueError(f"{name} of sphere {i} is not finite: {a[i].tolist()}.")
        return jnp.asarray(a, dtype)

    def _check_walls(self, x, active=None):
        from jaxrot import walls

        if not self.walls:
            return
        x = np.asarray(x, float)
        for k, wall in enumerate(self.walls):
            if wall.motion is None:  # on the host, in numpy
                d = wall.distance(x)
            else:  # where it is at t = 0 (a prescribed motion need not start at its still pose)
                d = np.asarray(walls.surfaces((wall,), jnp.asarray(x))[1]).min(axis=1)
            limit = (1.0 - self.max_overlap) * self.radius
            bad = np.flatnonzero((d < limit) & (True if active is None else np.asarray(active)))
            if bad.size:
                i = bad[0]
                side = "behind" if d[i] < 0 else "too deep into"
                where = (f"the side the normal {wall.normal.tolist()} points to" if isinstance(wall, Plane)
                         else "the spheres' side (inside, or outside with inside=False)")
                raise ValueError(
                    f"sphere {i} at {np.asarray(x[i]).tolist()} is {side} walls[{k}], a {wall.kind} (distance "
                    f"{d[i]:.4g} from its surface, radius {self.radius[i]:.4g}); move it to {where}, at least a "
                    "radius away."
                )

    # ---- the initial state -------------------------------------------------

    def init(self, x, v=None, omega=None, q=None, params=None, active=None) -> State:
        """The initial `State`; the simulation runs in the dtype of `x`.

        Missing velocities and angular velocities are zero, missing orientations
        the identity. With `params` (the law's), the forces and torques at t = 0
        (contacts and gravity) are evaluated, so the first step is a true
        velocity-Verlet step; without, the initial force is gravity alone and
        contacts act from the first step on. In a scene with inserters or
        outlets, `active` (N,) bool says which spheres take part at the start
        (default all); the others wait at their x (anywhere, unchecked) until
        an inserter places them. (`jaxrot.initial.init`.)
        """
        from jaxrot import initial  # the state is built downstream of the scene

        return initial.init(self, x, v, omega, q, params, active)

    def validated_start(self, x, v=None, omega=None, q=None, active=None):
        """(x, v, omega, q) as arrays in the dtype of x, checked against the scene; x wrapped into a periodic box."""
        from jaxrot import pool, quaternion

        active = pool.checked_active(self, active)
        x_np = np.asarray(x)
        if x_np.shape != (self.n, 3):
            raise ValueError(f"x must have shape ({self.n}, 3) for this scene of {self.n} spheres, got {x_np.shape}.")
        dtype = jnp.asarray(x_np).dtype if np.issubdtype(x_np.dtype, np.floating) else jnp.zeros(()).dtype
        x = self._per_sphere(x_np, "x", 3, dtype, 0.0)
        v = self._per_sphere(v, "v", 3, dtype, 0.0)
        omega = self._per_sphere(omega, "omega", 3, dtype, 0.0)
        q = self._per_sphere(q, "q", 4, dtype, quaternion.IDENTITY)
        norm = np.linalg.norm(np.asarray(q), axis=1)
        bad = np.flatnonzero(np.abs(norm - 1) > 1e-4)
        if bad.size:
            raise ValueError(f"q of sphere {bad[0]} has |q| = {norm[bad[0]]:.6g}; orientations must be unit quaternions.")
        q = quaternion.normalize(q)
        if self.box is not None:
            x = jnp.mod(x, jnp.asarray(self.box, dtype))
        self._check_walls(np.asarray(x), active)
        return x, v, omega, q
