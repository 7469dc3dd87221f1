"""The lecture's contact law: spring-dashpot normal force and Haff-Werner friction (LAMMPS gran/hooke).

F_n = k_n xi + gamma_n xi_dot along x_hat_ij, F_t = -v_hat_s min(gamma_t |v_s|, mu |F_n|),
history-free. Its parameters are `ContactParams`; its stability analysis
(the explicit spring-dashpot's and the viscous friction's dt limits, the
restitution error of a time step) is `jaxrot.stability`.
"""

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxrot.contacts import Contacts
from jaxrot.laws.base import ContactLaw, effective_mass, param, params_dataclass
from jaxrot.vector import safe_norm


@params_dataclass
class ContactParams:
    """Parameters of the lecture's contact law, shared by sphere-sphere and sphere-wall contacts.

    Damping is in the lecture's convention: a force per unit relative velocity
    (LAMMPS `gran/hooke` instead multiplies its gammas by the pair's effective mass).

    Attributes:
      k_n: normal spring constant K [force / length].
      gamma_n: normal damping gamma [force / velocity].
      gamma_t: tangential (Haff-Werner) viscous friction gamma^t [force / velocity].
      mu: Coulomb coefficient capping |F_t| at mu |F_n| [dimensionless].
    """

    k_n: Any = param(doc="normal spring constant K [force / length]")
    gamma_n: Any = param(0.0, doc="normal damping gamma [force / velocity]")
    gamma_t: Any = param(0.0, doc="tangential viscous friction gamma^t [force / velocity]")
    mu: Any = param(0.0, doc="Coulomb coefficient [dimensionless]")


def contact_duration(params: ContactParams, mass_i, mass_j=math.inf):
    """Duration of a spring-dashpot collision, pi / omega_d, for a pair of masses.

    With m = effective mass, omega_0^2 = k_n / m, beta = gamma_n / (2 m) and
    omega_d = sqrt(omega_0^2 - beta^2). An overdamped pair (beta >= omega_0) has
    no rebound; it returns pi / omega_0 there, the time scale of the spring.
    Without the clamp this is the exact duration; with it, contacts end earlier.
    """
    m = effective_mass(mass_i, mass_j)
    k = np.asarray(params.k_n, float)
    beta = np.asarray(params.gamma_n, float) / (2 * m)
    with np.errstate(divide="ignore", invalid="ignore"):
        omega0_sq = k / m
        omega_d_sq = np.where(beta**2 < omega0_sq, omega0_sq - beta**2, omega0_sq)
        return np.where(k > 0, np.pi / np.sqrt(omega_d_sq), np.inf)


def params_from_restitution(restitution, contact_time, mass_i, mass_j=math.inf, gamma_t=0.0, mu=0.0):
    """`ContactParams` whose unclamped spring-dashpot gives `restitution` and `contact_time`.

    For the pair's effective mass m, the normal overlap obeys m d'' + gamma_n d' + k_n d = 0
    during contact, so with beta = -ln(e) / t_c and omega_d = pi / t_c:
    k_n = m (omega_d^2 + beta^2), gamma_n = 2 m beta. `mass_j` defaults to a wall.
    """
    e = float(restitution)
    t_c = float(contact_time)
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution = {e} must lie in (0, 1].")
    if not t_c > 0:
        raise ValueError(f"contact_time = {t_c} must be > 0.")
    m = float(effective_mass(mass_i, mass_j))
    beta = -math.log(e) / t_c
    omega_d = math.pi / t_c
    return ContactParams(k_n=m * (omega_d**2 + beta**2), gamma_n=2 * m * beta, gamma_t=gamma_t, mu=mu)


def restitution_params(contact_time, mass_i, mass_j=math.inf):
    """A parametrisation by restitution e (and gamma_t, mu): (values, base) -> ContactParams.

    The traced counterpart of `params_from_restitution`: for a fixed contact
    duration t_c and effective mass m, k_n = m (omega_d^2 + beta^2),
    gamma_n = 2 m beta with beta = -ln(e) / t_c, omega_d = pi / t_c. Use it as
    `calibrate.fit(..., guess={"restitution": 0.6}, to_params=restitution_params(t_c, m))`.
    """
    m = float(mass_i) / (1.0 + float(mass_i) / float(mass_j))
    omega_d = math.pi / float(contact_time)

    def to_params(values, base):
        values = dict(values)
        e = values.pop("restitution")
        beta = -jnp.log(e) / contact_time
        return dataclasses.replace(base, k_n=m * (omega_d**2 + beta**2), gamma_n=2 * m * beta, **values)

    return to_params

def spring_dashpot_normal(overlap, v_n, k_n, gamma_n, clamp=False):
    """Magnitude along x_hat_ij of the lecture's F_n = K xi + gamma xi_dot.

    With xi = x_hat (sigma - |x_ij|) and xi_dot = -x_hat (x_hat . v_ij), the force
    on i is x_hat (k_n overlap - gamma_n v_n); positive pushes the spheres apart.
    `clamp` takes max(., 0) so a separating, damped contact never attracts.

    Args:
      overlap: sigma - |x_ij| [length], only meaningful where > 0.
      v_n: x_hat . v_ij [length / time].
    """
    f_n = k_n * overlap - gamma_n * v_n
    return jnp.maximum(f_n, 0.0) if clamp else f_n


