"""Scene files: TOML read with `tomllib`, validated with pydantic before anything runs.

A scene file describes spheres, walls, gravity, the contact law, the time step,
the run length and the output. Every mistake (unknown key, wrong type, missing
value, number out of range, an unreadable sphere file, spheres that do not fit)
becomes one `ConfigError` whose message names the file, the key and what is
allowed; the command line prints it without a traceback and exits with code 2.

A complete file (every table but [spheres], [contact] and [time] is optional)::

    seed = 0                        # random placement and jitter
    dtype = "float64"               # or "float32"
    gravity = [0.0, 0.0, -9.81]     # length / time^2; omit for none
    # floor = 0.0                   # height z of a floor plane (normal +z), without [box] (a box has its floor)
    # periodic = [20.0, 20.0, 20.0] # edges of a periodic box with its corner at the origin
    # lees_edwards = { rate = 0.5, flow = "x", gradient = "z" }  # its images slide: simple shear (jaxrot.LeesEdwards);
                                    # the spheres start on the shear's velocity profile (profile = false: they don't)

    [spheres]                       # either count + radius + density ...
    count = 200
    radius = [0.4, 0.5]             # [min, max] drawn uniformly, or one number
    density = 1.0                   # mass = density 4/3 pi R^3
    # file = "spheres.csv"          # ... or a .csv (header x,y,z,radius[,vx,vy,vz]) or
                                    # .npy (N, 4 or 7 columns in that order), relative to this file
    # lower = [1.0, 1.0, 0.5]       # the region a count's lattice fills (default: the box; a silo: inside it)
    # upper = [5.0, 5.0, 10.0]

    [box]                           # walls of the box lower <= x <= upper
    lower = [0.0, 0.0, 0.0]
    upper = [6.0, 6.0, 20.0]
    open_top = true                 # no lid

    [[planes]]                      # any number of extra walls (an incline is a tilted plane)
    point = [0.0, 0.0, 0.0]
    normal = [0.0, -0.3, 1.0]       # pointing to the spheres' side
    # motion = { kind = "rigid", velocity = [1.0, 0.0, 0.0] }        # a conveyor (jaxrot.walls.Rigid)

    # [[cylinders]]                 # cylinder walls (jaxrot.walls.Cylinder): a silo, a drum, a post
    # point = [3.0, 3.0, 0.0]       # a point on the axis
    # axis = [0.0, 0.0, 1.0]
    # radius = 2.5
    # inside = true                 # the spheres are inside (false: outside)
    # motion = { kind = "rigid", angular_velocity = [0.0, 0.0, 1.0], center = [3.0, 3.0, 0.0] }  # a drum
    # motion = { kind = "wiggle", amplitude = [0.0, 0.0, 0.1], period = 0.5 }  # LAMMPS' wiggle

    # [[sphere_walls]]              # spherical walls (jaxrot.walls.SphereWall), the same keys as a cylinder's
    # center = [3.0, 3.0, 3.0]      # but center instead of point and axis
    # radius = 3.0

    # [[revolutions]]               # a profile turned about an axis (jaxrot.walls.Revolution): a hopper
    # point = [3.0, 3.0, 0.0]
    # axis = [0.0, 0.0, 1.0]
    # profile = [[0.0, 0.5], [2.0, 2.5], [8.0, 2.5]]   # [z, rho]: an outlet of radius 0.5, a cone, a side

    # [[meshes]]                    # a triangle mesh (jaxrot.walls.TriangleMesh): any shape from a CAD file
    # file = "hopper.stl"           # STL, OBJ, PLY, VTK (meshio), relative to this file
    # motion = { kind = "rigid", velocity = [0.0, 0.0, 0.1] }

    # [[inserters]]                 # pour spheres in (jaxrot.pool.Inserter): the [spheres] are then the pool,
    # lower = [0.0, 0.0, 15.0]      # waiting until inserted (spheres.active: how many take part at the start)
    # upper = [6.0, 6.0, 18.0]      # the region the inserted spheres lie in
    # rate = 200.0                  # spheres per unit time
    # count = 500                   # at most (default: as long as the pool lasts)
    # velocity = [0.0, 0.0, -1.0]

    # [[outlets]]                   # take out the spheres whose centres enter a region (jaxrot.pool.Outlet)
    # lower = [-inf, -inf, -inf]
    # upper = [inf, inf, -1.0]

    [contact]                       # law = "lecture" (default; jaxrot.laws.REGISTRY) and its parameters,
                                    # or lammps = "<LAMMPS text>" alone (jaxrot.laws.from_lammps),
                                    # with walls = "<LAMMPS text>" for the sphere-wall contacts:
                                    # restitution + contact_time (lightest pair) ...
    restitution = 0.5
    contact_time = 0.01
    # k_n = 1e5                     # ... or the spring and dashpot themselves
    # gamma_n = 10.0
    gamma_t = 0.5
    mu = 0.5

    [time]
    dt_fraction = 0.02              # dt as a fraction of the shortest contact duration ...
    # dt = 2e-4                     # ... or dt itself
    steps = 8000

    [physics]
    friction = true
    clamp_normal = false
    orientation = "exponential"     # "exponential", "lecture" or "none"
    damping_velocity = "predicted"  # "predicted" or "half_step" (LAMMPS' choice)
    pair_kernel = "auto"            # "auto" (compiled where it can), "jax" (pure JAX) or "cpu" (compiled C++)

    [output]
    every = 100                     # steps between trajectory frames
    checkpoint_every = 1000         # steps between checkpoints (a multiple of every)
    formats = ["extxyz", "vtk"]
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import tomllib
from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, field_validator, model_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class ConfigError(ValueError):
    """A user mistake in a scene or config file; the message names the file and the key."""


class _Strict(BaseModel):
    # strict: TOML already gives typed values, so "1" for a number is a mistake, not a number
    model_config = ConfigDict(extra="forbid", strict=True)


class Spheres(_Strict):
    count: Optional[int] = Field(None, gt=0, description="number of spheres, a whole number > 0")
    radius: Optional[Union[float, Annotated[list[float], Field(min_length=2, max_length=2)]]] = Field(
        None, description="a radius > 0, or [min, max] with 0 < min <= max"
    )
    density: float = Field(1.0, gt=0, description="mass per volume > 0")
    file: Optional[str] = Field(
        None, description="a .csv (header x,y,z,radius[,vx,vy,vz]) or .npy (N, 4 or 7) file of spheres"
    )
    spacing: float = Field(1.1, ge=1.0, le=10.0, description="lattice spacing in largest diameters, 1 to 10")
    speed: float = Field(0.0, ge=0.0, description="initial speed in random directions >= 0")
    active: Optional[int] = Field(None, ge=0, description="how many spheres (the first) take part at the start, a "
                                  "whole number >= 0 (default: all, none with [[inserters]])")
    lower: Optional[Vec3] = Field(None, description="corner [x, y, z] of the region the lattice fills (default: the "
                                  "box, the periodic box or the floor's side)")
    upper: Optional[Vec3] = Field(None, description="opposite corner of that region, above lower on every axis")

    @field_validator("radius")
    @classmethod
    def _radius(cls, r):
        lo, hi = (r, r) if isinstance(r, (int, float)) else r
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"radius = {r} must be > 0, or [min, max] with 0 < min <= max")
        return r

    @model_validator(mode="after")
    def _one_source(self):
        if (self.count is None) == (self.file is None):
            raise ValueError("give either count (with radius) or file, not both and not neither")
        if self.count is not None and self.radius is None:
            raise ValueError("count needs radius: one number or [min, max]")
        if self.file is not None and self.radius is not None:
            raise ValueError("with file the radii come from the file; remove radius")
        if self.file is not None and self.lower is not None:
            raise ValueError("lower and upper place a count's lattice; with file the positions come from the file: "
                             "remove them")
        if (self.lower is None) != (self.upper is None):
            raise ValueError("give both lower and upper (the lattice's region), or neither")
        if self.lower is not None and not all(u > l for l, u in zip(self.lower, self.upper)):
            raise ValueError(f"upper = {self.upper} must exceed lower = {self.lower} on every axis")
        return self


class Box(_Strict):
    lower: Vec3 = Field(description="corner [x, y, z] with the smallest coordinates")
    upper: Vec3 = Field(description="opposite corner, above lower on every axis")
    open_top: bool = Field(True, description="true leaves out the lid (the wall at upper z)")

    @model_validator(mode="after")
    def _ordered(self):
        if not all(u > l for l, u in zip(self.lower, self.upper)):
            raise ValueError(f"upper = {self.upper} must exceed lower = {self.lower} on every axis")
        return self


class RigidSpec(_Strict):
    kind: Literal["rigid"]
    velocity: Vec3 = Field([0.0, 0.0, 0.0], description="velocity [x, y, z] of the wall")
    angular_velocity: Vec3 = Field([0.0, 0.0, 0.0], description="angular velocity [x, y, z], radians / time")
    center: Optional[Vec3] = Field(None, description="the point [x, y, z] the rotation turns about (default: the "
                                   "wall's own point: a cylinder's axis point, a sphere's centre)")
    start: float = Field(0.0, ge=0, description="the time >= 0 the motion begins (still before it)")
    stop: Optional[float] = Field(None, description="the time > start the motion ends (still after it, where it got "
                                  "to); default: never")

    @model_validator(mode="after")
    def _stop_after_start(self):
        if self.stop is not None and not (math.isfinite(self.stop) and self.stop > self.start):
            raise ValueError(f"stop = {self.stop} must be a finite time after start = {self.start}")
        return self

    def build(self):
        return _walls_module().Rigid(self.velocity, self.angular_velocity, self.center, self.start, self.stop)


class WiggleSpec(_Strict):
    kind: Literal["wiggle"]
    amplitude: Vec3 = Field(description="amplitude [x, y, z]: the wall moves by amplitude (1 - cos(2 pi t / period))")
    period: float = Field(gt=0, description="period > 0")

    def build(self):
        return _walls_module().Wiggle(self.amplitude, self.period)


Motion = Annotated[Union[RigidSpec, WiggleSpec], Field(discriminator="kind")]


def _walls_module():
    from jaxrot import walls

    return walls


def _nonzero(name):
    def check(cls, n):
        if not any(c != 0 for c in n):
            raise ValueError(f"{name} must not be zero")
        return n

    return field_validator(name)(classmethod(check))


class PlaneSpec(_Strict):
    point: Vec3 = Field(description="any point [x, y, z] on the plane")
    normal: Vec3 = Field(description="non-zero normal [x, y, z] pointing to the spheres' side")
    motion: Optional[Motion] = Field(None, description='a motion: { kind = "rigid", ... } or { kind = "wiggle", ... }')
    _normal = _nonzero("normal")

    def build(self):
        return _walls_module().Plane(self.point, self.normal, motion=self.motion and self.motion.build())


class CylinderSpec(_Strict):
    point: Vec3 = Field(description="a point [x, y, z] on the axis")
    axis: Vec3 = Field(description="non-zero axis direction [x, y, z]")
    radius: float = Field(gt=0, description="radius > 0")
    inside: bool = Field(True, description="true: the spheres are inside the cylinder; false: outside")
    motion: Optional[Motion] = Field(None, description='a motion: { kind = "rigid", ... } or { kind = "wiggle", ... }')
    _axis = _nonzero("axis")

    def build(self):
        return _walls_module().Cylinder(self.point, self.axis, self.radius, self.inside,
                                       motion=self.motion and self.motion.build())


class RevolutionSpec(_Strict):
    point: Vec3 = Field(description="the origin [x, y, z] of the axis (z = 0 of the profile)")
    axis: Vec3 = Field(description="non-zero axis direction [x, y, z]")
    profile: list[Annotated[list[float], Field(min_length=2, max_length=2)]] = Field(
        min_length=2, description="points [z, rho] of the profile polyline, rho >= 0")
    motion: Optional[Motion] = Field(None, description='a motion: { kind = "rigid", ... } or { kind = "wiggle", ... }')
    _axis = _nonzero("axis")

    def build(self):
        return _walls_module().Revolution(self.point, self.axis, self.profile,
                                          motion=self.motion and self.motion.build())


class SphereWallSpec(_Strict):
    center: Vec3 = Field(description="centre [x, y, z]")
    radius: float = Field(gt=0, description="radius > 0")
    inside: bool = Field(True, description="true: the spheres are inside it; false: outside")
    motion: Optional[Motion] = Field(None, description='a motion: { kind = "rigid", ... } or { kind = "wiggle", ... }')

    def build(self):
        return _walls_module().SphereWall(self.center, self.radius, self.inside,
                                         motion=self.motion and self.motion.build())


class MeshSpec(_Strict):
    file: str = Field(description="a triangle mesh file (STL, OBJ, PLY, VTK, ...), relative to the scene file")
    reach: Optional[float] = Field(None, gt=0, description="the largest sphere radius its candidate grid serves "
                                                          "(default: the largest radius)")
    motion: Optional[Motion] = Field(None, description='a motion: { kind = "rigid", ... } or { kind = "wiggle", ... }')

    def build(self, base_dir=".", reach=None):
        path = pathlib.Path(base_dir) / self.file
        if not path.is_file():
            raise ValueError(f"'meshes.file' = {self.file!r}: no such file ({path}); give the mesh's path "
                             "relative to the scene file")
        return _walls_module().TriangleMesh.load(path, reach=self.reach or reach,
                                                 motion=self.motion and self.motion.build())


def _pool_module():
    import jaxrot.pool

    return jaxrot.pool


class InserterSpec(_Strict):
    lower: Vec3 = Field(description="corner [x, y, z] of the region the inserted spheres lie in")
    upper: Vec3 = Field(description="opposite corner, above lower on every axis")
    rate: float = Field(gt=0, description="spheres per unit time > 0")
    count: Optional[int] = Field(None, gt=0, description="the most spheres to insert, a whole number > 0 (default: "
                                 "as long as the pool lasts)")
    velocity: Vec3 = Field([0.0, 0.0, 0.0], description="velocity [x, y, z] of the inserted spheres")
    start: float = Field(0.0, ge=0, description="the time >= 0 of the first insertion")
    every: int = Field(10, gt=0, description="steps between tries, a whole number > 0")

    def build(self, seed):
        pool = _pool_module()
        return pool.Inserter(pool.Region(self.lower, self.upper), self.rate, self.count, self.velocity, self.start,
                             self.every, seed)


class LeesEdwardsSpec(_Strict):
    rate: float = Field(description="the shear rate du_flow/dx_gradient [1 / time], a finite number", allow_inf_nan=False)
    flow: Literal["x", "y", "z"] = "x"
    gradient: Literal["x", "y", "z"] = "z"
    profile: bool = Field(True, description="true: the spheres start on the shear's velocity profile; false: as given")

    def build(self):
        import jaxrot

        return jaxrot.LeesEdwards(self.rate, self.flow, self.gradient)


class OutletSpec(_Strict):
    lower: Vec3 = Field(description="corner [x, y, z] of the region (-inf allowed)")
    upper: Vec3 = Field(description="opposite corner, above lower on every axis (inf allowed)")

    def build(self):
        pool = _pool_module()
        return pool.Outlet(pool.Region(self.lower, self.upper))


_CONSTRAINTS = {">= 0": dict(ge=0), "> 0": dict(gt=0), "in (0, 1]": dict(gt=0, le=1), "any": {}}


@functools.cache
def contact_model(law_name):
    """The [contact] table of a scene file for the law registered as `law_name`: `law` and the law's keys
    (`ContactLaw.table_keys`), each with its range."""
    from jaxrot import laws

    fields = {"law": (Literal[tuple(laws.REGISTRY)], Field("lecture", description=f"one of {sorted(laws.REGISTRY)}"))}
    for name, (domain, default, doc) in laws.REGISTRY[law_name].table_keys().items():
        kind = float if default is not None else Optional[float]
        fields[name] = (kind, Field(default, description=doc, **_CONSTRAINTS[domain]))
    return create_model(f"Contact_{law_name}", __base__=_Strict, **fields)


class LammpsContact(_Strict):
    """A [contact] table that gives the law as LAMMPS text (`jaxrot.laws.from_lammps`)."""

    lammps: str = Field(
        description="a classic pair_style line (\"gran/hooke/history kn kt gamman gammat xmu dampflag\") or a pair "
        "granular pair_coeff after the type numbers (\"hertz/material E damp nu tangential mindlin NULL xt mu ...\")"
    )
    walls: Optional[str] = Field(
        None, description="the sphere-wall contacts' coefficients, LAMMPS text with the same models as lammps (only "
        "the numbers differ: rough walls of a higher friction); the walls are then species 1, the spheres 0"
    )


class Time(_Strict):
    dt: Optional[float] = Field(None, gt=0, description="time step > 0")
    dt_fraction: Optional[float] = Field(
        None, gt=0, le=0.1, description="dt as a fraction of the shortest contact duration, in (0, 0.1]"
    )
    steps: int = Field(gt=0, description="number of steps, a whole number > 0")

    @model_validator(mode="after")
    def _one_dt(self):
        if (self.dt is None) == (self.dt_fraction is None):
            raise ValueError("give either dt or dt_fraction, not both and not neither")
        return self


class Physics(_Strict):
    friction: bool = Field(True, description="true or false")
    clamp_normal: bool = Field(False, description="true or false")
    # the same defaults as jaxrot.Scene
    orientation: Literal["exponential", "lecture", "none"] = "exponential"
    damping_velocity: Literal["predicted", "half_step"] = "predicted"
    pair_kernel: Literal["auto", "jax", "cpu"] = "auto"


class Output(_Strict):
    every: int = Field(100, gt=0, description="steps between trajectory frames, a whole number > 0")
    checkpoint_every: int = Field(1000, gt=0, description="steps between checkpoints, a multiple of every")
    formats: list[Literal["extxyz", "vtk"]] = ["extxyz", "vtk"]
    picture: bool = Field(True, description="true or false")

    @model_validator(mode="after")
    def _multiple(self):
        if self.checkpoint_every % self.every:
            raise ValueError(
                f"checkpoint_every = {self.checkpoint_every} must be a multiple of every = {self.every}"
            )
        return self


class SceneConfig(_Strict):
    seed: int = Field(0, ge=0, description="random seed, a whole number >= 0")
    dtype: Literal["float64", "float32"] = "float64"
    gravity: Optional[Vec3] = Field(None, description="acceleration [x, y, z]")
    floor: Optional[float] = Field(None, description="height z of a floor plane")
    periodic: Optional[Vec3] = Field(None, description="edges of a periodic box, each > 0")
    lees_edwards: Optional[LeesEdwardsSpec] = None
    spheres: Spheres = Field(description="a [spheres] table: count, radius, density, or file")
    box: Optional[Box] = None
    planes: list[PlaneSpec] = []
    cylinders: list[CylinderSpec] = []
    sphere_walls: list[SphereWallSpec] = []
    revolutions: list[RevolutionSpec] = []
    meshes: list[MeshSpec] = []
    inserters: list[InserterSpec] = []
    outlets: list[OutletSpec] = []
    contact: contact_model("lecture") = Field(
        description="a [contact] table: law (default lecture) and its parameters, for the lecture's law restitution "
        "and contact_time, or k_n"
    )
    time: Time = Field(description="a [time] table: dt or dt_fraction, and steps")
    physics: Physics = Physics()
    output: Output = Output()

    @model_validator(mode="after")
    def _consistent(self):
        if self.periodic is not None and not all(e > 0 for e in self.periodic):
            raise ValueError(f"periodic = {self.periodic} must be three edge lengths > 0")
        if self.lees_edwards is not None:
            if self.periodic is None:
                raise ValueError("'lees_edwards' slides the images of a periodic box: give 'periodic' = [...] too")
            if self.lees_edwards.flow == self.lees_edwards.gradient:
                raise ValueError(f"'lees_edwards': flow and gradient are both {self.lees_edwards.flow!r}; give two "
                                 "different axes")
        if self.spheres.active is not None and not (self.inserters or self.outlets):
            raise ValueError("'spheres.active' needs [[inserters]] or [[outlets]]: without them every sphere takes "
                             "part; remove 'active'")
        if self.time.steps % self.output.every:
            raise ValueError(
                f"time.steps = {self.time.steps} must be a multiple of output.every = {self.output.every}"
            )
        return self


class CalibrationConfig(_Strict):
    """A calibration file for `jaxrot calibrate`::

        scene = "scene.toml"            # the scene (its [contact] holds the fixed parameters)
        observed = "run/trajectory"     # a folder of frames written by jaxrot run (.vtu, exact)
        fields = ["x"]                  # which of x, v, omega, q are compared
        max_iter = 50

        [guess]                         # the fitted contact parameters and their starting values
        mu = 0.3
        gamma_t = 1.0

    Paths are relative to the calibration file.
    """

    scene: str = Field(description="path of the TOML scene file")
    observed: str = Field(description="path of a trajectory folder written by jaxrot run")
    fields: list[Literal["x", "v", "omega", "q"]] = Field(["x"], min_length=1)
    max_iter: int = Field(50, gt=0, le=10000, description="a whole number from 1 to 10000")
    guess: dict[str, Annotated[float, Field(gt=0)]] = Field(
        description="a [guess] table of the law's parameters (e.g. k_n, gamma_n, gamma_t or mu), each > 0",
        min_length=1,
    )


# ---- messages ---------------------------------------------------------------

def _key(loc):
    parts = []
    for p in loc:
        if isinstance(p, int):
            parts[-1] = f"{parts[-1]}[{p}]" if parts else f"[{p}]"
        elif p in ("float", "int", "str", "bool") or any(ch in p for ch in "[(-"):
            continue  # pydantic's names of union branches and validators, not keys
        else:
            parts.append(str(p))
    return ".".join(parts)


def _field_info(model, loc):
    """The pydantic FieldInfo at `loc` (or None), to say what is allowed."""
    info = None
    for p in loc:
        if isinstance(p, int) or model is None:
            continue
        fields = getattr(model, "model_fields", {})
        if p not in fields:
            return None
        info = fields[p]
        ann = info.annotation
        model = None
        for cand in (ann, *getattr(ann, "__args__", ())):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                model = cand
            for inner in getattr(cand, "__args__", ()):
                if isinstance(inner, type) and issubclass(inner, BaseModel):
                    model = inner
    return info


def _allowed_keys(model, loc):
    for p in loc:
        if isinstance(p, int):
            continue
        fields = getattr(model, "model_fields", {})
        if p not in fields:
            break
        ann = fields[p].annotation
        nxt = None
        for cand in (ann, *getattr(ann, "__args__", ())):
            for c in (cand, *getattr(cand, "__args__", ())):
                if isinstance(c, type) and issubclass(c, BaseModel):
                    nxt = c
        if nxt is None:
            break
        model = nxt
    return list(getattr(model, "model_fields", {}))


def _describe(errors, root):
    """One clause per key from pydantic's errors (a union reports each of its branches)."""
    seen = {}
    per_key = {}
    for e in errors:
        per_key.setdefault(_key(tuple(e["loc"])), []).append(e)
    for key, errs in per_key.items():
        e = errs[0]
        if len(errs) > 1 and e["type"] != "extra_forbidden" and "input" in e:
            # no branch of a union fits: say what is allowed rather than why each branch failed
            info = _field_info(root, tuple(e["loc"]))
            allowed = info.description if info is not None and info.description else "see the documentation"
            seen[key] = f"'{key}' = {e['input']!r} ({type(e['input']).__name__}) is not allowed; allowed: {allowed}"
            continue
        loc = tuple(e["loc"])
        if e["type"] == "extra_forbidden":
            parent = loc[:-1]
            allowed = ", ".join(_allowed_keys(root, parent))
            where = f"[{_key(parent)}]" if parent else "the top level"
            seen.setdefault(key, f"unknown key '{key}' in {where}; allowed keys: {allowed}")
            continue
        info = _field_info(root, loc)
        allowed = f" (allowed: {info.description})" if info is not None and info.description else ""
        if e["type"] == "missing":
            seen.setdefault(key, f"missing key '{key}'{allowed}")
            continue
        msg = e["msg"].removeprefix("Value error, ")
        where = f"'{key}'" if key else "the top level"
        if "input" in e and key and e["type"] not in ("value_error",):
            value = e["input"]
            kind = type(value).__name__
            msg = f"{where} = {value!r} ({kind}): {msg}"
        else:
            msg = f"{where}: {msg}"
        seen.setdefault(key, msg + allowed)
    return "; ".join(seen.values())


