"""An infinite plane."""

import dataclasses

import numpy as np

from jaxrot.vector import Vec3, dot
from jaxrot.walls.base import Wall, constant, _frame, unit3, vector3


@dataclasses.dataclass(frozen=True, eq=False)
class Plane(Wall):
    """An infinite plane; still unless given a `motion`.

    Args:
      point: (3,) any point on the plane.
      normal: (3,) normal pointing into the half-space where spheres live
        (normalised here).
      species, motion: see `jaxrot.walls.Wall`.
    """

    kind = "plane"
    point: np.ndarray
    normal: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "point", vector3(self.point, "Plane point"))
        if not np.any(vector3(self.normal, "Plane normal")):
            raise ValueError("Plane normal is zero; give the direction pointing towards the spheres.")
        object.__setattr__(self, "normal", unit3(self.normal, "Plane normal"))
        self._check_common()

    @property
    def reference(self):
        return self.point

    def gap(self, r: Vec3):
        n = constant(self.normal, r.x)
        return n, dot(r, n)

    def surface_mesh(self, center, half):
        n = self.normal
        c = center - ((center - self.point) @ n) * n  # the centre projected onto the plane
        t1, t2 = _frame(n)
        corners = [c + half * (s1 * t1 + s2 * t2) for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        return np.asarray(corners), np.array([[0, 1, 2, 3]])
