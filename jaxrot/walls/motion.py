"""Rigid motion of walls: a pose (d(t), R(t)) about a centre c, traced in t and in its parameters.

A point p of a wall's still geometry is at y = c + d(t) + R(t) (p - c) at time
t = step * dt. A motion's parameters (`args`, a dict of arrays) live in the
state (`State.walls`, one entry per wall), so `jax.grad` and `vmap` see them:
d outcome / d drum speed is a derivative with respect to
`state.walls[k]["angular_velocity"]`. The velocities the contacts need come
from the pose itself (forward mode in t): v = d'(t), Omega = 2 vec(q' q*).

- `Rigid(velocity, angular_velocity, center)`: constant velocity and angular
  velocity (a conveyor floor, LAMMPS' `shear`; a rotating drum).
- `Wiggle(amplitude, period)`: LAMMPS' `wiggle`, d(t) = A (1 - cos(2 pi t / T)).
- `Prescribed(pose_fn, args, center)`: any traceable pose_fn(t, args) -> (d (3,), q (4,)).
"""

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import quaternion
from jaxrot.vector import safe_norm
from jaxrot.walls.base import finite_number, positive, vector3


def rotation(phi):
    """The unit quaternion of the rotation vector phi (3,): angle |phi| about phi / |phi|; smooth at phi = 0."""
    angle = safe_norm(phi)
    half = 0.5 * angle
    # sin(a/2) / a, written with sinc so that phi = 0 has the limit 1/2 and a finite derivative
    return jnp.concatenate([jnp.cos(half)[None], phi * (0.5 * jnp.sinc(half / math.pi))])


class Motion:
    """A wall's rigid motion. Subclasses give `center` (3,) (None: the wall's reference point, filled in by
    the wall), `args` (the initial parameters, a dict of float arrays) and `pose(t, args) -> (d (3,), q (4,))`."""

    center: np.ndarray
    args: dict

    def pose(self, t, args):
        raise NotImplementedError

    def frame(self, t, args):
        """(d, R, v, Omega) at time t: displacement (3,), rotation matrix (3, 3), and the velocity and
        angular velocity of the pose (3,), by forward mode in t."""
        (d, q), (d_dot, q_dot) = jax.jvp(lambda s: self.pose(s, args), (t,), (jnp.ones_like(t),))
        omega = 2.0 * quaternion.multiply(q_dot, quaternion.conjugate(q))[1:]
        return d, quaternion.rotate(q[None], jnp.eye(3, dtype=q.dtype)).T, d_dot, omega

    def describe(self):
        args = ", ".join(f"{k}={np.asarray(v).tolist()}" for k, v in sorted(self.args.items()))
        return f"{type(self).__name__}(center={np.asarray(self.center).tolist()}, {args})"


def _arg_vectors(**values):
    return {k: vector3(v, k) for k, v in values.items()}