# ---- reading ----------------------------------------------------------------

def load(path, model=None):
    """Read and validate a scene file (or, with `model`, another kind); raises `ConfigError` naming the file and the key."""
    path = pathlib.Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        what = "calibration file (scene, observed, [guess]; see jaxrot.config.CalibrationConfig)" if (
            model is CalibrationConfig) else "scene file"
        raise ConfigError(f"{path}: no such file; give the path of a TOML {what}.") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot be read ({e}).") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}.") from None
    return validate(raw, path, model)


@functools.cache
def _scene_model(law_name):
    """SceneConfig with the [contact] table of the law registered as `law_name`."""
    if law_name == "lecture":
        return SceneConfig
    table = LammpsContact if law_name is None else contact_model(law_name)
    return create_model("SceneConfig", __base__=SceneConfig, contact=(table, SceneConfig.model_fields["contact"]))


def validate(raw: dict, path="<scene>", model=None):
    """Validate a parsed TOML dict against `model` (default `SceneConfig`, with the [contact] table of the law
    it names); raises `ConfigError`."""
    from jaxrot import laws

    if model is None:
        contact = raw.get("contact") if isinstance(raw, dict) else None
        name = contact.get("law", "lecture") if isinstance(contact, dict) else "lecture"
        if isinstance(contact, dict) and "lammps" in contact:
            if "law" in contact:
                raise ConfigError(f"{path}: [contact] gives both 'law' and 'lammps'; keep one (the LAMMPS text "
                                  "names its law).")
            name = None
        elif name not in laws.REGISTRY:
            raise ConfigError(
                f"{path}: 'contact.law' = {name!r} is not a registered contact law; choose one of "
                f"{sorted(laws.REGISTRY)}."
            )
        model = _scene_model(name)
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(f"{path}: {_describe(e.errors(), model)}.") from None


