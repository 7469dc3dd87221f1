"""LAMMPS' `pair_style gran/hooke/history` and `gran/hertz/history`: a Cundall-Strack tangential spring.

For a contact of overlap delta, normal n = x_hat_ij, effective mass m_eff and
effective radius R_eff = R_i R_j / (R_i + R_j) (a wall: m_i, R_i):

- normal: F_n = p (kn delta - m_eff gamman n.v_ij) n, with p = 1 (hooke) or
  p = sqrt(delta R_eff) (hertz); `limit_damping` clamps it at zero;
- the shear displacement xi (the history, a Vec3 per contact) grows by
  v_s dt each step (v_s the surface velocity, as in the lecture's law), then
  loses its normal component; F_t = -p (kt xi + m_eff gammat v_s);
- Coulomb: where |F_t| > xmu |F_n|, F_t is scaled to xmu |F_n| and xi reset to
  (xmu |F_n| / |F_t|) (xi + m_eff gammat v_s / kt) - m_eff gammat v_s / kt,
  the displacement that gives the capped force; where the scaled xi was zero
  (|xi| = 0 before the projection), F_t is zero;
- xi is zero while a contact is open, and follows its partner across
  neighbour-list rebuilds (LAMMPS' fix NEIGH_HISTORY does the same).

This is the arithmetic of LAMMPS' `PairGranHookeHistory::compute` and
`PairGranHertzHistory::compute` (src/GRANULAR, 2025), with its meaning of every
coefficient: gamman, gammat in 1/time (times m_eff), kn, kt in force/length
(hooke) or force/area (hertz). The first force evaluation (`Scene.init`) does
not advance xi (dt = 0), as LAMMPS' setup does not. With
`Scene(damping_velocity="half_step")` the forces see the velocities LAMMPS'
velocity Verlet gives them; `benchmarks/peer/compare_laws.py` measures the
agreement (`benchmarks/results/lammps_laws.md`).
"""

import dataclasses
import math
from typing import Any

import jax.numpy as jnp

from jaxrot.laws.base import ContactLaw, effective_mass, param, params_dataclass
from jaxrot.vector import Vec3, dot, safe_norm, safe_sqrt

NORMAL_CHOICES = ("hooke", "hertz")


@params_dataclass
class GranParams:
    """Coefficients of LAMMPS' gran/hooke/history and gran/hertz/history, with LAMMPS' names and meaning."""

    kn: Any = param(doc="normal stiffness [force / length] (hooke), [force / area] (hertz)")
    kt: Any = param(0.0, doc="tangential stiffness, the units of kn")
    gamman: Any = param(0.0, doc="normal damping [1 / time], times the pair's effective mass")
    gammat: Any = param(0.0, doc="tangential damping [1 / time], times the pair's effective mass")
    xmu: Any = param(0.0, doc="Coulomb coefficient [dimensionless]")