@dataclasses.dataclass(frozen=True, eq=False)
class Rigid(Motion):
    """Constant velocity V and angular velocity Omega about `center`: d = V t, R = exp(Omega t).

    `center` defaults to the wall's own reference point (a cylinder's `point`
    on its axis, a sphere's centre, a plane's point), so a drum given only
    its angular velocity turns about its axis.

    A plane moving in itself is LAMMPS' `fix wall/gran ... shear`; a cylinder
    turning about its own axis is a rotating drum (geometry unchanged, its
    surface moves at Omega x r).

    `start` (static, >= 0): the wall stays still until t = start and moves
    from there, d = V (t - start) (a cylinder lifted off a settled heap, a lid
    set going once the bed has settled). `stop` (static, > start, or None:
    never): it stops at t = stop and stays where it got to, d = V (stop -
    start) (a floor raised to close a shear cell to its gap).
    """

    velocity: np.ndarray = (0.0, 0.0, 0.0)
    angular_velocity: np.ndarray = (0.0, 0.0, 0.0)
    center: np.ndarray = None
    start: float = 0.0
    stop: float = None

    def __post_init__(self):
        if self.center is not None:
            object.__setattr__(self, "center", vector3(self.center, "Rigid center"))
        if not (finite_number(self.start) and self.start >= 0):
            raise ValueError(f"Rigid start = {self.start!r} must be a finite time >= 0 (when the motion begins).")
        object.__setattr__(self, "start", float(self.start))
        if self.stop is not None:
            if not (finite_number(self.stop) and self.stop > self.start):
                raise ValueError(f"Rigid stop = {self.stop!r} must be a finite time after start = {self.start!r} "
                                 "(when the motion ends), or None (it never ends).")
            object.__setattr__(self, "stop", float(self.stop))
        args = _arg_vectors(velocity=self.velocity, angular_velocity=self.angular_velocity)
        object.__setattr__(self, "velocity", args["velocity"])
        object.__setattr__(self, "angular_velocity", args["angular_velocity"])

    @property
    def args(self):
        return {"velocity": self.velocity, "angular_velocity": self.angular_velocity}

    def pose(self, t, args):
        if self.stop is not None:
            t = jnp.minimum(t, self.stop)
        if self.start:
            t = jnp.maximum(t - self.start, 0.0)
        return args["velocity"] * t, rotation(args["angular_velocity"] * t)

    def describe(self):
        return (super().describe() + (f" from t = {self.start!r}" if self.start else "")
                + (f" until t = {self.stop!r}" if self.stop is not None else ""))


@dataclasses.dataclass(frozen=True, eq=False)
class Wiggle(Motion):
    """LAMMPS' `wiggle`: d(t) = A (1 - cos(w t)), w = 2 pi / period, so d'(t) = A w sin(w t), no rotation."""

    amplitude: np.ndarray
    period: float

    def __post_init__(self):
        object.__setattr__(self, "amplitude", vector3(self.amplitude, "Wiggle amplitude"))
        object.__setattr__(self, "period", positive(self.period, "Wiggle period"))

    center = property(lambda self: np.zeros(3))

    @property
    def args(self):
        return {"amplitude": self.amplitude, "angular_frequency": np.asarray(2 * math.pi / self.period)}

    def pose(self, t, args):
        a, w = args["amplitude"], args["angular_frequency"]
        return a * (1 - jnp.cos(w * t)), jnp.asarray(quaternion.IDENTITY, a.dtype)


@dataclasses.dataclass(frozen=True, eq=False)
class Prescribed(Motion):
    """A pose given as a function: pose(t, args) -> (d (3,), q (4,) unit quaternion), traceable in t and args.

    Args:
      pose_fn: the function (static; it must not capture traced values, pass them in `args`); q must be a
        unit quaternion.
      args: dict of its parameters (numbers or arrays): they start `State.walls[k]`.
      center: (3,) the point the rotation turns about; default the wall's reference point.
    """

    pose_fn: Callable
    args: dict = dataclasses.field(default_factory=dict)
    center: np.ndarray = None

    def __post_init__(self):
        if not callable(self.pose_fn):
            raise ValueError(f"Prescribed pose = {self.pose_fn!r} must be a function pose(t, args) -> (d, q).")
        if not isinstance(self.args, dict):
            raise ValueError(f"Prescribed args = {self.args!r} must be a dict of numbers or arrays.")
        object.__setattr__(self, "args", {k: np.asarray(v, dtype=float) for k, v in self.args.items()})
        bad = [k for k, v in self.args.items() if not np.all(np.isfinite(v))]
        if bad:
            raise ValueError(f"Prescribed args {bad} must be finite.")
        if self.center is not None:
            object.__setattr__(self, "center", vector3(self.center, "Prescribed center"))
        d, q = jax.eval_shape(self.pose_fn, jnp.zeros(()), self.args)
        if d.shape != (3,) or q.shape != (4,):
            raise ValueError(f"Prescribed pose returns shapes {d.shape}, {q.shape}; it must return (d (3,), q (4,)).")

    def pose(self, t, args):
        return self.pose_fn(t, args)

    def describe(self):
        return f"Prescribed({getattr(self.pose_fn, '__qualname__', repr(self.pose_fn))}, " + super().describe()
