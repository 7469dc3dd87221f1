"""The two pytrees that flow through a simulation: `State` and `ContactParams`.

Every leaf is an array (or a jax-md neighbour list, itself a pytree), so both
pass through `jit`, `lax.scan`, `vmap` and `grad` unchanged. `ContactParams`
holds the differentiable physics; `State` the dynamical variables.
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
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

    k_n: Any
    gamma_n: Any = 0.0
    gamma_t: Any = 0.0
    mu: Any = 0.0

    def __post_init__(self):
        # values come in here (also when JAX rebuilds the pytree with tracers or placeholders):
        # refuse only what is certainly not a number, so that a typo fails now, not deep in a run
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (str, bytes, bool, np.bool_)) or (
                isinstance(value, np.ndarray) and value.dtype.kind in "USOb"
            ):
                raise ValueError(
                    f"ContactParams.{f.name} = {value!r} is a {type(value).__name__}"
                    + (f" of {value.dtype}" if isinstance(value, np.ndarray) else "")
                    + "; give a number or an array of numbers (e.g. 0.3)."
                )

    def astype(self, dtype):
        """The same parameters as arrays of `dtype`."""
        return jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), self)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Dynamical state of N spheres.

    Attributes:
      x: (N, 3) positions [length], world coordinates (wrapped into a periodic box).
      v: (N, 3) velocities [length / time].
      q: (N, 4) unit quaternions, scalar first, rotating body frame to world frame.
      omega: (N, 3) angular velocities in the world frame [1 / time].
      force: (N, 3) total force at the current x (contacts and gravity) [force].
      torque: (N, 3) total torque at the current x [force * length].
      neighbors: jax-md neighbour list (dense format, (N, capacity) indices).
      history: per-contact state of the contact law (an empty tuple for
        history-free laws such as the lecture's), laid out like the candidates.
      step: number of steps taken (int32 scalar).
      error: bit flags of `jaxrot.errors` raised so far (int32 scalar): fatal
        ones stop the state changing, warnings only accumulate.
      x_lo: (N, 3) in float32, None in float64: the part of each position below
        float32's resolution at x, so that the position is x + x_lo to about
        2^-48 of |x| (a compensated, "double-float" sum). Far from the origin a
        step's drift v dt falls below the spacing of float32 numbers near x;
        the drift and the contact geometry use x + x_lo, so a scene 1e4 radii
        out is as accurate as at the origin. x alone is the position rounded
        to float32; it carries all derivatives (x_lo none).
    """

    x: jax.Array
    v: jax.Array
    q: jax.Array
    omega: jax.Array
    force: jax.Array
    torque: jax.Array
    neighbors: Any
    history: Any
    step: jax.Array
    error: jax.Array
    x_lo: Any = None

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def check_params(params: ContactParams) -> None:
    """Host-side check that every concrete parameter is finite and non-negative.

    Traced parameters (inside jit or grad) are skipped: they are checked where
    they enter from the host.
    """
    for name in ("k_n", "gamma_n", "gamma_t", "mu"):
        value = getattr(params, name)
        if isinstance(value, jax.core.Tracer):
            continue
        a = np.asarray(value)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"ContactParams.{name} = {value} is not finite; give a finite value >= 0.")
        if np.any(a < 0):
            raise ValueError(
                f"ContactParams.{name} = {value} is negative; {name} must be >= 0 "
                "(a negative value would feed energy into contacts)."
            )


def is_concrete(params: ContactParams) -> bool:
    return not any(isinstance(p, jax.core.Tracer) for p in jax.tree_util.tree_leaves(params))


def effective_mass(mass_i, mass_j=math.inf):
    """m_i m_j / (m_i + m_j); a wall (mass_j = inf) gives m_i."""
    mass_i = np.asarray(mass_i, float)
    mass_j = np.asarray(mass_j, float)
    # m_i / (1 + m_i / m_j) is m_i for a wall without an inf / inf
    return mass_i / (1.0 + mass_i / mass_j)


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
