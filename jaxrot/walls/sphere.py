"""A spherical wall, spheres inside it (a spherical container) or outside it (a fixed ball)."""

import dataclasses

import numpy as np

from jaxrot.vector import Vec3
from jaxrot.walls.base import Wall, positive, radial_gap, ring_mesh, side, vector3


@dataclasses.dataclass(frozen=True, eq=False)
class SphereWall(Wall):
    """The sphere of `radius` about `center`, as a wall.

    Args:
      center: (3,) its centre.
      radius: r_s > 0.
      inside: True (default) for spheres inside it, False for outside.
      species, motion: see `jaxrot.walls.Wall`.

    Its `curvature_radius` is -r_s inside and r_s outside (outside it is a
    sphere of infinite mass, R_eff = R_i r_s / (R_i + r_s) as for a pair).
    """

    kind = "sphere"
    center: np.ndarray
    radius: float
    inside: bool = True

    def __post_init__(self):
        object.__setattr__(self, "center", vector3(self.center, "SphereWall center"))
        object.__setattr__(self, "radius", positive(self.radius, "SphereWall radius"))
        object.__setattr__(self, "inside", side(self.inside, "SphereWall"))
        self._check_common()

    @property
    def reference(self):
        return self.center

    @property
    def curvature_radius(self):
        return -self.radius if self.inside else self.radius

    def gap(self, r: Vec3):
        return radial_gap(r, self.radius, self.inside)

    def surface_mesh(self, center, half):
        polar = np.linspace(0, np.pi, 25)
        return ring_mesh(self.center, np.array([0.0, 0.0, 1.0]), self.radius * np.sin(polar),
                         -self.radius * np.cos(polar))
