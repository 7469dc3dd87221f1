"""A surface of revolution from a polyline profile: finite cylinders with or without caps, cones and
hopper funnels, discs and annuli, as one primitive.

The profile is a polyline of points (z_k, rho_k) in the meridian half-plane:
z along the axis from `point`, rho >= 0 from the axis. Each segment turns
into a band of the surface (a cylinder for constant rho, a cone, or a disc or
annulus for constant z). The surface is a thin shell, felt from both sides:
a sphere's centre, taken into the meridian plane as (z, rho), is at the
distance |P - Q| from the nearest point Q of each segment, with the normal
(P - Q)/|P - Q| turned back into 3D.

Each segment is one contact column, so a sphere in a concave corner (a
cylinder's side and its floor) touches both. Where two segments meet, a
sphere whose nearest point on one of them is the shared vertex while the
other reaches it inside its face (a convex rim) feels the face only; where
both reach the vertex, the vertex counts once (for the earlier segment). So
no contact is counted twice at a rim and rolling across a straight join
feels one face; a contact that moves across a join keeps the law's history
(`jaxrot.walls.carry_history`).
"""

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxrot.vector import Vec3, dot, safe_sqrt
from jaxrot.walls.base import Wall, constant, ring_mesh, unit3, vector3

# a contact column dropped by the ownership rule is this many times the profile's size away: no overlap, and
# finite squares in float32 (a 1e30 would overflow to inf, and a masked inf still poisons gradients)
FAR = 1e3


