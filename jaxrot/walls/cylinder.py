"""An infinite circular cylinder, spheres inside it (a drum, a silo) or outside it (a post)."""

import dataclasses

import numpy as np

from jaxrot.vector import Vec3, dot
from jaxrot.walls.base import Wall, constant, positive, radial_gap, ring_mesh, side, unit3, vector3


@dataclasses.dataclass(frozen=True, eq=False)
class Cylinder(Wall):
    """The surface at distance `radius` from the line through `point` along `axis`.

    Args:
      point: (3,) a point on the axis.
      axis: (3,) the axis direction (normalised here).
      radius: the cylinder's radius r_c > 0.
      inside: True (default) for spheres inside the cylinder, False for outside.
      species, motion: see `jaxrot.walls.Wall`. A `Rigid` motion with
        angular_velocity along the axis and center on it turns the cylinder
        in place (a rotating drum).

    Its `curvature_radius` for Hertz-type laws is -2 r_c inside and 2 r_c
    outside, LAMMPS' choice for `fix wall/gran zcylinder` and cylinder
    regions (a cylinder curves in one direction only; 2 r_c is the radius of
    its mean curvature).
    """

    kind = "cylinder"
    point: np.ndarray
    axis: np.ndarray
    radius: float
    inside: bool = True

    def __post_init__(self):
        object.__setattr__(self, "point", vector3(self.point, "Cylinder point"))
        object.__setattr__(self, "axis", unit3(self.axis, "Cylinder axis"))
        object.__setattr__(self, "radius", positive(self.radius, "Cylinder radius"))
        object.__setattr__(self, "inside", side(self.inside, "Cylinder"))
        self._check_common()

    @property
    def reference(self):
        return self.point

    @property
    def curvature_radius(self):
        return -2.0 * self.radius if self.inside else 2.0 * self.radius

    def gap(self, r: Vec3):
        e = constant(self.axis, r.x)
        return radial_gap(r - e * dot(r, e), self.radius, self.inside)

    def surface_mesh(self, center, half):
        mid = (center - self.point) @ self.axis
        return ring_mesh(self.point, self.axis, np.full(2, self.radius), np.array([mid - half, mid + half]))