def load_calibration(path) -> CalibrationConfig:
    """Read and validate a calibration file, and the scene file it names."""
    path = pathlib.Path(path)
    from jaxrot import laws

    job = load(path, CalibrationConfig)
    scene = path.parent / job.scene
    if not scene.exists():
        raise ConfigError(f"{path}: 'scene' = {job.scene!r}: {scene} does not exist; give the path of a scene file.")
    config = load(scene)
    if isinstance(config.contact, LammpsContact) and config.contact.walls is not None:
        raise ConfigError(f"{path}: the scene {job.scene!r} gives the walls their own coefficients ('contact.walls'); "
                          "the command line fits one material: remove 'contact.walls' from the scene, or fit the "
                          "(2, 2) tables with jaxrot.calibrate in Python")
    if isinstance(config.contact, LammpsContact):
        try:
            law = laws.from_lammps(config.contact.lammps)[0]
        except ValueError as e:
            raise ConfigError(f"{scene}: 'contact.lammps': {e}") from None
    else:
        law = laws.REGISTRY[config.contact.law]
    names = laws.param_names(law.Params)
    for key in job.guess:
        if key not in names:
            raise ConfigError(
                f"{path}: unknown key 'guess.{key}' in [guess]; allowed keys: {', '.join(names)} (the parameters "
                f"of the scene's law {law.__name__ if isinstance(law, type) else type(law).__name__})"
            )
    return job