@dataclasses.dataclass(frozen=True, eq=False)
class Revolution(Wall):
    """The surface swept by a profile polyline turning about an axis.

    Args:
      point: (3,) the origin of the axis (z = 0 of the profile).
      axis: (3,) its direction (normalised here).
      profile: (M, 2) points (z, rho), M >= 2, rho >= 0, consecutive points
        distinct: e.g. [(0, 0), (0, 2), (5, 2)] a cup of radius 2 and height 5
        (a floor disc and the side), [(0, 0.5), (2, 2.5), (6, 2.5)] a hopper
        with an outlet of radius 0.5.
      species, motion: see `jaxrot.walls.Wall`.

    Its `curvature_radius` (for the dt check) is -2 rho_min, the smallest
    rho > 0 of the profile seen from inside: the stiffest band for Hertz. Contacts take each band's
    curvature where they are: R_eff = R_i / (1 + R_i n_rho / (2 rho_Q)) on a
    band (mean curvature; LAMMPS' -2 r_c inside a cylinder), R_i at a vertex.
    """

    kind = "revolution"
    point: np.ndarray
    axis: np.ndarray
    profile: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "point", vector3(self.point, "Revolution point"))
        object.__setattr__(self, "axis", unit3(self.axis, "Revolution axis"))
        p = np.asarray(self.profile, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
            raise ValueError(f"Revolution profile must be (M, 2) finite points (z, rho) with M >= 2, got shape "
                             f"{p.shape}.")
        if np.any(p[:, 1] < 0):
            raise ValueError(f"Revolution profile has rho < 0 at point {int(np.argmax(p[:, 1] < 0))}; rho is the "
                             "distance from the axis, >= 0.")
        if np.any(np.all(np.diff(p, axis=0) == 0, axis=1)):
            raise ValueError("Revolution profile has two equal consecutive points; remove one.")
        if np.all(p[0] == p[-1]):
            raise ValueError("Revolution profile is closed (its first point is its last); leave it open: a join "
                             "between the last and the first band would count a touch twice.")
        on_axis = (p[:-1, 1] == 0) & (p[1:, 1] == 0)
        if np.any(on_axis):
            raise ValueError(f"Revolution profile segment {int(np.argmax(on_axis))} lies on the axis (rho = 0 at both "
                             "ends): it sweeps no surface; remove it.")
        p.setflags(write=False)
        object.__setattr__(self, "profile", p)
        self._check_common()

    @classmethod
    def cylinder(cls, point, axis, radius, length, caps=(), **kw):
        """A cylinder of `radius` from z = 0 to `length` along the axis, with flat caps where
        `caps` names them: "bottom" (z = 0), "top" (z = length)."""
        bad = set(caps) - {"bottom", "top"}
        if bad:
            raise ValueError(f"caps = {caps!r}: name 'bottom' and/or 'top'.")
        if not (radius > 0 and length > 0):
            raise ValueError(f"Revolution.cylinder radius = {radius!r} and length = {length!r} must be > 0.")
        profile = [(0.0, radius), (length, radius)]
        if "bottom" in caps:
            profile = [(0.0, 0.0)] + profile
        if "top" in caps:
            profile = profile + [(length, 0.0)]
        return cls(point, axis, profile, **kw)

    @classmethod
    def cone(cls, point, axis, radii, length, **kw):
        """A cone frustum from radius radii[0] at z = 0 to radii[1] at z = length (a hopper's funnel)."""
        if not (length > 0 and min(radii) >= 0 and max(radii) > 0):
            raise ValueError(f"Revolution.cone radii = {radii!r} must be >= 0 (not both 0) and length = {length!r} "
                             "> 0.")
        return cls(point, axis, [(0.0, radii[0]), (length, radii[1])], **kw)

    @property
    def columns(self):
        return len(self.profile) - 1

    adjacent_columns = True

    @property
    def reference(self):
        return self.point

    @property
    def curvature_radius(self):
        rho = self.profile[:, 1]
        return -2.0 * float(rho[rho > 0].min()) if np.any(rho > 0) else None

    def gap(self, r: Vec3):
        """The nearest band's (normal, distance)."""
        return self.nearest_column(r)

    def columns_gap(self, r: Vec3):
        xp = np if isinstance(r.x, (np.ndarray, np.generic)) else jnp  # numpy for host-side checks
        e = constant(self.axis, r.x)
        z = dot(r, e)
        radial = r - e * z
        rho = safe_sqrt(dot(radial, radial))
        u = radial * (1.0 / (rho + (rho == 0)))  # the radial direction (0 on the axis)
        a, b = self.profile[:-1].tolist(), self.profile[1:].tolist()  # python floats: no float64 in a float32 run
        far = FAR * (1.0 + float(np.abs(self.profile).max()))
        normals, distances, inv_radii, ends = [], [], [], []
        for (za, ra), (zb, rb) in zip(a, b):
            dz, dr = zb - za, rb - ra
            s = xp.clip(((z - za) * dz + (rho - ra) * dr) / (dz * dz + dr * dr), 0.0, 1.0)
            qz, qr = za + s * dz, ra + s * dr
            pz, pr = z - qz, rho - qr
            d = safe_sqrt(pz * pz + pr * pr)
            inv = 1.0 / (d + (d == 0))
            nz, nr = pz * inv, pr * inv
            normals.append(e * nz + u * nr)
            distances.append(d)
            # the band's mean curvature where it is touched (1/r_w = n_rho / (2 rho_Q)); none at a vertex
            face = (s > 0) & (s < 1)
            inv_radii.append(xp.where(face & (qr > 0), nr / (2 * xp.where(qr > 0, qr, 1.0)), 0.0))
            ends.append((s <= 0, s >= 1, face))
        # ownership at each shared vertex k (end of segment k-1, start of segment k)
        for k in range(1, len(distances)):
            at_end, at_start = ends[k - 1][1], ends[k][0]
            face_prev, face_next = ends[k - 1][2], ends[k][2]
            drop_prev = at_end & face_next  # the next segment's face owns it
            drop_next = at_start & (face_prev | at_end)  # the previous segment's face, or the vertex once
            distances[k - 1] = xp.where(drop_prev, far, distances[k - 1])
            distances[k] = xp.where(drop_next, far, distances[k])
        return normals, distances, inv_radii

    def surface_mesh(self, center, half):
        points, quads = ring_mesh(self.point, self.axis, self.profile[:, 1], self.profile[:, 0])
        return points, quads
