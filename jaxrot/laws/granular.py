"""LAMMPS' `pair_style granular`: normal, damping, tangential, rolling and twisting sub-models.

One contact of overlap delta, normal n = x_hat_ij, effective radius R and mass
m (a wall: R_i, m_i), relative velocity v_ij and spin omega_ij = omega_i - omega_j:

- contact radius a = sqrt(delta R) (`jkr`: the root of delta = a^2 / R -
  2 sqrt(pi gamma a / E*), LAMMPS' closed form);
- normal, elastic part F_ne: `hooke` kn delta; `hertz` kn a delta;
  `hertz/material` and `dmt` (4/3) E* a delta with E* = E / (2 (1 - nu^2))
  (two spheres of one material, or a sphere and a wall of it); `dmt` less the
  pull-off force 4 pi gamma R (gamma = `cohesion`, a surface energy); `jkr`
  (4/3) E* a^3 / R - 4 sqrt(pi gamma E*) a^(3/2), whose least value is the
  pull-off force -3 pi gamma R: a JKR contact forms at touching and its neck
  holds on past it (`ContactLaw.beyond_contact`, a "touch" history) until
  delta < -d_po, d_po = cbrt(3 pi^2 / 16) (R gamma^2 / E*^2)^(1/3), where that
  force is reached (the scene lists pairs to half the skin past touching and
  refuses parameters whose d_po exceeds it; a neck is not carried across the
  columns of a Revolution or a mesh, so those walls are refused with jkr);
  worked in JKR's own units (float32 holds micron grains), cohesion = 0 is
  Hertz's force;
- damping F_d = -eta v_n, v_n = n . v_ij, with eta: `velocity` damp;
  `mass_velocity` damp m; `viscoelastic` damp m a; `tsuji`
  alpha(e) sqrt(m F_ne / delta), where damp is the restitution e and alpha the
  sixth-order fit of Marshall (2009, eq. 53) (LAMMPS 22 Jul 2025; later
  versions multiply alpha by sqrt(2));
- F_n = F_ne + F_d (clamped at 0 with `limit_damping`); the Coulomb limits use
  F_crit = |F_n| (`dmt`, `jkr`: |F_ne + 2 F_pulloff|);
- tangential, with v_t the surface velocity (`Contacts.surface_velocity`) and
  its damping eta_t = xt eta: `linear_nohistory` F_t = -min(mu F_crit,
  eta_t |v_t|) v_t / |v_t|; `linear_history` and `mindlin` a displacement xi
  (history) that is turned into the tangent plane keeping its length, grows by
  v_t dt, and gives F_t = -k xi - eta_t v_t with k = kt (`linear_history`) or
  kt a (`mindlin`; kt = 8 G*, G* = E / (4 (2 - nu) (1 + nu)), where kt is NULL);
  at |F_t| > mu F_crit the force is scaled to that and xi set to the
  displacement that gives it; `mindlin_rescale` also shrinks xi by a / a_prev
  when the contact unloads;
- rolling `sds`: a displacement xi_r growing by v_r dt, v_r = R (omega_ij x n),
  F_r = -k_roll xi_r - gamma_roll v_r capped at mu_roll F_crit the same way;
  torque R n x F_r on i. Two more, not in LAMMPS, for angle-of-repose work
  (Ai et al., Powder Technol. 206, 2011): `constant`, a constant directional
  torque (their model A; EDEM's and JaxDEM's), F_r = -mu_roll F_crit
  v_r / |v_r|; `epsd2`, the elastic-plastic spring (their model C, LIGGGHTS'
  epsd2), the sds spring with k_roll = 2.25 k_n mu_roll^2 (k_n = dF_ne/ddelta,
  the normal stiffness: a rotational stiffness 2.25 k_n mu_roll^2 R^2) and no
  damping;
- twisting `sds`: an angle growing by (omega_ij . n) dt, M = -k_twist angle -
  gamma_twist (omega_ij . n) capped at mu_twist F_crit; `marshall` the same
  with k = kt a^2 / 2, gamma = eta_t a^2 / 2, mu = 2/3 mu a; torque M n on i.

F_t acts at R_i - delta/2 from the centre of i for a pair, at R_i for a wall
(LAMMPS' lever arms), with the surface velocity of `Scene(contact_arm="radius")`.
A contact's history is zero while it is open and follows its partner across
neighbour-list rebuilds. This is the arithmetic of LAMMPS' `GranularModel` and
its sub-models (src/GRANULAR, 2025) with their meaning of every coefficient;
`benchmarks/peer/compare_laws.py` measures the agreement
(`benchmarks/results/lammps_laws.md`). `from_lammps` reads a pair_coeff text.
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot.laws.base import ContactLaw, effective_mass, is_concrete, param, param_names, params_dataclass
from jaxrot.vector import Vec3, cross, dot, safe_norm, safe_sqrt

NORMAL = {"hooke": 2, "hertz": 2, "hertz/material": 3, "dmt": 4, "jkr": 4}  # model -> number of coefficients
COHESIVE = ("dmt", "jkr")
JKR_PREFIX = 1.2277228507842888  # cbrt(3 pi^2 / 16): the pull-off distance's
DAMPING = ("velocity", "mass_velocity", "viscoelastic", "tsuji")
TANGENTIAL = {"linear_nohistory": 2, "linear_history": 3, "mindlin": 3, "mindlin_rescale": 3}
# model -> the GranularParams it reads, in LAMMPS' coefficient order (constant and epsd2 are not LAMMPS')
ROLLING = {"none": (), "sds": ("k_roll", "gamma_roll", "mu_roll"), "constant": ("mu_roll",), "epsd2": ("mu_roll",)}
TWISTING = {"none": (), "sds": ("k_twist", "gamma_twist", "mu_twist"), "marshall": ()}
EPSILON = 1e-10  # LAMMPS': below it a history vector already lies in the tangent plane


@params_dataclass
class GranularParams:
    """Coefficients of LAMMPS' pair granular; the law's options say which it uses (the rest stay 0)."""

    kn: Any = param(0.0, doc="normal stiffness: hooke [force / length], hertz [force / area]")
    E: Any = param(0.0, doc="Young's modulus [pressure] (hertz/material, dmt, jkr)")
    nu: Any = param(0.0, doc="Poisson's ratio [dimensionless] (hertz/material, dmt, jkr)")
    cohesion: Any = param(0.0, doc="surface energy [energy / area] (dmt, jkr)")
    damp: Any = param(0.0, doc="normal damping eta_n0 (units by the damping model); tsuji: the restitution")
    kt: Any = param(0.0, doc="tangential stiffness: linear_history [force / length], mindlin [force / area]")
    xt: Any = param(0.0, doc="tangential damping as a multiple of the normal damping [dimensionless]")
    mu: Any = param(0.0, doc="sliding friction coefficient [dimensionless]")
    k_roll: Any = param(0.0, doc="rolling stiffness [force / length] (rolling sds)")
    gamma_roll: Any = param(0.0, doc="rolling damping [force / velocity] (rolling sds)")
    mu_roll: Any = param(0.0, doc="rolling friction coefficient [dimensionless] (rolling sds)")
    k_twist: Any = param(0.0, doc="twisting stiffness [torque / angle] (twisting sds)")
    gamma_twist: Any = param(0.0, doc="twisting damping [torque / angular velocity] (twisting sds)")
    mu_twist: Any = param(0.0, doc="twisting friction coefficient [length] (twisting sds)")


def _rotate_rescale(h, n):
    """h turned into the plane normal to n, keeping its length (zero if h lies along n)."""
    length = safe_norm(h)
    h = h - n * dot(h, n)
    projected = safe_norm(h)
    return h * jnp.where(projected > 0, length / jnp.where(projected > 0, projected, 1.0), 0.0)


def _where(cond, a: Vec3, b: Vec3):
    return Vec3(*(jnp.where(cond, x, y) for x, y in zip(a, b)))


def _inv(k):
    """1 / k, 0 where k = 0 (a rescale that divides by a zero stiffness has nothing to rescale)."""
    return jnp.where(k != 0, 1.0 / jnp.where(k != 0, k, 1.0), 0.0)


def _smooth_cap(fmag, crit, smoothing):
    """crit / smax(fmag, crit), the soft form of min(1, crit / fmag) (`jaxrot.laws.smooth`'s smooth maximum);
    1 where both are 0."""
    total = fmag + crit
    safe = total > 0
    t = jnp.where(safe, total, 1.0)  # double where: no 0/0 in value or gradient
    smax = 0.5 * (t + jnp.sqrt((fmag - crit) ** 2 + (smoothing * t) ** 2))
    return jnp.where(safe, crit / smax, 1.0)


def _spring_dashpot(h, rate, k, gamma, crit, dt, update, smoothing=0.0):
    """One history spring-dashpot of LAMMPS' granular models (tangential, rolling).

    h: displacement (Vec3), already in the tangent plane; rate: its velocity;
    force -k h - gamma rate, capped at crit. Returns (force, new h, the
    damping force): at the cap, h becomes the displacement whose spring plus
    the damping gives the capped force; a zero h gives a zero force. With
    smoothing > 0 the force is scaled by the soft cap crit / smax(|f|, crit)
    everywhere (below the cap by 1 - O(smoothing^2), so a sticking contact's
    force depends on mu), h is reset as in the exact law.
    """
    h = h + rate * (dt * update)
    damping = rate * -gamma
    f = h * -k + damping
    fmag = safe_norm(f)
    slip = fmag > crit
    held = safe_norm(h) != 0
    if smoothing:
        scale = _smooth_cap(fmag, crit, smoothing)
    else:
        scale = jnp.where(slip, crit / jnp.where(slip, fmag, 1.0), 1.0)
    capped = f * jnp.where(slip & ~held, 0.0, scale)
    h = _where(slip & held, (capped - damping) * -_inv(k), h)
    return capped, h, damping


@dataclasses.dataclass(frozen=True)
class Granular(ContactLaw):
    """LAMMPS pair granular with the sub-models named by the options (module docstring).

    Attributes:
      normal: "hooke", "hertz", "hertz/material", "dmt" or "jkr".
      damping: "velocity", "mass_velocity", "viscoelastic" (LAMMPS' default) or "tsuji".
      tangential: "linear_nohistory", "linear_history", "mindlin" or "mindlin_rescale".
      kt_from_material: mindlin's kt = 8 G* from E and nu (LAMMPS' NULL kt).
      rolling: "none", "sds", "constant" or "epsd2".
      twisting: "none", "sds" or "marshall".
      limit_damping: clamp the normal force at zero.
      smoothing: 0 (LAMMPS' law), or eps > 0: the Coulomb caps of the tangential and rolling springs
        become soft (`_smooth_cap`, the smooth maximum of `jaxrot.laws.smooth`), so that a sticking
        contact's force depends on mu and mu_roll (by O(eps^2)) and gradients see them; a different
        model, converging to the exact one as eps -> 0 (`tests/test_granular.py`).
      dt_overlap: the overlap, as a fraction of R, at which a Hertz contact's
        stiffness sets the contact duration of the dt check.
    """

    normal: str = "hertz/material"
    damping: str = "viscoelastic"
    tangential: str = "mindlin"
    kt_from_material: bool = False
    rolling: str = "none"
    twisting: str = "none"
    limit_damping: bool = False
    smoothing: float = 0.0
    dt_overlap: float = 0.05

    Params = GranularParams

    def __post_init__(self):
        for name, choices in (("normal", NORMAL), ("damping", DAMPING), ("tangential", TANGENTIAL),
                              ("rolling", ROLLING), ("twisting", TWISTING)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} = {getattr(self, name)!r}; choose one of {tuple(choices)}.")
        if self.kt_from_material and not (self.tangential.startswith("mindlin") and self.material):
            raise ValueError("kt_from_material needs a mindlin tangential model and a material normal model "
                             "(hertz/material, dmt or jkr), whose E and nu give kt.")
        if self.damping == "tsuji" and self.normal in COHESIVE:
            raise ValueError(f"tsuji damping cannot be used with the cohesive {self.normal} normal model (as in "
                             "LAMMPS).")
        if self.limit_damping and self.normal in COHESIVE:
            raise ValueError(f"limit_damping cannot be used with the cohesive {self.normal} normal model (as in "
                             "LAMMPS).")
        smoothing = self.smoothing
        if isinstance(smoothing, bool) or not (isinstance(smoothing, (int, float)) and 0 <= smoothing < 1):
            raise ValueError(f"smoothing = {self.smoothing!r} must be a number in [0, 1) (0: the exact law).")
        if self.smoothing and self.tangential == "linear_nohistory":
            raise ValueError("smoothing softens the history springs' caps; linear_nohistory has none (use "
                             "jaxrot.laws.SmoothSpringDashpotHaffWerner for a smooth history-free law).")
        if not (isinstance(self.dt_overlap, (int, float)) and 0 < self.dt_overlap < 1):
            raise ValueError(f"dt_overlap = {self.dt_overlap!r} must be a number in (0, 1).")

    @property
    def material(self):
        return self.normal in ("hertz/material", "dmt", "jkr")

    @property
    def beyond_contact(self):  # a JKR neck holds on past touching, to the pull-off distance
        return self.normal == "jkr"

    # -- which parameters the options use ---------------------------------

    def used_params(self):
        """The names of the parameters these options read."""
        used = {"damp", "mu", "xt"}
        used |= {"E", "nu"} if self.material else {"kn"}
        if self.normal in COHESIVE:
            used.add("cohesion")
        if self.tangential != "linear_nohistory" and not self.kt_from_material:
            used.add("kt")
        return used | set(ROLLING[self.rolling]) | set(TWISTING[self.twisting])

    def check_params(self, params):
        super().check_params(params)
        unused = [n for n in param_names(params) if n not in self.used_params()
                  and _nonzero(getattr(params, n))]
        if unused:
            raise ValueError(f"GranularParams sets {unused}, which the law {self!r} does not use; "
                             "leave them 0 or choose the sub-model that uses them.")
        if self.material and is_concrete(params.nu) and not (float(np.max(params.nu)) < 0.5):
            raise ValueError(f"GranularParams.nu = {params.nu}: Poisson's ratio must be below 0.5.")
        if self.damping == "tsuji" and is_concrete(params.damp) and not (0 < float(np.min(params.damp)) <= 1):
            raise ValueError(f"GranularParams.damp = {params.damp}: with tsuji damping it is the coefficient of "
                             "restitution, in (0, 1].")
        needed = ("E",) if self.material else ("kn",)
        for name in needed:
            if is_concrete(getattr(params, name)) and not float(np.min(getattr(params, name))) > 0:
                raise ValueError(f"GranularParams.{name} = {getattr(params, name)} must be > 0 for normal "
                                 f"{self.normal!r}.")

    def mix(self, a, b):
        """LAMMPS' pair granular mixing: E* = 1 / ((1 - nu_a^2) / E_a + (1 - nu_b^2) / E_b) (stored as the E that
        gives it with the mixed nu, E = 2 (1 - nu^2) E*), every other parameter the geometric mean. (With a NULL
        Mindlin kt LAMMPS takes 8 G* of unlike species from the mixed E* itself; here 8 G* comes from the pair's
        E and nu, as for like species: give kt to match LAMMPS there.)"""
        mixed = super().mix(a, b)
        if not self.material:
            return mixed
        e_star = 1.0 / ((1 - float(a.nu) ** 2) / float(a.E) + (1 - float(b.nu) ** 2) / float(b.E))
        return dataclasses.replace(mixed, E=2.0 * (1.0 - float(mixed.nu) ** 2) * e_star)

    # -- the physics -------------------------------------------------------

    def stiffness(self, p):
        """kn (hooke, hertz), or (4/3) E* of one material (hertz/material, dmt, jkr)."""
        if self.material:
            return 4.0 / 3.0 * p.E / (2.0 * (1.0 - p.nu**2))
        return p.kn

    def tangential_stiffness(self, p):
        """kt, or 8 G* from E and nu with kt_from_material."""
        if self.kt_from_material:
            return 8.0 * p.E / (4.0 * (2.0 - p.nu) * (1.0 + p.nu))
        return p.kt

    def _damping_coefficient(self, p):
        """LAMMPS' damp after its setup: tsuji's alpha(e) (Marshall 2009, eq. 53)."""
        if self.damping != "tsuji":
            return p.damp
        e = p.damp
        alpha = 1.2728 - 4.2783 * e + 11.087 * e**2 - 22.348 * e**3 + 27.467 * e**4 - 18.022 * e**5 + 4.8218 * e**6
        return alpha

    def init_history(self, shape, dtype):
        z = jnp.zeros(shape, dtype)
        history = {"touch": z} if self.beyond_contact else {}  # 1 while a JKR contact holds
        if self.tangential != "linear_nohistory":
            history["shear"] = Vec3(z, z, z)
        if self.tangential == "mindlin_rescale":
            history["a_prev"] = z
        if self.rolling in ("sds", "epsd2"):
            history["roll"] = Vec3(z, z, z)
        if self.twisting != "none":
            history["twist"] = z
        return history

    # -- JKR (Johnson, Kendall & Roberts 1971), in LAMMPS' form: E* = E / (2 (1 - nu^2)), gamma = cohesion;
    # the contact radius a solves delta = a^2 / R - 2 sqrt(pi gamma a / E*), F_ne = (4/3) E* a^3 / R
    # - 4 sqrt(pi gamma E*) a^(3/2); a contact forms at touching and holds until delta < -pull-off distance

    def pulloff_distance(self, p, r_eff, xp=jnp):
        """JKR's pull-off distance [length]: cbrt(3 pi^2 / 16) (R gamma^2 / E*^2)^(1/3) (xp: jnp, or np for
        concrete values)."""
        e_star = 0.75 * self.stiffness(p)
        return JKR_PREFIX * xp.cbrt(r_eff * p.cohesion**2 / e_star**2)

    def touching(self, c, p, history):
        if not self.beyond_contact:
            return super().touching(c, p, history)
        held = (history["touch"] > 0) & (c.overlap > -self.pulloff_distance(p, c.radius_eff))
        return c.mask | held

    def reach(self, params, radius_eff):
        if not self.beyond_contact:
            return super().reach(params, radius_eff)
        # numpy: concrete values, also where a user's trace closed over them
        concrete = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf, float), params)
        return float(np.max(self.pulloff_distance(concrete, radius_eff, np)))

    def _jkr(self, p, r_eff, delta, mask):
        """(cohesive, contact radius a, F_ne, the neck's energy U(a) - U(a_touch)), S each, for JKR;
        where cohesion = 0 (cohesive False) the callers take Hertz's values instead.

        Worked in the units a_c = (pi gamma R^2 / E*)^(1/3), delta_c = a_c^2 / R and pi gamma R, where
        the numbers stay of order one for any grain size (float32 too): with alpha = a / a_c the relation
        is delta / delta_c = alpha^2 - 2 sqrt(alpha), solved by LAMMPS' closed form
        (gran_normal_jkr_contact_radius at R = E* = 1, gamma = 1 / pi); F_ne = pi gamma R ((4/3) alpha^3
        - 4 alpha^(3/2)); U = pi gamma a_c^2 u(alpha), u = (8/15) alpha^5 - (8/3) alpha^(7/2) + 2 alpha^2,
        less u at touching (alpha^3 = 4). Where gamma = 0 the values are those of a stand-in gamma (finite,
        so that no gradient is NaN where the callers select Hertz's); candidates not in contact get alpha
        at touching.
        """
        e_star = 0.75 * self.stiffness(p)
        cohesive = p.cohesion > 0
        gamma = jnp.where(cohesive, p.cohesion, 1.0)
        a_c = jnp.cbrt(math.pi * gamma * r_eff**2 / e_star)
        x = jnp.where(mask, delta, 0.0) * r_eff / (a_c * a_c)  # delta / delta_c
        x3 = x * x * x
        t4 = jnp.cbrt(27.0 + 8.0 * x3 + 3.0 * math.sqrt(3.0) * safe_sqrt(jnp.maximum(27.0 + 16.0 * x3, 0.0)))
        t5 = 4.0 * x * x / t4 + t4
        t6 = safe_sqrt(jnp.maximum(2.0 * x + t5, 0.0))
        alpha = (t6 + safe_sqrt(jnp.maximum(4.0 * x - t5 + 6.0 * math.sqrt(6.0) / t6, 0.0))) / math.sqrt(6.0)
        root = jnp.sqrt(alpha)

        def u(alpha, root):
            return 8.0 / 15.0 * alpha**5 - 8.0 / 3.0 * alpha**3 * root + 2.0 * alpha**2

        touch = 4.0 ** (1.0 / 3.0)
        force = math.pi * gamma * r_eff * (4.0 / 3.0 * alpha**3 - 4.0 * alpha * root)
        energy = math.pi * gamma * a_c * a_c * (u(alpha, root) - u(touch, math.sqrt(touch)))
        return cohesive, a_c * alpha, force, energy

    def _normal(self, c, p):
        """(contact radius a, elastic F_ne, damping prefactor eta, F_n, F_crit), S each."""
        if c.mass_eff is None:
            raise ValueError("Granular needs the contacts' effective masses (pair_contacts(..., mass=...)).")
        delta, r_eff, m = c.overlap, c.radius_eff, c.mass_eff
        k = self.stiffness(p)
        a = safe_sqrt(jnp.maximum(delta, 0.0) * r_eff)
        f_e = k * delta if self.normal == "hooke" else k * a * delta
        pulloff = 0.0
        if self.normal == "jkr":  # Hertz's a and f_e where cohesion = 0
            cohesive, a_jkr, f_jkr, _ = self._jkr(p, r_eff, delta, c.mask)
            a, f_e = jnp.where(cohesive, a_jkr, a), jnp.where(cohesive, f_jkr, f_e)
            pulloff = 3.0 * math.pi * p.cohesion * r_eff
        if self.normal == "dmt":
            pulloff = 4.0 * math.pi * p.cohesion * r_eff
            f_e = f_e - pulloff
        damp = self._damping_coefficient(p)
        if self.damping == "velocity":
            eta = damp * jnp.ones_like(delta)
        elif self.damping == "mass_velocity":
            eta = damp * m
        elif self.damping == "viscoelastic":
            eta = damp * m * a
        else:  # tsuji: sqrt(m F_ne / delta), guarded as LAMMPS does
            positive = delta > 0
            eta = damp * safe_sqrt(jnp.where(positive, jnp.maximum(m * f_e / jnp.where(positive, delta, 1.0), 0.0),
                                             0.0))
        f_n = f_e - eta * c.normal_velocity()
        if self.limit_damping:
            f_n = jnp.maximum(f_n, 0.0)
        crit = jnp.abs(f_e + 2.0 * pulloff) if self.normal in COHESIVE else jnp.abs(f_n)
        return a, f_e, eta, f_n, crit

    def block(self, c, p, history, dt):
        n = c.normal
        update = 1.0 if not isinstance(dt, (int, float)) else float(dt != 0)  # LAMMPS' history_update
        a, f_e, eta, f_n, crit = self._normal(c, p)
        v_t = c.surface_velocity()
        eta_t = p.xt * eta
        cap = p.mu * crit
        new = dict(history)
        if self.beyond_contact:  # in contact now (the mask is the law's, `touching`), at setup too (LAMMPS')
            new["touch"] = jnp.where(c.mask, jnp.ones_like(c.overlap), 0.0)

        # tangential
        if self.tangential == "linear_nohistory":
            speed = safe_norm(v_t)
            f_t = v_t * -(jnp.minimum(cap, eta_t * speed) * _inv(speed))
        else:
            k_t = self.tangential_stiffness(p)
            k = k_t if self.tangential == "linear_history" else k_t * a
            h = Vec3(*history["shear"])
            if self.tangential == "mindlin_rescale":  # unloading shrinks the displacement with a
                shrink = a < history["a_prev"]
                h = h * jnp.where(shrink, a / jnp.where(shrink, history["a_prev"], 1.0), 1.0)
                new["a_prev"] = jnp.where(update > 0, a, history["a_prev"])
            turn = (jnp.abs(dot(h, n)) * k > EPSILON * cap) & (update > 0)
            h = _where(turn, _rotate_rescale(h, n), h)
            f_t, new["shear"], _ = _spring_dashpot(h, v_t, k, eta_t, cap, dt, update, self.smoothing)

        force = n * f_n + f_t
        # LAMMPS' lever arms: R_i - delta/2 for a pair, R_i for a wall; forces adds -c.arm n x F_t
        lever = c.radius_i if c.wall else c.radius_i - 0.5 * c.overlap
        torque = cross(n, f_t) * (c.arm - lever)

        if self.rolling != "none":
            v_r = cross(c.omega_ij, n) * c.radius_eff
            crit_r = p.mu_roll * crit
            if self.rolling == "constant":
                speed = safe_norm(v_r)
                f_r = v_r * -(crit_r * _inv(speed))
            else:
                if self.rolling == "sds":
                    k_r, gamma_r = p.k_roll, p.gamma_roll
                else:  # epsd2: the normal stiffness dF_ne/ddelta sets the spring
                    k_n = self.stiffness(p) if self.normal == "hooke" else 1.5 * self.stiffness(p) * a
                    k_r, gamma_r = 2.25 * k_n * p.mu_roll**2, 0.0
                h = Vec3(*history["roll"])
                turn = (jnp.abs(dot(h, n)) * k_r > EPSILON * crit_r) & (update > 0)
                h = _where(turn, _rotate_rescale(h, n), h)
                f_r, h, _ = _spring_dashpot(h, v_r, k_r, gamma_r, crit_r, dt, update, self.smoothing)
                new["roll"] = h if update else history["roll"]  # LAMMPS keeps the rolling history at setup
            torque = torque + cross(n, f_r) * c.radius_eff

        if self.twisting != "none":
            w_n = dot(c.omega_ij, n)
            if self.twisting == "marshall":
                k_tw, g_tw, mu_tw = 0.5 * self.tangential_stiffness(p) * a**2, 0.5 * eta_t * a**2, 2.0 / 3.0 * p.mu * a
            else:
                k_tw, g_tw, mu_tw = p.k_twist, p.gamma_twist, p.mu_twist
            angle = history["twist"] + w_n * (dt * update)
            m_tw = -k_tw * angle - g_tw * w_n
            sign = jnp.sign(w_n)
            m_crit = mu_tw * crit
            slip = jnp.abs(m_tw) > m_crit
            new["twist"] = jnp.where(slip, (m_crit * sign - g_tw * w_n) * _inv(k_tw), angle)
            torque = torque + n * jnp.where(slip, -m_crit * sign, m_tw)

        return force, f_t, new, torque

    def contact_duration(self, params, mass_i, mass_j=math.inf, radius_i=None, radius_j=None):
        """pi sqrt(m / k) with the contact's stiffness (Hertz: at dt_overlap x R), undamped."""
        m = float(effective_mass(mass_i, mass_j))
        k = float(self.stiffness(params))
        if self.normal != "hooke":
            r_eff = radius_i if radius_j is None else radius_i * radius_j / (radius_i + radius_j)
            k *= self.dt_overlap**0.5 * r_eff
        return math.inf if k <= 0 else math.pi * math.sqrt(m / k)

    def elastic_energy(self, c, p, history=()):
        """The springs' energy: normal (1/2 kn delta^2, or (2/5) k sqrt(R) delta^(5/2), dmt less the
        pull-off's F delta; jkr the integral of F_ne d delta from touching, delta = 0: U(a) - U(a_0) with
        U(a) = (8/15) E* a^5 / R^2 - (8/3) sqrt(pi gamma E*) a^(7/2) / R + 2 pi gamma a^2, a_0^3 =
        4 pi gamma R^2 / E*, positive past touching, and lost when the neck breaks), tangential
        1/2 k |xi|^2, rolling 1/2 k_roll |xi_r|^2, twisting 1/2 k angle^2."""
        delta = jnp.maximum(c.overlap, 0.0)
        k = self.stiffness(p)
        a = safe_sqrt(delta * c.radius_eff)
        if self.normal == "hooke":
            energy = 0.5 * k * delta**2
        else:
            energy = 0.4 * k * safe_sqrt(c.radius_eff) * delta**2.5
        if self.normal == "dmt":
            energy = energy - 4.0 * math.pi * p.cohesion * c.radius_eff * delta
        if self.normal == "jkr":  # Hertz's where cohesion = 0
            cohesive, a_jkr, _, e_jkr = self._jkr(p, c.radius_eff, c.overlap, c.mask)
            a, energy = jnp.where(cohesive, a_jkr, a), jnp.where(cohesive, e_jkr, energy)
        if "shear" in history:
            k_t = self.tangential_stiffness(p) * (1.0 if self.tangential == "linear_history" else a)
            energy = energy + 0.5 * k_t * dot(history["shear"], history["shear"])
        if "roll" in history:
            if self.rolling == "sds":
                k_r = p.k_roll
            else:
                k_r = 2.25 * p.mu_roll**2 * (k if self.normal == "hooke" else 1.5 * k * a)
            energy = energy + 0.5 * k_r * dot(history["roll"], history["roll"])
        if self.twisting == "sds":
            energy = energy + 0.5 * p.k_twist * history["twist"] ** 2
        elif self.twisting == "marshall":
            energy = energy + 0.25 * self.tangential_stiffness(p) * a**2 * history["twist"] ** 2
        return jnp.where(c.mask, energy, 0.0)

    def sliding(self, c, p, history=()):
        """Contacts whose tangential force is at the Coulomb cap (the history's force, without this step's growth)."""
        _, f_t, _, _ = self.block(c, p, history, 0.0)
        _, _, _, _, crit = self._normal(c, p)
        return c.mask & (safe_norm(f_t) >= (1.0 - 1e-9) * p.mu * crit)


def _nonzero(value):
    # numpy: under an outer jit even a concrete (closed-over) value's jnp comparison is traced
    return is_concrete(value) and bool(np.any(np.asarray(value) != 0))


def from_lammps(text):
    """(law, params) from the text of a `pair_style granular` pair_coeff after the type numbers, e.g.
    "hertz/material 1e5 0.3 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji rolling sds 500 20 0.1
    twisting marshall", with LAMMPS' defaults (damping viscoelastic, no rolling or twisting)."""
    words = text.split()
    if not words or words[0] not in NORMAL:
        hint = " (mdr is not implemented)" if words and words[0] == "mdr" else ""
        raise ValueError(f"{text!r}: a pair granular coefficient text starts with a normal model, one of "
                         f"{sorted(NORMAL)}{hint}.")

    def numbers(model, start, count, null_ok=()):
        got = words[start:start + count]
        if len(got) < count:
            raise ValueError(f"{text!r}: {model} takes {count} coefficients, got {len(got)}.")
        out = []
        for i, w in enumerate(got):
            if w == "NULL" and i in null_ok:
                out.append(None)
                continue
            try:
                out.append(float(w))
            except ValueError:
                raise ValueError(f"{text!r}: coefficient {i + 1} of {model} = {w!r} is not a number.") from None
        return out, start + count

    options, values = {"normal": words[0]}, {}
    coeffs, i = numbers(words[0], 1, NORMAL[words[0]])
    if words[0] in ("hooke", "hertz"):
        values.update(kn=coeffs[0], damp=coeffs[1])
    else:
        values.update(E=coeffs[0], damp=coeffs[1], nu=coeffs[2])
        if words[0] in COHESIVE:
            values["cohesion"] = coeffs[3]
    while i < len(words):
        key = words[i]
        model = words[i + 1] if i + 1 < len(words) else None
        if key == "limit_damping":
            options["limit_damping"] = True
            i += 1
        elif key == "damping":
            if model not in DAMPING:
                raise ValueError(f"{text!r}: damping {model!r}; choose one of {DAMPING}.")
            options["damping"] = model
            i += 2
        elif key == "tangential":
            if model not in TANGENTIAL:
                raise ValueError(f"{text!r}: tangential {model!r}; choose one of {tuple(TANGENTIAL)}.")
            options["tangential"] = model
            if model == "linear_nohistory":
                (xt, mu), i = numbers(model, i + 2, 2)
                values.update(xt=xt, mu=mu)
            else:
                (kt, xt, mu), i = numbers(model, i + 2, 3, null_ok=(0,) if model.startswith("mindlin") else ())
                if kt is None:
                    options["kt_from_material"] = True
                else:
                    values["kt"] = kt
                values.update(xt=xt, mu=mu)
        elif key in ("rolling", "twisting"):  # "rolling constant mu_roll", "rolling epsd2 mu_roll": jaxrot's own
            models = ROLLING if key == "rolling" else TWISTING
            if model not in models:
                raise ValueError(f"{text!r}: {key} {model!r}; choose one of {tuple(models)}.")
            options[key] = model
            coeffs, i = numbers(model, i + 2, len(models[model]))
            values.update(zip(models[model], coeffs))
        else:
            raise ValueError(f"{text!r}: {key!r} is not a pair granular keyword here; give damping, tangential, "
                             "rolling, twisting or limit_damping.")
    if "tangential" not in options:
        raise ValueError(f"{text!r}: pair granular needs a tangential model (e.g. tangential linear_history "
                         "kt xt mu).")
    law = Granular(**options)
    params = GranularParams(**values)
    law.check_params(params)
    return law, params
