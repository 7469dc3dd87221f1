"""Smooth variants of the lecture's contact law, for gradients where the exact law gives none.

The exact law has two switches that make gradients uninformative:

- the Coulomb cap F_t = -v_hat_s min(gamma_t |v_s|, mu |F_n|): in a sticking
  contact (gamma_t |v_s| < mu |F_n|) the force does not depend on mu, so
  d/d mu is exactly 0 however close the contact is to sliding;
- the contact onset: the dashpot term -gamma_n v_n jumps from 0 to a finite
  value when the overlap becomes positive, so the force is discontinuous in
  time and in the initial state.

`SmoothSpringDashpotHaffWerner(smoothing=eps)` replaces them with

- a soft minimum for the cap. With a = gamma_t |v_s| and c = mu |F_n|,
  min(a, c) = a c / max(a, c), and max is replaced by the smooth maximum
  smax(a, c) = (a + c + sqrt((a - c)^2 + eps^2 (a + c)^2)) / 2,
  so |F_t| = a c / smax(a, c). It is never larger than the exact cap, it is
  off by at most a factor 1/(1 + eps) (at a = c), and by O(eps^2) away from
  the switch; at zero slip it is the viscous law with gamma_t / (1 + O(eps^2)),
  so F_t is still zero and smooth there. In a sticking contact d|F_t|/d mu is
  of order eps^2 instead of exactly 0.
- optionally (`smooth_onset=True`) a ramp on the dashpot,
  F_n = k_n delta - gamma_n v_n tanh(delta / (eps R_min)), which makes the
  normal force continuous (zero) at the onset; it changes the law only for
  overlaps below a few eps R_min.

Both converge to the exact law as eps -> 0, linearly in eps in the worst case
(`tests/test_smooth.py`). They are off by default: `Scene(law=...)` takes this
law explicitly, e.g.

    scene = jaxrot.Scene(radius, mass, ..., law=SmoothSpringDashpotHaffWerner(smoothing=1e-2))

A smooth law is a different model: fit with it to get off a zero gradient,
then refine (or report) with the exact law.
"""

import dataclasses

import jax.numpy as jnp

from jaxrot.contacts import Contacts
from jaxrot.laws.lecture import ContactParams, SpringDashpotHaffWerner
from jaxrot.vector import safe_norm


def soft_coulomb_scale(slip, f_n_abs, gamma_t, mu, smoothing):
    """The factor s with F_t = -s v_s: gamma_t c / smax(gamma_t |v_s|, c), c = mu |F_n|.

    Exact limit (smoothing -> 0): gamma_t where gamma_t |v_s| < c (sticking),
    c / |v_s| where sliding. Where a = c = 0 (no slip and no cap) it is gamma_t.
    """
    a = gamma_t * slip
    c = mu * f_n_abs
    total = a + c
    safe = total > 0
    t = jnp.where(safe, total, 1.0)  # double where: no 0/0 in value or gradient
    smax = 0.5 * (t + jnp.sqrt((a - c) ** 2 + (smoothing * t) ** 2))
    return jnp.where(safe, gamma_t * c / smax, gamma_t)


def smooth_haff_werner_tangential(v_surf, f_n_abs, gamma_t, mu, smoothing):
    """F_t = -v_hat_s softmin(gamma_t |v_s|, mu |F_n|), shape (3, ...)."""
    return -soft_coulomb_scale(safe_norm(v_surf), f_n_abs, gamma_t, mu, smoothing) * v_surf


@dataclasses.dataclass(frozen=True, kw_only=True)
class SmoothSpringDashpotHaffWerner(SpringDashpotHaffWerner):
    """The lecture's law with a soft Coulomb cap and, optionally, a smooth contact onset.

    Its parameters, contact duration, energy and stability limits are the
    lecture's law's (`ContactParams`).

    Attributes:
      smoothing: eps > 0, the relative width of the soft minimum (and of the
        onset ramp, in units of the smaller radius); 0 is the exact law.
      friction: include the tangential force; without it there are no torques.
      clamp_normal: clamp the normal force at zero (no attraction).
      smooth_onset: ramp the dashpot in over overlaps ~ eps R so F_n is continuous at onset.
    """

    smoothing: float = 1e-2
    smooth_onset: bool = False

    def __post_init__(self):
        if not (isinstance(self.smoothing, (int, float)) and self.smoothing >= 0):
            raise ValueError(
                f"smoothing = {self.smoothing!r} must be a number >= 0 (the relative width of the soft "
                "minimum; 1e-2 is a good start, 0 is the exact law)."
            )
        if self.smooth_onset and self.smoothing == 0:
            raise ValueError("smooth_onset=True needs smoothing > 0 (the ramp width is smoothing * radius).")

    def normal_force(self, c: Contacts, p: ContactParams):
        if not self.smooth_onset:
            return super().normal_force(c, p)
        # the dashpot grows from 0 at first touch, so F_n has no jump at the onset
        ramp = jnp.tanh(jnp.maximum(c.overlap, 0.0) / (self.smoothing * c.size))
        f_n = p.k_n * c.overlap - p.gamma_n * ramp * c.normal_velocity()
        return jnp.maximum(f_n, 0.0) if self.clamp_normal else f_n

    def block(self, c: Contacts, p: ContactParams, history=(), dt=None):
        f_n = self.normal_force(c, p)
        force = c.normal * f_n
        if not self.friction:
            return force, None, history
        f_t = smooth_haff_werner_tangential(c.surface_velocity(), jnp.abs(f_n), p.gamma_t, p.mu, self.smoothing)
        return force + f_t, f_t, history