@dataclasses.dataclass(frozen=True)
class GranHistory(ContactLaw):
    """LAMMPS gran/hooke/history (normal="hooke") or gran/hertz/history (normal="hertz"); module docstring.

    Attributes:
      normal: "hooke" or "hertz".
      limit_damping: clamp the normal force at zero (LAMMPS' keyword of that name).
      dt_overlap: the overlap, as a fraction of R_eff, at which the Hertz
        stiffness kn sqrt(delta R_eff) sets the contact duration of the dt check
        (a Hertz contact is stiffer the deeper it goes).
    """

    normal: str = "hooke"
    limit_damping: bool = False
    dt_overlap: float = 0.05

    Params = GranParams

    def __post_init__(self):
        if self.normal not in NORMAL_CHOICES:
            raise ValueError(f"normal = {self.normal!r}; choose one of {NORMAL_CHOICES}.")
        if not (isinstance(self.dt_overlap, (int, float)) and 0 < self.dt_overlap < 1):
            raise ValueError(f"dt_overlap = {self.dt_overlap!r} must be a number in (0, 1).")

    def init_history(self, shape, dtype):
        z = jnp.zeros(shape, dtype)
        return Vec3(z, z, z)

    def _poly(self, c):
        if self.normal == "hooke":
            return 1.0
        return safe_sqrt(jnp.maximum(c.overlap, 0.0) * c.radius_eff)

    def _needs_masses(self, c):
        if c.mass_eff is None:
            raise ValueError("GranHistory needs the contacts' effective masses (pair_contacts(..., mass=...)).")

    def normal_force(self, c, p):
        """|F_n| along x_hat, S: p (kn delta - m_eff gamman v_n), clamped at 0 with limit_damping."""
        self._needs_masses(c)
        f_n = self._poly(c) * (p.kn * c.overlap - c.mass_eff * p.gamman * c.normal_velocity())
        return jnp.maximum(f_n, 0.0) if self.limit_damping else f_n

    def block(self, c, p, shear, dt):
        n = c.normal
        poly = self._poly(c)
        f_n = self.normal_force(c, p)
        v_s = c.surface_velocity()
        shear = Vec3(*shear) + v_s * dt
        held = safe_norm(shear) != 0  # |xi| before the projection, as LAMMPS tests it
        shear = shear - n * dot(n, shear)
        drag = c.mass_eff * p.gammat
        f_t = (shear * p.kt + v_s * drag) * -poly
        fs = safe_norm(f_t)
        cap = p.xmu * jnp.abs(f_n)
        slip = fs > cap
        ratio = jnp.where(slip, cap / jnp.where(fs > 0, fs, 1.0), 1.0)
        # at slip: the displacement whose force is the capped one (none without a spring)
        lag = v_s * (drag / jnp.where(p.kt > 0, p.kt, 1.0))
        rescaled = (shear + lag) * ratio - lag
        shear = Vec3(*(jnp.where(slip & held, r, s) for r, s in zip(rescaled, shear)))
        f_t = f_t * jnp.where(slip & ~held, 0.0, ratio)
        return n * f_n + f_t, f_t, shear

    def contact_duration(self, params, mass_i, mass_j=math.inf, radius_i=None, radius_j=None):
        """pi / omega_d of the spring-dashpot with the contact's stiffness (Hertz: at dt_overlap x R_eff)."""
        m = float(effective_mass(mass_i, mass_j))
        poly = 1.0
        if self.normal == "hertz":
            r_eff = radius_i if radius_j is None else radius_i * radius_j / (radius_i + radius_j)
            poly = self.dt_overlap**0.5 * r_eff
        k, beta = float(params.kn) * poly / m, 0.5 * float(params.gamman) * poly
        if k <= 0:
            return math.inf
        return math.pi / math.sqrt(k - beta**2 if beta**2 < k else k)

    def elastic_energy(self, c, p, shear=()):
        """The normal spring's energy (1/2 kn delta^2; Hertz 2/5 kn sqrt(R_eff) delta^(5/2)) and the
        tangential spring's, 1/2 p kt |xi|^2."""
        delta = jnp.maximum(c.overlap, 0.0)
        if self.normal == "hooke":
            normal = 0.5 * p.kn * delta**2
        else:
            normal = 0.4 * p.kn * safe_sqrt(c.radius_eff) * delta**2.5
        tangential = 0.5 * self._poly(c) * p.kt * dot(shear, shear)
        return jnp.where(c.mask, normal + tangential, 0.0)

    def sliding(self, c, p, shear=()):
        """Contacts at the Coulomb cap after this step's update (the fresh xi of a new contact: its v_s dt
        is not known here, so the trial force is the damping alone)."""
        drag = c.mass_eff * p.gammat
        trial = safe_norm((Vec3(*shear) * p.kt + c.surface_velocity() * drag) * self._poly(c))
        return c.mask & (trial > p.xmu * jnp.abs(self.normal_force(c, p)))


def from_lammps(text):
    """(law, params) from a LAMMPS pair_style line: "gran/hooke/history kn kt gamman gammat xmu dampflag
    [limit_damping]" or the same for gran/hertz/history, with LAMMPS' NULL defaults (kt = 2/7 kn,
    gammat = gamman / 2) and dampflag 0 meaning gammat = 0."""
    words = text.split()
    styles = {"gran/hooke/history": "hooke", "gran/hertz/history": "hertz"}
    if not words or words[0] not in styles:
        raise ValueError(f"{text!r}: give a pair_style line starting with one of {sorted(styles)}.")
    args, limit = words[1:], False
    if args and args[-1] == "limit_damping":
        args, limit = args[:-1], True
    if len(args) != 6:
        raise ValueError(f"{text!r}: {words[0]} takes kn kt gamman gammat xmu dampflag [limit_damping].")

    def number(word, name):
        try:
            return float(word)
        except ValueError:
            raise ValueError(f"{text!r}: {name} = {word!r} is not a number.") from None

    kn = number(args[0], "kn")
    kt = 2.0 / 7.0 * kn if args[1] == "NULL" else number(args[1], "kt")
    gamman = number(args[2], "gamman")
    gammat = 0.5 * gamman if args[3] == "NULL" else number(args[3], "gammat")
    xmu = number(args[4], "xmu")
    if args[5] not in ("0", "1"):
        raise ValueError(f"{text!r}: dampflag = {args[5]!r} must be 0 or 1.")
    if args[5] == "0":
        gammat = 0.0
    law = GranHistory(normal=styles[words[0]], limit_damping=limit)
    params = GranParams(kn=kn, kt=kt, gamman=gamman, gammat=gammat, xmu=xmu)
    law.check_params(params)
    return law, params