# ---- building the scene -------------------------------------------------------

def _law_and_params(config, light):
    """(law, params) of the [contact] table: LAMMPS text, or a registered law and its keys (light: the masses,
    lightest first, for a law whose table gives a restitution)."""
    import jaxrot.laws

    lammps = isinstance(config.contact, LammpsContact)
    if lammps:
        try:
            law, params = jaxrot.laws.from_lammps(config.contact.lammps)
        except ValueError as e:
            raise ValueError(f"'contact.lammps': {e}") from None
        label, has = "given by 'contact.lammps'", set()
    else:
        table = config.contact.model_dump()
        name = table.pop("law")
        label, has = repr(name), {f.name for f in dataclasses.fields(jaxrot.laws.REGISTRY[name])}
    # the [physics] switches that are the law's options (fields of its dataclass)
    options = {}
    for key, value, default in (("friction", config.physics.friction, True),
                                ("clamp_normal", config.physics.clamp_normal, False)):
        if key in has:
            options[key] = value
        elif value != default:
            raise ValueError(f"'physics.{key}' = {str(value).lower()}: the law {label} has no such switch; remove it")
    if lammps:
        return law, params
    law = jaxrot.laws.get(name, **options)
    try:
        return law, law.params_from_table(table, light[0], light[1] if light.size > 1 else math.inf)
    except ValueError as e:
        raise ValueError(f"'contact': {e}") from None


