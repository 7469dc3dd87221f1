"""Contact laws: pure functions from candidate contacts and parameters to forces.

A law is an object with a bool attribute `friction` and two methods:

- `init_history(shape, dtype)`: the per-contact state the law carries between
  steps for a block of candidates of `shape` ((N, K) pairs or (N, W) walls),
  a pytree of arrays (shape + ...); `()` for history-free laws.
- `block(contacts, params, history) -> (force, f_t, history)`: for one block
  of candidate contacts (`jaxrot.contacts.Contacts`, shape S), the force on
  sphere i (a `jaxrot.vector.Vec3` of S arrays), its tangential part F_t
  (from which the torque -arm x_hat x F_t is formed; None without friction)
  and the new history.

The forces module zeroes non-contacts, sums over candidates (pair slots in
blocks, skipping the empty ones) and remaps pair history across neighbour-list
rebuilds (`jaxrot.contacts.remap_pair_history`), so a law only describes the
physics of one contact.
"""

import dataclasses

import jax.numpy as jnp

from jaxrot.contacts import Contacts
from jaxrot.state import ContactParams
from jaxrot.vector import safe_norm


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
class SpringDashpotHaffWerner:
    """The lecture's law: spring-dashpot normal force and Haff-Werner friction (LAMMPS gran/hooke).

    Attributes:
      clamp_normal: clamp the normal force at zero (no attraction).
      friction: include the tangential force; without it there are no torques.
    """

    clamp_normal: bool = False
    friction: bool = True

    def init_history(self, shape, dtype):
        return ()

    def block(self, c: Contacts, p: ContactParams, history=()):
        f_n = spring_dashpot_normal(c.overlap, c.normal_velocity(), p.k_n, p.gamma_n, self.clamp_normal)
        force = c.normal * f_n
        if not self.friction:
            return force, None, history
        f_t = haff_werner_tangential(c.surface_velocity(), jnp.abs(f_n), p.gamma_t, p.mu)
        return force + f_t, f_t, history