def haff_werner_tangential(v_surf, f_n_abs, gamma_t, mu):
    """F_t = -v_hat_surf min(gamma_t |v_surf|, mu |F_n|), a Vec3 like v_surf.

    Written as -v_surf times gamma_t (sticking, viscous) or mu |F_n| / |v_surf|
    (sliding), so zero slip has a finite value and gradient. In the sticking
    branch F_t does not depend on mu: the gradient with respect to mu is zero.
    """
    slip = safe_norm(v_surf)
    cap = mu * f_n_abs
    # At a zero cap with gamma_t > 0, F_t = 0 for every v_surf, also at zero slip:
    # take the sliding branch there so that dF_t/dv_surf is 0, not -gamma_t.
    sliding = (gamma_t * slip > cap) | ((cap == 0) & (gamma_t > 0))
    scale = jnp.where(sliding, cap / jnp.where(slip > 0, slip, 1.0), gamma_t)
    return v_surf * -scale


@dataclasses.dataclass(frozen=True)
class SpringDashpotHaffWerner(ContactLaw):
    """The lecture's law: spring-dashpot normal force and Haff-Werner friction (LAMMPS gran/hooke).

    Attributes:
      clamp_normal: clamp the normal force at zero (no attraction).
      friction: include the tangential force; without it there are no torques.
    """

    clamp_normal: bool = False
    friction: bool = True

    Params = ContactParams

    def normal_force(self, c: Contacts, p: ContactParams):
        """|F_n| along x_hat (positive pushes apart), shape S."""
        return spring_dashpot_normal(c.overlap, c.normal_velocity(), p.k_n, p.gamma_n, self.clamp_normal)

    def block(self, c: Contacts, p: ContactParams, history=(), dt=None):
        f_n = self.normal_force(c, p)
        force = c.normal * f_n
        if not self.friction:
            return force, None, history
        f_t = haff_werner_tangential(c.surface_velocity(), jnp.abs(f_n), p.gamma_t, p.mu)
        return force + f_t, f_t, history

    def contact_duration(self, params, mass_i, mass_j=math.inf, radius_i=None, radius_j=None):
        return contact_duration(params, mass_i, mass_j)

    def elastic_energy(self, c: Contacts, p: ContactParams, history=()):
        """1/2 k_n overlap^2 per contact [energy]."""
        return jnp.where(c.mask, 0.5 * p.k_n * c.overlap**2, 0.0)

    def sliding(self, c: Contacts, p: ContactParams, history=()):
        """gamma_t |v_s| > mu |F_n|: the Coulomb branch, where F_t depends on mu (sticking: d F / d mu = 0)."""
        return c.mask & (p.gamma_t * safe_norm(c.surface_velocity()) > p.mu * jnp.abs(self.normal_force(c, p)))

    def time_step_warnings(self, scene, params):
        from jaxrot import stability  # the law's stability analysis, a host-side module

        return stability.time_step_warnings(scene, params)

    @classmethod
    def table_keys(cls):
        return {
            "restitution": ("in (0, 1]", None, "coefficient of restitution in (0, 1]"),
            "contact_time": ("> 0", None, "contact duration of the lightest pair > 0"),
            "k_n": ("> 0", None, "normal spring constant > 0"),
            "gamma_n": (">= 0", None, "normal damping >= 0"),
            "gamma_t": (">= 0", 0.0, "tangential damping >= 0"),
            "mu": (">= 0", 0.0, "friction coefficient >= 0"),
        }

    def params_from_table(self, table, mass_i, mass_j=math.inf):
        """From restitution and contact_time (of the lightest pair, mass_i and mass_j), or k_n (and gamma_n);
        gamma_t and mu by name."""
        table = {k: v for k, v in table.items() if v is not None}
        allowed = {"restitution", "contact_time", "k_n", "gamma_n", "gamma_t", "mu"}
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise ValueError(f"unknown key(s) {unknown}; the lecture's law takes {sorted(allowed)}")
        by_e = "restitution" in table or "contact_time" in table
        by_k = "k_n" in table or "gamma_n" in table
        if by_e == by_k:
            raise ValueError("give either restitution and contact_time, or k_n (and gamma_n), not both")
        rest = {k: table.pop(k) for k in ("gamma_t", "mu") if k in table}
        if by_e:
            if not ("restitution" in table and "contact_time" in table):
                raise ValueError("restitution and contact_time go together; give both")
            return params_from_restitution(table["restitution"], table["contact_time"], mass_i, mass_j, **rest)
        if "k_n" not in table:
            raise ValueError("gamma_n needs k_n")
        return ContactParams(k_n=table["k_n"], gamma_n=table.get("gamma_n", 0.0), **rest)