def _wall_material(contact, law, params, walls, n):
    """(walls as species 1, the spheres' species (N,) zeros, params as (2, 2) tables) for 'contact.walls': the
    spheres' coefficients between spheres, the walls' between a sphere and a wall."""
    import jaxrot.laws
    import jaxrot.materials

    try:
        wall_law, wall_params = jaxrot.laws.from_lammps(contact.walls)
    except ValueError as e:
        raise ValueError(f"'contact.walls': {e}") from None
    if wall_law != law:
        raise ValueError(f"'contact.walls' = {contact.walls!r} gives other models than 'contact.lammps' ({wall_law} "
                         f"against {law}); give the same models, only their numbers may differ")
    if not walls:
        raise ValueError("'contact.walls' gives the walls' coefficients, but the scene has no walls; remove it")
    walls = [dataclasses.replace(w, species=1) for w in walls]
    return walls, np.zeros(n, int), jaxrot.materials.table(law, [params, wall_params], {(0, 1): wall_params})


def _read_sphere_file(file, base):
    """(x, radius, v) from a .npy (N, 4 or 7) or a .csv with header x,y,z,radius[,vx,vy,vz]."""
    p = pathlib.Path(file)
    if not p.is_absolute():
        p = pathlib.Path(base) / p
    key = "spheres.file"
    if not p.exists():
        raise ValueError(f"'{key}' = {file!r}: {p} does not exist")
    if p.suffix == ".npy":
        try:
            a = np.load(p, allow_pickle=False)
        except Exception as e:  # numpy raises several types for a bad file
            raise ValueError(f"'{key}' = {file!r}: not a readable .npy file ({e})") from None
        if a.ndim != 2 or a.shape[1] not in (4, 7) or not np.issubdtype(a.dtype, np.number):
            raise ValueError(
                f"'{key}' = {file!r}: the array has shape {a.shape}; give (N, 4) columns x, y, z, radius "
                "or (N, 7) with vx, vy, vz"
            )
        a = a.astype(float)
        cols = {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2], "radius": a[:, 3]}
        if a.shape[1] == 7:
            cols.update(vx=a[:, 4], vy=a[:, 5], vz=a[:, 6])
    elif p.suffix == ".csv":
        try:
            table = np.genfromtxt(p, delimiter=",", names=True, dtype=float, ndmin=1)
        except Exception as e:
            raise ValueError(f"'{key}' = {file!r}: not a readable CSV file ({e})") from None
        names = table.dtype.names or ()
        need = ("x", "y", "z", "radius")
        if not set(need) <= set(names) or set(names) - set(need + ("vx", "vy", "vz")):
            raise ValueError(
                f"'{key}' = {file!r}: columns {list(names)}; the header must be x,y,z,radius with optional vx,vy,vz"
            )
        cols = {n: np.asarray(table[n], float) for n in names}
    else:
        raise ValueError(f"'{key}' = {file!r}: give a .csv or .npy file")
    if not all(np.isfinite(c).all() for c in cols.values()):
        raise ValueError(f"'{key}' = {file!r}: holds a value that is not a finite number")
    x = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    v = np.stack([cols.get("vx", 0 * x[:, 0]), cols.get("vy", 0 * x[:, 0]), cols.get("vz", 0 * x[:, 0])], axis=1)
    return x, cols["radius"], v


def _lattice(config, radius, rng, walls=()):
    """Spheres on a loose cubic lattice in the box (or above the floor), jittered within the gaps, at the
    first sites clear of the walls (a two-sided wall, a `Revolution`, is clear from either side)."""
    n = radius.shape[0]
    s = config.spheres.spacing * 2 * radius.max()
    if config.spheres.lower is not None:  # a region of its own (inside a silo)
        lower = np.asarray(config.spheres.lower, float)
        extent = np.asarray(config.spheres.upper, float) - lower
    elif config.box is not None:
        lower = np.asarray(config.box.lower, float)
        extent = np.asarray(config.box.upper, float) - lower
    elif config.periodic is not None:
        lower, extent = np.zeros(3), np.asarray(config.periodic, float)
    else:
        side = max(2, math.ceil(math.sqrt(n / 8)))
        lower = np.array([0.0, 0.0, 0.0 if config.floor is None else config.floor])
        extent = np.array([side * s, side * s, math.inf])
    if config.box is not None and config.floor is not None and config.spheres.lower is None:
        lower[2] = max(lower[2], config.floor)
        extent[2] = config.box.upper[2] - lower[2]
    cells = np.floor(extent / s).astype(float)
    cells[~np.isfinite(cells)] = math.inf
    fit = cells[0] * cells[1] * cells[2]
    if n > fit:
        where = ("region spheres.lower - spheres.upper" if config.spheres.lower is not None
                 else "box" if config.box is not None else "periodic box")
        raise ValueError(
            f"'spheres.count' = {n}: at most {int(fit)} spheres of radius up to {radius.max():g} fit in the "
            f"{where} at spacing {config.spheres.spacing:g} diameters; enlarge the {where}, lower the count "
            "or the spacing"
        )
    nx, ny = int(cells[0]), int(cells[1])
    gap = s - 2 * radius.max()

    def sites(i):
        ijk = np.stack([i % nx, (i // nx) % ny, i // (nx * ny)], axis=1)
        return lower + (ijk + 0.5) * s + rng.uniform(-0.4 * gap, 0.4 * gap, (len(i), 3))

    def clear(x):  # every wall (where it is at t = 0) at least a largest radius away
        return np.all([w.distance(x) >= radius.max() for w in walls], axis=0) if walls else np.ones(len(x), bool)

    x = sites(np.arange(n))
    if np.all(clear(x)):
        return x
    # curved walls (a drum, a silo) leave only part of the lattice: the first n sites clear of every wall
    total = fit if np.isfinite(fit) else nx * ny * (n + 1)
    x = sites(np.arange(int(total)))
    ok = clear(x)
    if ok.sum() < n:
        raise ValueError(
            f"'spheres.count' = {n}: only {int(ok.sum())} lattice sites at spacing {config.spheres.spacing:g} "
            "diameters lie clear of the walls; lower the count or the spacing, or widen the walls"
        )
    return x[ok][:n]


def start_active(config, n):
    """Which of the n spheres take part at the start: (n,) bool, or None in a scene without a pool."""
    if not (config.inserters or config.outlets):
        return None
    count = config.spheres.active
    if count is None:
        count = 0 if config.inserters else n
    return np.arange(n) < count


def build(config: SceneConfig, base_dir=".", path="<scene>"):
    """The scene a config describes: (scene, x, v, params), in the config's dtype; `start_active` says which
    spheres take part at the start.

    Problems that only show once the numbers meet (spheres that do not fit,
    behind a wall, a dt too long for the contact) raise `ConfigError`.
    """
    try:
        return _build(config, base_dir)
    except ValueError as e:
        raise ConfigError(f"{path}: {e}") from None


def _build(config, base_dir):
    import jaxrot
    import jaxrot.laws

    walls = []
    if config.floor is not None and config.box is not None and config.floor == config.box.lower[2]:
        raise ValueError(
            f"'floor' = {config.floor:g} is the floor of [box] already (lower z = {config.box.lower[2]:g}): "
            "remove 'floor'; two identical floors would push every sphere on them twice"
        )
    if config.floor is not None:
        walls.append(jaxrot.Plane((0.0, 0.0, config.floor), (0.0, 0.0, 1.0)))
    if config.box is not None:
        box_walls = jaxrot.box_walls(config.box.lower, config.box.upper)
        walls += [w for k, w in enumerate(box_walls) if not (config.box.open_top and k == 5)]
    walls += [w.build() for w in (*config.planes, *config.cylinders, *config.sphere_walls, *config.revolutions)]

    rng = np.random.default_rng(config.seed)
    sp = config.spheres
    if sp.file is not None:
        x, radius, v = _read_sphere_file(sp.file, base_dir)
        if not np.all(radius > 0):
            raise ValueError(f"'spheres.file' = {sp.file!r}: every radius must be > 0")
        walls += [m.build(base_dir, float(radius.max())) for m in config.meshes]
    else:
        lo, hi = (sp.radius, sp.radius) if isinstance(sp.radius, (int, float)) else sp.radius
        radius = rng.uniform(lo, hi, sp.count)
        walls += [m.build(base_dir, float(radius.max())) for m in config.meshes]
        active = start_active(config, sp.count)
        if active is None or active.all():
            x = _lattice(config, radius, rng, walls)
        else:  # the spheres that take part on the lattice; the waiting ones in the first inserter's region
            x = np.zeros((sp.count, 3))
            k = int(active.sum())
            x[:k] = _lattice(config, radius[:k], rng, walls) if k else x[:k]
            first = (config.inserters or config.outlets)[0]
            x[k:] = 0.5 * (np.asarray(first.lower) + np.asarray(first.upper)) if config.inserters else 0.0
        v = np.zeros_like(x)
    if sp.speed > 0:
        d = rng.normal(size=x.shape)
        v = v + sp.speed * d / np.linalg.norm(d, axis=1, keepdims=True)
    lees_edwards = None if config.lees_edwards is None else config.lees_edwards.build()
    if lees_edwards is not None and config.lees_edwards.profile:
        v = v + lees_edwards.profile(x, config.periodic)
    mass = sp.density * 4 / 3 * math.pi * radius**3

    order = np.argsort(mass, kind="stable")
    light, light_radius = mass[order], radius[order]
    law, params = _law_and_params(config, light)
    species = None
    if isinstance(config.contact, LammpsContact) and config.contact.walls is not None:
        walls, species, params = _wall_material(config.contact, law, params, walls, radius.shape[0])

    t = config.time
    if t.dt is not None:
        dt = t.dt
    else:
        durations = []
        grains, wall = (params, params) if species is None else (jaxrot.materials.pair_params(params, 0, 0),
                                                                 jaxrot.materials.pair_params(params, 0, 1))
        if light.size > 1:
            durations.append(float(law.contact_duration(grains, light[0], light[1], light_radius[0], light_radius[1])))
        if walls:
            durations.append(float(law.contact_duration(wall, light[0], math.inf, light_radius[0], None)))
        if not durations:
            raise ValueError("'time.dt_fraction': a single sphere without walls has no contact; give time.dt")
        dt = t.dt_fraction * min(durations)
    orientation = None if config.physics.orientation == "none" else config.physics.orientation
    if sp.active is not None and sp.active > radius.shape[0]:
        raise ValueError(f"'spheres.active' = {sp.active} exceeds the {radius.shape[0]} spheres")
    scene = jaxrot.Scene(
        radius, mass, box=config.periodic, walls=walls,
        gravity=config.gravity, dt=dt, law=law, orientation=orientation,
        damping_velocity=config.physics.damping_velocity, pair_kernel=config.physics.pair_kernel,
        inserters=[spec.build(config.seed + k) for k, spec in enumerate(config.inserters)],
        outlets=[spec.build() for spec in config.outlets], species=species, lees_edwards=lees_edwards,
    )
    scene.check_params(params)
    return scene, x.astype(config.dtype), v.astype(config.dtype), params
